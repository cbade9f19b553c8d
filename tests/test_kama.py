"""KAMA articulation (fitting.kama): Kabsch, Procrustes, swing (twist removal), round trips, missing keypoints."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.fitting.kama import Kama, kabsch, kama, procrustes_scale_trans, swing_between
from mocapd.fitting.prior import sample_limited_poses
from mocapd.fitting.rotations import rotvec_to_rotmat, swing_twist
from mocapd.fitting.types import HALPE_INDEX as H
from mocapd.fitting.types import SMPL_JOINTS

J = {n: i for i, n in enumerate(SMPL_JOINTS)}
# joints KAMA determines from the keypoints (and whose rotations come back on twist-free poses)
SEEN = [J[n] for n in ("l_hip", "r_hip", "l_knee", "r_knee", "l_shoulder", "r_shoulder",
                       "l_elbow", "r_elbow", "l_ankle", "r_ankle")]  # fmt: skip


@pytest.fixture(scope="module")
def K(toy):
    return Kama(toy)


def _pose(rng, twist=False):
    th = sample_limited_poses(1, rng, frac=0.6, twist=twist, joints=SEEN)[0]
    th[0] = rng.normal(size=3)
    return th


def test_kabsch_recovers_rotation_and_ignores_zero_weight():
    rng = np.random.default_rng(0)
    R = rotvec_to_rotmat(rng.normal(size=3))
    a = rng.normal(size=(6, 3))
    b = a @ R.T + [1.0, 2.0, 3.0]
    b[5] += 10.0  # an outlier with zero weight
    w = np.array([1, 0.5, 2, 1, 1, 0.0])
    Rk, rank = kabsch(a, b, w)
    np.testing.assert_allclose(Rk, R, atol=1e-12)
    assert rank == 3
    assert np.linalg.det(Rk) == pytest.approx(1.0)
    # reflection-free even when the points are mirrored
    Rm, _ = kabsch(a, a * [-1, 1, 1], np.ones(6))
    assert np.linalg.det(Rm) == pytest.approx(1.0)
    # degenerate: collinear points -> rank 1; nothing weighted -> identity, rank 0
    line = np.outer(np.arange(4.0), [1, 2, 3])
    assert kabsch(line, line @ R.T, np.ones(4))[1] == 1
    R0, r0 = kabsch(a, b, np.zeros(6))
    np.testing.assert_array_equal(R0, np.eye(3))
    assert r0 == 0


def test_procrustes_scale_translation():
    rng = np.random.default_rng(1)
    m = rng.normal(size=(26, 3))
    o = 1.3 * m + [0.5, -1.0, 4.0]
    w = rng.uniform(0.2, 1.0, 26)
    s, t = procrustes_scale_trans(m, o, w)
    assert s == pytest.approx(1.3, abs=1e-12)
    np.testing.assert_allclose(t, [0.5, -1.0, 4.0], atol=1e-12)
    # weighted least squares: optimum of the weighted objective (gradient zero)
    o2 = o + rng.normal(scale=0.05, size=o.shape)
    s2, t2 = procrustes_scale_trans(m, o2, w)
    res = s2 * m + t2 - o2
    assert abs(np.sum(w[:, None] * res * m)) < 1e-10
    np.testing.assert_allclose((w[:, None] * res).sum(0), 0, atol=1e-10)
    # one point: unit scale, centroids aligned; none: identity
    w1 = np.zeros(26)
    w1[3] = 1
    s1, t1 = procrustes_scale_trans(m, o, w1)
    assert s1 == 1.0
    np.testing.assert_allclose(m[3] + t1, o[3])
    assert procrustes_scale_trans(m, o, np.zeros(26))[0] == 1.0


def test_swing_between_is_the_twist_free_part():
    rng = np.random.default_rng(2)
    axis = rng.normal(size=(50, 3))
    R = rotvec_to_rotmat(rng.normal(size=(50, 3)))
    target = np.einsum("nab,nb->na", R, axis)
    Rs, aa = swing_between(axis, target)
    ref_swing, _ = swing_twist(R, axis)
    np.testing.assert_allclose(Rs, ref_swing, atol=1e-9)
    np.testing.assert_allclose(rotvec_to_rotmat(aa), Rs, atol=1e-9)
    # invariants: maps axis onto target; its own twist about the axis is zero
    au = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    np.testing.assert_allclose(
        np.einsum("nab,nb->na", Rs, au),
        target / np.linalg.norm(target, axis=1, keepdims=True),
        atol=1e-12,
    )
    _, tw = swing_twist(Rs, axis)
    np.testing.assert_allclose(tw, 0.0, atol=1e-9)
    # R = swing @ twist reconstructs R
    sw, ang = swing_twist(R, axis)
    np.testing.assert_allclose(sw @ rotvec_to_rotmat(au * ang[:, None]), R, atol=1e-9)
    # antiparallel and zero inputs stay finite rotations
    Ra, _ = swing_between(
        np.array([[0, 1.0, 0], [0, 0, 0.0]]), np.array([[0, -2.0, 0], [1, 0, 0.0]])
    )
    np.testing.assert_allclose(Ra[0] @ [0, 1, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(Ra[1], np.eye(3), atol=1e-12)


def test_rest_pose_comes_back(toy):
    kp = toy.keypoints(np.zeros(72), trans=[0.2, 0.0, 2.0], scale=0.9)[0]
    pose, s, t = kama(toy, kp, np.ones(26))
    np.testing.assert_allclose(pose, 0.0, atol=1e-9)
    assert s == pytest.approx(0.9)
    np.testing.assert_allclose(t, [0.2, 0.0, 2.0], atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_round_trip_twist_free_poses(toy, K, seed):
    rng = np.random.default_rng(seed)
    th = _pose(rng)
    trans, scale = rng.normal(size=3) + [0, 0, 3], rng.uniform(0.8, 1.2)
    kp = toy.keypoints(th, None, trans, scale)[0]
    r = K(kp, np.ones(26))
    assert r.scale == pytest.approx(scale, rel=0.02)
    err = np.linalg.norm(r.kp_model - kp, axis=1)
    assert err.mean() < 0.012 and err.max() < 0.04
    # the root and the limb joints come back (twist-free within limits)
    G_true = rotvec_to_rotmat(th)
    G_fit = rotvec_to_rotmat(r.pose_aa)
    for j in [0] + SEEN:
        d = np.rad2deg(np.arccos(np.clip((np.trace(G_true[j].T @ G_fit[j]) - 1) / 2, -1, 1)))
        assert d < 12.0, (SMPL_JOINTS[j], d)
    jt = toy.joints(th, None, trans, scale)[0]
    jf = toy.joints(r.pose_aa, None, r.trans, r.scale)[0]
    assert np.linalg.norm(jt - jf, axis=1).mean() < 0.02


def test_hinge_twist_recovers_hip_twist(toy):
    """A bent knee fixes the hip's twist (the plane of the leg); dropping it instead puts the
    knee's bend out of its hinge plane."""
    th = np.zeros((24, 3))
    th[J["l_hip"]] = [0.0, 0.5, 0.0]  # hip twist (about y)
    th[J["l_knee"]] = [1.0, 0.0, 0.0]  # knee flexion (about x)
    kp = toy.keypoints(th)[0]
    with_h = Kama(toy)(kp, np.ones(26))
    without = Kama(toy, hinge_twist=False)(kp, np.ones(26))
    assert abs(with_h.pose_aa[J["l_hip"], 1] - 0.5) < 0.05
    assert abs(with_h.pose_aa[J["l_knee"], 2]) < 0.05
    assert abs(without.pose_aa[J["l_hip"], 1]) < 0.05  # twist dropped, as in the paper
    assert abs(without.pose_aa[J["l_knee"], 2]) > 0.2  # ... and the knee pays for it


