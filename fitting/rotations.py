"""Rotation conversions in numpy, for any batch shape ``(...)``.

Conventions (the whole project uses these):

- rotation vector / axis-angle ``aa``: (..., 3), radians, direction = axis;
- rotation matrix ``R``: (..., 3, 3), acting on column vectors (``R @ v``);
- quaternion ``q``: (..., 4) in (x, y, z, w) order (scalar last), unit norm;
  ``quat_multiply(q1, q2)`` composes like ``R1 @ R2`` (apply q2 first);
- Euler angles: intrinsic Tait-Bryan, ``order="xyz"`` means
  ``R = Rx(a0) @ Ry(a1) @ Rz(a2)`` (SciPy's uppercase ``"XYZ"``);
- 6D (Zhou et al. 2019): the first two columns of R, ``[R[:, 0], R[:, 1]]``
  concatenated, (..., 6).

All functions return float64 and accept float32 or float64 input. Functions
that divide by an angle have an explicit small-angle (Taylor) branch so they
stay exact and finite at and near zero rotation.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "euler_nearest",
    "euler_to_rotmat",
    "quat_conjugate",
    "quat_multiply",
    "quat_nlerp",
    "quat_normalize",
    "quat_to_rotmat",
    "quat_to_rotvec",
    "rot6d_to_rotmat",
    "rotmat_between",
    "rotmat_to_euler",
    "rotmat_to_quat",
    "rotmat_to_rot6d",
    "rotmat_to_rotvec",
    "rotvec_to_quat",
    "rotvec_to_rotmat",
    "skew",
    "swing_twist",
]

# Below this angle (radians) the Taylor branches are used; their truncation
# error is O(angle^4) ~ 1e-16 at this threshold.
_SMALL = 1e-4


def _f64(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def skew(v) -> np.ndarray:
    """Cross-product matrix: (..., 3) -> (..., 3, 3), ``skew(v) @ u == cross(v, u)``."""
    v = _f64(v)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def rotvec_to_rotmat(aa) -> np.ndarray:
    """Rodrigues: axis-angle (..., 3) -> rotation matrix (..., 3, 3).

    R = I + a K + b K^2 with K = skew(aa), a = sin(t)/t, b = (1 - cos t)/t^2.
    """
    aa = _f64(aa)
    t2 = np.sum(aa * aa, axis=-1)
    t = np.sqrt(t2)
    small = t < _SMALL
    ts = np.where(small, 1.0, t)  # avoid 0/0 in the branch not taken
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    K = skew(aa)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def rotmat_to_quat(R) -> np.ndarray:
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4) xyzw with w >= 0.

    Shepperd's method: uses the largest of (trace, R00, R11, R22) to pick the
    well-conditioned formula, so it is accurate for every angle including pi.
    """
    R = _f64(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], -1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
    # w largest
    s = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2.0
    q0 = np.stack(
        [(R[..., 2, 1] - R[..., 1, 2]) / s, (R[..., 0, 2] - R[..., 2, 0]) / s,
         (R[..., 1, 0] - R[..., 0, 1]) / s, 0.25 * s], -1)  # fmt: skip
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2.0
    q1 = np.stack(
        [0.25 * s, (R[..., 0, 1] + R[..., 1, 0]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s,
         (R[..., 2, 1] - R[..., 1, 2]) / s], -1)  # fmt: skip
    s = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 1e-300)) * 2.0
    q2 = np.stack(
        [(R[..., 0, 1] + R[..., 1, 0]) / s, 0.25 * s, (R[..., 1, 2] + R[..., 2, 1]) / s,
         (R[..., 0, 2] - R[..., 2, 0]) / s], -1)  # fmt: skip
    s = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 1e-300)) * 2.0
    q3 = np.stack(
        [(R[..., 0, 2] + R[..., 2, 0]) / s, (R[..., 1, 2] + R[..., 2, 1]) / s, 0.25 * s,
         (R[..., 1, 0] - R[..., 0, 1]) / s], -1)  # fmt: skip
    kk = k[..., None]
    q = np.where(kk == 0, q0, np.where(kk == 1, q1, np.where(kk == 2, q2, q3)))
    q = q * np.where(q[..., 3:4] < 0, -1.0, 1.0)
    return quat_normalize(q)


