"""Refinement (fitting.refine / kinematics / prior): analytic gradients vs finite differences,
swing-twist parameters, LM and Adam on exact and noisy keypoints."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.fitting.kama import Kama
from mocapd.fitting.kinematics import Kinematics
from mocapd.fitting.prior import PosePrior, sample_limited_poses, swing_twist_params
from mocapd.fitting.refine import FitState, FrameData, Refiner, View
from mocapd.fitting.rotations import rotvec_to_rotmat, swing_twist
from mocapd.fitting.toy_body import make_toy_body


def _fd(f, x, eps=1e-6):
    g = np.zeros((np.size(f(x)), x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        g[:, i] = (np.ravel(f(x + d)) - np.ravel(f(x - d))) / (2 * eps)
    return g


@pytest.mark.parametrize("posedirs", [False, True])
def test_kinematics_matches_body_model(posedirs):
    m = make_toy_body(posedirs=posedirs)
    k = Kinematics(m)
    rng = np.random.default_rng(0)
    th, be = rng.normal(scale=0.5, size=(24, 3)), rng.normal(size=10)
    np.testing.assert_allclose(k.forward(th, k.shape(be)).kp, m.keypoints(th, be)[0], atol=1e-12)
    np.testing.assert_allclose(k.forward(th, k.shape(be)).g, m.joints(th, be)[0], atol=1e-12)


def test_kinematics_takes_the_betas_the_body_model_takes():
    """Kinematics.shape (the streaming fit's and the refiner's) dropped betas past the model's
    B silently and read (T, B) betas as one long vector (their first row), where BodyModel
    refuses both: keypoints that ``body.keypoints(pose, betas)`` did not reproduce."""
    m = make_toy_body()
    k = Kinematics(m)
    th, be = np.random.default_rng(4).normal(scale=0.5, size=(24, 3)), np.full(10, 0.3)
    for ok in (be, be[:4], np.r_[be, 0.0, 0.0], be[None]):  # shorter, zero-padded, (1, B)
        np.testing.assert_allclose(k.forward(th, k.shape(ok)).kp, m.keypoints(th, ok)[0], atol=1e-12)
    for bad, msg in ((np.r_[be, 0.5], r"11 betas given, the model has 10 \(the extra ones must be 0\)"),
                     (np.tile(be, (2, 1)), r"betas must be \(B,\), got \(2, 10\)")):  # fmt: skip
        with pytest.raises(ValueError, match=msg):
            k.shape(bad)
        with pytest.raises(ValueError):
            m.rest_keypoints(bad)


def test_kinematics_jacobians(toy):
    k = Kinematics(toy)
    rng = np.random.default_rng(1)
    th, be = rng.normal(scale=0.6, size=72), rng.normal(size=10)
    st = k.forward(th, k.shape(be), jac=True, jac_beta=True)
    Jt = _fd(lambda x: k.forward(x, k.shape(be)).kp, th)
    Jb = _fd(lambda b: k.forward(th, k.shape(b)).kp, be)
    np.testing.assert_allclose(st.J_theta.reshape(78, 72), Jt, atol=1e-7)
    np.testing.assert_allclose(st.J_beta.reshape(78, 10), Jb, atol=1e-7)


def test_swing_twist_params_match_rotations_and_gradients():
    rng = np.random.default_rng(2)
    th = rng.normal(size=(200, 3)) * 1.2
    th[:3] *= 1e-7  # small-angle branches
    th[3] = [0.0, 0.7, 0.0]  # pure twist (zero swing)
    th[4] = [3.4, 0.0, 0.0]  # beyond pi: quaternion sign flip
    ax = rng.integers(0, 3, 200)
    P, dP = swing_twist_params(th, ax, jac=True)
    sw, tw = swing_twist(rotvec_to_rotmat(th), np.eye(3)[ax])
    np.testing.assert_allclose(np.angle(np.exp(1j * (P[:, 0] - tw))), 0, atol=1e-12)
    s = np.zeros((200, 3))
    s[np.arange(200), (ax + 1) % 3] = P[:, 1]
    s[np.arange(200), (ax + 2) % 3] = P[:, 2]
    np.testing.assert_allclose(rotvec_to_rotmat(s), sw, atol=1e-12)
    for c in range(3):
        d = np.zeros(3)
        d[c] = 1e-6
        num = (swing_twist_params(th + d, ax)[0] - swing_twist_params(th - d, ax)[0]) / 2e-6
        np.testing.assert_allclose(dP[:, :, c], num, atol=1e-6)


def test_prior_zero_inside_limits_and_gradient():
    rng = np.random.default_rng(3)
    pr = PosePrior(w_limit=10.0, w_rest=0.0)
    inside = sample_limited_poses(5, rng, frac=0.9)
    for p in inside:
        assert pr.value_grad(p)[0] == 0.0
    bad = np.zeros((24, 3))
    bad[4] = [-0.8, 0.0, 0.0]  # knee hyperextended by ~46 degrees
    bad[18] = [0.0, 0.0, 1.0]  # elbow bent sideways
    assert pr.violation(bad)[4] > 0.5 and pr.violation(bad)[18] > 0.5
    pr2 = PosePrior()
    th = rng.normal(scale=0.8, size=72)
    L, g = pr2.value_grad(th)
    num = _fd(lambda x: pr2.value_grad(x)[0], th)[0]
    np.testing.assert_allclose(g.ravel(), num, rtol=1e-5, atol=1e-5)


def _scene(toy, seed, noise=0.0, betas=0.0):
    rng = np.random.default_rng(seed)
    th = sample_limited_poses(1, rng, frac=0.6, twist=False)[0]
    th[0] = rng.normal(size=3)
    be = rng.normal(size=10) * betas
    trans, scale = np.array([0.1, 0.3, 3.5]), 1.05
    kp = toy.keypoints(th, be, trans, scale)[0]
    return th, be, trans, scale, kp + rng.normal(scale=noise, size=kp.shape)


def test_loss_gradient_against_finite_differences(toy):
    """All terms at once: 3D, 2D (a camera with extrinsics), pose prior, shape, temporal."""
    th, be, trans, scale, kp = _scene(toy, 4, noise=0.01, betas=0.5)
    rng = np.random.default_rng(5)
    K = np.array([[900.0, 0, 640], [0, 910.0, 360], [0, 0, 1]])
    R = rotvec_to_rotmat(np.array([0.05, -0.2, 0.02]))
    t = np.array([0.3, -0.1, 0.5])
    Xc = kp @ R.T + t
    uv = (Xc @ K.T)[:, :2] / (Xc @ K.T)[:, 2:] + rng.normal(scale=2.0, size=(26, 2))
    conf = rng.uniform(0.3, 1.0, 26)
    conf[3] = 0.0
    fd = FrameData(kp, conf, [View(K, R, t, uv, conf)], theta_prev=th + 0.05)
    ref = Refiner(toy, w_temporal=3.0)
    st = FitState(th + rng.normal(scale=0.3, size=th.shape), be * 0.5, 1.0, trans + 0.02)
    L, g = ref.loss_grad(st, fd)
    x = ref.pack(st)
    num = _fd(lambda y: ref.evaluate(y, fd, jac=False)[0], x)[0]
    np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-4 * np.abs(num).max())


def test_lm_drives_exact_keypoints_to_zero(toy):
    K = Kama(toy)
    ref = Refiner(toy, kin=K.kin)
    for seed in range(3):
        th, be, trans, scale, kp = _scene(toy, 10 + seed)
        r = K(kp, np.ones(26))
        init = FitState(r.pose_aa, np.zeros(10), r.scale, r.trans)
        e0 = np.linalg.norm(r.kp_model - kp, axis=1).mean()
        s, info = ref.solve_lm(init, FrameData(kp, np.ones(26)), iters=30)
        kpf = toy.keypoints(s.theta, s.betas, s.trans, s.scale)[0]
        e1 = np.linalg.norm(kpf - kp, axis=1).mean()
        assert info.cost < info.cost_init
        assert e1 < 1e-3 < e0, (e0, e1)


def test_adam_and_lm_reduce_the_loss_on_noisy_keypoints(toy):
    K = Kama(toy)
    ref = Refiner(toy, kin=K.kin)
    th, be, trans, scale, kp = _scene(toy, 20, noise=0.02)
    r = K(kp, np.ones(26))
    init = FitState(r.pose_aa, np.zeros(10), r.scale, r.trans)
    fd = FrameData(kp, np.ones(26))
    _, ia = ref.solve_adam(init, fd, iters=50, lr=0.01)
    _, il = ref.solve_lm(init, fd, iters=5)
    assert ia.cost < ia.cost_init and il.cost < il.cost_init
    assert il.cost < 0.9 * il.cost_init and ia.cost < 0.9 * ia.cost_init


def test_prior_normal_terms_match_residual_jacobian():
    """The refinement's fast path (normal_terms) equals J^T r and J^T J of the residuals."""
    pr = PosePrior()
    rng = np.random.default_rng(6)
    for scale in (0.3, 1.0, 2.0):
        th = rng.normal(scale=scale, size=(24, 3))
        cost, g, H = pr.normal_terms(th)
        r, J = pr.residuals(th, jac=True)
        assert cost == pytest.approx(float(r @ r), rel=1e-12)
        np.testing.assert_allclose(g.ravel(), J.T @ r, atol=1e-10)
        JJ = (J.T @ J).reshape(24, 3, 24, 3)
        blocks = np.stack([JJ[j, :, j, :] for j in pr.joints])
        np.testing.assert_allclose(H, blocks, atol=1e-10)