def test_missing_and_nan_keypoints_are_ignored(toy, K):
    rng = np.random.default_rng(7)
    th = _pose(rng)
    kp = toy.keypoints(th, None, [0, 0, 3.0])[0]
    conf = np.ones(26)
    kp_bad = kp.copy()
    for name in ("l_wrist", "l_elbow", "nose", "r_heel"):
        conf[H[name]] = 0.0
        kp_bad[H[name]] = 1e6  # garbage at zero confidence must not matter
    kp_bad[H["r_ear"]] = np.nan  # NaN with full confidence: treated as missing
    r = K(kp_bad, conf)
    assert np.isfinite(r.pose_aa).all() and np.isfinite(r.trans).all() and np.isfinite(r.scale)
    assert not r.determined[J["l_shoulder"]] and not r.determined[J["l_elbow"]]
    np.testing.assert_array_equal(r.pose_aa[J["l_elbow"]], 0.0)
    ok = conf > 0
    ok[H["r_ear"]] = False
    assert np.linalg.norm(r.kp_model[ok] - kp[ok], axis=1).mean() < 0.015
    # a missing hip set: the root follows the thorax; the whole torso missing: rest, finite
    c2 = np.ones(26)
    c2[[H["hip"], H["l_hip"], H["r_hip"]]] = 0
    r2 = K(kp, c2)
    assert np.isfinite(r2.pose_aa).all() and r2.determined[0]
    assert np.linalg.norm(r2.kp_model[c2 > 0] - kp[c2 > 0], axis=1).mean() < 0.03
    c2[[H["neck"], H["l_shoulder"], H["r_shoulder"]]] = 0
    r2 = K(kp, c2)
    assert np.isfinite(r2.pose_aa).all() and not r2.determined[0]
    # nothing at all: rest pose, unit scale, finite
    r3 = K(np.full((26, 3), np.nan), np.zeros(26))
    np.testing.assert_array_equal(r3.pose_aa, 0.0)
    assert r3.scale == 1.0 and np.isfinite(r3.trans).all()