def quat_normalize(q) -> np.ndarray:
    """Scale quaternions (..., 4) to unit norm (a zero quaternion becomes identity)."""
    q = _f64(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    ident = np.zeros_like(q)
    ident[..., 3] = 1.0
    return np.where(n > 1e-300, q / np.where(n > 1e-300, n, 1.0), ident)


def quat_conjugate(q) -> np.ndarray:
    """Inverse of a unit quaternion (..., 4) xyzw."""
    q = _f64(q).copy()
    q[..., :3] *= -1.0
    return q


def quat_to_rotmat(q) -> np.ndarray:
    """Quaternion (..., 4) xyzw (normalised here) -> rotation matrix (..., 3, 3)."""
    q = quat_normalize(q)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return np.stack(
        [
            np.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], -1),
            np.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], -1),
            np.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], -1),
        ],
        -2,
    )


def rotvec_to_quat(aa) -> np.ndarray:
    """Axis-angle (..., 3) -> unit quaternion (..., 4) xyzw (w >= 0 for angles <= pi)."""
    aa = _f64(aa)
    t2 = np.sum(aa * aa, axis=-1)
    t = np.sqrt(t2)
    small = t < _SMALL
    ts = np.where(small, 1.0, t)
    # sin(t/2)/t, Taylor: 1/2 - t^2/48
    k = np.where(small, 0.5 - t2 / 48.0, np.sin(0.5 * ts) / ts)
    return np.concatenate([aa * k[..., None], np.cos(0.5 * t)[..., None]], -1)


def quat_to_rotvec(q) -> np.ndarray:
    """Unit quaternion (..., 4) xyzw -> axis-angle (..., 3) with angle in [0, pi]."""
    q = quat_normalize(q)
    q = q * np.where(q[..., 3:4] < 0, -1.0, 1.0)  # q and -q: same rotation; take w >= 0
    v = q[..., :3]
    w = q[..., 3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < _SMALL
    ss = np.where(small, 1.0, s)
    # angle / s; for small s: 2/w * (1 - s^2/(3 w^2)) (series of 2 atan(s/w)/s)
    ws = np.where(small, w, 1.0)
    k = np.where(small, 2.0 / ws * (1.0 - s * s / (3.0 * ws * ws)), angle / ss)
    return v * k[..., None]


def rotmat_to_rotvec(R) -> np.ndarray:
    """Rotation matrix (..., 3, 3) -> axis-angle (..., 3), angle in [0, pi]."""
    return quat_to_rotvec(rotmat_to_quat(R))


NEAREST_MAX_ANGLE = 1.5 * np.pi


def rotvec_nearest(aa, ref, max_angle: float = NEAREST_MAX_ANGLE) -> np.ndarray:
    """The axis-angle (..., 3) of the same rotations as ``aa`` nearest ``ref`` (..., 3),
    among the forms whose angle is at most ``max_angle``.

    A rotation by t in [0, pi] about a is also one by 2 pi - t about -a. Angles near pi,
    where an upright person's root lies in a camera frame (y down), flip between the two
    from one estimate to the next; the form nearest the previous value keeps a sequence
    continuous through pi. Bounded (by default 1.5 pi), so that a turn that goes on comes
    back to the principal form at 0.5 pi, where the axis is well defined, instead of growing
    to 2 pi, where a rotation near identity has an axis that noise decides."""
    aa, ref = _f64(aa), _f64(ref)
    t = np.linalg.norm(aa, axis=-1, keepdims=True)
    a = aa / np.where(t < _SMALL, 1.0, t)
    tp = np.mod(t, 2.0 * np.pi)  # the same turn about a in [0, 2 pi); past pi: 2 pi - tp about -a
    p = np.where(tp > np.pi, a * (tp - 2.0 * np.pi), a * tp)  # the principal form
    tq = np.linalg.norm(p, axis=-1, keepdims=True)
    other = p * ((tq - 2.0 * np.pi) / np.where(tq < _SMALL, 1.0, tq))  # 2 pi - t about the other way

    def dist(v):
        return np.linalg.norm(v - ref, axis=-1, keepdims=True)

    best = np.where((2.0 * np.pi - tq <= max_angle) & (dist(other) < dist(p)) & (tq >= _SMALL), other, p)
    # the input itself where it is one of the allowed forms and no nearer one exists (as it came)
    keep = (t <= max_angle) & (dist(aa) <= dist(best) + 1e-9)  # (best may be aa up to rounding)
    return np.where(keep, aa, best)


def quat_nlerp(q0, q1, w) -> np.ndarray:
    """(..., 4) quaternions ``w`` of the way from q0 to q1 along the shorter arc, normalised
    (nlerp: the same path as slerp, not at constant speed; w = 0.5 is the exact midpoint)."""
    q0, q1 = _f64(q0), _f64(q1)
    q1 = np.where((q0 * q1).sum(-1, keepdims=True) < 0, -q1, q1)
    q = (1.0 - w) * q0 + w * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_multiply(q1, q2) -> np.ndarray:
    """Hamilton product q1 * q2 of (..., 4) xyzw quaternions (broadcasting).

    ``quat_to_rotmat(quat_multiply(q1, q2)) == quat_to_rotmat(q1) @ quat_to_rotmat(q2)``.
    """
    q1, q2 = _f64(q1), _f64(q2)
    x1, y1, z1, w1 = (q1[..., i] for i in range(4))
    x2, y2, z2, w2 = (q2[..., i] for i in range(4))
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        -1,
    )


