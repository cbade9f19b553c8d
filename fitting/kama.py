"""KAMA: analytic SMPL articulation from 26 3D keypoints (Iqbal et al. 2021, section 3.2).

``kama(body, kp3d (26, 3), conf (26,), betas=None) -> (pose_aa (24, 3), scale, trans (3,))``

Rules (paper eq. 1), applied per SMPL joint along the kinematic chain, with
the rest keypoints ``Xbar`` of the body model (zero pose, given ``betas``) and
the observed keypoints ``X`` (Halpe-26 order):

- one child: the axis-angle between the rest bone and the observed bone
  (eq. 2); the bone is the vector between the mean of its "from" keypoints
  and that of its "to" keypoints, from the first of its alternatives (ONE_CHILD)
  whose keypoints are all present, seen or filled in from their rigid set (plain
  means: only neck -> mid-ears has more than one keypoint);
- several children: confidence-weighted Kabsch/SVD (eq. 3) between the rest
  and observed keypoints of the joint's neighbourhood (centred);
- childless or unobservable joints: zero.

Global rotations become local ones along the chain (eq. 4), and the twist of
every one-child joint about its rest bone is dropped by swing-twist
decomposition (``rotations.swing_twist``: keep the swing). Unlike the paper,
which decomposes after converting all joints at once, the chain is walked
parent first, so every joint is computed against its parent's *twist-free*
global rotation: dropping a parent's twist then cannot turn the child's bone
away from its keypoint. Scale and translation come last, by Procrustes (eq. 5)
between the articulated model's keypoints and the observed ones.

The correspondence table (keypoints → SMPL joints, :data:`ONE_CHILD`,
:data:`KABSCH`, :data:`SPLIT`, :data:`ZERO`) is documented in
docs/fitting.md. Joints the 26 keypoints cannot see (spine split, wrists,
hands, toes) are left at zero or shared equally (the minimum-norm choice,
the same one the refinement's pull-to-rest prior makes).

Missing keypoints (confidence 0, or NaN/inf coordinates) are never guessed:
a rule whose keypoints are missing falls back to its parent's orientation
(local zero); a Kabsch set with too few points falls back to the one-vector
rule, then to the parent. The output is always finite.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from mocapd.fitting._jit import carray, njit, python_twin
from mocapd.fitting.kinematics import (
    Kinematics,
    ShapeState,
    _cp1,
    _cp2,
    _exp_jr_into,
    _fk_pos,
    exp_and_right_jacobian,
)
from mocapd.fitting.rotations import rotmat_between, rotmat_to_rotvec
from mocapd.fitting.types import HALPE_INDEX, N_JOINTS, N_KP, SMPL_JOINTS

__all__ = [
    "kama",
    "log_rotmat",
    "Kama",
    "KamaResult",
    "kabsch",
    "procrustes_scale_trans",
    "swing_between",
    "ONE_CHILD",
    "KABSCH",
    "SPLIT",
    "ZERO",
    "HINGE",
    "FILL",
]

_H = HALPE_INDEX
_J = {n: i for i, n in enumerate(SMPL_JOINTS)}


def _k(*names: str) -> tuple[int, ...]:
    return tuple(_H[n] for n in names)


# --- correspondence table ----------------------------------------------------
# Several children: weighted Kabsch over a rigid-ish neighbourhood (global rotation);
# (keypoints, weights). The low-weight points only matter when the others are missing.
KABSCH: dict[int, tuple[tuple[int, ...], tuple[float, ...]]] = {
    # hips give left-right, neck (and, faintly, the shoulders) give up
    _J["pelvis"]: (_k("hip", "l_hip", "r_hip", "neck", "l_shoulder", "r_shoulder"),
                   (1.0, 1.0, 1.0, 1.0, 0.2, 0.2)),
    # thorax (spine3's global rotation, shared over SPLIT): shoulders, neck, and the hips for up
    _J["spine3"]: (_k("neck", "l_shoulder", "r_shoulder", "hip", "l_hip", "r_hip"),
                   (1.0, 1.0, 1.0, 1.0, 0.2, 0.2)),
    _J["l_ankle"]: (_k("l_ankle", "l_heel", "l_big_toe", "l_small_toe"), (1.0, 1.0, 1.0, 1.0)),
    _J["r_ankle"]: (_k("r_ankle", "r_heel", "r_big_toe", "r_small_toe"), (1.0, 1.0, 1.0, 1.0)),
    _J["head"]: (_k("head", "nose", "l_eye", "r_eye", "l_ear", "r_ear"), (1.0,) * 6),
}  # fmt: skip
# Missing keypoints of these rigid sets are filled in from the set's Kabsch fit (only for the
# one-child rules below; Procrustes and the refinement never see filled points).
FILL: dict[int, tuple[int, ...]] = {
    _J["pelvis"]: _k("hip", "l_hip", "r_hip"),
    _J["spine3"]: _k("neck", "l_shoulder", "r_shoulder"),
    _J["l_ankle"]: _k("l_ankle", "l_heel", "l_big_toe", "l_small_toe"),
    _J["r_ankle"]: _k("r_ankle", "r_heel", "r_big_toe", "r_small_toe"),
    _J["head"]: _k("head", "nose", "l_eye", "r_eye", "l_ear", "r_ear"),
}
# One child: the bone from mean("from" keypoints) to mean("to" keypoints); alternatives in
# order of preference, the first whose keypoints are all present is used.
ONE_CHILD: dict[int, tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]] = {
    _J["l_hip"]: ((_k("l_hip"), _k("l_knee")), (_k("l_hip"), _k("l_ankle")), (_k("hip"), _k("l_knee"))),
    _J["r_hip"]: ((_k("r_hip"), _k("r_knee")), (_k("r_hip"), _k("r_ankle")), (_k("hip"), _k("r_knee"))),
    _J["l_knee"]: ((_k("l_knee"), _k("l_ankle")), (_k("l_knee"), _k("l_heel"))),
    _J["r_knee"]: ((_k("r_knee"), _k("r_ankle")), (_k("r_knee"), _k("r_heel"))),
    _J["neck"]: ((_k("neck"), _k("l_ear", "r_ear")), (_k("neck"), _k("head")), (_k("neck"), _k("nose"))),
    _J["l_collar"]: ((_k("neck"), _k("l_shoulder")), (_k("r_shoulder"), _k("l_shoulder"))),
    _J["r_collar"]: ((_k("neck"), _k("r_shoulder")), (_k("l_shoulder"), _k("r_shoulder"))),
    _J["l_shoulder"]: ((_k("l_shoulder"), _k("l_elbow")), (_k("l_shoulder"), _k("l_wrist"))),
    _J["r_shoulder"]: ((_k("r_shoulder"), _k("r_elbow")), (_k("r_shoulder"), _k("r_wrist"))),
    _J["l_elbow"]: ((_k("l_elbow"), _k("l_wrist")),),
    _J["r_elbow"]: ((_k("r_elbow"), _k("r_wrist")),),
}  # fmt: skip
# Hinge twist (an addition to the paper): a hip's / shoulder's twist is not ambiguous when the
# knee / elbow is bent — the limb plane fixes it. joint: (middle kp, end kp, hinge axis of the
# child joint in the model frame; the normal of the bent limb's plane, thigh x shank).
HINGE: dict[int, tuple[int, int, tuple[float, float, float]]] = {
    _J["l_hip"]: (_H["l_knee"], _H["l_ankle"], (1.0, 0.0, 0.0)),
    _J["r_hip"]: (_H["r_knee"], _H["r_ankle"], (1.0, 0.0, 0.0)),
    _J["l_shoulder"]: (_H["l_elbow"], _H["l_wrist"], (0.0, -1.0, 0.0)),
    _J["r_shoulder"]: (_H["r_elbow"], _H["r_wrist"], (0.0, 1.0, 0.0)),
}
# A head set fitted without the head top is not used when the head's up (model y) is more
# than 90 deg from the thorax's (cos below this): nose, eyes and ears lie nearly in one plane,
# so a face mixed up left for right fits a head turned upside down. Pose2Sim demo, KAMA alone:
# cam01+cam02, all 24 frames with the head's local rotation 90-179 deg: cos -0.05 to -0.99,
# the other 76 frames 0.72 or more; 3 views: 10 frames 107-177 deg at -0.33 to -0.99, the
# rest 0.46 or more; 4 views 0.94 or more. Neck and head together bend 45 deg (AAOS; the
# prior's limits), so a real head stays within ~60 deg (cos 0.5); turning it leaves its up.
_HEAD_UP_MIN_COS = 0.0
_HEAD_JOINT = _J["head"]
_HEAD_TOP = _H["head"]
# Below sin(bend) = 0.1 the hinge twist is not used (straight limb: twist really ambiguous),
# fully used above 0.3, blended in between.
_HINGE_SIN = (0.1, 0.3)
# The pelvis→thorax rotation is shared equally by spine1, spine2, spine3.
SPLIT: tuple[int, ...] = (_J["spine1"], _J["spine2"], _J["spine3"])
# No keypoint sees these (toes bend, wrists, hands): zero, left to the refinement's prior.
ZERO: tuple[int, ...] = tuple(
    _J[n] for n in ("l_foot", "r_foot", "l_wrist", "r_wrist", "l_hand", "r_hand")
)

# Stages: joints whose parents are final before the stage starts.
_STAGES: tuple[tuple[int, ...], ...] = (
    (_J["l_hip"], _J["r_hip"], _J["neck"], _J["l_collar"], _J["r_collar"]),
    (_J["l_knee"], _J["r_knee"], _J["l_shoulder"], _J["r_shoulder"], _J["head"]),
    (_J["l_elbow"], _J["r_elbow"], _J["l_ankle"], _J["r_ankle"]),
)


# --- building blocks -----------------------------------------------------------
# The fused kernel's helpers write into caller-provided outputs: allocation-free, as its
# per-frame cost was mostly its ~290 small temporaries (numba heap allocations).
@njit
def _mm3(A, B, out):
    """out = A @ B for 3x3 in plain loops (numba's ``@`` calls BLAS: ~1 us per tiny product);
    out must not alias A or B."""
    for r in range(3):
        for c in range(3):
            out[r, c] = A[r, 0] * B[0, c] + A[r, 1] * B[1, c] + A[r, 2] * B[2, c]


@njit
def _mtm3(A, B, out):
    """out = A^T @ B for 3x3 (out must not alias A or B)."""
    for r in range(3):
        for c in range(3):
            out[r, c] = A[0, r] * B[0, c] + A[1, r] * B[1, c] + A[2, r] * B[2, c]


@njit
def _mtv3(A, v, out):
    """out = A^T @ v for 3x3, (3,) (out must not alias v)."""
    for c in range(3):
        out[c] = A[0, c] * v[0] + A[1, c] * v[1] + A[2, c] * v[2]


@njit
def _wsum(w, P, out):
    """out = w (n,) @ P (n, 3) in loops."""
    for c in range(3):
        out[c] = 0.0
    for i in range(w.shape[0]):
        if w[i] != 0.0:
            for c in range(3):
                out[c] += w[i] * P[i, c]


@njit
def _eye3(out):
    """out = I (3x3)."""
    for r in range(3):
        for c in range(3):
            out[r, c] = 1.0 if r == c else 0.0


@njit
def _det3(A):
    return (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
            - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
            + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))  # fmt: skip


@njit
def _order3_desc(S):
    """np.argsort(-S) of three values (stable), as a tuple, without numba's quicksort (seconds
    of compile)."""
    i0, i1, i2 = 0, 1, 2
    if S[i1] > S[i0]:
        i0, i1 = i1, i0
    if S[i2] > S[i1]:
        i1, i2 = i2, i1
        if S[i1] > S[i0]:
            i0, i1 = i1, i0
    return i0, i1, i2


@njit
def _kabsch3_into(a, b, w, R, W):
    """Weighted Kabsch of one point set (N, 3), (N, 3), (N,) for the fused KAMA: R (3, 3)
    written, -> rank; W (4, 3, 3) work space. The 3x3 cross-covariance's SVD by one-sided
    (Hestenes) Jacobi in plain loops instead of LAPACK (whose call costs ~3 us): singular
    values to ~1e-16 of the largest, so the rank test (> 1e-9 of the largest) is the same;
    R = V diag(1, 1, d) U^T as in :func:`_kabsch_kernel` (U's third column u0 x u1). R is only
    meaningful for rank >= 2 (identity otherwise)."""
    N = w.shape[0]
    ws = 0.0
    for i in range(N):
        ws += w[i]
    if not ws > 0:
        _eye3(R)
        return 0
    ca0 = ca1 = ca2 = cb0 = cb1 = cb2 = 0.0
    for i in range(N):
        wn = w[i] / ws
        ca0 += wn * a[i, 0]
        cb0 += wn * b[i, 0]
        ca1 += wn * a[i, 1]
        cb1 += wn * b[i, 1]
        ca2 += wn * a[i, 2]
        cb2 += wn * b[i, 2]
    ca = (ca0, ca1, ca2)
    cb = (cb0, cb1, cb2)
    A, V, U, Vs = W[0], W[1], W[2], W[3]
    A.fill(0.0)  # H = sum w (a - ca)(b - cb)^T; its columns are orthogonalised
    for i in range(N):
        wn = w[i] / ws
        if wn == 0.0:
            continue
        for r in range(3):
            ar = wn * (a[i, r] - ca[r])
            for c in range(3):
                A[r, c] += ar * (b[i, c] - cb[c])
    _eye3(V)
    for _sweep in range(12):
        rot = False
        for p in range(2):
            for q in range(p + 1, 3):
                al = A[0, p] ** 2 + A[1, p] ** 2 + A[2, p] ** 2
                be = A[0, q] ** 2 + A[1, q] ** 2 + A[2, q] ** 2
                ga = A[0, p] * A[0, q] + A[1, p] * A[1, q] + A[2, p] * A[2, q]
                if abs(ga) <= 1e-17 * np.sqrt(al * be) or ga == 0.0:
                    continue
                rot = True
                ze = (be - al) / (2.0 * ga)
                t = (1.0 if ze >= 0 else -1.0) / (abs(ze) + np.sqrt(1.0 + ze * ze))
                cs = 1.0 / np.sqrt(1.0 + t * t)
                sn = cs * t
                for r in range(3):
                    x, y = A[r, p], A[r, q]
                    A[r, p] = cs * x - sn * y
                    A[r, q] = sn * x + cs * y
                    x, y = V[r, p], V[r, q]
                    V[r, p] = cs * x - sn * y
                    V[r, q] = sn * x + cs * y
        if not rot:
            break
    S = (np.sqrt(A[0, 0] ** 2 + A[1, 0] ** 2 + A[2, 0] ** 2),
         np.sqrt(A[0, 1] ** 2 + A[1, 1] ** 2 + A[2, 1] ** 2),
         np.sqrt(A[0, 2] ** 2 + A[1, 2] ** 2 + A[2, 2] ** 2))  # fmt: skip
    o = _order3_desc(S)
    s0 = S[o[0]]
    rank = 0
    if s0 > 1e-18:
        thr = 1e-9 * s0
        rank = int(S[0] > thr) + int(S[1] > thr) + int(S[2] > thr)
    if rank < 2:
        _eye3(R)
        return rank
    # H V = A (orthogonal columns): H = U S V^T with U = A's columns normalised (the third
    # u0 x u1: a proper rotation), V the accumulated rotations; R = V diag(1, 1, d) U^T with
    # d = det(V) det(U) (= the reference's sign(det(V U^T)))
    for k in range(3):
        c = o[k]
        for r in range(3):
            Vs[r, k] = V[r, c]
            if k < 2:
                U[r, k] = A[r, c] / S[c]
    U[0, 2] = U[1, 0] * U[2, 1] - U[2, 0] * U[1, 1]
    U[1, 2] = U[2, 0] * U[0, 1] - U[0, 0] * U[2, 1]
    U[2, 2] = U[0, 0] * U[1, 1] - U[1, 0] * U[0, 1]
    d = 1.0 if _det3(U) * _det3(Vs) > 0 else -1.0
    for r in range(3):
        for c2 in range(3):
            R[r, c2] = Vs[r, 0] * U[c2, 0] + Vs[r, 1] * U[c2, 1] + d * Vs[r, 2] * U[c2, 2]
    return rank


def kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, int]:
    """Weighted Kabsch: rotation R minimising sum_i w_i |R (a_i - a_c) - (b_i - b_c)|^2.

    a, b: (..., N, 3) point sets; w: (..., N) weights >= 0. Returns
    ``(R (..., 3, 3), rank (...))`` where rank is the number of significant
    singular values of the weighted cross-covariance (R is unique for rank >= 2;
    for rank <= 1 it is still a rotation but not determined about the points'
    line). Zero total weight gives identity and rank 0.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    bs, n = w.shape[:-1], w.shape[-1]
    R, rank = _kabsch_kernel(
        carray(np.broadcast_to(a, bs + (n, 3))).reshape(-1, n, 3),
        carray(np.broadcast_to(b, bs + (n, 3))).reshape(-1, n, 3),
        carray(w).reshape(-1, n),
    )  # fmt: skip
    return R.reshape(bs + (3, 3)), np.asarray(rank.reshape(bs))


@njit
def _kabsch_kernel(a, b, w):
    """kabsch over (M, N, 3), (M, N, 3), (M, N) in compiled loops (LAPACK gesdd per set)."""
    M, N = w.shape
    R = np.empty((M, 3, 3))
    rank = np.zeros(M, dtype=np.int64)
    H = np.empty((3, 3))
    for m in range(M):
        ws = 0.0
        for i in range(N):
            ws += w[m, i]
        if not ws > 0:
            R[m] = np.eye(3)
            continue
        ca = np.zeros(3)
        cb = np.zeros(3)
        for i in range(N):
            wn = w[m, i] / ws
            for c in range(3):
                ca[c] += wn * a[m, i, c]
                cb[c] += wn * b[m, i, c]
        H[:] = 0.0
        for i in range(N):
            wn = w[m, i] / ws
            for r in range(3):
                ar = wn * (a[m, i, r] - ca[r])
                for c in range(3):
                    H[r, c] += ar * (b[m, i, c] - cb[c])
        U, S, Vt = np.linalg.svd(H)
        V = Vt.T.copy()
        Ut = U.T.copy()
        _mm3(V, Ut, R[m])
        d = np.sign(_det3(R[m]))
        if d == 0:
            d = 1.0
        for r in range(3):
            V[r, 2] *= d
        _mm3(V, Ut, R[m])
        s0 = S[0]
        if s0 > 1e-18:
            thr = 1e-9 * max(s0, 1e-300)
            rank[m] = (S[0] > thr) + (S[1] > thr) + (S[2] > thr)
    return R, rank


def swing_between(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shortest rotation taking direction a onto direction b (eq. 2), both (n, 3).

    Returns ``(R (n, 3, 3), aa (n, 3))``. This is the twist-free (swing) part
    about ``a`` of any rotation that maps a to b, i.e. what
    ``rotations.swing_twist`` keeps; closed form ``R = c I + [v]x + v v^T/(1+c)``
    (v = a x b, c = a . b for unit a, b). Antiparallel or zero inputs go through
    ``rotations.rotmat_between``.
    """
    a = carray(a)
    b = carray(b)
    R, aa, bad = _swing_kernel(a, b)
    if bad.any():
        Rb = rotmat_between(
            np.where(bad[:, None], a, 1.0)[bad], np.where(bad[:, None], b, 1.0)[bad]
        )
        R[bad] = Rb
        aa[bad] = rotmat_to_rotvec(Rb)
    return R, aa


@njit
def _swing_kernel(a, b):
    """swing_between's closed form in compiled loops -> (R, aa, bad (n,) for the fallback)."""
    n = a.shape[0]
    R = np.empty((n, 3, 3))
    aa = np.empty((n, 3))
    bad = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        bad[i] = _swing3(a[i], b[i], R[i], aa[i])
    return R, aa, bad


@njit
def _swing3(a, b, R, aa):
    """swing_between's closed form for one pair of vectors (3,) into R (3, 3), aa (3,)
    -> bad (antiparallel or zero: R, aa are to be replaced by the fallback)."""
    na = np.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)
    nb = np.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
    ia = 1.0 / na if na > 0 else 1.0
    ib = 1.0 / nb if nb > 0 else 1.0
    a0, a1, a2 = a[0] * ia, a[1] * ia, a[2] * ia
    b0, b1, b2 = b[0] * ib, b[1] * ib, b[2] * ib
    v0 = a1 * b2 - a2 * b1
    v1 = a2 * b0 - a0 * b2
    v2 = a0 * b1 - a1 * b0
    c = a0 * b0 + a1 * b1 + a2 * b2
    bd = (c < -1.0 + 1e-9) or (na <= 0) or (nb <= 0)
    k = 1.0 if bd else 1.0 / (1.0 + c)
    v = (v0, v1, v2)
    for r in range(3):
        for q in range(3):
            R[r, q] = k * v[r] * v[q] + (c if r == q else 0.0)
    R[0, 1] -= v2
    R[0, 2] += v1
    R[1, 0] += v2
    R[1, 2] -= v0
    R[2, 0] -= v1
    R[2, 1] += v0
    sn = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    ang = np.arctan2(sn, c)
    # aa = angle * v / |v|; for small s, angle/s -> 1 (+ s^2/6)
    f = ang / sn if sn > 1e-8 else 1.0 + sn * sn / 6.0
    aa[0], aa[1], aa[2] = v0 * f, v1 * f, v2 * f
    return bd


def procrustes_scale_trans(
    model: np.ndarray, obs: np.ndarray, w: np.ndarray
) -> tuple[float, np.ndarray]:
    """Weighted scale and translation (no rotation) minimising
    ``sum_k w_k |s model_k + t - obs_k|^2`` (paper eq. 5). (N, 3), (N, 3), (N,).

    Fewer than 2 weighted points: s = 1 and t aligns the weighted centroids (or 0).
    A non-positive optimal scale (degenerate input) is replaced by 1.
    """
    w = np.asarray(w, dtype=np.float64)
    ws = w.sum()
    if ws <= 0:
        return 1.0, np.zeros(3)
    mu_m = w @ model / ws
    mu_o = w @ obs / ws
    if np.count_nonzero(w > 0) < 2:
        return 1.0, mu_o - mu_m
    dm = model - mu_m
    do = obs - mu_o
    den = float(w @ np.einsum("ni,ni->n", dm, dm))
    s = float(w @ np.einsum("ni,ni->n", dm, do)) / den if den > 1e-18 else 1.0
    if not np.isfinite(s) or s <= 1e-6:
        s = 1.0
    return s, mu_o - s * mu_m


def sanitize(kp3d, conf, min_conf: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Copies with non-finite keypoints (or non-finite / <= min_conf confidence) set to
    position 0 and confidence 0; confidences clipped to [0, 1]."""
    x = np.array(kp3d, dtype=np.float64).reshape(N_KP, 3)
    c = np.array(conf, dtype=np.float64).reshape(N_KP)
    ok = np.isfinite(x).all(-1) & np.isfinite(c) & (c > min_conf)
    c = np.where(ok, np.clip(c, 0.0, 1.0), 0.0)
    x[~ok] = 0.0
    return x, c


@dataclass(frozen=True)
class KamaResult:
    """pose_aa (24, 3) local axis-angle; scale; trans (3,); kp_model (26, 3) the
    fitted model keypoints (posed, placed); determined (24,) bool: joints whose
    rotation came from keypoints (False = zero / fallback)."""

    pose_aa: np.ndarray
    scale: float
    trans: np.ndarray
    kp_model: np.ndarray
    determined: np.ndarray


class Kama:
    """KAMA for one body model (precomputes the rest keypoints and index tables)."""

    def __init__(self, body, kin: Kinematics | None = None, hinge_twist: bool = True,
                 warm: bool = True) -> None:  # fmt: skip
        self.body = body
        self.hinge_twist = bool(hinge_twist)
        self.kin = kin or Kinematics(body)
        self.parents = self.kin.parents
        self._shape_cache: tuple[bytes, ShapeState, np.ndarray] | None = None
        # Kabsch sets padded to 6 points, with their table weights
        self._kab_joints = np.array(list(KABSCH), dtype=np.int64)
        P = max(len(v[0]) for v in KABSCH.values())
        idx = np.zeros((len(KABSCH), P), dtype=np.int64)
        msk = np.zeros((len(KABSCH), P))
        for r, (pts, wts) in enumerate(KABSCH.values()):
            idx[r, : len(pts)] = pts
            msk[r, : len(pts)] = wts
        self._kab_idx, self._kab_mask = idx, msk
        self._kab_row = {j: r for r, j in enumerate(KABSCH)}
        # one-child alternatives as rows of "from"/"to" averaging weights over keypoints
        self._alts: dict[int, list[tuple[tuple[int, ...], int]]] = {}
        Wf, Wt = [], []
        for j, alts in ONE_CHILD.items():
            self._alts[j] = []
            for fr, to in alts:
                wf = np.zeros(N_KP)
                wt = np.zeros(N_KP)
                wf[list(fr)] = 1.0 / len(fr)
                wt[list(to)] = 1.0 / len(to)
                self._alts[j].append((tuple(fr) + tuple(to), len(Wf)))
                Wf.append(wf)
                Wt.append(wt)
        self._alt_from, self._alt_to = np.array(Wf), np.array(Wt)
        self._alt_diff = self._alt_to - self._alt_from
        self._stages = [(st, np.array(st), self.parents[list(st)]) for st in _STAGES]
        self._fused_tables()
        self._numpy = False  # set_numpy: the fused kernel's plain-Python twin (no compile)
        if warm:
            self.warm_up()

    def warm_up(self) -> None:
        """Compile (or load from numba's disk cache) the fused KAMA kernel and the jac-free
        kinematics now, not on a live frame: the rest keypoints with bent elbows/knees pass
        through all of their branches."""
        th = np.zeros((N_JOINTS, 3))
        for name in ("l_knee", "r_knee", "l_elbow", "r_elbow"):
            th[_J[name]] = (0.5, 0.0, 0.0) if "knee" in name else (0.0, 0.5, 0.0)
        self(self.kin.forward(th).kp, np.ones(N_KP))

    def set_numpy(self, on: bool) -> None:
        """Numpy mode on / off: :meth:`__call__` runs the fused kernel's plain-Python twin
        (:func:`mocapd.fitting._jit.python_twin`: the same code, nothing compiled, ~5 ms)."""
        self._numpy = bool(on)

    def _shape(self, betas) -> tuple[ShapeState, np.ndarray]:
        key = b"" if betas is None else np.asarray(betas, np.float64).tobytes()
        if self._shape_cache is None or self._shape_cache[0] != key:
            sh = self.kin.shape(betas)
            sh = ShapeState(sh.betas, sh.J, carray(sh.o), carray(sh.q))
            self._shape_cache = (key, sh, carray(self.kin.rest_keypoints(sh)))
        return self._shape_cache[1], self._shape_cache[2]

    # ------------------------------------------------------------------ rules
    def _kabsch_rows(self, rows: list[int], X, Xbar, c):
        """Global rotations for Kabsch rows; (R (n,3,3), ok (n,)) with the 2-point
        fallback applied (ok False = nothing usable)."""
        idx = self._kab_idx[rows]
        w = self._kab_mask[rows] * c[idx]
        R, rank = kabsch(Xbar[idx], X[idx], w)
        ok = rank >= 2
        full = ok.copy()
        joints = [int(self._kab_joints[r]) for r in rows]
        row_of = {j: n for n, j in enumerate(joints)}
        thorax = SPLIT[-1]
        for r in np.nonzero(~ok)[0]:
            pts = idx[r][w[r] > 0]
            if pts.size >= 2:  # one vector: first → farthest confident point
                dist = ((X[pts[1:]] - X[pts[0]]) ** 2).sum(-1)
                a, b = pts[0], pts[1:][np.argmax(dist)]
                va, vb = Xbar[b] - Xbar[a], X[b] - X[a]
                # about it: the chain root above (pelvis / thorax; for each other the other),
                # when its own Kabsch is full (see _kama_kernel)
                j = joints[r]
                if j == 0:
                    ref = thorax
                elif j == thorax:
                    ref = 0
                else:
                    ref = int(self.parents[j])
                    while ref > 0 and ref != thorax:
                        ref = int(self.parents[ref])
                rr = row_of.get(ref)
                if rr is not None and full[rr]:
                    R[r] = swing_between((R[rr] @ va)[None], vb[None])[0][0] @ R[rr]
                else:
                    R[r] = swing_between(va[None], vb[None])[0][0]
                ok[r] = True
        # an upside-down face fit without the head top: the parent's orientation (see
        # _HEAD_UP_MIN_COS)
        rh, rt = row_of.get(_HEAD_JOINT), row_of.get(thorax)
        if (rh is not None and rt is not None and ok[rh] and full[rt] and c[_HEAD_TOP] <= 0
                and R[rt][:, 1] @ R[rh][:, 1] < _HEAD_UP_MIN_COS):  # fmt: skip
            ok[rh] = False
        return R, ok

    def _hinge(self, oc, L, a_, good, Gp, d_rest, X, Xbar, c) -> None:
        """Replace the dropped twist of hinge-limb roots (in place) by the twist after which
        the child's observed bone is reachable by a rotation about its hinge axis alone
        (see HINGE); blended out for straight limbs, where the twist is ambiguous."""
        if not any(j in HINGE for j in oc):
            return
        rows = [n for n, j in enumerate(oc) if j in HINGE and good[n]]
        rows = [n for n in rows if c[HINGE[oc[n]][0]] > 0 and c[HINGE[oc[n]][1]] > 0]
        if not rows:
            return
        mid = [HINGE[oc[n]][0] for n in rows]
        end = [HINGE[oc[n]][1] for n in rows]
        h = np.array([HINGE[oc[n]][2] for n in rows], dtype=np.float64)
        Lt, a_t, near, on = _hinge_apply(d_rest[rows], Gp[rows], L[rows], X[end] - X[mid],
                                   Xbar[end] - Xbar[mid], h, _HINGE_SIN[0], _HINGE_SIN[1])  # fmt: skip
        if not on:
            return
        L[rows] = Lt
        a_[rows] = a_t
        if near.any():  # within 1e-3 of pi: log_rotmat's careful branch
            a_[rows] = log_rotmat(Lt)

    def _fill(self, X, c, cl, Xbar, kab):
        """Keypoints of FILL sets missing from a successful Kabsch fit, predicted rigidly."""
        miss = [(j, i) for j, pts in FILL.items() if kab[j][1] for i in pts if cl[i] <= 0]
        if not miss:
            return X, cl
        X = X.copy()
        cl = list(cl)
        for j, i in miss:
            R = kab[j][0]
            pts, wts = KABSCH[j]
            w = np.array([wt * c[p] for p, wt in zip(pts, wts, strict=True)])
            P = list(pts)
            mu, mub = w @ X[P] / w.sum(), w @ Xbar[P] / w.sum()
            X[i] = mu + R @ (Xbar[i] - mub)
            cl[i] = 1e-3  # usable by the one-child rules only
        return X, cl

    def _fused_tables(self) -> None:
        """The correspondence tables as arrays for :func:`_kama_kernel`."""
        nk, P = self._kab_idx.shape
        fill = -np.ones((nk, P), dtype=np.int64)
        for r, j in enumerate(self._kab_joints):
            pts = FILL.get(int(j), ())
            fill[r, : len(pts)] = pts
        oc, stg, ptr, pts, rows, hin, hax = [], [], [0], [], [], [], []
        for si, stage in enumerate(_STAGES):
            for j in stage:
                if j not in self._alts:
                    continue
                oc.append(j)
                stg.append(si)
                for p_, row in self._alts[j]:
                    pts.append(list(p_) + [-1] * (4 - len(p_)))
                    rows.append(row)
                ptr.append(len(rows))
                h = HINGE.get(j)
                hin.append((h[0], h[1]) if h else (-1, -1))
                hax.append(h[2] if h else (0.0, 0.0, 0.0))
        stage_kab = -np.ones((len(_STAGES), len(KABSCH)), dtype=np.int64)
        for si, stage in enumerate(_STAGES):
            kj = [j for j in stage if j in self._kab_row]
            stage_kab[si, : len(kj)] = kj
        k = self.kin
        self._fk_tabs = (k.parents, k._perm, k.j_idx, k.kp_idx, k.c, k._p_pose2, k.dO, k.dq)
        self._ktabs = (
            self._kab_joints, self._kab_idx, carray(self._kab_mask), fill,
            np.array(oc, dtype=np.int64), np.array(stg, dtype=np.int64),
            np.array(ptr, dtype=np.int64), np.array(pts, dtype=np.int64),
            carray(self._alt_diff[rows]), np.array(hin, dtype=np.int64),
            np.array(hax, dtype=np.float64), stage_kab, np.array(SPLIT, dtype=np.int64),
            float(_HINGE_SIN[0]), float(_HINGE_SIN[1]),
        )  # fmt: skip

    def __call__(self, kp3d, conf, betas=None, min_conf: float = 0.0) -> KamaResult:
        """KAMA on keypoints (26, 3) with confidences (26,): one compiled call
        (:func:`_kama_kernel`, sanitising included; the same rules as
        :meth:`call_reference`)."""
        kern = python_twin(_kama_kernel) if self._numpy else _kama_kernel
        sh, Xbar = self._shape(betas)
        aa, s, t, kp, det = kern(carray(np.reshape(kp3d, (N_KP, 3))),
                                 carray(np.reshape(conf, (N_KP,))), float(min_conf), Xbar, sh.o,
                                 sh.q, self._fk_tabs, *self._ktabs, self.hinge_twist)  # fmt: skip
        return KamaResult(aa, float(s), t, kp, det)

    def call_reference(self, kp3d, conf, betas=None, min_conf: float = 0.0) -> KamaResult:
        """KAMA in numpy and small kernels (the reference the tests compare the fused
        :meth:`__call__` with)."""
        X, c = sanitize(kp3d, conf, min_conf)
        sh, Xbar = self._shape(betas)
        cl = c.tolist()
        par = self.parents
        G = np.empty((N_JOINTS, 3, 3))
        aa = np.zeros((N_JOINTS, 3))
        det = np.zeros(N_JOINTS, dtype=bool)
        # 1. every Kabsch rotation at once: they are global and need no parent
        Rk, okk = self._kabsch_rows(list(range(len(self._kab_joints))), X, Xbar, c)
        kab = {int(j): (Rk[r], bool(okk[r])) for r, j in enumerate(self._kab_joints)}
        X, cl = self._fill(X, c, cl, Xbar, kab)
        R0, ok0 = kab[0]
        Rt, okt = kab[SPLIT[-1]]
        # no usable pelvis set: the thorax's orientation is the best guess for the root
        G[0] = R0 if ok0 else (Rt if okt else np.eye(3))
        det[0] = ok0 or okt
        # 2. thorax: the pelvis→thorax rotation shared equally over spine1..3
        if okt and ok0:
            rel = log_rotmat((G[0].T @ Rt)[None])[0] / len(SPLIT)
            Ls = exp_and_right_jacobian(rel[None], jac=False)[0][0]
            det[list(SPLIT)] = True
        else:
            rel, Ls = np.zeros(3), np.eye(3)
        for j in SPLIT:
            aa[j] = rel
            G[j] = G[par[j]] @ Ls
        # 3. stages along the chain (parents final before each stage)
        kab_local = []
        for stage, st_idx, st_par in self._stages:
            G[st_idx] = G[st_par]  # fallback: parent orientation (local zero)
            oc, rows = [], []
            for j in stage:
                if j in self._alts:
                    for pts, row in self._alts[j]:
                        if all(cl[i] > 0 for i in pts):
                            oc.append(j)
                            rows.append(row)
                            break
            if oc:
                wd = self._alt_diff[rows]
                d_obs = wd @ X
                d_rest = wd @ Xbar
                good = np.einsum("ni,ni->n", d_obs, d_obs) > 1e-12
                Gp = G[par[oc]]
                # the observed bone in the (twist-free) parent frame; the swing onto it is
                # the local rotation with its twist about the rest bone dropped.
                t_loc = np.einsum("nba,nb->na", Gp, d_obs)
                L, a_ = swing_between(d_rest, t_loc)
                L[~good] = np.eye(3)
                a_[~good] = 0.0
                if self.hinge_twist:
                    self._hinge(oc, L, a_, good, Gp, d_rest, X, Xbar, c)
                G[oc] = Gp @ L
                aa[oc] = a_
                det[oc] = good
            for j in stage:
                if j in self._kab_row:
                    Rj, okj = kab[j]
                    G[j] = Rj if okj else G[par[j]]
                    det[j] = okj
                    if okj:
                        kab_local.append(j)
        # 4. locals of the Kabsch joints (and the root), one batched log
        lj = np.array([0] + kab_local)
        loc = np.einsum("nba,nbc->nac", G[par[lj[1:]]], G[lj[1:]])
        logs = log_rotmat(np.concatenate([G[:1], loc]))
        aa[lj] = logs
        # 5. Procrustes scale and translation on the articulated model's keypoints
        kp = self.kin.forward(aa, sh).kp
        s, t = procrustes_scale_trans(kp, X, c)
        return KamaResult(aa, s, t, s * kp + t, det)


@njit
def _hinge_tau(u, h, d, r):
    """Twist tau about the unit bone u (3,) after which the child's observed unit bone d
    is reachable from its rest bone r by a rotation about the hinge axis h alone:
    ``h . R_u(-tau) d = h . r``, i.e. ``A cos tau + B sin tau = D`` (the smaller |tau|
    of the two solutions; 0 when the rest pose already satisfies it)."""
    hu = h[0] * u[0] + h[1] * u[1] + h[2] * u[2]
    ud = u[0] * d[0] + u[1] * d[1] + u[2] * d[2]
    A = h[0] * d[0] + h[1] * d[1] + h[2] * d[2] - hu * ud
    c0 = u[1] * d[2] - u[2] * d[1]
    c1 = u[2] * d[0] - u[0] * d[2]
    c2 = u[0] * d[1] - u[1] * d[0]
    B = -(h[0] * c0 + h[1] * c1 + h[2] * c2)
    D = h[0] * r[0] + h[1] * r[1] + h[2] * r[2] - hu * ud
    rho = np.sqrt(A * A + B * B)
    phi0 = np.arctan2(B, A)
    dl = np.arccos(min(max(D / max(rho, 1e-12), -1.0), 1.0))
    t1 = (phi0 + dl + np.pi) % (2 * np.pi) - np.pi
    t2 = (phi0 - dl + np.pi) % (2 * np.pi) - np.pi
    return t1 if abs(t1) <= abs(t2) else t2


@njit
def _hinge_prep(dr, Gp, L, d2, r, s_lo, s_hi, T):
    """The hinge geometry of one joint (rest bone dr, parent rotation Gp, swing L, observed
    and rest child bones d2, r; all unnormalised) into T (3, 3): T[0] the unit rest bone u,
    T[1] the observed child bone in the swing-only frame (Gp L)^T d2 (unit), T[2] the unit
    rest child bone. -> the hinge twist's blend weight w from the bend's sine u x T[1]."""
    # (a body model whose rest keypoints of a bone coincide has dr = 0: numba raised
    # ZeroDivisionError out of the fit)
    nu = max(np.sqrt(dr[0] ** 2 + dr[1] ** 2 + dr[2] ** 2), 1e-18)
    nd = max(np.sqrt(d2[0] ** 2 + d2[1] ** 2 + d2[2] ** 2), 1e-18)
    nr = max(np.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2), 1e-18)
    for c in range(3):
        T[0, c] = dr[c] / nu
        T[2, c] = r[c] / nr
    for c in range(3):  # g = (Gp L)[:, c]
        g0 = Gp[0, 0] * L[0, c] + Gp[0, 1] * L[1, c] + Gp[0, 2] * L[2, c]
        g1 = Gp[1, 0] * L[0, c] + Gp[1, 1] * L[1, c] + Gp[1, 2] * L[2, c]
        g2 = Gp[2, 0] * L[0, c] + Gp[2, 1] * L[1, c] + Gp[2, 2] * L[2, c]
        T[1, c] = (g0 * d2[0] + g1 * d2[1] + g2 * d2[2]) / nd
    c0 = T[0, 1] * T[1, 2] - T[0, 2] * T[1, 1]
    c1 = T[0, 2] * T[1, 0] - T[0, 0] * T[1, 2]
    c2 = T[0, 0] * T[1, 1] - T[0, 1] * T[1, 0]
    sinb = np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    return min(max((sinb - s_lo) / (s_hi - s_lo), 0.0), 1.0)


@njit
def _hinge_turn(T, h, w, L, E, Lt):
    """Lt = L exp(tau u): the swing L turned about its rest bone u = T[0] by the hinge twist
    (:func:`_hinge_tau` on :func:`_hinge_prep`'s T, hinge axis h) blended by w; E (3, 3) work."""
    tau = _hinge_tau(T[0], h, T[1], T[2]) * w
    _exp_jr_into(T[0, 0] * tau, T[0, 1] * tau, T[0, 2] * tau, E, E, False)
    _mm3(L, E, Lt)


@njit
def _hinge_apply(dr, Gp, L, d2, r, h, s_lo, s_hi):
    """_hinge's math for its rows: -> (L @ exp(tau u), its rotation vectors, near pi (n,),
    any w > 0)."""
    n = dr.shape[0]
    T = np.empty((n, 3, 3))
    w = np.empty(n)
    on = False
    for i in range(n):
        w[i] = _hinge_prep(dr[i], Gp[i], L[i], d2[i], r[i], s_lo, s_hi, T[i])
        on = on or w[i] > 0
    if not on:
        return L, np.zeros((n, 3)), np.zeros(n, dtype=np.bool_), False
    Lt = np.empty((n, 3, 3))
    E = np.empty((3, 3))
    out = np.empty((n, 3))
    near = np.empty(n, dtype=np.bool_)
    for i in range(n):
        _hinge_turn(T[i], h[i], w[i], L[i], E, Lt[i])
        near[i] = _log_fast(Lt[i], out[i])
    return Lt, out, near, True


def log_rotmat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) -> rotation vectors (n, 3), fast path.

    angle = atan2(|v|, (tr - 1)/2) with v the skew part (= sin(angle) axis),
    aa = angle / sin(angle) * v (Taylor 1 + angle^2/6 near 0). Within 1e-3 rad
    of pi the axis is ill-conditioned there and ``rotations.rotmat_to_rotvec``
    is used instead.
    """
    R = carray(R)
    out, near_pi = _log_kernel(R)
    if near_pi.any():
        out[near_pi] = rotmat_to_rotvec(R[near_pi])
    return out


@njit
def _log_kernel(R):
    n = R.shape[0]
    out = np.empty((n, 3))
    near = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        near[i] = _log_fast(R[i], out[i])
    return out, near


@njit
def _log_fast(R, out):
    """log_rotmat's fast path for one matrix into out (3,) -> whether within 1e-3 of pi
    (where out is not to be used)."""
    v0 = 0.5 * (R[2, 1] - R[1, 2])
    v1 = 0.5 * (R[0, 2] - R[2, 0])
    v2 = 0.5 * (R[1, 0] - R[0, 1])
    sn = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    cs = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    ang = np.arctan2(sn, cs)
    f = ang / sn if sn > 1e-8 else 1.0 + ang * ang / 6.0
    out[0], out[1], out[2] = v0 * f, v1 * f, v2 * f
    return ang > np.pi - 1e-3


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def kama(body, kp3d, conf, betas=None) -> tuple[np.ndarray, float, np.ndarray]:
    """KAMA articulation of ``body`` to keypoints ``kp3d`` (26, 3) with ``conf`` (26,).

    Returns ``(pose_aa (24, 3), scale, trans (3,))`` such that
    ``body.keypoints(pose_aa, betas, trans, scale)`` approximates ``kp3d``.
    Keypoints with confidence 0 or non-finite coordinates are ignored. betas as the body
    model takes them for one shape: (B',), missing ones 0, extra ones must be 0; a wrong
    shape, NaN / inf betas are a ValueError.
    """
    if np.size(kp3d) != N_KP * 3:
        raise ValueError(f"kp3d must be ({N_KP}, 3), got {np.shape(kp3d)}")
    if np.size(conf) != N_KP:
        raise ValueError(f"conf must be ({N_KP},), got {np.shape(conf)}")
    if betas is not None:
        if np.ndim(betas) != 1 and not (np.ndim(betas) == 2 and np.shape(betas)[0] == 1):
            raise ValueError(f"betas must be (B,), got {np.shape(betas)}")
        # the body model's own checks (finite; extra ones 0: the kinematics drop them, so the fit
        # would not be the body's), padded to its B
        betas = body._betas(betas)
    k = _CACHE.get(body)
    if k is None:
        k = _CACHE[body] = Kama(body)
    r = k(kp3d, conf, betas)
    return r.pose_aa, r.scale, r.trans


# --- fused KAMA (one compiled call per frame) ------------------------------------
@njit
def _swing_into(a, b, R, aa):
    """swing_between for one pair of vectors (3,), fallback included, into R (3, 3), aa (3,)."""
    if not _swing3(a, b, R, aa):
        return
    na = np.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)
    nb = np.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
    v0 = v1 = v2 = 0.0
    if na >= 1e-300 and nb >= 1e-300:
        au0, au1, au2 = a[0] / na, a[1] / na, a[2] / na
        bu0, bu1, bu2 = b[0] / nb, b[1] / nb, b[2] / nb
        cr0 = au1 * bu2 - au2 * bu1
        cr1 = au2 * bu0 - au0 * bu2
        cr2 = au0 * bu1 - au1 * bu0
        s = np.sqrt(cr0**2 + cr1**2 + cr2**2)
        d = au0 * bu0 + au1 * bu1 + au2 * bu2
        ang = np.arctan2(s, d)
        if s < 1e-12 and d < 0:  # antiparallel: pi about an axis perpendicular to a
            hx = 1.0 if abs(au0) < 0.9 else 0.0
            hy = 1.0 - hx
            p0, p1, p2 = -au2 * hy, au2 * hx, au0 * hy - au1 * hx
            f = np.pi / max(np.sqrt(p0**2 + p1**2 + p2**2), 1e-300)
            v0, v1, v2 = p0 * f, p1 * f, p2 * f
        elif s >= 1e-300:
            f = ang / s
            v0, v1, v2 = cr0 * f, cr1 * f, cr2 * f
    aa[0], aa[1], aa[2] = v0, v1, v2
    _exp_jr_into(v0, v1, v2, R, R, False)


@njit
def _log_into(R, out):
    """log_rotmat for one matrix into out (3,), the near-pi case included (axis from the
    largest diagonal of (R + I) / 2, signs from the symmetric part)."""
    if not _log_fast(R, out):
        return
    cs = min(max(0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0), -1.0), 1.0)
    sv = 0.5 * np.sqrt(
        (R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2 + (R[1, 0] - R[0, 1]) ** 2
    )
    ang = np.arctan2(sv, cs)
    # B = (R + R^T)/2 = cos I + (1 - cos) n n^T
    k = 0
    for i in range(1, 3):
        if R[i, i] > R[k, k]:
            k = i
    den = 1.0 - cs
    nk = np.sqrt(max((0.5 * (R[k, k] + R[k, k]) - cs) / den, 0.0))
    for i in range(3):
        out[i] = nk if i == k else (0.5 * (R[k, i] + R[i, k]) / den) / nk
    nn = np.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2)
    v0 = R[2, 1] - R[1, 2]
    v1 = R[0, 2] - R[2, 0]
    v2 = R[1, 0] - R[0, 1]
    if out[0] * v0 + out[1] * v1 + out[2] * v2 < 0:
        nn = -nn
    f = ang / nn
    for i in range(3):
        out[i] *= f


@njit
def _kama_kernel(x, conf, min_conf, Xbar, o, q, fk, kab_joint, kab_idx, kab_w, fill_idx,
                 oc_joint, oc_stage, alt_ptr, alt_pts, alt_diff, hinge, hinge_axis, stage_kab,
                 split, s_lo, s_hi, use_hinge):  # fmt: skip
    """Kama.__call__ (the reference) in one compiled call, on keypoints x (26, 3) with
    confidences conf (26,) (sanitised here, :func:`_sanitize_kernel`) and the rest keypoints
    Xbar of the shape; o, q the shape's bone / pair offsets; fk the forward kinematics tables
    (parents, order, j_idx, kp_idx, c, p_pose, dO, dq). Tables: Kabsch rows (joint,
    keypoints, weights), their FILL keypoints (-1 padded), one-child joints with their stage
    and alternatives (keypoints for the presence test, -1 padded; averaging weights
    alt_diff), hinge (mid, end keypoint, -1 = none) and axis per one-child joint, the Kabsch
    joint of each stage (-1 = none) after the root. -> (aa, s, t, kp model, determined)."""
    X, c = _sanitize_kernel(x, conf, min_conf)
    parents, order, j_idx, kp_idx, cpair, p_pose, dO, dq = fk
    # work arrays, allocated once per call (per-step temporaries were most of the kernel's
    # cost): 3x3 ones (the Kabsch's four, then one per name) and 3-vectors
    W = np.empty((11, 3, 3))
    KW = W[0:4]
    M, Ls, L, E, Lt, T = W[4:10]
    Sw = W[10]
    ba, bb, bv, mu, mub, e, rel, d_obs, d_rest, t_loc, d2, r2, mu_m, mu_o, ba2 = np.empty((15, 3))
    nk = kab_joint.shape[0]
    Rk = np.empty((nk, 3, 3))
    okk = np.zeros(nk, dtype=np.bool_)
    P = kab_idx.shape[1]
    a_ = np.empty((P, 3))
    b_ = np.empty((P, 3))
    w_ = np.empty(P)
    for r in range(nk):
        for i in range(P):
            kk = kab_idx[r, i]
            w_[i] = kab_w[r, i] * c[kk]
            _cp1(a_[i], Xbar[kk])
            _cp1(b_[i], X[kk])
        okk[r] = _kabsch3_into(a_, b_, w_, Rk[r], KW) >= 2
    # Rows with fewer than two independent directions (two points, or all on a line): one
    # vector, first -> farthest confident point. The rotation about it is not observed: it
    # is taken from the chain root above the joint (the pelvis for the ankles, the thorax for
    # the head; pelvis and thorax for each other) when that root's own Kabsch is full:
    # R = swing(R_ref a -> b) R_ref, which turns with the body. (A swing from the rest pose in
    # the keypoints' own axes depended on those axes: two calibrations of one rig, z up and
    # y up, gave feet 1-7 cm and 1-4 rad apart.) Without one, the swing from the rest pose.
    full = okk.copy()
    r_pel = -1
    r_tho = -1
    for r in range(nk):
        if kab_joint[r] == 0:
            r_pel = r
        elif kab_joint[r] == split[split.shape[0] - 1]:
            r_tho = r
    for r in range(nk):
        if not okk[r]:
            for i in range(P):
                w_[i] = kab_w[r, i] * c[kab_idx[r, i]]
            first = -1
            best = -1
            bd = -1.0
            for i in range(P):
                if w_[i] > 0:
                    kk = kab_idx[r, i]
                    if first < 0:
                        first = kk
                    else:
                        d = ((X[kk, 0] - X[first, 0]) ** 2 + (X[kk, 1] - X[first, 1]) ** 2
                             + (X[kk, 2] - X[first, 2]) ** 2)  # fmt: skip
                        if d > bd:
                            bd = d
                            best = kk
            if best >= 0:
                for cc in range(3):
                    ba[cc] = Xbar[best, cc] - Xbar[first, cc]
                    bb[cc] = X[best, cc] - X[first, cc]
                jr = kab_joint[r]
                if jr == 0:
                    rr = r_tho
                elif r == r_tho:
                    rr = r_pel
                else:  # the first of pelvis / thorax up the chain
                    tj = split[split.shape[0] - 1]
                    pj = parents[jr]
                    while pj > 0 and pj != tj:
                        pj = parents[pj]
                    rr = r_pel if pj == 0 else r_tho
                if rr >= 0 and full[rr]:
                    for cc in range(3):
                        ba2[cc] = Rk[rr, cc, 0] * ba[0] + Rk[rr, cc, 1] * ba[1] + Rk[rr, cc, 2] * ba[2]
                    _swing_into(ba2, bb, Sw, bv)
                    for r1 in range(3):
                        for c1 in range(3):
                            Rk[r, r1, c1] = (Sw[r1, 0] * Rk[rr, 0, c1] + Sw[r1, 1] * Rk[rr, 1, c1]
                                             + Sw[r1, 2] * Rk[rr, 2, c1])  # fmt: skip
                else:
                    _swing_into(ba, bb, Rk[r], bv)
                okk[r] = True
    # Without the head top, a head fit whose up (model y) is more than 90 deg from the
    # thorax's is a face mixed up left for right, not a head pose: the parent's orientation
    # (see _HEAD_UP_MIN_COS).
    if r_tho >= 0 and full[r_tho] and c[_HEAD_TOP] <= 0:
        for r in range(nk):
            if kab_joint[r] == _HEAD_JOINT and okk[r]:
                up = 0.0
                for cc in range(3):
                    up += Rk[r_tho, cc, 1] * Rk[r, cc, 1]
                if up < _HEAD_UP_MIN_COS:
                    okk[r] = False
    # FILL: missing keypoints of a rigid set predicted from its Kabsch fit
    Xf = X.copy()
    cl = c.copy()
    for r in range(nk):
        if not okk[r]:
            continue
        ws = 0.0
        mu.fill(0.0)
        mub.fill(0.0)
        for i in range(P):
            kk = kab_idx[r, i]
            w = kab_w[r, i] * c[kk]
            ws += w
            for cc in range(3):
                mu[cc] += w * X[kk, cc]
                mub[cc] += w * Xbar[kk, cc]
        for i in range(fill_idx.shape[1]):
            kk = fill_idx[r, i]
            if kk < 0 or c[kk] > 0:
                continue
            for cc in range(3):
                e[cc] = Xbar[kk, cc] - mub[cc] / ws
            for cc in range(3):
                Xf[kk, cc] = mu[cc] / ws + (Rk[r, cc, 0] * e[0] + Rk[r, cc, 1] * e[1]
                                            + Rk[r, cc, 2] * e[2])  # fmt: skip
            cl[kk] = 1e-3
    G = np.empty((24, 3, 3))
    aa = np.zeros((24, 3))
    det = np.zeros(24, dtype=np.bool_)
    ok0 = okk[0]
    r_t = -1
    for r in range(nk):
        if kab_joint[r] == split[split.shape[0] - 1]:
            r_t = r
    okt = okk[r_t]
    if ok0:
        _cp2(G[0], Rk[0])
    elif okt:
        _cp2(G[0], Rk[r_t])
    else:
        _eye3(G[0])
    det[0] = ok0 or okt
    _eye3(Ls)
    rel.fill(0.0)
    if okt and ok0:
        _mtm3(G[0], Rk[r_t], M)
        _log_into(M, rel)
        for cc in range(3):
            rel[cc] = rel[cc] / split.shape[0]
        _exp_jr_into(rel[0], rel[1], rel[2], Ls, Ls, False)
        for j in split:
            det[j] = True
    for j in split:
        _cp1(aa[j], rel)
        _mm3(G[parents[j]], Ls, G[j])
    kab_local = np.zeros(24, dtype=np.bool_)
    for st in range(stage_kab.shape[0]):
        for n in range(oc_joint.shape[0]):
            if oc_stage[n] == st:
                _cp2(G[oc_joint[n]], G[parents[oc_joint[n]]])
        for n in range(oc_joint.shape[0]):
            if oc_stage[n] != st:
                continue
            j = oc_joint[n]
            row = -1
            for al in range(alt_ptr[n], alt_ptr[n + 1]):
                allp = True
                for i in range(alt_pts.shape[1]):
                    kk = alt_pts[al, i]
                    if kk >= 0 and not cl[kk] > 0:
                        allp = False
                if allp:
                    row = al
                    break
            if row < 0:
                continue
            _wsum(alt_diff[row], Xf, d_obs)
            _wsum(alt_diff[row], Xbar, d_rest)
            good = d_obs[0] ** 2 + d_obs[1] ** 2 + d_obs[2] ** 2 > 1e-12
            Gp = G[parents[j]]
            av = aa[j]
            if good:
                _mtv3(Gp, d_obs, t_loc)
                _swing_into(d_rest, t_loc, L, av)
                mid, end = hinge[n, 0], hinge[n, 1]
                if use_hinge and mid >= 0 and c[mid] > 0 and c[end] > 0:
                    for cc in range(3):
                        d2[cc] = X[end, cc] - X[mid, cc]
                        r2[cc] = Xbar[end, cc] - Xbar[mid, cc]
                    w = _hinge_prep(d_rest, Gp, L, d2, r2, s_lo, s_hi, T)
                    if w > 0:
                        _hinge_turn(T, hinge_axis[n], w, L, E, Lt)
                        _cp2(L, Lt)
                        _log_into(L, av)
            else:
                _eye3(L)
                av.fill(0.0)
            _mm3(Gp, L, G[j])
            det[j] = good
        for jk in range(stage_kab.shape[1]):
            j = stage_kab[st, jk]
            if j < 0:
                continue
            for r in range(nk):
                if kab_joint[r] == j:
                    _cp2(G[j], Rk[r] if okk[r] else G[parents[j]])
                    det[j] = okk[r]
                    kab_local[j] = okk[r]
    _log_into(G[0], aa[0])
    for j in range(1, 24):
        if kab_local[j]:
            _mtm3(G[parents[j]], G[j], M)
            _log_into(M, aa[j])
    # Procrustes scale and translation on the articulated model's keypoints
    # (the jac-free kinematics kernel, the signature Kinematics.forward warms: one compile)
    kp = _fk_pos(aa, o, q, parents, order, j_idx, kp_idx, cpair, p_pose, dO, dq, X.shape[0])[3]
    ws = c.sum()
    s = 1.0
    t = np.zeros(3)
    if ws > 0:
        _wsum(c, kp, mu_m)
        _wsum(c, X, mu_o)
        npos = 0
        for k in range(c.shape[0]):
            if c[k] > 0:
                npos += 1
        for r in range(3):
            mu_m[r] = mu_m[r] / ws
            mu_o[r] = mu_o[r] / ws
        if npos < 2:
            for r in range(3):
                t[r] = mu_o[r] - mu_m[r]
        else:
            num = 0.0
            den = 0.0
            for k in range(26):
                for r in range(3):
                    dm = kp[k, r] - mu_m[r]
                    den += c[k] * dm * dm
                    num += c[k] * dm * (X[k, r] - mu_o[r])
            s = num / den if den > 1e-18 else 1.0
            if not np.isfinite(s) or s <= 1e-6:
                s = 1.0
            for r in range(3):
                t[r] = mu_o[r] - s * mu_m[r]
    for k in range(kp.shape[0]):  # the model keypoints placed (in place)
        for r in range(3):
            kp[k, r] = s * kp[k, r] + t[r]
    return aa, s, t, kp, det


@njit
def _sanitize_kernel(x, c, min_conf):
    """sanitize() on C-contiguous (26, 3), (26,) copies."""
    X = x.copy()
    C = c.copy()
    for k in range(X.shape[0]):
        ok = np.isfinite(C[k]) and C[k] > min_conf
        for r in range(3):
            ok = ok and np.isfinite(X[k, r])
        if ok:
            C[k] = min(max(C[k], 0.0), 1.0)
        else:
            C[k] = 0.0
            X[k] = 0.0
    return X, C
