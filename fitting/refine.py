"""Per-frame refinement of KAMA's fit (Iqbal et al. 2021, section 3.3), analytic gradients.

Minimises over pose theta (24, 3), shape beta (B,), scale s and translation t::

    L = w_2d L2D + w_3d L3D + w_pose L_pose + w_shape L_shape (+ w_temporal L_temp)

- ``L3D = sum_k c_k |s kp_k(theta, beta) + t - x_k|^2`` (metres);
- ``L2D = sum_views sum_k c_vk |proj_v(s kp_k + t) - u_vk|^2`` (pixels; ``proj_v`` the
  pinhole ``K [R | t]`` of view v, the observed points undistorted first);
- ``L_pose``: the open joint-limit prior of :mod:`mocapd.fitting.prior`;
- ``L_shape = |beta|^2``; ``L_temp = |theta - theta_prev|^2`` (streaming; ``w_temporal`` a
  number, or one weight per pose parameter (72,): ``sum_i w_i (theta_i - theta_prev_i)^2``).

All terms are sums of squared residuals; their Jacobians are analytic
(:class:`~mocapd.fitting.kinematics.Kinematics` for the kinematic chain,
``prior.swing_twist_params`` for the limits, the pinhole derivative for L2D),
so the same code feeds two solvers: Adam (gradient ``2 J^T r``, as the paper)
and Levenberg-Marquardt on the normal equations (``J^T J + lambda diag``),
which needs far fewer iterations. No autograd at run time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mocapd.fitting import _fused
from mocapd.fitting._jit import carray, njit
from mocapd.fitting.kinematics import FKState, Kinematics
from mocapd.fitting.prior import PosePrior
from mocapd.fitting.types import N_JOINTS, N_KP

__all__ = ["FitState", "View", "FrameData", "Refiner", "RefineInfo"]


def _dposv(A, b):
    """Cholesky solve of the (symmetric positive definite) damped normal equations."""
    from scipy.linalg import lapack

    _, x, info = lapack.dposv(A, b)
    return x, info


_NT = N_JOINTS * 3


def _block_diag(B):
    """(m, 3, 3) blocks -> (3m, 3m) block-diagonal matrix."""
    m = B.shape[0]
    out = np.zeros((m, 3, m, 3))
    out[np.arange(m), :, np.arange(m), :] = B
    return out.reshape(3 * m, 3 * m)


_EYE3 = np.eye(3)


@njit
def _normal_eq(Jt, Jb, kp, X, sel, wq3, s, t, n_params, i_s, has3, Ks, Rs, ts, uvs, vconf,
               w_2d, hess):  # fmt: skip
    """Data terms (L3D and the L2D views) of the selected keypoints ``sel``: residuals r,
    their Jacobian Jd (rows pre-weighted) -> (cost = |r|^2, H = Jd^T Jd (or (0, 0)),
    g = Jd^T r).

    Jt (26, 3, 72), Jb (26, 3, B) or (0, 3, B) (shape not fitted), kp (26, 3) model-space
    keypoints; columns of x: theta, betas, scale (``i_s``), translation. L3D (``has3``):
    ``wq3 (s kp + t - X)``. View v (Ks, Rs (V, 3, 3), ts (V, 3), uvs (V, 26, 2), vconf
    (V, 26)): ``sqrt(w_2d c) (proj_v(s kp + t) - uv)`` for its keypoints with c > 0 (0 rows
    behind the camera), du/dP = (K[:2] - u K[2]) / h_z R."""
    n = sel.shape[0]
    nt = Jt.shape[2]
    nb = Jb.shape[2] if Jb.shape[0] > 0 else 0
    nv = Ks.shape[0]
    rows = 3 * n if has3 else 0
    for v in range(nv):
        for q in range(n):
            if vconf[v, sel[q]] > 0:
                rows += 2
    Jd = np.zeros((rows, n_params))
    r = np.empty(rows)
    row = 0
    if has3:
        for q in range(n):
            k = sel[q]
            w = wq3[q]
            sw = s * w
            for a in range(3):
                for c in range(nt):
                    Jd[row, c] = sw * Jt[k, a, c]
                for c in range(nb):
                    Jd[row, nt + c] = sw * Jb[k, a, c]
                Jd[row, i_s] = kp[k, a] * w
                Jd[row, i_s + 1 + a] = w
                r[row] = (s * kp[k, a] + t[a] - X[k, a]) * w
                row += 1
    P = np.empty(3)
    M = np.empty((2, 3))
    for v in range(nv):
        K = Ks[v]
        R = Rs[v]
        for q in range(n):
            k = sel[q]
            cf = vconf[v, k]
            if not cf > 0:
                continue
            for a in range(3):
                P[a] = s * kp[k, a] + t[a]
            h = np.zeros(3)
            for a in range(3):
                xc = ts[v, a] + R[a, 0] * P[0] + R[a, 1] * P[1] + R[a, 2] * P[2]
                for b in range(3):
                    h[b] += K[b, a] * xc
            front = h[2] > 1e-6
            hz = h[2] if front else 1.0
            wq = np.sqrt(w_2d * cf) if front else 0.0
            u0 = h[0] / hz
            u1 = h[1] / hz
            r[row] = (u0 - uvs[v, k, 0]) * wq
            r[row + 1] = (u1 - uvs[v, k, 1]) * wq
            f = wq / hz
            for b in range(3):  # M = du/dXc R
                d0 = (K[0, 0] - u0 * K[2, 0]) * R[0, b] + (K[0, 1] - u0 * K[2, 1]) * R[1, b]
                d0 += (K[0, 2] - u0 * K[2, 2]) * R[2, b]
                d1 = (K[1, 0] - u1 * K[2, 0]) * R[0, b] + (K[1, 1] - u1 * K[2, 1]) * R[1, b]
                d1 += (K[1, 2] - u1 * K[2, 2]) * R[2, b]
                M[0, b] = f * d0
                M[1, b] = f * d1
            for j in range(2):
                m0, m1, m2 = s * M[j, 0], s * M[j, 1], s * M[j, 2]
                for c in range(nt):
                    Jd[row + j, c] = m0 * Jt[k, 0, c] + m1 * Jt[k, 1, c] + m2 * Jt[k, 2, c]
                for c in range(nb):
                    Jd[row + j, nt + c] = m0 * Jb[k, 0, c] + m1 * Jb[k, 1, c] + m2 * Jb[k, 2, c]
                Jd[row + j, i_s] = M[j, 0] * kp[k, 0] + M[j, 1] * kp[k, 1] + M[j, 2] * kp[k, 2]
                for a in range(3):
                    Jd[row + j, i_s + 1 + a] = M[j, a]
            row += 2
    cost = 0.0
    for i in range(rows):
        cost += r[i] * r[i]
    Jdt = Jd.T
    g = Jdt @ r
    if hess:
        H = Jdt @ Jd
    else:
        H = np.zeros((0, 0))
    return cost, H, g


def _normal_eq_numpy(Jt, Jb, kp, X, sel, wq3, s, t, n_params, i_s, has3, Ks, Rs, ts, uvs,
                     vconf, w_2d, hess):  # fmt: skip
    """:func:`_normal_eq` in vectorised numpy (the numpy path: no compile, ~0.1 ms): the same
    rows in the same order (L3D rows per selected keypoint, then each view's)."""
    n = sel.shape[0]
    nt = Jt.shape[2]
    nb = Jb.shape[2] if Jb.shape[0] > 0 else 0
    Jsel = np.zeros((n, 3, n_params))  # d(s kp + t)/dx of the selected keypoints
    Jsel[:, :, :nt] = s * Jt[sel]
    if nb:
        Jsel[:, :, nt : nt + nb] = s * Jb[sel]
    Jsel[:, :, i_s] = kp[sel]
    Jsel[:, :, i_s + 1 : i_s + 4] = np.eye(3)
    P = s * kp[sel] + t  # (n, 3)
    Jr, rr = [], []
    if has3:
        Jr.append((Jsel * wq3[:, None, None]).reshape(3 * n, n_params))
        rr.append(((P - X[sel]) * wq3[:, None]).ravel())
    for v in range(Ks.shape[0]):
        cf = vconf[v, sel]
        q = np.nonzero(cf > 0)[0]
        if not q.size:
            continue
        K, R = Ks[v], Rs[v]
        h = (P[q] @ R.T + ts[v]) @ K.T  # (m, 3)
        front = h[:, 2] > 1e-6
        hz = np.where(front, h[:, 2], 1.0)
        wq = np.where(front, np.sqrt(w_2d * cf[q]), 0.0)
        u = h[:, :2] / hz[:, None]
        rr.append(((u - uvs[v, sel[q]]) * wq[:, None]).ravel())
        # M = (wq / hz) (K[:2] - u K[2]) R: (m, 2, 3)
        M = (K[None, :2, :] - u[:, :, None] * K[None, 2:3, :]) @ R
        M *= (wq / hz)[:, None, None]
        Jr.append((M @ Jsel[q]).reshape(2 * q.size, n_params))
    Jd = np.concatenate(Jr) if Jr else np.zeros((0, n_params))
    r = np.concatenate(rr) if rr else np.zeros(0)
    g = Jd.T @ r
    H = Jd.T @ Jd if hess else np.zeros((0, 0))
    return float(r @ r), H, g


@dataclass
class FitState:
    """theta (24, 3) local axis-angle, betas (B,), scale, trans (3,)."""

    theta: np.ndarray
    betas: np.ndarray
    scale: float
    trans: np.ndarray

    def copy(self) -> FitState:
        return FitState(self.theta.copy(), self.betas.copy(), float(self.scale), self.trans.copy())


@dataclass
class View:
    """One camera for L2D: K (3, 3); R (3, 3), t (3,) from the keypoints' frame to
    the camera; uv (26, 2) observed pixels, already undistorted; conf (26,); weight: the
    view's factor on ``w_2d`` (its squared residuals count ``w_2d * weight * conf``;
    :func:`mocapd.fitting.streaming.views_for` sets it so that L2D is in crop pixels,
    averaged over the views)."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    uv: np.ndarray
    conf: np.ndarray
    weight: float = 1.0


@dataclass
class FrameData:
    """What one frame is fitted to: x (26, 3) keypoints, conf (26,), views (L2D),
    theta_prev (24, 3) for the temporal term (None = no temporal term); shape_prior
    (mean (B,), precision (B, B)): the shape term ``(beta - mean)^T precision (beta - mean)``
    instead of ``w_shape |beta|^2`` (None) — a sequence's running shape posterior, so that
    the prior is counted once per person, not once per frame (StreamingFitter)."""

    x: np.ndarray
    conf: np.ndarray
    views: list[View] = field(default_factory=list)
    theta_prev: np.ndarray | None = None
    shape_prior: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class RefineInfo:
    iters: int
    cost_init: float
    cost: float
    accepted: int


class Refiner:
    """Analytic-gradient refinement for one body model; see the module docstring."""

    def __init__(self, body, kin: Kinematics | None = None, prior: PosePrior | None = None,
                 w_2d: float = 1.0, w_3d: float = 500.0, w_pose: float = 5.0,
                 w_shape: float = 4.78, w_temporal: float | np.ndarray = 0.0, fit_shape: bool = True,
                 frozen_joints=None, warm: str | None = "all") -> None:  # fmt: skip
        self.kin = kin or Kinematics(body)
        self.prior = prior or PosePrior()
        self.w_2d, self.w_3d, self.w_pose = float(w_2d), float(w_3d), float(w_pose)
        self.w_shape = float(w_shape)
        self.fit_shape = bool(fit_shape)
        self.nb = self.kin.n_betas
        nb = self.nb if self.fit_shape else 0
        self.n_params = _NT + nb + 4
        self._sl_beta = slice(_NT, _NT + nb)
        self._i_s = _NT + nb
        self._sl_t = slice(_NT + nb + 1, _NT + nb + 4)
        # prior blocks: (joint, 3x3) positions in H
        pj = self.prior.joints
        self._prior_rows = (3 * pj[:, None, None] + np.arange(3)[None, :, None]).repeat(3, 2)
        self._prior_cols = self._prior_rows.transpose(0, 2, 1)
        self._prior_flat = (self._prior_rows * self.n_params + self._prior_cols).ravel()
        # constant diagonal of H: the prior's pull to rest, the shape prior, (temporal term)
        dg = np.zeros(self.n_params)
        if self.w_pose > 0:
            dg[(3 * pj[:, None] + np.arange(3)).ravel()] = self.w_pose * self.prior.w_rest
        if self.fit_shape and self.w_shape > 0:
            dg[self._sl_beta] += self.w_shape
        self._diag = dg
        # the temporal weight of each pose parameter (a number: the same for all; the
        # streaming fitter weighs the ankles and feet more: streaming.temporal_weights)
        self.set_w_temporal(w_temporal)
        self._shape_cache: tuple[bytes, object] | None = None
        self._no_beta = np.zeros((0, 3, self.nb))
        self._ib = np.arange(_NT, _NT + nb)
        self._it = np.arange(_NT)
        self._last_fk = None
        self._last_eval = None
        self._prior_pt = None  # (theta bytes, limit_terms result, active, r2): last step end
        self._fk_cache = None  # (key, FKState, prior terms, ...) of the last accepted LM state
        self.last_fk = None  # FKState of the state the last solve returned
        self.last_info = None  # solve_lm(info=True): the shape information there
        # numpy mode (set_numpy): the reference path with no compiled kernel at all
        self._numpy = False
        # joints no keypoint moves (their Jacobian columns are zero): kept where they start,
        # and left out of the normal equations (smaller solve)
        if frozen_joints is None:
            # (numpy: the compiled Jacobian kernel is not needed by the fused solvers)
            J = self.kin.forward_numpy(np.full((N_JOINTS, 3), 0.1), jac=True).J_theta
            colmax = np.abs(J).reshape(-1, N_JOINTS, 3).max(axis=(0, 2))
            frozen_joints = np.nonzero(colmax < 1e-12)[0]
        self.frozen_joints = np.asarray(frozen_joints, dtype=np.int64)
        free = np.ones(self.n_params, dtype=bool)
        for j in self.frozen_joints:
            free[3 * j : 3 * j + 3] = False
        self.free = np.nonzero(free)[0]
        self._any_frozen = not bool(free.all())
        self._free_mask = free
        self._shape_prec = self.w_shape * np.eye(self.nb)
        self._tabs = _fused.build_tables(self.kin, self.prior, self.fit_shape, self.free)
        self._no_views = (np.zeros((0, 3, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)),
                          np.zeros((0, N_KP, 2)), np.zeros((0, N_KP)))  # fmt: skip
        _dposv(np.eye(2), np.ones(2))  # LAPACK's first call initialises it (~0.1 s): not on a frame
        if warm:
            self.warm_up(warm)

    def warm_up(self, solver: str = "all") -> None:
        """Run the fused kernels a solver uses once (numba compiles them, or loads them from
        its disk cache, on a first call: not on a live frame); leaves no state behind.

        ``solver``: "lm" (:func:`_fused.lm_solve`), "adam" (:func:`_fused.adam_solve`, and
        lm_solve, which computes the shape information) or "all" (both). The
        reference paths (``*_reference``, :meth:`evaluate`) are never warmed: they compile
        on their first call (tests, tools)."""
        if solver not in ("lm", "adam", "all"):
            raise ValueError(f"solver must be 'lm', 'adam' or 'all', not {solver!r}")
        fd = FrameData(np.zeros((N_KP, 3)), np.ones(N_KP))
        x = self.pack(FitState(np.full((N_JOINTS, 3), 0.1), np.zeros(self.nb), 1.0, np.zeros(3)))
        st = self.unpack(x)
        # (the shape information is lm_solve with no iteration: compiled by either)
        self.solve_lm(st, fd, iters=1, info=True)
        if solver in ("adam", "all"):
            self.solve_adam(st, fd, iters=1)
        self._last_fk = self._last_eval = None
        self.last_fk = self.last_info = None

    def set_w_temporal(self, w) -> None:
        """A new temporal weight (a number, or one per pose parameter (72,)) for the frames
        solved from now on (the streaming fitter scales its weights by the fit's residual)."""
        wt = np.broadcast_to(np.asarray(w, dtype=np.float64), (_NT,)).copy()
        if not (np.isfinite(wt).all() and (wt >= 0).all()):
            raise ValueError(f"w_temporal must be finite and >= 0, got {w!r}")
        self.w_temporal = wt
        self._temporal = bool(self.w_temporal.any())
        self._diag_t = self._diag.copy()  # H's constant diagonal with the temporal term
        self._diag_t[:_NT] += self.w_temporal

    def set_numpy(self, on: bool) -> None:
        """Numpy mode on / off: :meth:`evaluate` (and so the ``*_reference`` solvers and
        :meth:`shape_information_reference`) then run on numpy only (forward_numpy,
        limit_terms_numpy, :func:`_normal_eq_numpy`), never compiling: the live fitter's path
        while the kernels compile in the background (a few ms a frame)."""
        self._numpy = bool(on)
        self._fk_cache = None
        self._shape_cache = None
        self._prior_pt = None

    # ------------------------------------------------------------- packing
    def pack(self, s: FitState) -> np.ndarray:
        x = np.empty(self.n_params)
        x[:_NT] = np.asarray(s.theta, np.float64).ravel()
        if self.fit_shape:
            x[self._sl_beta] = s.betas
        x[self._i_s] = s.scale
        x[self._sl_t] = s.trans
        return x

    def unpack(self, x: np.ndarray, betas_fixed: np.ndarray | None = None) -> FitState:
        b = x[self._sl_beta].copy() if self.fit_shape else (
            np.zeros(self.nb) if betas_fixed is None else np.asarray(betas_fixed, np.float64).copy()
        )  # fmt: skip
        return FitState(
            x[:_NT].reshape(N_JOINTS, 3).copy(), b, float(x[self._i_s]), x[self._sl_t].copy()
        )

    def _shape(self, betas):
        key = np.asarray(betas, np.float64).tobytes()
        if self._shape_cache is None or self._shape_cache[0] != key:
            self._shape_cache = (key, self.kin.shape(betas))
        return self._shape_cache[1]

    # ---------------------------------------------------------- evaluation
    def evaluate(self, x: np.ndarray, fd: FrameData, betas_fixed=None, jac: bool = True,
                 hess: bool = True):  # fmt: skip
        """-> (cost, H (P, P), g (P,)) with cost = L, g = J^T r (= dL/dx / 2), H = J^T J.

        With ``jac=False`` H and g are None; with ``hess=False`` (first-order solvers) H is."""
        th = x[:_NT].reshape(N_JOINTS, 3)
        betas = x[self._sl_beta] if self.fit_shape else (
            np.zeros(self.nb) if betas_fixed is None else betas_fixed
        )  # fmt: skip
        s, t = x[self._i_s], x[self._sl_t]
        key = None
        cached = None
        if jac:
            # the kinematics and prior at a point do not depend on the frame's data: a warm
            # start from the previous frame's accepted solution reuses them
            key = x.tobytes() if self.fit_shape or betas_fixed is None else (
                x.tobytes() + np.asarray(betas_fixed, np.float64).tobytes()
            )  # fmt: skip
            c = self._fk_cache
            if c is not None and c[0] == key:
                cached = c
        if cached is not None:
            st = cached[1]
        else:
            fwd = self.kin.forward_numpy if self._numpy else self.kin.forward
            st = fwd(th, self._shape(betas), jac=jac, jac_beta=jac and self.fit_shape)
        self._last_fk = st
        P = s * st.kp + t  # (26, 3) posed keypoints
        sel, wq3, allk = self._prep(fd)
        views = fd.views if self.w_2d > 0 else ()
        has3 = self.w_3d > 0 and sel.size > 0
        if jac:  # data terms and their normal equations: one compiled kernel
            xc, vk = self._views(fd, views)
            cost, H, g = (_normal_eq_numpy if self._numpy else _normal_eq)(
                st.J_theta, st.J_beta if self.fit_shape else self._no_beta, st.kp, xc, sel,
                wq3, float(s), t, self.n_params, self._i_s, has3, *vk, self.w_2d, hess,
            )  # fmt: skip
        else:
            rs = []
            if has3:
                Pd = P - fd.x if allk else P[sel] - fd.x[sel]
                Pd *= wq3[:, None]
                rs.append(Pd.ravel())
            for v in views:
                vs = np.nonzero(v.conf[sel] > 0)[0]
                if not vs.size:
                    continue
                Xc = P[sel[vs]] @ v.R.T + v.t
                h = Xc @ v.K.T
                front = h[:, 2] > 1e-6
                hz = np.where(front, h[:, 2], 1.0)
                u = h[:, :2] / hz[:, None]
                wq = np.sqrt(self.w_2d * v.weight * v.conf[sel[vs]]) * front
                rs.append(((u - v.uv[sel[vs]]) * wq[:, None]).ravel())
            r_d = np.concatenate(rs) if rs else np.zeros(0)
            cost = float(r_d @ r_d)
        # priors (block-diagonal / diagonal: added to H directly)
        if self.w_pose > 0:
            if cached is not None:
                pc, pg, pHl = cached[2]
                self.prior.last_active, self.prior.last_r2 = cached[3], cached[4]
            else:
                pk = self._prior_pt
                if jac and pk is not None and pk[0] == th.tobytes():  # from _limit_correction
                    pc, pg, pHl = pk[1]
                    self.prior.last_active, self.prior.last_r2 = pk[2], pk[3]
                else:
                    pc, pg, pHl = self._limit_terms(th, jac)
            cost += self.w_pose * pc
        if jac:
            pr = self.prior
            self._last_eval = (key, st, (pc, pg, pHl) if self.w_pose > 0 else None,
                               pr.last_active, pr.last_r2)  # fmt: skip
        sp = fd.shape_prior if self.fit_shape else None
        if sp is not None:
            db = betas - sp[0]
            pdb = sp[1] @ db
            cost += float(db @ pdb)
        elif self.fit_shape and self.w_shape > 0:
            cost += self.w_shape * float(betas @ betas)
        temporal = fd.theta_prev is not None and self._temporal
        if temporal:
            dth = x[:_NT] - np.asarray(fd.theta_prev, np.float64).ravel()
            cost += float(dth @ (self.w_temporal * dth))
        if not jac:
            return cost, None, None
        if self.w_pose > 0:
            g[:_NT] += self.w_pose * pg.ravel()
        if sp is not None:
            g[self._sl_beta] += pdb
        elif self.fit_shape and self.w_shape > 0:
            g[self._sl_beta] += self.w_shape * betas
        if temporal:
            g[:_NT] += self.w_temporal * dth
        if not hess:
            return cost, None, g
        # constant diagonal: pull to rest, shape prior, temporal term
        H.flat[:: self.n_params + 1] += self._diag_t if temporal else self._diag
        if sp is not None:  # the diagonal holds w_shape I: replace it by the precision
            H[self._sl_beta, self._sl_beta] += sp[1] - self.w_shape * np.eye(self.nb)
        if self.w_pose > 0 and pHl is not None:
            H.flat[self._prior_flat] += (self.w_pose * pHl).ravel()
        return cost, H, g

    def _limit_terms(self, th, jac: bool):
        pr = self.prior
        return pr.limit_terms_numpy(th, jac=jac) if self._numpy else pr.limit_terms(th, jac=jac)

    def _prep(self, fd: FrameData):
        """Per-frame constants (cached on the FrameData): selected keypoints, their L3D
        residual weights, whether all 26 are used."""
        pr = getattr(fd, "_prep_cache", None)
        if pr is None or pr[0] != self.w_3d:
            conf = np.asarray(fd.conf, dtype=np.float64)
            sel = np.nonzero(conf > 0)[0]
            pr = (self.w_3d, sel, np.sqrt(self.w_3d * conf[sel]), sel.size == conf.size)
            fd._prep_cache = pr
        return pr[1], pr[2], pr[3]

    def _views(self, fd: FrameData, views):
        """(keypoints (26, 3) contiguous, stacked views (K, R, t, uv, conf)) of a frame,
        cached on the FrameData."""
        c = getattr(fd, "_views_cache", None)
        if c is None or c[0] is not views:
            nv, n = len(views), fd.conf.shape[0]
            vk = (
                np.array([v.K for v in views], dtype=np.float64).reshape(nv, 3, 3),
                np.array([v.R for v in views], dtype=np.float64).reshape(nv, 3, 3),
                np.array([v.t for v in views], dtype=np.float64).reshape(nv, 3),
                np.array([v.uv for v in views], dtype=np.float64).reshape(nv, n, 2),
                np.array([v.weight * v.conf for v in views], dtype=np.float64).reshape(nv, n),
            )  # fmt: skip
            c = (views, carray(fd.x), vk)
            fd._views_cache = c
        return c[1], c[2]

    def loss_grad(self, state: FitState, fd: FrameData) -> tuple[float, np.ndarray]:
        """(L, dL/dx) at ``state`` (x = pack(state)); for tests and Adam."""
        x = self.pack(state)
        cost, _, g = self.evaluate(x, fd, betas_fixed=state.betas)
        return cost, 2.0 * g

    # -------------------------------------------------------------- solvers
    def _fused_args(self, fd: FrameData, betas_fixed):
        """The fused kernels' frame arguments (``_fused._evaluate``'s ``fr``): views stacked
        (cached on the FrameData), L3D weights of the selected keypoints, temporal term."""
        sel, wq3s, _ = self._prep(fd)
        c = getattr(fd, "_fused_cache", None)
        views = fd.views if self.w_2d > 0 else ()
        if c is None or c[0] is not views:
            wq3 = np.zeros(N_KP)
            wq3[sel] = wq3s
            if views:
                xc, vk = self._views(fd, views)
                used = np.zeros(N_KP)
                used[sel] = 1.0
                vk = vk[:4] + (carray(vk[4] * used),)  # L2D only where the keypoint is used
            else:
                xc, vk = carray(fd.x), self._no_views
            c = (views, xc, wq3, vk)
            fd._fused_cache = c
        _, xc, wq3, vk = c
        temporal = fd.theta_prev is not None and self._temporal
        th_prev = carray(fd.theta_prev).ravel() if temporal else np.zeros(_NT)
        bfix = np.zeros(self.nb) if betas_fixed is None else betas_fixed
        sp = fd.shape_prior
        if sp is None:
            mu, prec = np.zeros(self.nb), self._shape_prec
        else:
            mu, prec = sp
        fx, fv = _fused.pack_frame(xc, wq3, self.w_3d > 0 and sel.size > 0, vk, self.w_2d,
                                   self.w_pose, mu, prec, self.w_temporal, th_prev, temporal,
                                   bfix)  # fmt: skip
        return (*self._tabs, fx, fv)

    def shape_information(self, state: FitState, fd: FrameData) -> np.ndarray:
        """What the frame's data (and pose prior) tell about the shape at ``state``: the
        Gauss-Newton information on betas (B, B) with pose, scale and translation eliminated
        (Schur complement of J^T J), the shape prior left out — the amount by which a
        sequence's shape posterior precision grows with this frame."""
        if not self.fit_shape:
            return np.zeros((self.nb, self.nb))
        return _fused.shape_info(self.pack(state), *self._fused_args(fd, state.betas))

    def shape_information_reference(self, state: FitState, fd: FrameData) -> np.ndarray:
        """:meth:`shape_information` in numpy (the tests' reference)."""
        x = self.pack(state)
        _, H, _ = self.evaluate(x, fd, state.betas)
        ib = self._ib
        oth = np.setdiff1d(self.free, ib)
        Hbo = H[np.ix_(ib, oth)]
        Hoo = H[np.ix_(oth, oth)]
        Hoo.flat[:: oth.size + 1] += 1e-9
        S = H[np.ix_(ib, ib)] - Hbo @ np.linalg.solve(Hoo, Hbo.T)
        S -= self._shape_prec if fd.shape_prior is None else fd.shape_prior[1]
        return 0.5 * (S + S.T)

    def solve_lm(self, init: FitState, fd: FrameData, iters: int = 5, lam: float = 1e-2,
                 max_step: float = 0.3, tol: float = 0.0, info: bool = False):  # fmt: skip
        """Levenberg-Marquardt from ``init``; returns (FitState, RefineInfo).

        :meth:`solve_lm_reference`'s algorithm as one compiled call
        (:func:`mocapd.fitting._fused.lm_solve`); ``last_fk`` holds the returned state's
        model-space keypoints and joints (``R``/``G`` not kept). With ``info`` (and a fitted
        shape) ``last_info`` holds :meth:`shape_information` at the returned state, computed
        in the same call (else None)."""
        x0 = self.pack(init)
        bf = init.betas
        x, c0, cost, acc, kp, gj, S = _fused.lm_solve(
            x0, *self._fused_args(fd, bf), int(iters), float(lam), float(max_step), float(tol),
            bool(info),
        )  # fmt: skip
        self.last_fk = FKState(None, None, gj, kp)
        self.last_info = S if (info and self.fit_shape) else None
        return self.unpack(x, bf), RefineInfo(iters, c0, cost, acc)

    def solve_adam(self, init: FitState, fd: FrameData, iters: int = 100, lr: float = 0.02,
                   betas1: float = 0.9, betas2: float = 0.999):  # fmt: skip
        """Adam from ``init`` (:meth:`solve_adam_reference`'s algorithm as one compiled call,
        :func:`mocapd.fitting._fused.adam_solve`, gradient-only evaluations); returns
        (FitState, RefineInfo)."""
        x0 = self.pack(init)
        bf = init.betas
        lrv = np.full(self.n_params, float(lr))
        lrv[self._i_s] = lr * 0.1
        lrv[self._sl_t] = lr * 0.25
        x, c0, cost, kp, gj = _fused.adam_solve(x0, *self._fused_args(fd, bf), int(iters), lrv,
                                                float(betas1), float(betas2),
                                                self._free_mask.astype(np.float64))  # fmt: skip
        self.last_fk = FKState(None, None, gj, kp)
        return self.unpack(x, bf), RefineInfo(iters, c0, cost, iters)

    def solve_lm_reference(self, init: FitState, fd: FrameData, iters: int = 5, lam: float = 1e-2,
                           max_step: float = 0.3, tol: float = 0.0):  # fmt: skip
        """Levenberg-Marquardt from ``init``; returns (FitState, RefineInfo). The Python loop
        over compiled pieces that :meth:`solve_lm` fuses (the tests' reference).

        Marquardt damping (``lam`` x diag), /3 on success, x8 on failure; no joint
        turns by more than ``max_step`` rad in one step (fewer rejected first steps
        from KAMA). ``tol`` > 0 stops early once an accepted step lowers the cost by less
        than that fraction."""
        x = self.pack(init)
        bf = init.betas
        cost, H, g = self.evaluate(x, fd, bf)
        self._fk_cache = self._last_eval
        active = self.prior.last_active.copy() if self.w_pose > 0 else None
        fk = self._last_fk
        c0, acc = cost, 0
        for _ in range(iters):
            step = self._lm_step(H, g, lam, max_step)
            if step is None:
                lam *= 10.0
                continue
            # the model's predicted decrease (undamped quadratic): below tol, converged
            if tol > 0 and -(2.0 * (g @ step) + step @ (H @ step)) < tol * cost:
                break
            if active is not None:
                step = self._limit_correction(x, step, H, g, lam, max_step, active)
            xn = x + step
            xn[self._i_s] = max(xn[self._i_s], 1e-3)
            cn, Hn, gn = self.evaluate(xn, fd, bf)
            if cn < cost:
                done = cost - cn < tol * cost
                x, cost, H, g = xn, cn, Hn, gn
                fk = self._last_fk
                self._fk_cache = self._last_eval
                if active is not None:
                    active = self.prior.last_active.copy()
                lam = max(lam / 3.0, 1e-7)
                acc += 1
                if done:  # converged: the last step gained less than tol
                    break
            else:
                lam = min(lam * 8.0, 1e8)
        self.last_fk = fk  # kinematics (model-space keypoints, joints) of the returned state
        return self.unpack(x, bf), RefineInfo(iters, c0, cost, acc)

    def _lm_step(self, H, g, lam, max_step):
        """Damped Gauss-Newton step (None: not positive definite); each joint's rotation
        step capped at ``max_step`` (not the whole step: joints with little curvature,
        e.g. unseen hands, would shrink everything else)."""
        fr = self.free
        A = H[np.ix_(fr, fr)] if self._any_frozen else H.copy()
        A.flat[:: fr.size + 1] *= 1.0 + lam
        A.flat[:: fr.size + 1] += 1e-9
        dx, info = _dposv(A, -g[fr] if self._any_frozen else -g)
        if info != 0:
            return None
        if self._any_frozen:
            step = np.zeros(self.n_params)
            step[fr] = dx
        else:
            step = dx
        st3 = step[:_NT].reshape(N_JOINTS, 3)
        m = np.sqrt(np.einsum("ji,ji->j", st3, st3))
        if m.max() > max_step:
            step[:_NT] = (st3 * np.minimum(1.0, max_step / np.maximum(m, 1e-12))[:, None]).ravel()
        return step

    def _limit_correction(self, x, step, H, g, lam, max_step, active):
        """A step that takes joints beyond a joint limit the start was inside of would
        overshoot (the limit had no curvature at the start): linearise those joints' limit
        residuals at the step's end and solve once more (instead of a rejected step)."""
        th_n = (x[:_NT] + step[:_NT]).reshape(N_JOINTS, 3)
        pr = self.prior
        res = self._limit_terms(th_n, True)
        self._prior_pt = (th_n.tobytes(), res, pr.last_active, pr.last_r2)
        new = pr.last_active & ~active
        if not new.any():
            return step
        # the quadratic model plus the true penalty of the new limits: still a gain -> keep
        pred = 2.0 * (g @ step) + step @ (H @ step)
        pen = self.w_pose * pr.w_limit * float(pr.last_r2[new].sum())
        if pred + pen < 0.5 * pred:
            return step
        _, gl, Hl = res
        pj = self.prior.joints[new]
        cols = (3 * pj[:, None] + np.arange(3)).ravel()
        Hb = self.w_pose * Hl[new]  # (m, 3, 3)
        # limit part of the gradient at the end point (the pull to rest is in g already)
        gb = self.w_pose * (gl[pj] - self.prior.w_rest * th_n[pj])
        d = step[cols].reshape(-1, 3)
        Hc = H.copy()
        Hc[cols[:, None], cols[None, :]] += _block_diag(Hb)
        gc = g.copy()
        gc[cols] += (gb - np.einsum("mij,mj->mi", Hb, d)).ravel()
        st2 = self._lm_step(Hc, gc, lam, max_step)
        return step if st2 is None else st2

    def solve_adam_reference(self, init: FitState, fd: FrameData, iters: int = 100,
                             lr: float = 0.02, betas1: float = 0.9, betas2: float = 0.999):  # fmt: skip
        """Adam from ``init`` on the same loss (per-group step sizes: pose/shape ``lr``,
        scale ``lr/10``, translation ``lr/4`` metres); returns (FitState, RefineInfo). The
        Python loop that :meth:`solve_adam` fuses (the tests' reference)."""
        x = self.pack(init)
        bf = init.betas
        lrv = np.full(self.n_params, lr)
        lrv[self._i_s] = lr * 0.1
        lrv[self._sl_t] = lr * 0.25
        m = np.zeros(self.n_params)
        v = np.zeros(self.n_params)
        c0 = None
        cost = 0.0
        best = None  # (cost, x, kinematics) of the best iterate, the start included
        for i in range(1, iters + 1):
            cost, _, g = self.evaluate(x, fd, bf, hess=False)
            if c0 is None:
                c0 = cost
            if best is None or cost < best[0]:
                best = (cost, x.copy(), self._last_fk)
            g = 2.0 * g
            m = betas1 * m + (1 - betas1) * g
            v = betas2 * v + (1 - betas2) * g * g
            mh = m / (1 - betas1**i)
            vh = v / (1 - betas2**i)
            x = x - self._free_mask * lrv * mh / (np.sqrt(vh) + 1e-8)
            x[self._i_s] = max(x[self._i_s], 1e-3)
        cost = self.evaluate(x, fd, bf, jac=False)[0]
        if best is None or cost < best[0]:
            best = (cost, x, self._last_fk)
        # the best iterate: Adam's first steps move every parameter by about its step size
        # whatever its gradient, so a few iterations from a good start can end above it
        cost, x, self.last_fk = best
        return self.unpack(x, bf), RefineInfo(iters, c0 if c0 is not None else cost, cost, iters)