def swing_twist(R, axis) -> tuple[np.ndarray, np.ndarray]:
    """Split R = swing @ twist, twist being a rotation about ``axis``.

    R: (..., 3, 3); axis: (..., 3) (normalised here; broadcasts against R).
    Returns ``(swing_R (..., 3, 3), twist_angle (...))`` with the twist angle
    in (-pi, pi], signed about ``axis``. The swing's axis is perpendicular to
    ``axis`` (the swing is the shortest rotation taking ``axis`` to
    ``R @ axis``). When R turns ``axis`` by exactly pi the twist is undefined;
    it is then reported as 0 (swing = R).
    """
    q = rotmat_to_quat(R)
    a = _f64(axis)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-300)
    a = np.broadcast_to(a, q.shape[:-1] + (3,))
    p = np.sum(q[..., :3] * a, axis=-1)  # projection of the vector part on the axis
    w = q[..., 3]
    n = np.sqrt(p * p + w * w)
    degenerate = n < 1e-12
    nn = np.where(degenerate, 1.0, n)
    tw = np.concatenate([a * (p / nn)[..., None], (w / nn)[..., None]], -1)
    tw = np.where(degenerate[..., None], np.array([0.0, 0.0, 0.0, 1.0]), tw)
    # q has w >= 0, so atan2(p, w) is in [-pi/2, pi/2] and the angle in [-pi, pi]
    angle = np.where(degenerate, 0.0, 2.0 * np.arctan2(p, w))
    angle = np.where(angle <= -np.pi, angle + 2 * np.pi, angle)
    swing = quat_multiply(q, quat_conjugate(tw))
    return quat_to_rotmat(swing), angle


_AXIS = {"x": 0, "y": 1, "z": 2}


def _parse_order(order: str) -> tuple[int, int, int, float]:
    o = order.lower()
    if len(o) != 3 or any(c not in _AXIS for c in o) or len(set(o)) != 3:
        raise ValueError(f"Euler order must be a permutation of 'xyz' (Tait-Bryan), got {order!r}")
    i, j, k = (_AXIS[c] for c in o)
    sign = 1.0 if (j - i) % 3 == 1 else -1.0  # +1 for cyclic orders xyz, yzx, zxy
    return i, j, k, sign


def _axis_rotmat(axis: int, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    i, j = (axis + 1) % 3, (axis + 2) % 3
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., j, i] = s
    R[..., i, j] = -s
    return R


def euler_to_rotmat(angles, order: str = "xyz") -> np.ndarray:
    """Intrinsic Euler angles (..., 3) -> (..., 3, 3): R = R_o0(a0) @ R_o1(a1) @ R_o2(a2)."""
    angles = _f64(angles)
    i, j, k, _ = _parse_order(order)
    return (
        _axis_rotmat(i, angles[..., 0])
        @ _axis_rotmat(j, angles[..., 1])
        @ _axis_rotmat(k, angles[..., 2])
    )


