"""Fused solvers: a whole Levenberg-Marquardt or Adam solve of the refinement in one compiled call.

The reference path (:meth:`Refiner.solve_lm_reference`, :meth:`Refiner.solve_adam_reference`)
is a Python loop over compiled pieces (forward kinematics, prior, normal equations, LAPACK);
each piece is fast, but a solve makes ~20 such calls with array arguments (a few µs each)
and builds the dense 78 x 86 data Jacobian. Here everything one solve needs runs inside one
``njit`` call (:func:`lm_solve`, :func:`adam_solve`), on the same residuals and weights:

- forward kinematics as in ``kinematics._fk_kernel``; the pose Jacobian kept compact, one
  3x3 block per (keypoint, ancestor joint) combination (``-[L_ka]x G_a Jr_a``);
- the data terms folded per keypoint: L3D and every L2D view share that keypoint's
  Jacobian ``J_k`` (3 x n_k, only the ~30-40 columns it depends on: its ancestors' poses,
  betas, scale, translation), so ``H += J_k^T W_k J_k`` with ``W_k = w3 c_k I + sum_v
  M_v^T M_v`` (``M_v`` the weighted 2x3 projection derivative) and ``g += J_k^T e_k``:
  J^T J from the nonzero columns only, no row-by-row dense product;
- first-order solves (Adam) need only ``g = J^T r``: the pose part by levers
  (``g_a = s (G_a Jr_a)^T sum_k L_ka x e_k``) and the shape part in reverse mode (subtree
  sums, no shape Jacobian), no H at all (:func:`_evaluate` with ``mode`` 1);
- the joint-limit prior (``prior._limit_kernel``), shape prior and temporal term as in
  :meth:`Refiner.evaluate`; a hand-written Cholesky for the damped system;
- the accept/reject loop of :meth:`Refiner.solve_lm_reference` (Marquardt damping, per-joint
  step cap, limit correction, early stop), with two savings: a candidate step is first
  evaluated for its cost alone, its Jacobian and H formed only once it is accepted and
  another iteration follows; the limit correction's re-solve refactors the damped system
  only from its first changed column.

Tests compare both solvers with the reference ones and :func:`evaluate` with
:meth:`Refiner.evaluate` and finite differences (tests/test_fitting_fused.py).
"""

from __future__ import annotations

import numba
import numpy as np

from mocapd.fitting._jit import njit
from mocapd.fitting.kinematics import _cp2, _exp_jr_kernel
from mocapd.fitting.prior import _limit_kernel

__all__ = ["build_tables", "evaluate", "lm_solve", "adam_solve"]

_NT = 72


_HDR = 8  # int table header: n_pairs, nb, n_combos, n_pc, n_free, posedirs rows, cols, fit_shape


