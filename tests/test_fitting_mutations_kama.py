"""Mutation audit of KAMA, the rotations, the pose prior and the kinematics (fitting/kama.py,
rotations.py, prior.py, kinematics.py): behaviours the other fitting tests left open.

Each test fails on a mutant that the rest of the suite let through: a one-sided table entry
(KAMA and the joint limits are mirror-symmetric), a one-child rule on the wrong bone, the
spine split, the weights of the rigid sets, the min_conf boundary, Procrustes' scale guard,
the swing-twist edge cases, the prior's twist limits and custom limits (a real bug:
``PosePrior.violation`` ignored the ``lo``/``hi`` it was built with) and the numpy right
Jacobian."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.fitting.kama import Kama, procrustes_scale_trans, sanitize
from mocapd.fitting.kinematics import exp_and_right_jacobian, right_jacobian
from mocapd.fitting.prior import LIMIT_HI, LIMIT_LO, PosePrior, sample_limited_poses
from mocapd.fitting.rotations import rotmat_to_rotvec, rotvec_to_rotmat, swing_twist
from mocapd.fitting.types import HALPE_26, SMPL_JOINTS
from mocapd.fitting.types import HALPE_INDEX as H

J = {n: i for i, n in enumerate(SMPL_JOINTS)}


def _mirror_index(names: list[str]) -> np.ndarray:
    """Index of each name's left/right counterpart (itself on the midline)."""
    other = {"l": "r", "r": "l"}
    return np.array([names.index(other[n[0]] + n[1:] if n[:2] in ("l_", "r_") else n)
                     for n in names])  # fmt: skip