def rotmat_to_euler(R, order: str = "xyz") -> np.ndarray:
    """(..., 3, 3) -> intrinsic Euler angles (..., 3), inverse of :func:`euler_to_rotmat`.

    The middle angle is in [-pi/2, pi/2]; the others in (-pi, pi]. At gimbal
    lock (middle angle = +-pi/2) the last angle is set to 0.
    """
    R = _f64(R)
    i, j, k, s = _parse_order(order)
    sb = np.clip(s * R[..., i, k], -1.0, 1.0)
    b = np.arcsin(sb)
    lock = np.abs(sb) > 1.0 - 1e-12
    a = np.arctan2(-s * R[..., j, k], R[..., k, k])
    c = np.arctan2(-s * R[..., i, j], R[..., i, i])
    a_lock = np.arctan2(s * R[..., k, j], R[..., j, j])
    a = np.where(lock, a_lock, a)
    c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], -1)


def euler_nearest(angles, ref, order: str = "xyz") -> np.ndarray:
    """Intrinsic Euler angles (..., 3) -> the angles of the same rotation nearest ``ref``
    (..., 3), for angle curves that follow on from frame to frame.

    A Tait-Bryan rotation has two sets of angles, (a, b, c) and (a + pi, pi - b, c + pi), each
    angle good to whole turns; the set nearest ``ref`` is taken (a middle angle past
    +-pi/2 instead of the flipped principal set). At gimbal lock (b = +-pi/2), where only
    a +- c is fixed, ``c`` is kept at ``ref``'s and ``a`` takes the rest.
    """
    e = _f64(angles)
    ref = np.broadcast_to(_f64(ref), e.shape)
    a, b, c = e[..., 0], e[..., 1], e[..., 2]
    lock = np.abs(np.cos(b)) < 1e-6
    if lock.any():
        R = euler_to_rotmat(e, order)
        for sigma in (1.0, -1.0):
            moved = np.stack([a + sigma * (c - ref[..., 2]), b, ref[..., 2]], -1)
            same = np.abs(euler_to_rotmat(moved, order) - R).max(axis=(-2, -1)) < 1e-9
            take = lock & same
            a, c = np.where(take, moved[..., 0], a), np.where(take, moved[..., 2], c)
            lock = lock & ~same
    best, cost = None, None
    for cand in (np.stack([a, b, c], -1), np.stack([a + np.pi, np.pi - b, c + np.pi], -1)):
        cand = cand + 2 * np.pi * np.round((ref - cand) / (2 * np.pi))
        d = np.sum((cand - ref) ** 2, -1)
        best, cost = (cand, d) if best is None else (np.where((d < cost)[..., None], cand, best), np.minimum(d, cost))
    return best


def rot6d_to_rotmat(d6) -> np.ndarray:
    """6D (..., 6) = two (not necessarily orthonormal) columns -> (..., 3, 3) by Gram-Schmidt."""
    d6 = _f64(d6)
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), 1e-300)
    a2 = a2 - np.sum(b1 * a2, -1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), 1e-300)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], -1)


def rotmat_to_rot6d(R) -> np.ndarray:
    """(..., 3, 3) -> 6D (..., 6): the first two columns concatenated."""
    R = _f64(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], -1)


def rotmat_between(a, b) -> np.ndarray:
    """Shortest rotation (..., 3, 3) taking direction ``a`` (..., 3) onto direction ``b``.

    Axis a x b, angle from atan2(|a x b|, a . b). Antiparallel inputs rotate by
    pi about an axis perpendicular to ``a``; a zero vector gives identity.
    """
    a, b = _f64(a), _f64(b)
    a, b = np.broadcast_arrays(a, b)
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    zero = (na[..., 0] < 1e-300) | (nb[..., 0] < 1e-300)
    au = a / np.where(na < 1e-300, 1.0, na)
    bu = b / np.where(nb < 1e-300, 1.0, nb)
    c = np.cross(au, bu)
    s = np.linalg.norm(c, axis=-1)
    d = np.sum(au * bu, -1)
    angle = np.arctan2(s, d)
    ss = np.where(s < 1e-300, 1.0, s)
    aa = c * (angle / ss)[..., None]
    # antiparallel: any axis perpendicular to a
    anti = (s < 1e-12) & (d < 0)
    helper = np.where(np.abs(au[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    perp = np.cross(au, helper)
    perp = perp / np.maximum(np.linalg.norm(perp, axis=-1, keepdims=True), 1e-300)
    aa = np.where(anti[..., None], perp * np.pi, aa)
    aa = np.where(zero[..., None], 0.0, aa)
    return rotvec_to_rotmat(aa)