def _open_body():
    from mocapd.daemon.errors import ModelError
    from mocapd.fitting import load_body_model

    try:
        return load_body_model("open")
    except ModelError as e:
        pytest.skip(f"open body not built: {e}")


@pytest.mark.parametrize("twist", [False, True])
def test_round_trip_on_the_open_body(twist):
    """The shipped open body: KAMA gets within a centimetre or two, the refinement drives the
    keypoint error to ~0; twist-free limb poses come back joint for joint."""
    from mocapd.fitting.refine import FitState, FrameData, Refiner

    body = _open_body()
    K = Kama(body)
    ref = Refiner(body, kin=K.kin)
    rng = np.random.default_rng(11)
    for _ in range(2):
        th = sample_limited_poses(1, rng, frac=0.6, twist=twist, joints=None if twist else SEEN)[0]
        th[0] = rng.normal(size=3)
        trans = np.array([0.0, 0.2, 3.0])
        kp = body.keypoints(th, None, trans)[0]
        r = K(kp, np.ones(26))
        assert np.linalg.norm(r.kp_model - kp, axis=1).mean() < (0.025 if twist else 0.012)
        s, _ = ref.solve_lm(
            FitState(r.pose_aa, np.zeros(10), r.scale, r.trans), FrameData(kp, np.ones(26)), 20
        )
        kf = body.keypoints(s.theta, s.betas, s.trans, s.scale)[0]
        assert np.linalg.norm(kf - kp, axis=1).mean() < 1.5e-3
        if not twist:
            jt = body.joints(th, None, trans)[0]
            jf = body.joints(s.theta, s.betas, s.trans, s.scale)[0]
            assert np.linalg.norm(jt - jf, axis=1).mean() < 0.006  # all 24 joints


def test_kama_with_degenerate_rigid_sets_turns_with_the_world(toy):
    """A foot (or head, pelvis, thorax) set with only two points left gives one direction,
    not a rotation: the turn about it comes from the chain root above (pelvis for the feet,
    thorax for the head, each other for those two), so the same keypoints in turned axes
    (two calibrations of one rig) give the same body, turned; the fused kernel and the
    reference agree. (The swing from the rest pose in the keypoints' own axes gave feet
    1-7 cm and up to 4 rad apart.)"""
    k = Kama(toy)
    rng = np.random.default_rng(4)
    sets = {"l_foot": [H["l_heel"], H["l_small_toe"]], "r_foot": [H["r_ankle"], H["r_small_toe"]],
            "head": [H["l_eye"], H["r_eye"], H["l_ear"], H["r_ear"]], "pelvis": [H["hip"], H["l_hip"]],
            "thorax": [H["neck"], H["l_shoulder"]]}  # fmt: skip
    for name, drop in sets.items():
        for _ in range(5):
            th = _pose(rng, twist=True)
            X = toy.keypoints(th.reshape(1, 72))[0] + rng.normal(scale=0.01, size=(26, 3))
            c = np.ones(26)
            c[drop] = 0.0
            Q = rotvec_to_rotmat(rng.normal(size=3))
            a, b = k(X, c), k(X @ Q.T, c)
            ja = toy.joints(a.pose_aa.reshape(1, 72), None, a.trans[None], a.scale)[0]
            jb = toy.joints(b.pose_aa.reshape(1, 72), None, b.trans[None], b.scale)[0]
            np.testing.assert_allclose(jb, ja @ Q.T, atol=1e-9, err_msg=name)
            np.testing.assert_allclose(b.pose_aa[1:], a.pose_aa[1:], atol=1e-7, err_msg=name)
            r = k.call_reference(X, c)
            np.testing.assert_allclose(a.pose_aa, r.pose_aa, atol=1e-9, err_msg=name)


