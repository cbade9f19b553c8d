"""Differentiable O(joints) forward kinematics of a body model, for KAMA and the refinement.

:class:`Kinematics` evaluates the same keypoints as
``BodyModel.keypoints`` (it reuses the model's precomputed
``kp_pairs`` — the fixed joint-frame keypoint offsets) and, on request, their
analytic Jacobians with respect to the local axis-angle pose ``theta`` (24, 3)
and the shape ``betas`` (B,). It is written for one frame at a time and for
speed: a handful of batched numpy calls per evaluation, no per-vertex work.

Derivation (all in model space, before ``scale`` and ``trans``):

1. ``R_j = exp(theta_j)``; global rotations ``G_j = G_p(j) R_j`` (by tree level);
   posed joints ``g = Anc @ (Gpar @ o)`` with ``o_j = J_j - J_p(j)`` (``o_0 = J_0``),
   ``Gpar_j = G_p(j)`` (identity for the root) and ``Anc[j, a] = 1`` when ``a`` is
   ``j`` or one of its ancestors.
2. Keypoint ``k`` is a sum over (keypoint, joint) pairs ``n = (k, i)``:
   ``term_n = G_i q_n + c_n g_i`` with ``q_n = p_n - c_n J_i``.
3. Pose Jacobian: perturbing ``theta_a`` by ``d`` turns joint ``a``'s subtree
   about ``g_a`` by the world rotation vector ``w = G_a Jr(theta_a) d``
   (``Jr`` = right Jacobian of SO(3): ``exp(theta + d) = exp(theta) exp(Jr d)``),
   so ``d term_n = w x (term_n - c_n g_a)`` for every ancestor-or-self ``a`` of
   ``i``; summed per (keypoint, joint) combination into a lever ``L_ka`` and
   ``dkp_k/dtheta_a = -[L_ka]x G_a Jr(theta_a)``.
4. Shape Jacobian: ``q_n`` and ``o_j`` are linear in betas, so
   ``dkp_k/dbeta = sum_n G_i dq_n + c_n dg_i`` with ``dg = Anc @ (Gpar @ dO)``.

Pose blend shapes (``posedirs``, SMPL files only) enter the keypoint values
exactly; their (small) contribution to the Jacobian is left out, so with a
posedirs model the Gauss-Newton steps are slightly inexact (still converge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocapd.fitting._jit import carray, njit
from mocapd.fitting.types import N_JOINTS, N_KP

__all__ = ["Kinematics", "ShapeState", "FKState", "right_jacobian", "exp_and_right_jacobian"]

_EYE3 = np.eye(3)


def right_jacobian(theta: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3) at rotation vectors (n, 3) -> (n, 3, 3).

    ``Jr = I - (1 - cos t)/t^2 K + (t - sin t)/t^3 K^2``, K = [theta]x; Taylor
    branch below 1e-4 rad (``1/2 - t^2/24`` and ``1/6 - t^2/120``).
    """
    t2 = np.einsum("ni,ni->n", theta, theta)
    t = np.sqrt(t2)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - np.sin(ts)) / (ts * ts * ts))
    K = _skew(theta)
    return _EYE3 - a[:, None, None] * K + b[:, None, None] * (K @ K)


def exp_and_right_jacobian(theta: np.ndarray, jac: bool = True):
    """Rotation vectors (n, 3) -> (R (n, 3, 3), Jr (n, 3, 3) | None), sharing K and K^2.

    ``R = I + sin(t)/t K + (1 - cos t)/t^2 K^2`` (same as ``rotations.rotvec_to_rotmat``,
    fused here with the right Jacobian for the hot path), written with the half angle
    ``h = sin(t/2)/t`` (``sin t / t = 2 h cos(t/2)``, ``(1 - cos t)/t^2 = 2 h^2``: no
    cancellation); Taylor below 1e-4 rad. One compiled kernel (:func:`_exp_jr_kernel`).
    """
    th = carray(theta).reshape(-1, 3)
    R, Jr = _exp_jr_kernel(th, bool(jac))
    return R, (Jr if jac else None)