def test_fast_rotation_paths_match_rotations_module():
    """The hot-path specialisations agree with fitting.rotations (and Jr with finite differences)."""
    from mocapd.fitting.kama import log_rotmat
    from mocapd.fitting.kinematics import exp_and_right_jacobian
    from mocapd.fitting.rotations import rotmat_to_rotvec

    rng = np.random.default_rng(8)
    aa = rng.normal(size=(300, 3))
    aa *= (rng.uniform(0, np.pi - 1e-4, 300) / np.linalg.norm(aa, axis=1))[:, None]
    aa[:3] *= 1e-7
    aa[3] = [np.pi - 1e-5, 0, 0]  # near pi: falls back to rotations.rotmat_to_rotvec
    R, Jr = exp_and_right_jacobian(aa)
    np.testing.assert_allclose(R, rotvec_to_rotmat(aa), atol=1e-13)
    np.testing.assert_allclose(log_rotmat(R), rotmat_to_rotvec(R), atol=1e-9)
    # exp(a + d) = exp(a) exp(Jr d)
    d = 1e-6 * rng.normal(size=(300, 3))
    lhs = rotvec_to_rotmat(aa + d)
    rhs = R @ rotvec_to_rotmat(np.einsum("nij,nj->ni", Jr, d))
    np.testing.assert_allclose(lhs, rhs, atol=1e-11)