def test_a_body_whose_rest_bone_has_no_length_fits_finite(toy):
    """A body model whose thigh's two rest keypoints coincide (the knee's regressor row the
    hip's): the hinge twist's rest bone has no direction. KAMA gives a finite pose, fused
    and reference alike (numba's float division raised ZeroDivisionError out of the fit)."""
    from mocapd.fitting.body_model import BodyModel

    a = toy.to_arrays()
    kreg = a["kp_regressor"].copy()
    kreg[H["l_knee"]] = kreg[H["l_hip"]]
    body = BodyModel(a["v_template"], a["shapedirs"], a["J_regressor"], a["weights"],
                     a["parents"], a["faces"], kreg, name="flat-thigh")  # fmt: skip
    th = np.zeros((24, 3))
    th[[J["l_knee"], J["r_knee"]], 0] = 0.8  # bent knees: the hinge twist is used
    X = toy.keypoints(th.reshape(1, 72), None, [0.0, 0.0, 3.0])[0]
    k = Kama(body)
    for r in (k(X, np.ones(26)), k.call_reference(X, np.ones(26))):
        assert np.isfinite(r.pose_aa).all() and np.isfinite(r.trans).all() and np.isfinite(r.scale)


@pytest.mark.parametrize(
    "args,msg",
    [
        (dict(betas=np.r_[np.zeros(10), 0.5]), r"11 betas given, the model has 10 \(the extra ones must be 0\)"),
        (dict(betas=np.ones((2, 10))), r"betas must be \(B,\), got \(2, 10\)"),
        (dict(betas=np.r_[np.zeros(9), np.nan]), r"betas hold NaN or inf"),
        (dict(kp3d=np.zeros((2, 26, 3))), r"kp3d must be \(26, 3\), got \(2, 26, 3\)"),
        (dict(conf=1.0), r"conf must be \(26,\), got \(\)"),
    ],
    ids=["extra-betas", "per-frame-betas", "nan-betas", "kp3d-2-frames", "conf-scalar"],
)
def test_kama_refuses_what_the_body_model_would(toy, args, msg):
    """kama(): betas the body model refuses (non-zero beyond its B, one per frame, NaN) were
    used silently (dropped, the first row, a NaN pose), so ``body.keypoints(pose, betas, ...)``
    did not reproduce the fit or raised; a wrong kp3d / conf shape was numpy's 'cannot
    reshape'."""
    a = dict(kp3d=toy.rest_keypoints(), conf=np.ones(26), betas=None)
    a.update(args)
    with pytest.raises(ValueError, match=msg):
        kama(toy, a["kp3d"], a["conf"], a["betas"])
    aa, s, t = kama(toy, toy.rest_keypoints(), np.ones(26), np.r_[np.ones(3), np.zeros(9)])  # zero extras: fine
    assert np.isfinite(aa).all() and s > 0


def _face_mirrored(toy, yaw_head=0.0):
    """A standing pose (head turned yaw_head rad about its own up axis) with the head top
    missing and the face mixed up left for right (eyes and ears swapped), as two views
    triangulate it on the Pose2Sim demo."""
    th = np.zeros((24, 3))
    th[0] = (0.0, 0.4, 0.0)
    th[J["head"]] = (0.0, yaw_head, 0.0)
    kp = toy.keypoints(th.reshape(1, 72), None, [0, 0, 3.0])[0]
    conf = np.ones(26)
    conf[H["head"]] = 0.0
    mir = kp.copy()
    for a, b in (("l_eye", "r_eye"), ("l_ear", "r_ear")):
        mir[[H[a], H[b]]] = kp[[H[b], H[a]]]
    return kp, mir, conf


def test_mirrored_face_without_head_top_keeps_the_head_upright(toy, K):
    """Without the head top the face (nose, eyes, ears: nearly one plane) fits a head turned
    upside down as well as the real one; a face mixed up left for right gave KAMA's head a
    160-180 deg local rotation. Such a head-set fit (its up more than 90 deg from the
    thorax's) is not used: the head keeps its parent's orientation, undetermined."""
    twin = Kama(toy, warm=False)
    twin.set_numpy(True)  # the compiled kernel's plain-Python twin
    _, mir, conf = _face_mirrored(toy)
    rs = [k(mir, conf) for k in (K, K.call_reference, twin)]
    for r in rs:
        assert np.degrees(np.linalg.norm(r.pose_aa[J["head"]])) < 1e-6
        assert not r.determined[J["head"]]
        assert r.determined[J["neck"]]
        np.testing.assert_allclose(r.pose_aa, rs[0].pose_aa, atol=1e-9)
    # a real head turn without the head top is still followed
    kp, _, conf = _face_mirrored(toy, yaw_head=1.2)
    for k in (K, K.call_reference, twin):
        r = k(kp, conf)
        assert r.determined[J["head"]]
        assert np.degrees(np.linalg.norm(r.pose_aa[J["head"]])) == pytest.approx(68.8, abs=3)
    # with the head top the face set is used as it is (nothing to decide between)
    _, mir, conf = _face_mirrored(toy)
    conf[H["head"]] = 1.0
    assert K(mir, conf).determined[J["head"]]