# Mirroring across the body's sagittal plane (model x = body left): points (x, y, z) ->
# (-x, y, z); rotation vectors (axial) (x, y, z) -> (x, -y, -z); left and right swap.
KP_MIRROR = _mirror_index(list(HALPE_26))
J_MIRROR = _mirror_index(list(SMPL_JOINTS))
P_FLIP = np.array([-1.0, 1.0, 1.0])
AA_FLIP = np.array([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def K(toy):
    return Kama(toy)


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.rad2deg(np.linalg.norm(rotmat_to_rotvec(Ra.T @ Rb))))


def _chain(aa: np.ndarray, joints) -> np.ndarray:
    """Global rotation at the end of ``joints`` (a root-first chain) from local axis-angles."""
    G = np.eye(3)
    for j in joints:
        G = G @ rotvec_to_rotmat(aa[j])
    return G


# --- KAMA ---------------------------------------------------------------------------------
def test_kama_is_mirror_symmetric(toy, K):
    """The toy body is mirror-symmetric, and so are KAMA's tables: the mirrored keypoints
    give the mirrored pose. (A left-side rule on the wrong bone, e.g. the left collar from
    neck -> right shoulder, or one knee from the heel, breaks it.)"""
    rest = toy.keypoints(np.zeros(72))[0]
    np.testing.assert_allclose((rest * P_FLIP)[KP_MIRROR], rest, atol=1e-12)
    rng = np.random.default_rng(21)
    for _ in range(6):
        th = sample_limited_poses(1, rng, frac=0.7)[0]
        th[0] = rng.normal(scale=0.5, size=3)
        X = toy.keypoints(th.reshape(1, 72), None, [0.1, 0.2, 3.0])[0]
        X = X + rng.normal(scale=0.005, size=X.shape)
        a = K(X, np.ones(26))
        b = K((X * P_FLIP)[KP_MIRROR], np.ones(26))
        np.testing.assert_allclose(b.pose_aa, (a.pose_aa * AA_FLIP)[J_MIRROR], atol=1e-7)
        assert b.scale == pytest.approx(a.scale, rel=1e-9)
        np.testing.assert_allclose(b.trans, a.trans * P_FLIP, atol=1e-9)
        np.testing.assert_array_equal(b.determined, a.determined[J_MIRROR])


def test_knee_is_fitted_to_the_ankle_not_the_heel(toy, K):
    """The knee's bone is knee -> ankle: a flexed ankle moves the heel, not the shank, so the
    knee's rotation must not change with it (knee -> heel gave ~6 degrees off)."""
    th = np.zeros((24, 3))
    th[J["l_knee"]] = [0.9, 0.0, 0.0]
    th[J["r_knee"]] = [0.9, 0.0, 0.0]
    th[J["l_ankle"]] = [0.8, 0.0, 0.0]
    th[J["r_ankle"]] = [0.8, 0.0, 0.0]
    r = K(toy.keypoints(th)[0], np.ones(26))
    for n in ("l_knee", "r_knee", "l_ankle", "r_ankle"):
        d = _angle_deg(rotvec_to_rotmat(th[J[n]]), rotvec_to_rotmat(r.pose_aa[J[n]]))
        assert d < 1.0, (n, d)


def _twisted_trunk(toy):
    th = np.zeros((24, 3))
    th[0] = [0.3, -0.4, 0.2]
    th[[J["spine1"], J["spine2"], J["spine3"]]] = [0.0, 0.2, 0.0]  # 0.6 rad trunk twist
    return th, toy.keypoints(th)[0]


def test_spine_twist_is_shared_equally_and_reaches_the_thorax(toy, K):
    """The pelvis -> thorax rotation is split equally over spine1..3 (not given whole to each):
    the thorax ends where its keypoints are."""
    th, X = _twisted_trunk(toy)
    r = K(X, np.ones(26))
    sp = [J["spine1"], J["spine2"], J["spine3"]]
    np.testing.assert_allclose(r.pose_aa[sp[1:]], r.pose_aa[[sp[0], sp[0]]], atol=1e-12)
    assert r.determined[sp].all()
    chain = [0, *sp]
    assert _angle_deg(_chain(th, chain), _chain(r.pose_aa, chain)) < 5.0
    sh = [H["l_shoulder"], H["r_shoulder"], H["neck"]]
    assert np.linalg.norm(r.kp_model[sh] - X[sh], axis=1).max() < 0.01


def test_the_pelvis_follows_the_hips_more_than_the_shoulders(toy, K):
    """The pelvis set's shoulders weigh 0.2 (hips give left-right): with the trunk twisted,
    the root stays nearer the pelvis than half the twist (equal weights: ~27 degrees)."""
    th, X = _twisted_trunk(toy)
    r = K(X, np.ones(26))
    twist_deg = np.rad2deg(0.6)
    assert _angle_deg(rotvec_to_rotmat(th[0]), rotvec_to_rotmat(r.pose_aa[0])) < 0.5 * twist_deg
    hips = [H["l_hip"], H["r_hip"]]
    assert np.linalg.norm(r.kp_model[hips] - X[hips], axis=1).max() < 0.03


def test_kabsch_sets_are_confidence_weighted(toy, K):
    """A rigid set's points weigh by their confidence: a heel 8 cm off at confidence 0.01
    hardly turns the ankle (< 1.5 degrees), at confidence 1 it does (~6 degrees)."""
    th = np.zeros((24, 3))
    th[J["l_ankle"]] = [0.4, 0.0, 0.2]
    X = toy.keypoints(th)[0]
    X[H["l_heel"]] += [0.0, 0.06, -0.06]
    c = np.ones(26)
    c[H["l_heel"]] = 0.01
    R_true = rotvec_to_rotmat(th[J["l_ankle"]])
    low = _angle_deg(R_true, rotvec_to_rotmat(K(X, c).pose_aa[J["l_ankle"]]))
    full = _angle_deg(R_true, rotvec_to_rotmat(K(X, np.ones(26)).pose_aa[J["l_ankle"]]))
    assert low < 1.5 < 3.0 < full, (low, full)


def test_confidence_at_min_conf_counts_as_missing(toy, K):
    """``min_conf``: a confidence at (not only below) it is missing, in sanitize (the
    streaming fitter's) and in the fused KAMA alike."""
    X = toy.keypoints(np.zeros(72))[0]
    c = np.ones(26)
    c[[H["l_elbow"], H["l_wrist"]]] = 0.5
    Xs, cs = sanitize(X, c, 0.5)
    assert cs[H["l_wrist"]] == 0.0 and cs[H["l_elbow"]] == 0.0
    np.testing.assert_array_equal(Xs[H["l_wrist"]], 0.0)
    assert cs[H["r_wrist"]] == 1.0
    r = K(X, c, min_conf=0.5)
    assert not r.determined[J["l_shoulder"]] and not r.determined[J["l_elbow"]]
    assert r.determined[J["r_shoulder"]]
    assert K(X, c, min_conf=0.49).determined[J["l_shoulder"]]


def test_procrustes_never_returns_a_non_positive_scale():
    """A point-reflected observation (optimal scale -1) gets scale 1, as documented."""
    rng = np.random.default_rng(22)
    m = rng.normal(size=(26, 3))
    s, t = procrustes_scale_trans(m, -m + [0.0, 0.0, 2.0], np.ones(26))
    assert s == 1.0
    np.testing.assert_allclose(t, [0.0, 0.0, 2.0] - 2.0 * m.mean(0), atol=1e-12)


# --- rotations ----------------------------------------------------------------------------
def test_swing_twist_angle_is_in_minus_pi_to_pi():
    """A half turn about the negated axis is reported as +pi (the range is (-pi, pi])."""
    _, tw = swing_twist(np.diag([1.0, -1.0, -1.0]), np.array([-1.0, 0.0, 0.0]))
    assert tw == np.pi


def test_swing_twist_of_a_half_turn_swing_is_finite():
    """R turning the axis by exactly pi: the twist is undefined, reported as 0, swing = R."""
    R = np.diag([-1.0, -1.0, 1.0])  # pi about z, twist axis x
    with np.errstate(all="raise"):
        sw, tw = swing_twist(R, np.array([1.0, 0.0, 0.0]))
    assert tw == 0.0
    np.testing.assert_allclose(sw, R, atol=1e-12)


# --- prior --------------------------------------------------------------------------------
def test_joint_limits_are_mirror_symmetric():
    """The left and right limits mirror each other (twist axes included): the mirrored pose
    violates the mirrored joints' limits by exactly as much."""
    pr = PosePrior()
    rng = np.random.default_rng(23)
    for th in rng.normal(scale=0.9, size=(40, 24, 3)):
        a = pr.violation(th)
        b = pr.violation((th * AA_FLIP)[J_MIRROR])
        np.testing.assert_allclose(b, a[J_MIRROR], atol=1e-12)


@pytest.mark.parametrize("side", ["lo", "hi"])
def test_twist_limits_on_both_sides(side):
    """A knee twisted 25 degrees past either end of its range (+-20 degrees about y) is a
    violation, in ``violation``, the compiled ``limit_terms`` and ``residuals`` alike."""
    pr = PosePrior()
    j = J["l_knee"]
    lim = LIMIT_LO[j, 1]  # -20 degrees; the range is symmetric
    tau = (lim - np.deg2rad(25.0)) if side == "lo" else (-lim + np.deg2rad(25.0))
    th = np.zeros((24, 3))
    th[j, 1] = tau
    assert pr.violation(th)[j] == pytest.approx(np.deg2rad(25.0), rel=1e-9)
    cost, g, Hl = pr.limit_terms(th)
    rest = pr.w_rest * tau**2
    assert cost == pytest.approx(rest + pr.w_limit * np.deg2rad(25.0) ** 2, rel=1e-9)
    assert Hl is not None and pr.last_active[j - 1]
    assert np.sign(g[j, 1]) == np.sign(tau)  # the gradient pushes back into the range
    r, _ = pr.residuals(th)
    assert float(r @ r) == pytest.approx(cost, rel=1e-9)


def test_custom_limits_are_used_by_every_method():
    """PosePrior(lo=, hi=): the given limits, not the default table, are what limit_terms,
    residuals and violation measure against (violation() used to build a default prior)."""
    j = J["l_knee"]
    lo, hi = LIMIT_LO.copy(), LIMIT_HI.copy()
    lo[j, 1], hi[j, 1] = np.deg2rad(-5.0), np.deg2rad(5.0)  # knee twist +-5 (default +-20)
    pr = PosePrior(lo=lo, hi=hi)
    for sign in (-1.0, 1.0):
        th = np.zeros((24, 3))
        th[j, 1] = sign * np.deg2rad(15.0)
        over = np.deg2rad(10.0)
        assert pr.violation(th)[j] == pytest.approx(over, rel=1e-9)
        cost, _, Hl = pr.limit_terms(th)
        assert Hl is not None
        assert cost == pytest.approx(pr.w_rest * th[j, 1] ** 2 + pr.w_limit * over**2, rel=1e-9)
        r, _ = pr.residuals(th)
        assert float(r @ r) == pytest.approx(cost, rel=1e-9)
        assert PosePrior().violation(th)[j] == 0.0  # within the default +-20 degrees


# --- kinematics ---------------------------------------------------------------------------
def test_right_jacobian_is_the_kernels_one():
    """The exported numpy right_jacobian equals the compiled exp_and_right_jacobian's Jr
    (and obeys exp(a + d) = exp(a) exp(Jr d))."""
    rng = np.random.default_rng(25)
    th = rng.normal(size=(30, 3))
    th[0] = 0.0
    th[1] = [1e-6, 0.0, 0.0]
    Jr = right_jacobian(th)
    np.testing.assert_allclose(Jr, exp_and_right_jacobian(th)[1], atol=1e-14)
    d = 1e-6 * rng.normal(size=(30, 3))
    lhs = rotvec_to_rotmat(th + d)
    rhs = rotvec_to_rotmat(th) @ rotvec_to_rotmat(np.einsum("nij,nj->ni", Jr, d))
    np.testing.assert_allclose(lhs, rhs, atol=1e-11)