def build_tables(kin, prior, fit_shape: bool, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Static arrays of one Refiner (body model tables, prior tables, free columns) packed
    into one int64 and one float64 array (numba's dispatch is cheap for a few flat arrays,
    ~1 us per tuple argument): -> (ti, tf), unpacked in the kernels by :func:`_tables`."""
    n_pairs = kin.c.size
    # (pair -> its (keypoint, ancestor) combinations) CSR, and (keypoint -> combos) CSR
    ka = {
        (int(k), int(a)): i for i, (k, a) in enumerate(zip(kin.combo_k, kin.combo_a, strict=True))
    }
    pc_ptr = np.zeros(n_pairs + 1, dtype=np.int64)
    pc_cb = []
    par = kin.parents
    for n in range(n_pairs):
        k, a = int(kin.kp_idx[n]), int(kin.j_idx[n])
        while a >= 0:
            pc_cb.append(ka[(k, a)])
            a = int(par[a])
        pc_ptr[n + 1] = len(pc_cb)
    kc_ptr = np.zeros(27, dtype=np.int64)
    kc_cb = []
    for k in range(26):
        cbs = sorted((i for (kk, _a), i in ka.items() if kk == k), key=lambda i: kin.combo_a[i])
        kc_cb.extend(cbs)
        kc_ptr[k + 1] = len(kc_cb)
    n3 = 24 * 3
    base, lin = kin._shape_base, kin._shape_lin
    pp = kin._p_pose2
    free = np.asarray(free, dtype=np.int64)
    hdr = [n_pairs, kin.n_betas, kin.combo_a.size, len(pc_cb), free.size, pp.shape[0],
           pp.shape[1], int(bool(fit_shape))]  # fmt: skip
    ti = np.concatenate([
        np.array(hdr), kin.parents, kin._perm, kin.j_idx, kin.kp_idx, pc_ptr, np.array(pc_cb),
        kin.combo_a, kc_ptr, np.array(kc_cb), prior._perm_rows.ravel(), free,
    ]).astype(np.int64)  # fmt: skip
    tf = np.concatenate([
        kin.c, pp.ravel(), kin.dO.ravel(), kin.dq.ravel(), base[n3 : 2 * n3], lin[n3 : 2 * n3].ravel(),
        base[2 * n3 :], lin[2 * n3 :].ravel(), prior._lo_t, prior._hi_t, prior._Ap.ravel(),
        prior._An.ravel(), [prior.w_limit, prior.w_rest],
    ]).astype(np.float64)  # fmt: skip
    return ti, tf


@njit
def _tables(ti, tf):
    """(ti, tf) -> the tables as views: (parents, order, j_idx, kp_idx, c, p_pose, dO, dq,
    o_base, o_lin, q_base, q_lin, pc_ptr, pc_cb, combo_a, kc_ptr, kc_cb, perm, lo_t, hi_t, Ap,
    An, w_limit, w_rest, fit_shape, free)."""
    N, nb, nka, npc, nfree, ppr, ppc = ti[0], ti[1], ti[2], ti[3], ti[4], ti[5], ti[6]
    fit_shape = ti[7] != 0
    o = _HDR
    parents = ti[o : o + 24]
    o += 24
    order = ti[o : o + 24]
    o += 24
    j_idx = ti[o : o + N]
    o += N
    kp_idx = ti[o : o + N]
    o += N
    pc_ptr = ti[o : o + N + 1]
    o += N + 1
    pc_cb = ti[o : o + npc]
    o += npc
    combo_a = ti[o : o + nka]
    o += nka
    kc_ptr = ti[o : o + 27]
    o += 27
    kc_cb = ti[o : o + nka]
    o += nka
    perm = ti[o : o + 69].reshape(23, 3)
    o += 69
    free = ti[o : o + nfree]
    f = 0
    c = tf[f : f + N]
    f += N
    p_pose = tf[f : f + ppr * ppc].reshape(ppr, ppc)
    f += ppr * ppc
    dO = tf[f : f + 72 * nb].reshape(24, 3, nb)
    f += 72 * nb
    dq = tf[f : f + 3 * N * nb].reshape(N, 3, nb)
    f += 3 * N * nb
    o_base = tf[f : f + 72]
    f += 72
    o_lin = tf[f : f + 72 * nb].reshape(72, nb)
    f += 72 * nb
    q_base = tf[f : f + 3 * N]
    f += 3 * N
    q_lin = tf[f : f + 3 * N * nb].reshape(3 * N, nb)
    f += 3 * N * nb
    lo_t = tf[f : f + 23]
    f += 23
    hi_t = tf[f : f + 23]
    f += 23
    Ap = tf[f : f + 46].reshape(2, 23)
    f += 46
    An = tf[f : f + 46].reshape(2, 23)
    f += 46
    return (parents, order, j_idx, kp_idx, c, p_pose, dO, dq, o_base, o_lin, q_base, q_lin,
            pc_ptr, pc_cb, combo_a, kc_ptr, kc_cb, perm, lo_t, hi_t, Ap, An, tf[f], tf[f + 1],
            fit_shape, free)  # fmt: skip


_VIEW = 9 + 9 + 3 + 52 + 26  # one view in the packed view array: K, R, t, uv (26, 2), conf (26,)


def pack_frame(X, wq3, has3, views, w_2d, w_pose, shape_mu, shape_prec, w_temp, th_prev,
               temporal, bfix):  # fmt: skip
    """A frame's data as two float64 arrays (fx, fv) for the kernels (:func:`_frame`):
    X (26, 3), wq3 (26,) sqrt L3D weights (0 = unused), views = (Ks, Rs, ts, uvs, vconf)
    stacked, the shape prior ``(beta - mu)^T prec (beta - mu)`` (mu (B,), prec (B, B); the
    paper's ``w_shape |beta|^2`` is mu = 0, prec = w_shape I), th_prev (72,), bfix (B,) the
    fixed betas (when the shape is not fitted), w_temp the temporal weight of each pose
    parameter (a number or (72,))."""
    fx = np.concatenate([np.ravel(X), wq3, np.ravel(th_prev), np.broadcast_to(w_temp, (_NT,)), np.ravel(bfix),
                         [float(has3), float(temporal), w_2d, w_pose, 0.0, 0.0],
                         np.ravel(shape_mu), np.ravel(shape_prec)])  # fmt: skip
    Ks, Rs, ts, uvs, vconf = views
    nv = Ks.shape[0]
    fv = np.concatenate([Ks.reshape(nv, 9), Rs.reshape(nv, 9), ts.reshape(nv, 3),
                         uvs.reshape(nv, 52), vconf.reshape(nv, 26)], axis=1).ravel()  # fmt: skip
    return fx.astype(np.float64), np.ascontiguousarray(fv, dtype=np.float64)


@njit
def _frame(ti, tf, fx, fv):
    """(ti, tf, fx, fv) -> _evaluate's ``fr`` tuple (views into the arrays)."""
    nb = ti[1]
    X = fx[:78].reshape(26, 3)
    wq3 = fx[78:104]
    th_prev = fx[104:176]
    w_temp = fx[176:248]
    bfix = fx[248 : 248 + nb]
    o = 248 + nb
    has3 = fx[o] != 0.0
    temporal = fx[o + 1] != 0.0
    nv = fv.shape[0] // _VIEW
    V = fv.reshape(nv, _VIEW)
    Ks = np.ascontiguousarray(V[:, 0:9]).reshape(nv, 3, 3)
    Rs = np.ascontiguousarray(V[:, 9:18]).reshape(nv, 3, 3)
    ts = np.ascontiguousarray(V[:, 18:21])
    uvs = np.ascontiguousarray(V[:, 21:73]).reshape(nv, 26, 2)
    vconf = np.ascontiguousarray(V[:, 73:99])
    mu = fx[o + 6 : o + 6 + nb]
    prec = fx[o + 6 + nb : o + 6 + nb + nb * nb].reshape(nb, nb)
    return (_tables(ti, tf), bfix, X, wq3, has3, Ks, Rs, ts, uvs, vconf, fx[o + 2], fx[o + 3],
            mu, prec, w_temp, th_prev, temporal)  # fmt: skip


@njit
def _rest(b, o_base, o_lin, q_base, q_lin):
    """Bone offsets o (24, 3) and pair offsets q (N, 3) for betas b."""
    nb = b.shape[0]
    o = o_base.copy()
    for i in range(o.shape[0]):  # plain loops: numba's matrix @ vector is a BLAS call (~1 us)
        v = 0.0
        for k in range(nb):
            v += o_lin[i, k] * b[k]
        o[i] += v
    q = q_base.copy()
    for i in range(q.shape[0]):
        v = 0.0
        for k in range(nb):
            v += q_lin[i, k] * b[k]
        q[i] += v
    return o.reshape(24, 3), q.reshape(-1, 3)


@njit
def _proj_row(k0, k1, k2, Rv, f):
    """One row of a view's weighted projection derivative: f (k0, k1, k2) Rv, as a tuple."""
    return (f * (k0 * Rv[0, 0] + k1 * Rv[1, 0] + k2 * Rv[2, 0]),
            f * (k0 * Rv[0, 1] + k1 * Rv[1, 1] + k2 * Rv[2, 1]),
            f * (k0 * Rv[0, 2] + k1 * Rv[1, 2] + k2 * Rv[2, 2]))  # fmt: skip


@njit
def _add_jtb(H, Jk, Bk, cols, nc):
    """H[c_i, c_j] += Jk[:, i] . Bk[:, j] for i <= j < nc (c = cols, increasing: H's upper
    triangle), four rows at a time: each column of Bk (and its H column index) is loaded once
    for the four rows (~40 % less time than row by row, which those loads bound); every entry
    gets the same expression as row by row, so the same numbers."""
    i = 0
    while i < nc:
        if i + 4 > nc:  # the last rows one by one
            ci = cols[i]
            a0, a1, a2 = Jk[0, i], Jk[1, i], Jk[2, i]
            for j in range(i, nc):
                H[ci, cols[j]] += a0 * Bk[0, j] + a1 * Bk[1, j] + a2 * Bk[2, j]
            i += 1
            continue
        for r in range(4):  # the four rows' own triangle
            ci = cols[i + r]
            a0, a1, a2 = Jk[0, i + r], Jk[1, i + r], Jk[2, i + r]
            for j in range(i + r, i + 4):
                H[ci, cols[j]] += a0 * Bk[0, j] + a1 * Bk[1, j] + a2 * Bk[2, j]
        c0, c1, c2, c3 = cols[i], cols[i + 1], cols[i + 2], cols[i + 3]
        a0, a1, a2 = Jk[0, i], Jk[1, i], Jk[2, i]
        b0, b1, b2 = Jk[0, i + 1], Jk[1, i + 1], Jk[2, i + 1]
        d0, d1, d2 = Jk[0, i + 2], Jk[1, i + 2], Jk[2, i + 2]
        f0, f1, f2 = Jk[0, i + 3], Jk[1, i + 3], Jk[2, i + 3]
        for j in range(i + 4, nc):
            cj = cols[j]
            B0, B1, B2 = Bk[0, j], Bk[1, j], Bk[2, j]
            H[c0, cj] += a0 * B0 + a1 * B1 + a2 * B2
            H[c1, cj] += b0 * B0 + b1 * B1 + b2 * B2
            H[c2, cj] += d0 * B0 + d1 * B1 + d2 * B2
            H[c3, cj] += f0 * B0 + f1 * B1 + f2 * B2
        i += 4


@njit
def _evaluate(x, mode, fr, H, g, kp_out, gj_out):
    """Cost of the refinement at x; mode 0: cost only, 1: + g = J^T r (H untouched),
    2: + H = J^T J (damping-free normal equations, all terms). ``fr`` = (tabs, bfix, X, wq3,
    has3, Ks, Rs, ts, uvs, vconf, w_2d, w_pose, mu, prec, w_temp (72,), th_prev, temporal): the
    Refiner's tables and the frame's data. kp_out (26, 3), gj_out (24, 3): model-space
    keypoints and joints at x. -> (cost, prior active (23,) bool)."""
    (tabs, bfix, X, wq3, has3, Ks, Rs, ts, uvs, vconf, w_2d, w_pose, mu, prec, w_temp, th_prev,
     temporal) = fr  # fmt: skip
    (parents, order, j_idx, kp_idx, c, p_pose, dO, dq, o_base, o_lin, q_base, q_lin, pc_ptr,
     pc_cb, combo_a, kc_ptr, kc_cb, perm, lo_t, hi_t, Ap, An, w_limit, w_rest, fit_shape,
     free) = tabs  # fmt: skip
    nb = dO.shape[2]
    nbf = nb if fit_shape else 0
    i_s = _NT + nbf
    n_params = i_s + 4
    theta = x[:_NT].reshape(24, 3)
    b = x[_NT : _NT + nb] if fit_shape else bfix
    o, q = _rest(b, o_base, o_lin, q_base, q_lin)
    s = x[i_s]
    t = (x[i_s + 1], x[i_s + 2], x[i_s + 3])
    jac = mode > 0
    R, Mw = _exp_jr_kernel(theta, jac)
    G = np.empty((24, 3, 3))
    gj = gj_out
    for jj in range(24):
        j = order[jj]
        p = parents[j]
        if p < 0:
            _cp2(G[j], R[j])
            for r in range(3):
                gj[j, r] = o[j, r]
        else:
            for r in range(3):
                g0, g1, g2 = G[p, r, 0], G[p, r, 1], G[p, r, 2]
                for cc in range(3):
                    G[j, r, cc] = g0 * R[j, 0, cc] + g1 * R[j, 1, cc] + g2 * R[j, 2, cc]
                gj[j, r] = gj[p, r] + g0 * o[j, 0] + g1 * o[j, 1] + g2 * o[j, 2]
    npair = j_idx.shape[0]
    if p_pose.shape[0] > 0:
        pf = np.empty(23 * 9)
        for j in range(1, 24):
            for r in range(3):
                for cc in range(3):
                    pf[(j - 1) * 9 + 3 * r + cc] = R[j, r, cc] - (1.0 if r == cc else 0.0)
        q = q + (p_pose @ pf).reshape(npair, 3)
    term = np.empty((npair, 3))
    kp = kp_out
    kp[:] = 0.0
    for n in range(npair):
        i = j_idx[n]
        k = kp_idx[n]
        q0, q1, q2, cn = q[n, 0], q[n, 1], q[n, 2], c[n]
        for r in range(3):
            tr = G[i, r, 0] * q0 + G[i, r, 1] * q1 + G[i, r, 2] * q2 + cn * gj[i, r]
            term[n, r] = tr
            kp[k, r] += tr
    # data terms per keypoint: cost, W_k (3x3), e_k (3) = J-space residual weights
    W = np.zeros((26, 3, 3))
    e = np.zeros((26, 3))
    used = np.zeros(26, dtype=np.bool_)
    cost = 0.0
    nv = Ks.shape[0]
    for k in range(26):
        P = (s * kp[k, 0] + t[0], s * kp[k, 1] + t[1], s * kp[k, 2] + t[2])
        if has3 and wq3[k] > 0:
            w2 = wq3[k] * wq3[k]
            for a in range(3):
                r_ = P[a] - X[k, a]
                cost += w2 * r_ * r_
                W[k, a, a] += w2
                e[k, a] += w2 * r_
            used[k] = True
        for v in range(nv):
            cf = vconf[v, k]
            if not cf > 0:
                continue
            K = Ks[v]
            Rv = Rs[v]
            h0 = h1 = h2 = 0.0
            for a in range(3):
                xc = ts[v, a] + Rv[a, 0] * P[0] + Rv[a, 1] * P[1] + Rv[a, 2] * P[2]
                h0 += K[0, a] * xc
                h1 += K[1, a] * xc
                h2 += K[2, a] * xc
            front = h2 > 1e-6
            hz = h2 if front else 1.0
            wq = np.sqrt(w_2d * cf) if front else 0.0
            u0 = h0 / hz
            u1 = h1 / hz
            r0 = (u0 - uvs[v, k, 0]) * wq
            r1 = (u1 - uvs[v, k, 1]) * wq
            cost += r0 * r0 + r1 * r1
            if not jac or wq == 0.0:
                continue
            f = wq / hz
            M0 = _proj_row(K[0, 0] - u0 * K[2, 0], K[0, 1] - u0 * K[2, 1], K[0, 2] - u0 * K[2, 2],
                           Rv, f)  # fmt: skip
            M1 = _proj_row(K[1, 0] - u1 * K[2, 0], K[1, 1] - u1 * K[2, 1], K[1, 2] - u1 * K[2, 2],
                           Rv, f)  # fmt: skip
            for a in range(3):
                e[k, a] += M0[a] * r0 + M1[a] * r1
                for bb in range(3):
                    W[k, a, bb] += M0[a] * M0[bb] + M1[a] * M1[bb]
            used[k] = True
    # priors
    pc, pg, Hl, act, _r2 = _limit_kernel(theta, perm, lo_t, hi_t, Ap, An, w_limit, w_rest, jac)
    if w_pose > 0:
        cost += w_pose * pc
    if fit_shape:  # shape prior (beta - mu)^T prec (beta - mu)
        pdb = np.empty(nb)
        for i in range(nb):
            v = 0.0
            for j in range(nb):
                v += prec[i, j] * (b[j] - mu[j])
            pdb[i] = v
        for i in range(nb):
            cost += (b[i] - mu[i]) * pdb[i]
    if temporal:
        for i in range(_NT):
            d_ = x[i] - th_prev[i]
            cost += w_temp[i] * d_ * d_
    if not jac:
        return cost, act
    g[:] = 0.0
    for j in range(24):  # Mw = G Jr: dtheta -> world rotation vector (in place, by columns)
        for cc in range(3):
            jr0, jr1, jr2 = Mw[j, 0, cc], Mw[j, 1, cc], Mw[j, 2, cc]
            for r in range(3):
                Mw[j, r, cc] = G[j, r, 0] * jr0 + G[j, r, 1] * jr1 + G[j, r, 2] * jr2
    lever = np.zeros((combo_a.shape[0], 3))
    for n in range(npair):
        t0, t1, t2, cn = term[n, 0], term[n, 1], term[n, 2], c[n]
        for ci in range(pc_ptr[n], pc_ptr[n + 1]):
            cb = pc_cb[ci]
            a = combo_a[cb]
            lever[cb, 0] += t0 - cn * gj[a, 0]
            lever[cb, 1] += t1 - cn * gj[a, 1]
            lever[cb, 2] += t2 - cn * gj[a, 2]
    if mode == 1:
        # gradient only: pose by levers, s and t directly, betas in reverse mode
        for k in range(26):
            if not used[k]:
                continue
            e0, e1, e2 = e[k, 0], e[k, 1], e[k, 2]
            for ci in range(kc_ptr[k], kc_ptr[k + 1]):
                cb = kc_cb[ci]
                a = combo_a[cb]
                L0, L1, L2 = lever[cb, 0], lever[cb, 1], lever[cb, 2]
                y0 = L1 * e2 - L2 * e1  # L x e
                y1 = L2 * e0 - L0 * e2
                y2 = L0 * e1 - L1 * e0
                for cc in range(3):
                    g[3 * a + cc] += s * (Mw[a, 0, cc] * y0 + Mw[a, 1, cc] * y1 + Mw[a, 2, cc] * y2)
            g[i_s] += kp[k, 0] * e0 + kp[k, 1] * e1 + kp[k, 2] * e2
            g[i_s + 1] += e0
            g[i_s + 2] += e1
            g[i_s + 3] += e2
        if fit_shape:
            # d kp_k / d beta = sum_n G_i dq_n + c_n dg_i, dg_i = sum_{a anc i} G_p(a) dO_a:
            # g_beta = s sum_n dq_n^T G_i^T e_k(n) + s sum_a dO_a^T G_p(a)^T Y_a, Y = subtree sums
            # of y_i = sum_n c_n e_k(n)
            Y = np.zeros((24, 3))
            for n in range(npair):
                k = kp_idx[n]
                if not used[k]:
                    continue
                i = j_idx[n]
                ek = (e[k, 0], e[k, 1], e[k, 2])
                cn = c[n]
                for cc in range(3):
                    ge = G[i, 0, cc] * ek[0] + G[i, 1, cc] * ek[1] + G[i, 2, cc] * ek[2]
                    for bb in range(nb):
                        g[_NT + bb] += s * dq[n, cc, bb] * ge
                    Y[i, cc] += cn * ek[cc]
            for jj in range(23, -1, -1):
                j = order[jj]
                p = parents[j]
                yj = (Y[j, 0], Y[j, 1], Y[j, 2])
                if p < 0:
                    for cc in range(3):
                        for bb in range(nb):
                            g[_NT + bb] += s * dO[j, cc, bb] * yj[cc]
                else:
                    for cc in range(3):
                        ge = G[p, 0, cc] * yj[0] + G[p, 1, cc] * yj[1] + G[p, 2, cc] * yj[2]
                        for bb in range(nb):
                            g[_NT + bb] += s * dO[j, cc, bb] * ge
                    for cc in range(3):
                        Y[p, cc] += yj[cc]
    else:
        # normal equations: per keypoint J_k (3 x n_k) on its nonzero columns
        nka_max = 0
        for k in range(26):
            nka_max = max(nka_max, kc_ptr[k + 1] - kc_ptr[k])
        ncol_max = 3 * nka_max + nbf + 4
        Jk = np.empty((3, ncol_max))
        Bk = np.empty((3, ncol_max))
        cols = np.empty(ncol_max, dtype=np.int64)
        Jb = np.zeros((26 if fit_shape else 0, 3, nb))
        if fit_shape:
            dg = np.empty((24, 3, nb))
            for jj in range(24):
                j = order[jj]
                p = parents[j]
                if p < 0:
                    _cp2(dg[j], dO[j])
                else:
                    for r in range(3):
                        g0, g1, g2 = G[p, r, 0], G[p, r, 1], G[p, r, 2]
                        for bb in range(nb):
                            dg[j, r, bb] = dg[p, r, bb] + (g0 * dO[j, 0, bb] + g1 * dO[j, 1, bb]
                                                           + g2 * dO[j, 2, bb])  # fmt: skip
            for n in range(npair):
                k = kp_idx[n]
                if not used[k]:
                    continue
                i = j_idx[n]
                cn = c[n]
                g00, g01, g02 = G[i, 0, 0], G[i, 0, 1], G[i, 0, 2]
                g10, g11, g12 = G[i, 1, 0], G[i, 1, 1], G[i, 1, 2]
                g20, g21, g22 = G[i, 2, 0], G[i, 2, 1], G[i, 2, 2]
                for bb in range(nb):  # the three rows together: dq loaded once (~20 % faster)
                    q0, q1, q2 = dq[n, 0, bb], dq[n, 1, bb], dq[n, 2, bb]
                    Jb[k, 0, bb] += g00 * q0 + g01 * q1 + g02 * q2 + cn * dg[i, 0, bb]
                    Jb[k, 1, bb] += g10 * q0 + g11 * q1 + g12 * q2 + cn * dg[i, 1, bb]
                    Jb[k, 2, bb] += g20 * q0 + g21 * q1 + g22 * q2 + cn * dg[i, 2, bb]
        for i in range(n_params):
            for j in range(n_params):
                H[i, j] = 0.0
        for k in range(26):
            if not used[k]:
                continue
            nc = 0
            for ci in range(kc_ptr[k], kc_ptr[k + 1]):
                cb = kc_cb[ci]
                a = combo_a[cb]
                L0, L1, L2 = lever[cb, 0], lever[cb, 1], lever[cb, 2]
                for cc in range(3):
                    m0, m1, m2 = Mw[a, 0, cc], Mw[a, 1, cc], Mw[a, 2, cc]
                    Jk[0, nc] = s * (m1 * L2 - m2 * L1)
                    Jk[1, nc] = s * (m2 * L0 - m0 * L2)
                    Jk[2, nc] = s * (m0 * L1 - m1 * L0)
                    cols[nc] = 3 * a + cc
                    nc += 1
            if fit_shape:
                for bb in range(nb):
                    for r in range(3):
                        Jk[r, nc] = s * Jb[k, r, bb]
                    cols[nc] = _NT + bb
                    nc += 1
            for r in range(3):
                Jk[r, nc] = kp[k, r]
            cols[nc] = i_s
            nc += 1
            for a in range(3):
                for r in range(3):
                    Jk[r, nc] = 1.0 if r == a else 0.0
                cols[nc] = i_s + 1 + a
                nc += 1
            w00, w01, w02 = W[k, 0, 0], W[k, 0, 1], W[k, 0, 2]
            w10, w11, w12 = W[k, 1, 0], W[k, 1, 1], W[k, 1, 2]
            w20, w21, w22 = W[k, 2, 0], W[k, 2, 1], W[k, 2, 2]
            for j in range(nc):
                j0, j1, j2 = Jk[0, j], Jk[1, j], Jk[2, j]
                Bk[0, j] = w00 * j0 + w01 * j1 + w02 * j2
                Bk[1, j] = w10 * j0 + w11 * j1 + w12 * j2
                Bk[2, j] = w20 * j0 + w21 * j1 + w22 * j2
            e0, e1, e2 = e[k, 0], e[k, 1], e[k, 2]
            for i in range(nc):
                g[cols[i]] += Jk[0, i] * e0 + Jk[1, i] * e1 + Jk[2, i] * e2
            _add_jtb(H, Jk, Bk, cols, nc)
        for i in range(n_params):  # lower = upper triangle, written by rows (strided reads, not
            for j in range(i):  # strided writes: half the time)
                H[i, j] = H[j, i]
    # prior terms
    if w_pose > 0:
        for j in range(1, 24):
            for cc in range(3):
                g[3 * j + cc] += w_pose * pg[j, cc]
                if mode == 2:
                    H[3 * j + cc, 3 * j + cc] += w_pose * w_rest
                    if act[j - 1]:
                        for c2 in range(3):
                            H[3 * j + cc, 3 * j + c2] += w_pose * Hl[j - 1, cc, c2]
    if fit_shape:
        for i in range(nb):
            g[_NT + i] += pdb[i]
            if mode == 2:
                for j in range(nb):
                    H[_NT + i, _NT + j] += prec[i, j]
    if temporal:
        for i in range(_NT):
            g[i] += w_temp[i] * (x[i] - th_prev[i])
            if mode == 2:
                H[i, i] += w_temp[i]
    return cost, act


@numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz", "arcp"})
def _chol_solve_factored(L, y):
    """Solve with the lower factor :func:`_cholesky_solve` left in L, in place: the right-hand
    side y becomes the solution. -> y."""
    m = L.shape[0]
    for i in range(m):
        s = y[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, m):
            s -= L[k, i] * y[k]
        y[i] = s / L[i, i]
    return y


# The Cholesky factor's dot products may be reassociated (SIMD): rounding-level differences
# only, 17 instead of 44 us for the 86 x 86 system; no other fast-math assumption (a NaN or
# non-positive pivot is still caught).
@numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz", "arcp"})
def _cholesky_solve(A, rhs, p0=0):
    """Solve A x = rhs for symmetric A in place (lower Cholesky factor overwrites A, x
    overwrites rhs); -> (x, ok) (ok False: not positive definite, rhs untouched). With p0,
    the factor's first p0 columns are already in A (a factor's leading columns depend only
    on A's leading columns: a system changed from column p0 on is refactored from there,
    with the same numbers as from the start)."""
    m = A.shape[0]
    for j in range(p0, m):
        d = A[j, j]
        for k in range(j):
            d -= A[j, k] * A[j, k]
        if not d > 0.0:
            return rhs, False
        d = np.sqrt(d)
        A[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, m):
            s = A[i, j]
            for k in range(j):
                s -= A[i, k] * A[j, k]
            A[i, j] = s * inv
    return _chol_solve_factored(A, rhs), True


@njit
def _lm_step(H, g, lam, max_step, free, A, rhs, step, p0):
    """Damped Gauss-Newton step on the free columns, each joint's rotation capped at
    max_step (Refiner._lm_step), into step (n_params,); A (m, m), rhs (m,) work arrays for
    the m free columns. p0 > 0: A holds the factor of the last call (same lam), whose first
    p0 columns hold for this system too (H changed only in rows and columns of free columns
    p0 on). -> ok (False: not positive definite, step undefined)."""
    m = free.shape[0]
    for i in range(m):
        fi = free[i]
        if i >= p0:
            for j in range(p0, i + 1):
                A[i, j] = H[fi, free[j]]
            A[i, i] = A[i, i] * (1.0 + lam) + 1e-9
        rhs[i] = -g[fi]
    dx, ok = _cholesky_solve(A, rhs, p0)
    if not ok:
        return False
    step[:] = 0.0
    for i in range(m):
        step[free[i]] = dx[i]
    mx = 0.0
    for j in range(24):
        mx = max(mx, _norm3(step, 3 * j))
    if mx > max_step:
        for j in range(24):
            f = min(1.0, max_step / max(_norm3(step, 3 * j), 1e-12))
            for cc in range(3):
                step[3 * j + cc] *= f
    return True


@njit
def _norm3(v, i):
    """|v[i : i + 3]|."""
    return np.sqrt(v[i] ** 2 + v[i + 1] ** 2 + v[i + 2] ** 2)


@njit
def _quad(H, g, step):
    """2 g.step + step^T H step (the undamped model's change). The rows' sums four at a
    time: four independent chains instead of one bound by the add latency (~40 % faster),
    each summed in its own order as row by row."""
    n = step.shape[0]
    v = 0.0
    i = 0
    while i + 4 <= n:
        h0 = h1 = h2 = h3 = 0.0
        for j in range(n):
            sj = step[j]
            h0 += H[i, j] * sj
            h1 += H[i + 1, j] * sj
            h2 += H[i + 2, j] * sj
            h3 += H[i + 3, j] * sj
        v = _quad_row(v, step[i], g[i], h0)
        v = _quad_row(v, step[i + 1], g[i + 1], h1)
        v = _quad_row(v, step[i + 2], g[i + 2], h2)
        v = _quad_row(v, step[i + 3], g[i + 3], h3)
        i += 4
    while i < n:
        hs = 0.0
        for j in range(n):
            hs += H[i, j] * step[j]
        v = _quad_row(v, step[i], g[i], hs)
        i += 1
    return v


@njit
def _quad_row(v, si, gi, hs):
    """v + one row's part of :func:`_quad` (rows with a zero step add nothing)."""
    return v if si == 0.0 else v + si * (2.0 * gi + hs)


@njit
def _limit_correction(x, step, H, g, lam, max_step, active, tabs, w_pose, lw):
    """Refiner._limit_correction: re-solve with the limits a step newly crosses linearised
    at its end (instead of a rejected step). lw: :func:`lm_solve`'s step work arrays.
    -> the step to take (``step`` itself or lw's second step array)."""
    perm, lo_t, hi_t, Ap, An, w_limit, w_rest, free = (tabs[17], tabs[18], tabs[19], tabs[20],
                                                         tabs[21], tabs[22], tabs[23], tabs[25])  # fmt: skip
    A, rhs, st2, th, sv = lw
    for i in range(_NT):
        th[i] = x[i] + step[i]
    th_n = th.reshape(24, 3)
    jac = x.shape[0] > 0  # True, typed bool: a literal True would compile _limit_kernel again
    _c, gl, Hl, act_n, r2 = _limit_kernel(th_n, perm, lo_t, hi_t, Ap, An, w_limit, w_rest, jac)
    any_new = False
    pen = 0.0
    for i in range(act_n.shape[0]):
        if act_n[i] and not active[i]:
            any_new = True
            pen += r2[i]
    if not any_new:
        return step
    pred = _quad(H, g, step)
    pen *= w_pose * w_limit
    if pred + pen < 0.5 * pred:
        return step
    # the new limits' terms go into H and g in place, and the entries they change are put
    # back after the re-solve (H, g stay the normal equations at x: no copy of the system).
    # They change only the joints' diagonal blocks: the step's factor holds up to the first
    # free column in one (p0), and is refactored from there (on average ~20 % less work)
    p0 = free.shape[0]
    for i in range(free.shape[0]):
        ji = free[i] // 3 - 1
        if 0 <= ji < act_n.shape[0] and act_n[ji] and not active[ji]:
            p0 = i
            break
    ns = 0
    for i in range(act_n.shape[0]):
        if not (act_n[i] and not active[i]):
            continue
        j = i + 1
        for r in range(3):
            gb = w_pose * (gl[j, r] - w_rest * th_n[j, r])
            for cc in range(3):
                hb = w_pose * Hl[i, r, cc]
                sv[ns] = H[3 * j + r, 3 * j + cc]
                ns += 1
                H[3 * j + r, 3 * j + cc] += hb
                gb -= hb * step[3 * j + cc]
            sv[ns] = g[3 * j + r]
            ns += 1
            g[3 * j + r] += gb
    ok = _lm_step(H, g, lam, max_step, free, A, rhs, st2, p0)
    ns = 0
    for i in range(act_n.shape[0]):
        if not (act_n[i] and not active[i]):
            continue
        j = i + 1
        for r in range(3):
            for cc in range(3):
                H[3 * j + r, 3 * j + cc] = sv[ns]
                ns += 1
            g[3 * j + r] = sv[ns]
            ns += 1
    return st2 if ok else step


@njit
def lm_solve(x0, ti, tf, fx, fv, iters, lam, max_step, tol, info):
    """Levenberg-Marquardt from x0 (Refiner.solve_lm_reference's loop, fused).
    -> (x, cost0, cost, accepted, kp (26, 3), joints (24, 3), S (B, B)) of the returned state;
    S = the shape information at it (:func:`shape_info`) when ``info`` and the shape is
    fitted, else zeros. The shape information is computed here, through the one evaluation
    call site, instead of in a kernel of its own: each kernel that calls the evaluation
    inlines a copy of it (a separate kernel was 4 s more cold compile)."""
    n = x0.shape[0]
    H = np.empty((n, n))
    g = np.empty(n)
    kp = np.empty((26, 3))
    gj = np.empty((24, 3))
    kp_n = np.empty((26, 3))
    gj_n = np.empty((24, 3))
    x = x0.copy()
    i_s = n - 4
    a = _frame(ti, tf, fx, fv)
    tabs = a[0]
    free = tabs[25]
    w_pose = a[11]
    # the steps' work arrays, allocated once per solve instead of in every step: the damped
    # system (A, rhs), the limit correction's step, end pose and saved H, g entries; the
    # step, the candidate point
    m = free.shape[0]
    lw = (np.empty((m, m)), np.empty(m), np.empty(n), np.empty(_NT),
          np.empty(12 * tabs[17].shape[0]))  # fmt: skip
    A, rhs = lw[0], lw[1]
    step = np.empty(n)
    xb = np.empty(n)
    want = info and tabs[24]  # the shape information (only when the shape is fitted)
    # one _evaluate call site (LLVM inlines every call site of the large evaluation: three
    # would triple this kernel's compile time): phase 0 = the start, 1 = a candidate step
    # (cost only), 2 = the normal equations at an accepted point when another step follows,
    # 3 = the normal equations at the returned point (shape information)
    xe = x
    mode = 2 if (iters > 0 or want) else 0
    phase = 0
    it = 0
    cost = 0.0
    c0 = 0.0
    acc = 0
    active = np.zeros(23, dtype=np.bool_)
    while True:
        ce, act_e = _evaluate(xe, mode, a, H, g, kp_n, gj_n)
        if phase == 3:
            break
        if phase == 0:
            cost = ce
            c0 = ce
            active = act_e  # (each evaluation returns a new array: no copy needed)
            _cp2(kp, kp_n)
            _cp2(gj, gj_n)
        elif phase == 1:
            it += 1
            if ce < cost:
                done = cost - ce < tol * cost
                x, xb = xe, x  # the candidate (in xb) becomes x, the old x the next candidate's
                cost = ce
                _cp2(kp, kp_n)
                _cp2(gj, gj_n)
                active = act_e
                lam = max(lam / 3.0, 1e-7)
                acc += 1
                if done or it >= iters:
                    if not want:
                        break
                    phase = 3  # H at the returned point
                    mode = 2
                    continue
                mode = 2  # H, g at the new point only when another step follows
                phase = 2
                continue
            lam = min(lam * 8.0, 1e8)
        found = False
        while it < iters:
            ok = _lm_step(H, g, lam, max_step, free, A, rhs, step, 0)
            if not ok:
                lam *= 10.0
                it += 1
                continue
            if tol > 0 and -_quad(H, g, step) < tol * cost:
                break  # converged: the model predicts less than tol
            dx = step
            if w_pose > 0:
                dx = _limit_correction(x, step, H, g, lam, max_step, active, tabs, w_pose, lw)
            for i in range(n):
                xb[i] = x[i] + dx[i]
            xe = xb
            xe[i_s] = max(xe[i_s], 1e-3)
            found = True
            break
        if not found:
            break  # (H is the normal equations at x: evaluated with mode 2 there)
        mode = 0
        phase = 1
    nb = ti[1]
    S = _schur_info(H, free, nb, a[13]) if want else np.zeros((nb, nb))
    return x, c0, cost, acc, kp, gj, S


@njit
def adam_solve(x0, ti, tf, fx, fv, iters, lrv, beta1, beta2, free_mask):
    """Adam from x0 (Refiner.solve_adam_reference's loop, fused; gradient-only evaluations).
    -> (x, cost0, cost, kp (26, 3), joints (24, 3)) of the best iterate (x0 included):
    Adam's first steps move every parameter by about its step size whatever its gradient,
    so a few iterations from a good start can end above it."""
    n = x0.shape[0]
    g = np.empty(n)
    H = np.empty((0, 0))
    kp = np.empty((26, 3))
    gj = np.empty((24, 3))
    xb = x0.copy()
    kpb = np.empty((26, 3))
    gjb = np.empty((24, 3))
    best = np.inf
    x = x0.copy()
    i_s = n - 4
    m = np.zeros(n)
    v = np.zeros(n)
    a = _frame(ti, tf, fx, fv)
    c0 = 0.0
    cost = 0.0
    b1p = 1.0
    b2p = 1.0
    for i in range(iters + 1):  # the last pass: the final cost (one _evaluate call site)
        cost, _act = _evaluate(x, 1 if i < iters else 0, a, H, g, kp, gj)
        if i == 0:
            c0 = cost
        if cost < best or i == 0:
            best = cost
            for j in range(n):
                xb[j] = x[j]
            for r in range(26):
                for c in range(3):
                    kpb[r, c] = kp[r, c]
            for r in range(24):
                for c in range(3):
                    gjb[r, c] = gj[r, c]
        if i == iters:
            break
        b1p *= beta1
        b2p *= beta2
        for j in range(n):
            gg = 2.0 * g[j]
            m[j] = beta1 * m[j] + (1 - beta1) * gg
            v[j] = beta2 * v[j] + (1 - beta2) * gg * gg
            mh = m[j] / (1 - b1p)
            vh = v[j] / (1 - b2p)
            x[j] = x[j] - free_mask[j] * lrv[j] * mh / (np.sqrt(vh) + 1e-8)
        x[i_s] = max(x[i_s], 1e-3)
    return xb, c0, best, kpb, gjb


@njit
def evaluate(x, mode, ti, tf, fx, fv):
    """:func:`_evaluate` as one call (for the tests): -> (cost, H, g, kp, joints)."""
    n = x.shape[0]
    H = np.zeros((n, n)) if mode == 2 else np.zeros((0, 0))
    g = np.zeros(n)
    kp = np.empty((26, 3))
    gj = np.empty((24, 3))
    cost, _act = _evaluate(x, mode, _frame(ti, tf, fx, fv), H, g, kp, gj)
    return cost, H, g, kp, gj


def shape_info(x, ti, tf, fx, fv):
    """The shape information at x: the Schur complement of H = J^T J (all terms) on the
    betas, the other free parameters eliminated (Cholesky), minus the shape prior's
    precision (Refiner.shape_information). -> (B, B). :func:`lm_solve` with no iteration
    (its one evaluation call site: no kernel of its own to compile)."""
    return lm_solve(x, ti, tf, fx, fv, 0, 0.0, 0.0, 0.0, True)[6]


@njit
def _schur_info(H, free, nb, prec):
    """:func:`shape_info`'s Schur complement from the normal equations H at the point."""
    oth = np.empty(free.shape[0], dtype=np.int64)
    m = 0
    for i in range(free.shape[0]):
        if free[i] < _NT or free[i] >= _NT + nb:
            oth[m] = free[i]
            m += 1
    A = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            A[i, j] = H[oth[i], oth[j]]
        A[i, i] += 1e-9
    S = H[_NT : _NT + nb, _NT : _NT + nb].copy()
    rhs = np.empty(m)
    Z = np.empty((nb, m))
    for b in range(nb):  # Z[b] = A^-1 H[oth, beta_b] (one factorisation, reused)
        for i in range(m):
            rhs[i] = H[oth[i], _NT + b]
        if b == 0:
            z, ok = _cholesky_solve(A, rhs, 0)
            if not ok:
                return np.zeros((nb, nb))
        else:
            z = _chol_solve_factored(A, rhs)
        for i in range(m):
            Z[b, i] = z[i]
    for a in range(nb):
        for b in range(nb):
            v = 0.0
            for i in range(m):
                v += H[oth[i], _NT + a] * Z[b, i]
            S[a, b] -= v
    for a in range(nb):
        for b in range(nb):
            S[a, b] -= prec[a, b]
    out = np.empty((nb, nb))
    for a in range(nb):
        for b in range(nb):
            out[a, b] = 0.5 * (S[a, b] + S[b, a])
    return out


