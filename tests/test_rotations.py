"""Rotation conversions against SciPy, round trips, small angles, both dtypes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapd.fitting import rotations as rt

DTYPES = (np.float32, np.float64)


def _rand_rotvec(rng, n, max_angle=np.pi):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis * rng.uniform(0, max_angle, size=(n, 1))


def _tol(dtype):
    return 1e-5 if dtype == np.float32 else 1e-12


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotvec_rotmat_matches_scipy(dtype):
    rng = np.random.default_rng(0)
    aa = _rand_rotvec(rng, 200).astype(dtype)
    R = rt.rotvec_to_rotmat(aa)
    assert R.dtype == np.float64 and R.shape == (200, 3, 3)
    ref = Rotation.from_rotvec(aa.astype(np.float64)).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-12)
    back = rt.rotmat_to_rotvec(R)
    np.testing.assert_allclose(back, aa.astype(np.float64), atol=1e-9)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_conversions_match_scipy(dtype):
    rng = np.random.default_rng(1)
    aa = _rand_rotvec(rng, 200).astype(dtype)
    q = rt.rotvec_to_quat(aa)
    ref = Rotation.from_rotvec(aa.astype(np.float64)).as_quat()  # scipy is xyzw too
    ref = ref * np.sign(ref[:, 3:4])
    np.testing.assert_allclose(q, ref, atol=1e-12)
    np.testing.assert_allclose(rt.quat_to_rotvec(q), aa.astype(np.float64), atol=1e-9)
    R = rt.quat_to_rotmat(q.astype(dtype))
    np.testing.assert_allclose(R, Rotation.from_quat(q).as_matrix(), atol=_tol(dtype) * 10)
    q2 = rt.rotmat_to_quat(Rotation.from_quat(q).as_matrix().astype(dtype))
    np.testing.assert_allclose(np.abs(np.sum(q2 * q, -1)), 1.0, atol=_tol(dtype) * 10)
    assert np.all(q2[:, 3] >= 0)


def test_rotmat_to_quat_near_pi_and_identity():
    aa = np.array(
        [[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [1, 1, 0] / np.sqrt(2) * np.pi,
         [0, 0, 0], [0, 0, np.pi - 1e-7]]
    )  # fmt: skip
    R = Rotation.from_rotvec(aa).as_matrix()
    q = rt.rotmat_to_quat(R)
    np.testing.assert_allclose(rt.quat_to_rotmat(q), R, atol=1e-12)
    back = rt.rotmat_to_rotvec(R)
    np.testing.assert_allclose(rt.rotvec_to_rotmat(back), R, atol=1e-9)


@pytest.mark.parametrize("scale", [0.0, 1e-12, 1e-8, 1e-5, 9.99e-5, 1.01e-4, 1e-3])
def test_small_angles_are_exact_and_finite(scale):
    rng = np.random.default_rng(2)
    aa = rng.normal(size=(20, 3))
    aa = aa / np.linalg.norm(aa, axis=-1, keepdims=True) * scale
    R = rt.rotvec_to_rotmat(aa)
    np.testing.assert_allclose(R, Rotation.from_rotvec(aa).as_matrix(), atol=1e-15)
    q = rt.rotvec_to_quat(aa)
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(q, Rotation.from_rotvec(aa).as_quat(), atol=1e-15)
    back = rt.quat_to_rotvec(q)
    np.testing.assert_allclose(back, aa, atol=1e-15, rtol=1e-9)
    back = rt.rotmat_to_rotvec(R)
    np.testing.assert_allclose(back, aa, atol=1e-15, rtol=1e-7)


def test_batch_shapes():
    rng = np.random.default_rng(3)
    aa = _rand_rotvec(rng, 24).reshape(2, 4, 3, 3)
    R = rt.rotvec_to_rotmat(aa)
    assert R.shape == (2, 4, 3, 3, 3)
    assert rt.rotmat_to_quat(R).shape == (2, 4, 3, 4)
    assert rt.rotmat_to_rotvec(R).shape == (2, 4, 3, 3)
    assert rt.rotmat_to_euler(R).shape == (2, 4, 3, 3)
    assert rt.rotmat_to_rot6d(R).shape == (2, 4, 3, 6)
    assert rt.rotvec_to_rotmat(np.zeros(3)).shape == (3, 3)


def test_quat_multiply_composes_like_matrices():
    rng = np.random.default_rng(4)
    a, b = _rand_rotvec(rng, 50), _rand_rotvec(rng, 50)
    qa, qb = rt.rotvec_to_quat(a), rt.rotvec_to_quat(b)
    Rab = rt.quat_to_rotmat(rt.quat_multiply(qa, qb))
    np.testing.assert_allclose(Rab, rt.rotvec_to_rotmat(a) @ rt.rotvec_to_rotmat(b), atol=1e-12)
    ref = (Rotation.from_quat(qa) * Rotation.from_quat(qb)).as_quat()
    got = rt.quat_multiply(qa, qb)
    np.testing.assert_allclose(np.abs(np.sum(got * ref, -1)), 1.0, atol=1e-12)


@pytest.mark.parametrize("order", ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_euler_matches_scipy_intrinsic(order, dtype):
    rng = np.random.default_rng(5)
    ang = np.stack(
        [
            rng.uniform(-np.pi, np.pi, 100),
            rng.uniform(-1.5, 1.5, 100),
            rng.uniform(-np.pi, np.pi, 100),
        ],
        -1,
    ).astype(dtype)
    R = rt.euler_to_rotmat(ang, order)
    ref = Rotation.from_euler(order.upper(), ang.astype(np.float64)).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-12)
    back = rt.rotmat_to_euler(R, order)
    np.testing.assert_allclose(back, ang.astype(np.float64), atol=1e-9)


def test_euler_gimbal_lock_round_trip():
    for order in ("xyz", "zyx"):
        ang = np.array([[0.3, np.pi / 2, 0.2], [0.3, -np.pi / 2, -0.4]])
        R = rt.euler_to_rotmat(ang, order)
        back = rt.rotmat_to_euler(R, order)
        assert np.all(back[:, 2] == 0)
        np.testing.assert_allclose(rt.euler_to_rotmat(back, order), R, atol=1e-7)
    with pytest.raises(ValueError):
        rt.euler_to_rotmat(np.zeros(3), "xyx")


@pytest.mark.parametrize("order", ["xyz", "zxy", "zyx", "yxz"])
def test_euler_nearest_same_rotation_nearest_the_reference(order):
    """Of a rotation's Euler angle sets (two, each angle good to whole turns) the one nearest
    the reference: a curve through the middle angle's +-90° or past 180° follows on."""
    rng = np.random.default_rng(11)
    ang = np.stack([rng.uniform(-np.pi, np.pi, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(-np.pi, np.pi, 200)], -1)
    # the other set of the same rotation, some turns away: what a curve could have reached
    other = np.stack([ang[:, 0] + np.pi, np.pi - ang[:, 1], ang[:, 2] - np.pi], -1)
    ref = np.where((np.arange(200) % 2 == 0)[:, None], other, ang) + 2 * np.pi * rng.integers(-2, 3, (200, 3))
    R = rt.euler_to_rotmat(ang, order)
    got = rt.euler_nearest(rt.rotmat_to_euler(R, order), ref + rng.normal(0, 0.05, ref.shape), order)
    np.testing.assert_allclose(got, ref, atol=1e-9)
    np.testing.assert_allclose(rt.euler_to_rotmat(got, order), R, atol=1e-12)
    # at gimbal lock only a +- c is fixed: c stays the reference's, the rotation is kept
    for b in (np.pi / 2, -np.pi / 2):
        R = rt.euler_to_rotmat(np.array([0.3, b, 0.2]), order)
        got = rt.euler_nearest(rt.rotmat_to_euler(R, order), np.array([0.31, b - 0.01, 0.19]), order)
        np.testing.assert_allclose(got[2], 0.19, atol=1e-12)
        np.testing.assert_allclose(rt.euler_to_rotmat(got, order), R, atol=1e-9)
        np.testing.assert_allclose(got, [0.3, b, 0.2], atol=0.011)  # a moved by what c did


@pytest.mark.parametrize("dtype", DTYPES)
def test_swing_twist_invariants(dtype):
    rng = np.random.default_rng(6)
    R = Rotation.from_rotvec(_rand_rotvec(rng, 300)).as_matrix().astype(dtype)
    axis = rng.normal(size=(300, 3)).astype(dtype)
    swing, twist = rt.swing_twist(R, axis)
    a = axis.astype(np.float64) / np.linalg.norm(axis.astype(np.float64), axis=-1, keepdims=True)
    T = rt.rotvec_to_rotmat(a * twist[:, None])
    np.testing.assert_allclose(swing @ T, R.astype(np.float64), atol=_tol(dtype) * 10)
    # swing axis is perpendicular to the twist axis
    s_aa = rt.rotmat_to_rotvec(swing)
    np.testing.assert_allclose(np.sum(s_aa * a, -1), 0.0, atol=_tol(dtype) * 10)
    # swing maps the axis where R maps it
    np.testing.assert_allclose(
        np.einsum("nij,nj->ni", swing, a),
        np.einsum("nij,nj->ni", R.astype(np.float64), a),
        atol=_tol(dtype) * 10,
    )
    assert np.all(np.abs(twist) <= np.pi + 1e-12)


def test_swing_twist_pure_cases():
    axis = np.array([0.0, 1.0, 0.0])
    pure_twist = rt.rotvec_to_rotmat(axis * 0.7)
    s, t = rt.swing_twist(pure_twist, axis)
    np.testing.assert_allclose(s, np.eye(3), atol=1e-12)
    assert t == pytest.approx(0.7)
    pure_swing = rt.rotvec_to_rotmat(np.array([0.0, 0.0, -1.2]))
    s, t = rt.swing_twist(pure_swing, axis)
    np.testing.assert_allclose(s, pure_swing, atol=1e-12)
    assert t == pytest.approx(0.0, abs=1e-12)
    neg = rt.rotvec_to_rotmat(axis * -2.5)
    assert rt.swing_twist(neg, axis)[1] == pytest.approx(-2.5)
    # broadcasting one axis against a batch
    Rb = np.stack([pure_twist, pure_swing, np.eye(3)])
    s, t = rt.swing_twist(Rb, axis)
    assert s.shape == (3, 3, 3) and t.shape == (3,)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rot6d_round_trip_and_gram_schmidt(dtype):
    rng = np.random.default_rng(7)
    R = Rotation.from_rotvec(_rand_rotvec(rng, 100)).as_matrix()
    d6 = rt.rotmat_to_rot6d(R.astype(dtype))
    assert d6.shape == (100, 6)
    np.testing.assert_allclose(rt.rot6d_to_rotmat(d6), R, atol=_tol(dtype) * 10)
    noisy = d6 * 3.0 + rng.normal(scale=0.05, size=d6.shape)
    Rn = rt.rot6d_to_rotmat(noisy)
    np.testing.assert_allclose(
        Rn @ np.swapaxes(Rn, -1, -2), np.broadcast_to(np.eye(3), Rn.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(Rn), 1.0, atol=1e-12)


def test_rotmat_between():
    rng = np.random.default_rng(8)
    a, b = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    R = rt.rotmat_between(a, b)
    bu = b / np.linalg.norm(b, axis=-1, keepdims=True)
    au = a / np.linalg.norm(a, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, au), bu, atol=1e-12)
    # antiparallel and zero
    R = rt.rotmat_between(np.array([[1.0, 0, 0], [0, 0, 0]]), np.array([[-2.0, 0, 0], [1.0, 0, 0]]))
    np.testing.assert_allclose(R[0] @ [1, 0, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[1], np.eye(3))
    np.testing.assert_allclose(rt.rotmat_between([0, 0, 1.0], [0, 0, 3.0]), np.eye(3), atol=1e-15)


def test_quat_nlerp_takes_the_shorter_arc_and_halves_exactly():
    from scipy.spatial.transform import Rotation, Slerp

    from mocapd.fitting.rotations import quat_nlerp, quat_to_rotvec, rotvec_to_quat

    a, b = np.array([0.3, -0.2, 0.1]), np.array([-0.5, 0.9, 0.4])
    qa, qb = rotvec_to_quat(a), rotvec_to_quat(b)
    mid = quat_to_rotvec(quat_nlerp(qa, -qb, 0.5))  # -qb: the same rotation, the other hemisphere
    want = Slerp([0, 1], Rotation.from_rotvec([a, b]))([0.5]).as_rotvec()[0]
    np.testing.assert_allclose(mid, want, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotvec(quat_nlerp(qa, qb, 0.0)), a, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotvec(quat_nlerp(qa, qb, 1.0)), b, atol=1e-12)


def test_rotvec_nearest_is_the_same_rotation_nearest_the_reference():
    rng = np.random.default_rng(12)
    a = rng.normal(size=(500, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    t = rng.uniform(0, np.pi, size=(500, 1))
    v = a * t
    ref = -a * (2 * np.pi - t) + rng.normal(scale=0.05, size=(500, 3))  # near the other form
    got = rt.rotvec_nearest(v, ref)
    np.testing.assert_allclose(rt.rotvec_to_rotmat(got), rt.rotvec_to_rotmat(v), atol=1e-12)
    ang = np.linalg.norm(got, axis=1)
    assert ang.max() <= 1.5 * np.pi + 1e-12
    for alt in (v, -a * (2 * np.pi - t)):  # of the forms within 1.5 pi, none is nearer
        ok = np.linalg.norm(alt, axis=1) <= 1.5 * np.pi
        assert (np.linalg.norm(got - ref, axis=1)[ok] <= np.linalg.norm(alt - ref, axis=1)[ok] + 1e-12).all()
    np.testing.assert_allclose(rt.rotvec_nearest(v, v), v, atol=1e-12)  # already nearest: unchanged
    assert np.all(rt.rotvec_nearest(np.zeros(3), np.array([3.0, 0, 0])) == 0)


def test_rotvec_nearest_through_full_turns_is_continuous_and_bounded():
    """A body turning round and round: chained to the previous value, the axis-angle crosses
    pi smoothly and comes back to the principal form at 1.5 pi, once per turn, never
    near 2 pi (where noise decides the axis of a rotation near identity)."""
    rng = np.random.default_rng(3)
    phi = np.linspace(0, 6 * np.pi, 600)
    tilt = rng.normal(scale=0.02, size=(600, 3))
    R = rt.rotvec_to_rotmat(np.stack([np.zeros(600), phi, np.zeros(600)], -1)) @ rt.rotvec_to_rotmat(tilt)
    out = [rt.rotmat_to_rotvec(R[0])]
    for k in range(1, 600):
        out.append(rt.rotvec_nearest(rt.rotmat_to_rotvec(R[k]), out[-1]))
    out = np.array(out)
    np.testing.assert_allclose(rt.rotvec_to_rotmat(out), R, atol=1e-9)
    step = np.linalg.norm(np.diff(out, axis=0), axis=1)
    big = step > 1.0
    assert np.linalg.norm(out, axis=1).max() <= 1.5 * np.pi + 1e-9
    assert big.sum() == 3 and np.all(np.abs(step[big] - 2 * np.pi) < 0.3) and step[~big].max() < 0.35