@njit
def _exp_jr_kernel(theta, jac):
    n = theta.shape[0]
    R = np.empty((n, 3, 3))
    Jr = np.empty((n if jac else 0, 3, 3))
    for j in range(n):
        _exp_jr_into(theta[j, 0], theta[j, 1], theta[j, 2], R[j], Jr[j] if jac else R[j], jac)
    return R, Jr


@njit
def _exp_jr_into(x, y, z, R, Jr, jac):
    """One rotation vector's exp into R (3, 3) and, with ``jac``, its right Jacobian into Jr
    (without, Jr is not touched: any 3 x 3 may be passed). :func:`_exp_jr_kernel`'s body, and
    KAMA's single rotations, which have no output arrays to spare."""
    t2 = x * x + y * y + z * z
    if t2 < 1e-8:  # t < 1e-4: Taylor
        h = 0.5 - t2 / 48.0
        ch = 1.0 - t2 / 8.0
        cc = 1.0 / 6.0 - t2 / 120.0
    else:
        t = np.sqrt(t2)
        sh = np.sin(0.5 * t)
        ch = np.cos(0.5 * t)
        h = sh / t
        cc = (t - 2.0 * sh * ch) / (t2 * t)
    a = 2.0 * h * ch
    b = 2.0 * h * h
    K = ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))
    v = (x, y, z)
    for r in range(3):
        for s in range(3):
            k2 = v[r] * v[s] - (t2 if r == s else 0.0)
            e = 1.0 if r == s else 0.0
            R[r, s] = e + a * K[r][s] + b * k2
            if jac:
                Jr[r, s] = e - b * K[r][s] + cc * k2


def exp_and_right_jacobian_numpy(theta: np.ndarray, jac: bool = True):
    """:func:`exp_and_right_jacobian` in numpy (reference for the tests)."""
    t2 = np.einsum("ni,ni->n", theta, theta)
    t = np.sqrt(t2)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    sh, ch = np.sin(0.5 * ts), np.cos(0.5 * ts)
    h = np.where(small, 0.5 - t2 / 48.0, sh / ts)
    ch = np.where(small, 1.0 - t2 / 8.0, ch)
    K = _skew(theta)
    K2 = K @ K
    b = (2.0 * h * h)[:, None, None]
    R = K * (2.0 * h * ch)[:, None, None]
    R += b * K2
    R += _EYE3
    if not jac:
        return R, None
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - 2.0 * sh * ch) / (ts * ts * ts))
    Jr = K2 * c[:, None, None]
    Jr -= b * K
    Jr += _EYE3
    return R, Jr


_SKEW_IDX = np.array([2, 1, 2, 0, 1, 0])  # components of v placed at flat 1, 2, 3, 5, 6, 7
_SKEW_POS = np.array([1, 2, 3, 5, 6, 7])
_SKEW_SGN = np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices (flat-index fill, faster than stacking)."""
    n = v.shape[0]
    S = np.zeros((n, 9))
    S[:, _SKEW_POS] = v[:, _SKEW_IDX] * _SKEW_SGN
    return S.reshape(n, 3, 3)


@njit
def _cp1(d, s):
    """``d[:] = s`` (1-D) in a plain loop: numba's array-into-slice assignment brings its
    broadcasting and shape-error machinery (unicode formatting) into a kernel, seconds of
    compile for what is a copy of three numbers."""
    for i in range(d.shape[0]):
        d[i] = s[i]


@njit
def _cp2(d, s):
    """``d[:] = s`` (2-D) in plain loops (see :func:`_cp1`)."""
    for i in range(d.shape[0]):
        for j in range(d.shape[1]):
            d[i, j] = s[i, j]


@njit
def _fk_kernel(theta, o, q, parents, order, j_idx, kp_idx, c, p_pose, dO, dq, n_kp, jac, jac_beta):
    """The whole forward pass (module docstring, steps 1-4) in compiled loops.

    theta (24, 3); o (24, 3); q (N, 3); parents (24,) (-1 = root); order: joints parents
    first; j_idx, kp_idx, c (N,) the pairs; p_pose (N*3, 207) or (0, 0); dO (24, 3, B);
    dq (N, 3, B). -> R, G (24, 3, 3), g (24, 3), kp (n_kp, 3), J_theta (n_kp, 3, 72),
    J_beta (n_kp, 3, B) (empty when not asked)."""
    nj = theta.shape[0]
    R, Mw = _exp_jr_kernel(theta, nj > 0)  # Mw: Jr, then G Jr (nj > 0: True, typed bool)
    G = np.empty((nj, 3, 3))
    g = np.empty((nj, 3))
    for jj in range(nj):
        j = order[jj]
        p = parents[j]
        if p < 0:
            _cp2(G[j], R[j])
            _cp1(g[j], o[j])
        else:
            for r in range(3):
                for s in range(3):
                    G[j, r, s] = (
                        G[p, r, 0] * R[j, 0, s] + G[p, r, 1] * R[j, 1, s] + G[p, r, 2] * R[j, 2, s]
                    )
                g[j, r] = (
                    g[p, r] + G[p, r, 0] * o[j, 0] + G[p, r, 1] * o[j, 1] + G[p, r, 2] * o[j, 2]
                )
    npair = j_idx.shape[0]
    if p_pose.shape[0] > 0:
        pf = np.empty((nj - 1) * 9)
        for j in range(1, nj):
            for r in range(3):
                for s in range(3):
                    pf[(j - 1) * 9 + 3 * r + s] = R[j, r, s] - (1.0 if r == s else 0.0)
        qq = q + (p_pose @ pf).reshape(npair, 3)
    else:
        qq = q
    term = np.empty((npair, 3))
    kp = np.zeros((n_kp, 3))
    for n in range(npair):
        i = j_idx[n]
        for r in range(3):
            term[n, r] = (G[i, r, 0] * qq[n, 0] + G[i, r, 1] * qq[n, 1] + G[i, r, 2] * qq[n, 2]
                          + c[n] * g[i, r])  # fmt: skip
            kp[kp_idx[n], r] += term[n, r]
    if jac:
        Jt = np.zeros((n_kp, 3, nj * 3))
        for j in range(nj):  # dtheta -> world rotation vector: G Jr
            Jr = Mw[j].copy()
            for r in range(3):
                for s in range(3):
                    Mw[j, r, s] = (
                        G[j, r, 0] * Jr[0, s] + G[j, r, 1] * Jr[1, s] + G[j, r, 2] * Jr[2, s]
                    )
        for n in range(npair):
            k = kp_idx[n]
            a_ = j_idx[n]
            while a_ >= 0:
                # d term_n / d theta_a = -[term_n - c_n g_a]x G_a Jr_a (column-wise m x L)
                L0 = term[n, 0] - c[n] * g[a_, 0]
                L1 = term[n, 1] - c[n] * g[a_, 1]
                L2 = term[n, 2] - c[n] * g[a_, 2]
                for cc_ in range(3):
                    m0, m1, m2 = Mw[a_, 0, cc_], Mw[a_, 1, cc_], Mw[a_, 2, cc_]
                    col = 3 * a_ + cc_
                    Jt[k, 0, col] += m1 * L2 - m2 * L1
                    Jt[k, 1, col] += m2 * L0 - m0 * L2
                    Jt[k, 2, col] += m0 * L1 - m1 * L0
                a_ = parents[a_]
    else:
        Jt = np.zeros((0, 3, nj * 3))
    nb = dO.shape[2]
    if jac_beta:
        dg = np.empty((nj, 3, nb))
        for jj in range(nj):
            j = order[jj]
            p = parents[j]
            if p < 0:
                _cp2(dg[j], dO[j])
            else:
                for r in range(3):
                    for b_ in range(nb):
                        dg[j, r, b_] = dg[p, r, b_] + (G[p, r, 0] * dO[j, 0, b_] + G[p, r, 1] * dO[j, 1, b_]
                                                       + G[p, r, 2] * dO[j, 2, b_])  # fmt: skip
        Jb = np.zeros((n_kp, 3, nb))
        for n in range(npair):
            i = j_idx[n]
            k = kp_idx[n]
            for r in range(3):
                for b_ in range(nb):
                    Jb[k, r, b_] += (G[i, r, 0] * dq[n, 0, b_] + G[i, r, 1] * dq[n, 1, b_]
                                     + G[i, r, 2] * dq[n, 2, b_] + c[n] * dg[i, r, b_])  # fmt: skip
    else:
        Jb = np.zeros((0, 3, nb))
    return R, G, g, kp, Jt, Jb


@njit
def _fk_pos(theta, o, q, parents, order, j_idx, kp_idx, c, p_pose, dO, dq, n_kp):
    """:func:`_fk_kernel` without Jacobians (constant ``jac``: their code is left out of the
    compiled kernel, a third of its compile time). -> R, G, g, kp."""
    R, G, g, kp, _Jt, _Jb = _fk_kernel(theta, o, q, parents, order, j_idx, kp_idx, c, p_pose,
                                       dO, dq, n_kp, False, False)  # fmt: skip
    return R, G, g, kp


@dataclass
class ShapeState:
    """Rest quantities for one ``betas``: J (24, 3) rest joints, o (24, 3) bone
    offsets (o_0 = J_0), q (N, 3) pair offsets ``p - c J``, betas (B,)."""

    betas: np.ndarray
    J: np.ndarray
    o: np.ndarray
    q: np.ndarray


@dataclass
class FKState:
    """One evaluation: R, G (24, 3, 3) local/global rotations, g (24, 3) posed
    joints, kp (26, 3) keypoints (model space); with ``jac``: ``J_theta``
    (26, 3, 72) and ``J_beta`` (26, 3, B)."""

    R: np.ndarray
    G: np.ndarray
    g: np.ndarray
    kp: np.ndarray
    J_theta: np.ndarray | None = None
    J_beta: np.ndarray | None = None


class Kinematics:
    """Fast keypoints and Jacobians of a :class:`~mocapd.fitting.body_model.BodyModel`."""

    def __init__(self, body) -> None:
        self.body = body
        par = np.asarray(body.parents, dtype=np.int64)
        self.parents = carray(par, np.int64)
        self.n_betas = int(body.n_betas)
        pr = body.kp_pairs
        self.kp_idx = carray(pr.kp_index, np.int64)
        self.j_idx = carray(pr.joint_index, np.int64)
        self.c = carray(pr.c)
        self.p_t = np.asarray(pr.p_template, dtype=np.float64)
        self.p_d = np.asarray(pr.p_dirs, dtype=np.float64)
        self.p_pose = None if pr.p_posedirs is None else np.asarray(pr.p_posedirs, np.float64)
        self.scatter = np.asarray(pr.scatter, dtype=np.float64)
        self.J0 = np.asarray(body.rest_joints(None), dtype=np.float64)
        self.Jdirs = np.einsum("jv,vcb->jcb", body.J_regressor, body.shapedirs)  # (24, 3, B)
        # tree levels (joints of equal depth are independent given their parents)
        depth = np.zeros(N_JOINTS, dtype=np.int64)
        for j in range(1, N_JOINTS):
            depth[j] = depth[par[j]] + 1
        self.levels = [np.nonzero(depth == d)[0] for d in range(1, depth.max() + 1)]
        # joints re-ordered by depth so that each level is a contiguous slice
        self._perm = np.argsort(depth, kind="stable")
        self._inv = np.argsort(self._perm)
        self._ppos = self._inv[np.where(par < 0, 0, par)][self._perm]  # parent's slot
        bounds = np.searchsorted(depth[self._perm], np.arange(depth.max() + 2))
        self._slices = [(int(bounds[d]), int(bounds[d + 1])) for d in range(1, depth.max() + 1)]
        ptr = np.append(np.where(par < 0, N_JOINTS, par), N_JOINTS)  # 24: identity slot
        self._jump = []
        while (1 << len(self._jump)) < depth.max() + 1:
            self._jump.append(ptr[:N_JOINTS].copy())
            ptr = ptr[ptr]
        anc = np.zeros((N_JOINTS, N_JOINTS))
        for j in range(N_JOINTS):
            a = j
            while a >= 0:
                anc[j, a] = 1.0
                a = par[a] if a > 0 else -1
        self.anc = anc
        self.par_or_root = np.where(par < 0, 0, par)
        # bone-offset shape directions dO (24, 3, B): dO_0 = Jdirs_0, dO_j = Jdirs_j - Jdirs_p
        dO = self.Jdirs.copy()
        dO[1:] -= self.Jdirs[par[1:]]
        self.dO = dO
        # pair offsets' shape directions dq_n = p_dirs_n - c_n Jdirs_i (constant)
        self.dq = self.p_d - self.c[:, None, None] * self.Jdirs[self.j_idx]
        # (keypoint, ancestor) combinations for the pose Jacobian
        combos: dict[tuple[int, int], int] = {}
        rows, cols = [], []
        for n, (k, i) in enumerate(zip(self.kp_idx, self.j_idx, strict=True)):
            for a in np.nonzero(anc[i])[0]:
                key = (int(k), int(a))
                if key not in combos:
                    combos[key] = len(combos)
                rows.append(combos[key])
                cols.append(n)
        M = np.zeros((len(combos), self.c.size))
        M[rows, cols] = 1.0
        self.combo_sum = M  # (KA, N)
        self.combo_k = np.array([k for k, _ in combos], dtype=np.int64)
        self.combo_a = np.array([a for _, a in combos], dtype=np.int64)
        self.combo_c = M @ self.c  # (KA,)
        # flat positions of the combos' 3x3 blocks in J_theta (26*3, 72): row 3k+i, col 3a+c
        ii = np.arange(3)
        rows_ = 3 * self.combo_k[:, None, None] + ii[None, :, None]
        cols_ = 3 * self.combo_a[:, None, None] + ii[None, None, :]
        self._jflat = (rows_ * (N_JOINTS * 3) + cols_).ravel()
        # rest quantities are linear in betas: [J; o; q] = base + lin @ b, one matmul per shape
        nq = self.c.size
        base = np.concatenate([self.J0.ravel(), self.J0.ravel(), self.p_t.ravel()])
        base[N_JOINTS * 3 + 3 : N_JOINTS * 6] -= self.J0[par[1:]].ravel()
        base[N_JOINTS * 6 :] -= (self.c[:, None] * self.J0[self.j_idx]).ravel()
        self._shape_base = base
        self._shape_lin = np.concatenate(
            [self.Jdirs.reshape(-1, self.n_betas), self.dO.reshape(-1, self.n_betas),
             self.dq.reshape(nq * 3, self.n_betas)]
        )  # fmt: skip
        self.dO2 = self.dO.reshape(N_JOINTS, 3 * self.n_betas)
        self._p_pose2 = (np.zeros((0, 0)) if self.p_pose is None
                         else np.ascontiguousarray(self.p_pose.reshape(-1, self.p_pose.shape[-1])))  # fmt: skip
        self.dq = np.ascontiguousarray(self.dq)
        self.dO = np.ascontiguousarray(self.dO)
        self._rest_shape = self.shape(None)

    # ------------------------------------------------------------------ shape
    def shape(self, betas) -> ShapeState:
        """Rest quantities for ``betas`` ((B',) padded with zeros, or None). As
        ``BodyModel`` does, B' > B betas are taken only with zeros past B, and one shape only:
        a ValueError otherwise (the extra ones were dropped silently, and (T, B) betas were
        read as one long vector: keypoints that were not the body model's)."""
        b = np.zeros(self.n_betas)
        if betas is not None:
            bb = np.asarray(betas, dtype=np.float64)
            if bb.ndim > 2 or (bb.ndim == 2 and bb.shape[0] != 1):
                raise ValueError(f"betas must be (B,), got {bb.shape}")
            bb = bb.ravel()
            if bb.size > self.n_betas and np.any(bb[self.n_betas :] != 0):
                raise ValueError(f"{bb.size} betas given, the model has {self.n_betas} (the "
                                 "extra ones must be 0)")  # fmt: skip
            b[: bb.size] = bb[: self.n_betas]
        v = self._shape_base + self._shape_lin @ b
        n3 = N_JOINTS * 3
        return ShapeState(
            b, v[:n3].reshape(N_JOINTS, 3), v[n3 : 2 * n3].reshape(N_JOINTS, 3),
            v[2 * n3 :].reshape(-1, 3),
        )  # fmt: skip

    @property
    def rest_shape(self) -> ShapeState:
        return self._rest_shape

    def rest_keypoints(self, shape: ShapeState | None = None) -> np.ndarray:
        """Zero-pose keypoints (26, 3), model space."""
        s = shape or self._rest_shape
        return self.scatter @ (s.q + self.c[:, None] * s.J[self.j_idx])

    # ---------------------------------------------------------------- forward
    def chain(self, R: np.ndarray) -> np.ndarray:
        """Local rotations (24, 3, 3) -> global rotations (24, 3, 3).

        Pointer jumping: after round r every joint holds the product of its own and its
        2^r - 1 nearest ancestors' rotations (slot 24 = identity above the root), so the
        depth-8 SMPL tree takes 4 batched matmuls instead of one per level."""
        X = np.concatenate([R, _EYE3[None]])
        Xj = X[:N_JOINTS]
        for A in self._jump:
            np.matmul(X[A], Xj, out=Xj)
        return Xj

    def forward(self, theta: np.ndarray, shape: ShapeState | None = None, jac: bool = False,
                jac_beta: bool = False) -> FKState:  # fmt: skip
        """Keypoints (and Jacobians) for local axis-angle ``theta`` (24, 3) (one compiled
        kernel, :func:`_fk_kernel`)."""
        s = shape or self._rest_shape
        theta = carray(theta).reshape(N_JOINTS, 3)
        if not (jac or jac_beta):
            return FKState(*_fk_pos(theta, carray(s.o), carray(s.q), self.parents, self._perm,
                                    self.j_idx, self.kp_idx, self.c, self._p_pose2, self.dO,
                                    self.dq, N_KP))  # fmt: skip
        R, G, g, kp, Jt, Jb = _fk_kernel(
            theta, carray(s.o), carray(s.q), self.parents, self._perm, self.j_idx,
            self.kp_idx, self.c, self._p_pose2, self.dO, self.dq, N_KP, bool(jac),
            bool(jac_beta),
        )  # fmt: skip
        st = FKState(R, G, g, kp)
        if jac:
            st.J_theta = Jt
        if jac_beta:
            st.J_beta = Jb
        return st

    def forward_numpy(self, theta: np.ndarray, shape: ShapeState | None = None,
                      jac: bool = False, jac_beta: bool = False) -> FKState:  # fmt: skip
        """The same as :meth:`forward` in batched numpy (the reference the tests compare
        the compiled kernel with)."""
        s = shape or self._rest_shape
        theta = np.asarray(theta, dtype=np.float64).reshape(N_JOINTS, 3)
        R, Jr = exp_and_right_jacobian_numpy(theta, jac)  # no compiled kernel on this path
        G = self.chain(R)
        Gpar = G[self.par_or_root]
        Gpar[0] = _EYE3
        g = self.anc @ (Gpar @ s.o[:, :, None]).reshape(N_JOINTS, 3)
        q = s.q
        if self.p_pose is not None:
            pf = (R[1:] - _EYE3).reshape(-1)
            q = q + self.p_pose @ pf
        ji = self.j_idx
        Gi = G[ji]
        term = (Gi @ q[:, :, None]).reshape(-1, 3)
        term += self.c[:, None] * g[ji]  # (N, 3)
        kp = self.scatter @ term
        st = FKState(R, G, g, kp)
        if jac:
            ca = self.combo_a
            lever = self.combo_sum @ term
            lever -= self.combo_c[:, None] * g[ca]  # (KA, 3)
            Mw = G @ Jr  # (24, 3, 3): dtheta -> world rotation vector
            Jc = _skew(-lever) @ Mw[ca]  # (KA, 3, 3)
            Jt = np.zeros(N_KP * 3 * N_JOINTS * 3)
            Jt[self._jflat] = Jc.ravel()
            st.J_theta = Jt.reshape(N_KP, 3, N_JOINTS * 3)
        if jac_beta:
            nb = self.n_betas
            dg = (self.anc @ (Gpar @ self.dO).reshape(N_JOINTS, 3 * nb)).reshape(N_JOINTS, 3, nb)
            dterm = Gi @ self.dq
            dterm += self.c[:, None, None] * dg[ji]  # (N, 3, B)
            st.J_beta = (self.scatter @ dterm.reshape(-1, 3 * nb)).reshape(N_KP, 3, nb)
        return st
