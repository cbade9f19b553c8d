"""BodyModel forward passes on the procedural toy body: LBS, O(joints) keypoints, shapes, i/o."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.daemon.errors import ModelError
from mocapd.fitting import load_body_model
from mocapd.fitting.body_model import BodyModel, save_body_model
from mocapd.fitting.rotations import rotvec_to_rotmat
from mocapd.fitting.toy_body import make_toy_body
from mocapd.fitting.types import HALPE_INDEX as H
from mocapd.fitting.types import SMPL_JOINTS

J = {n: i for i, n in enumerate(SMPL_JOINTS)}


@pytest.fixture(scope="module")
def toy_pd():
    return make_toy_body(posedirs=True)


def _rand(seed, T=4):
    rng = np.random.default_rng(seed)
    return rng.normal(scale=0.5, size=(T, 72)), rng.normal(size=10)


def _lbs_reference(m: BodyModel, pose72, betas):
    """Naive per-vertex LBS, written independently of BodyModel (one pose)."""
    b = np.zeros(m.n_betas)
    b[: len(betas)] = betas
    v = m.v_template + m.shapedirs @ b
    Jr = m.J_regressor @ v
    R = [rotvec_to_rotmat(pose72[3 * j : 3 * j + 3]) for j in range(24)]
    if m.posedirs is not None:
        pf = np.concatenate([(R[j] - np.eye(3)).ravel() for j in range(1, 24)])
        v = v + m.posedirs @ pf
    Gs = []
    for j in range(24):
        L = np.eye(4)
        L[:3, :3] = R[j]
        L[:3, 3] = Jr[j] - (Jr[m.parents[j]] if j else 0)
        Gs.append(L if j == 0 else Gs[m.parents[j]] @ L)
    out = np.zeros_like(v)
    for i in range(len(v)):
        M = sum(m.weights[i, j] * Gs[j] for j in range(24))
        out[i] = (M @ np.append(v[i], 1.0))[:3] - sum(
            m.weights[i, j] * (Gs[j][:3, :3] @ Jr[j]) for j in range(24)
        )
    return out


@pytest.mark.parametrize("posedirs", [False, True])
def test_vertices_match_naive_lbs(posedirs, toy, toy_pd):
    m = toy_pd if posedirs else toy
    poses, betas = _rand(1, T=1)
    got = m.vertices(poses[0], betas)[0]
    ref = _lbs_reference(m, poses[0], betas)
    np.testing.assert_allclose(got, ref, atol=1e-12)


@pytest.mark.parametrize("posedirs", [False, True])
def test_keypoints_equal_regressor_on_skinned_vertices(posedirs, toy, toy_pd):
    m = toy_pd if posedirs else toy
    poses, betas = _rand(2)
    trans = np.array([[0.1, -0.2, 3.0]] * 4)
    scale = np.array([1.0, 0.9, 1.1, 1.2])
    kp = m.keypoints(poses, betas, trans, scale)
    v = m.vertices(poses, betas, trans, scale)
    np.testing.assert_allclose(kp, np.einsum("kv,tvc->tkc", m.kp_regressor, v), atol=1e-9)
    # per-frame betas too
    bt = np.random.default_rng(3).normal(size=(4, 10))
    kp = m.keypoints(poses, bt)
    v = m.vertices(poses, bt)
    np.testing.assert_allclose(kp, np.einsum("kv,tvc->tkc", m.kp_regressor, v), atol=1e-9)


def test_keypoints_are_o_joints(toy):
    """The keypoint pass touches only (keypoint, joint) pairs, never the vertices."""
    pr = toy.kp_pairs
    assert pr.kp_index.size < 26 * 4
    assert pr.p_template.shape == (pr.kp_index.size, 3)
    np.testing.assert_allclose(pr.scatter @ pr.c, 1.0, atol=1e-12)  # weights per kp sum to 1


def test_joints_and_transforms(toy):
    poses, betas = _rand(4)
    Jp = toy.joints(poses, betas, trans=[1.0, 2.0, 3.0], scale=2.0)
    G = toy.global_transforms(poses, betas, trans=[1.0, 2.0, 3.0], scale=2.0)
    assert Jp.shape == (4, 24, 3) and G.shape == (4, 24, 4, 4)
    np.testing.assert_allclose(G[..., :3, 3], Jp)
    np.testing.assert_allclose(G[..., :3, :3] @ np.swapaxes(G[..., :3, :3], -1, -2),
                               np.broadcast_to(np.eye(3), (4, 24, 3, 3)), atol=1e-12)  # fmt: skip
    # zero pose: joints are the rest joints
    np.testing.assert_allclose(toy.joints(np.zeros(72), betas)[0], toy.rest_joints(betas))
    # bone lengths are pose invariant
    Jp1 = toy.joints(poses, betas)
    for j in range(1, 24):
        d = np.linalg.norm(Jp1[:, j] - Jp1[:, toy.parents[j]], axis=-1)
        np.testing.assert_allclose(d, toy.bone_lengths(betas)[j], atol=1e-12)


def test_elbow_90_degrees_moves_wrist(toy):
    rest = toy.rest_joints()
    pose = np.zeros((24, 3))
    pose[J["l_elbow"]] = [0.0, -np.pi / 2, 0.0]  # about -y: +x forearm turns to +z (forward)
    Jp = toy.joints(pose)[0]
    fore = np.linalg.norm(rest[J["l_wrist"]] - rest[J["l_elbow"]])
    np.testing.assert_allclose(Jp[J["l_wrist"]] - Jp[J["l_elbow"]],
                               rotvec_to_rotmat([0, -np.pi / 2, 0]) @ (rest[20] - rest[18]),
                               atol=1e-12)  # fmt: skip
    assert Jp[J["l_wrist"], 2] - Jp[J["l_elbow"], 2] > 0.9 * fore
    np.testing.assert_allclose(Jp[J["l_elbow"]], rest[J["l_elbow"]], atol=1e-12)


def test_shoulder_z_rotation_lifts_left_arm(toy):
    pose = np.zeros((24, 3))
    pose[J["l_shoulder"]] = [0.0, 0.0, 0.8]
    Jp = toy.joints(pose)[0]
    assert Jp[J["l_wrist"], 1] > toy.rest_joints()[J["l_wrist"], 1] + 0.2


def test_shapes_and_single_pose(toy):
    assert toy.keypoints(np.zeros(72)).shape == (1, 26, 3)
    assert toy.keypoints(np.zeros((24, 3))).shape == (1, 26, 3)
    assert toy.keypoints(np.zeros((7, 24, 3)), betas=np.zeros(3)).shape == (7, 26, 3)
    assert toy.vertices(np.zeros((2, 72))).shape == (2, toy.n_vertices, 3)
    assert toy.rest_keypoints().shape == (26, 3)
    with pytest.raises(ValueError):
        toy.keypoints(np.zeros(71))
    with pytest.raises(ValueError, match="11 betas given, the model has 10"):
        toy.keypoints(np.zeros(72), betas=np.r_[np.zeros(10), 0.5])


@pytest.mark.parametrize("n_betas", [4, 10])
def test_longer_betas_with_zero_extras(n_betas):
    """Betas beyond the model's B are accepted when they are 0 (a 10-wide consumer of a
    4-beta model's poses, zero-padded), and equal the model's own; non-zero ones are refused."""
    m = make_toy_body(n_betas=n_betas)
    poses, b10 = _rand(3)
    own = b10[:n_betas]
    padded = np.r_[own, np.zeros(6)]
    for f in ("keypoints", "joints", "vertices"):
        np.testing.assert_allclose(getattr(m, f)(poses, padded), getattr(m, f)(poses, own), atol=1e-12)
    np.testing.assert_allclose(m.keypoints(poses, np.tile(padded, (len(poses), 1))), m.keypoints(poses, own), atol=1e-12)
    np.testing.assert_allclose(m.rest_joints(padded), m.rest_joints(own), atol=1e-12)
    bad = padded.copy()
    bad[-1] = 1e-3
    with pytest.raises(ValueError, match=f"{n_betas + 6} betas given, the model has {n_betas}"):
        m.keypoints(poses, bad)


def test_betas_change_height(toy):
    assert toy.stature_m(np.array([2.0])) > toy.stature_m() + 0.05
    assert toy.stature_m(np.array([-2.0])) < toy.stature_m() - 0.05
    kp0 = toy.rest_keypoints()
    kp1 = toy.rest_keypoints(np.array([2.0]))
    assert kp1[H["head"], 1] > kp0[H["head"], 1]
    assert toy.keypoint_bone_lengths().shape == (25,)


def test_save_load_round_trip(tmp_path, toy_pd):
    path = save_body_model(toy_pd, tmp_path / "toy.npz", dtype=np.float64)
    m = load_body_model(path)
    assert m.name == "toy" and m.posedirs is not None
    poses, betas = _rand(5)
    np.testing.assert_allclose(m.keypoints(poses, betas), toy_pd.keypoints(poses, betas))
    with np.load(path, allow_pickle=False) as z:
        assert str(z["kind"]) == "mocapd-body-model"


def test_load_errors(tmp_path):
    with pytest.raises(ModelError):
        load_body_model(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, foo=np.zeros(3))
    with pytest.raises(ModelError):
        load_body_model(bad)
    obj = tmp_path / "obj.npz"
    np.savez(obj, kind=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ModelError, match="pickled"):
        load_body_model(obj)


@pytest.mark.parametrize("empty", ["", "  "])
def test_an_empty_body_path_is_named_as_such(empty):
    """``--body ""`` (an unset variable in a script) was the working directory: ".: cannot read
    the body model file ([Errno 21] Is a directory: '.')"."""
    with pytest.raises(ModelError, match=r'body model: an empty path \("open" = the shipped body'):
        load_body_model(empty)


def test_corrupt_and_incomplete_files(tmp_path, toy):
    """A truncated npz and a body npz without kp_regressor: ModelError naming the file (and
    the array), not zipfile's BadZipFile or a KeyError."""
    good = save_body_model(toy, tmp_path / "toy.npz")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:3000])
    with pytest.raises(ModelError, match=r"cut\.npz: not a readable npz file"):
        load_body_model(cut)
    with np.load(good) as z:
        d = {k: z[k] for k in z.files if k != "kp_regressor"}
    np.savez(tmp_path / "nokp.npz", **d)
    with pytest.raises(ModelError, match=r"nokp\.npz: mocapd body model without kp_regressor"):
        load_body_model(tmp_path / "nokp.npz")
    d = toy.to_arrays()
    d["parents"] = d["parents"].copy()
    d["parents"][5] = -3  # not the root, yet no parent
    np.savez(tmp_path / "par.npz", **d)
    with pytest.raises(ModelError, match=r"par\.npz: .*parents must be topologically ordered"):
        load_body_model(tmp_path / "par.npz")


@pytest.mark.parametrize("bad", ["flat", "no-betas"])
def test_bad_shapedirs_in_constructor(toy, bad):
    V = toy.n_vertices
    sd = np.zeros((3 * V + 3, 4)) if bad == "flat" else np.zeros((V, 3, 0))
    with pytest.raises(ModelError, match="shapedirs"):
        BodyModel(toy.v_template, sd, toy.J_regressor, toy.weights, toy.parents, toy.faces,
                  toy.kp_regressor)  # fmt: skip


def test_a_model_without_vertices_is_refused_naming_v_template(tmp_path, toy):
    """V = 0 (every per-vertex array empty): refused as such, not with numpy's "cannot
    reshape array of size 0" from the blend shapes."""
    d = toy.to_arrays()
    d.update(v_template=np.zeros((0, 3)), shapedirs=np.zeros((0, 3, 10)),
             J_regressor=np.zeros((24, 0)), weights=np.zeros((0, 24)),
             faces=np.zeros((0, 3), np.int64), kp_regressor=np.zeros((26, 0)))  # fmt: skip
    np.savez(tmp_path / "empty.npz", **d)
    with pytest.raises(ModelError, match=r"empty\.npz: body model 'toy': v_template has no vertices"):
        load_body_model(tmp_path / "empty.npz")


def test_global_transforms_reproduce_skinning(toy):
    """vertex = sum_j w_j (R_j s (v - J_j) + T_j) with the returned world transforms."""
    poses, betas = _rand(6, T=2)
    s, t = np.array([1.2, 0.8]), np.array([[0.5, 0.0, 2.0], [0.0, 1.0, 0.0]])
    M = toy.global_transforms(poses, betas, t, s)
    Jr = toy.rest_joints(betas)
    v = toy.shaped_vertices(betas)
    local = s[:, None, None, None] * (v[None, :, None, :] - Jr[None, None])  # (T, V, 24, 3)
    per_joint = np.einsum("tjab,tvjb->tvja", M[..., :3, :3], local) + M[:, None, :, :3, 3]
    ref = np.einsum("vj,tvja->tva", toy.weights, per_joint)
    np.testing.assert_allclose(toy.vertices(poses, betas, t, s), ref, atol=1e-12)


def test_one_shape_helpers_refuse_per_frame_betas(toy):
    """stature_m / bone_lengths / rest_keypoints take one shape: (T, B) betas gave a silently
    wrong stature (the spread of vertex 1 over the frames) and an IndexError."""
    b = np.ones((3, 10))
    for f in ("stature_m", "bone_lengths", "rest_keypoints", "keypoint_bone_lengths"):
        with pytest.raises(ValueError, match=r"one shape: betas \(B,\), got \(3, 10\)"):
            getattr(toy, f)(b)
    assert toy.stature_m(b[:1]) == toy.stature_m(b[0])  # (1, B) is one shape


@pytest.mark.parametrize(
    "kw,msg",
    [
        (dict(betas=1.0), r"betas must be \(B,\) or \(T, B\), got \(\)"),
        (dict(betas=np.zeros((1, 1, 10))), r"betas must be \(B,\) or \(T, B\), got \(1, 1, 10\)"),
        (dict(trans=np.zeros((2, 3))), r"trans must be \(3,\) or \(T, 3\) with T = 4, got \(2, 3\)"),
        (dict(trans=np.zeros(4)), r"trans must be \(3,\) or \(T, 3\) with T = 4, got \(4,\)"),
        (dict(scale=np.ones(3)), r"scale must be a number or \(T,\) with T = 4, got \(3,\)"),
        (dict(scale=0.0), r"scale must be > 0, got 0"),
        (dict(scale=np.array([1.0, 1.0, -1.0, 1.0])), r"scale must be > 0, got -1 \(frame 2\)"),
        (dict(scale=np.nan), r"scale holds NaN or inf"),
        (dict(trans=np.array([0.0, np.inf, 0.0])), r"trans holds NaN or inf"),
        (dict(betas=np.r_[np.zeros(9), np.nan]), r"betas hold NaN or inf"),
        (dict(poses=np.where(np.arange(4)[:, None] == 2, np.nan, np.zeros((4, 72)))),
         r"poses hold NaN or inf \(first at frame 2\)"),
    ],
    ids=["betas-scalar", "betas-3d", "trans-T", "trans-1d", "scale-T", "scale-0", "scale-neg",
         "scale-nan", "trans-inf", "betas-nan", "poses-nan"],  # fmt: skip
)
def test_odd_arguments_are_refused_naming_them(toy, kw, msg):
    """Every forward pass refuses them with a ValueError naming the argument: numpy's
    IndexError / broadcast / einsum messages before, and a mirrored (scale < 0), collapsed
    (scale 0) or NaN body returned silently."""
    args = dict(poses=np.zeros((4, 72)), betas=None, trans=None, scale=None)
    args.update(kw)
    for f in ("keypoints", "joints", "vertices", "global_transforms"):
        with pytest.raises(ValueError, match=msg):
            getattr(toy, f)(args["poses"], args["betas"], args["trans"], args["scale"])


def test_many_frames_of_vertices_and_keypoints_in_bounded_memory(toy):
    """vertices() of T frames held ~8x its output at once ((T, V, 3, 4) blended transforms: a
    10k-frame take of the open body needed ~25 GB), keypoints() ~a hundred times its output
    (1e5 frames of the open body: 2.7 GB for a 62 MB result); now in chunks of frames: the
    same values, a bounded amount beyond the output."""
    import tracemalloc

    rng = np.random.default_rng(0)
    T = 20000
    poses = rng.normal(scale=0.4, size=(T, 72))
    betas = rng.normal(size=(T, 10))
    trans, scale = rng.normal(size=(T, 3)), 1.0 + 0.1 * rng.random(T)
    Tv = 4000
    tracemalloc.start()
    try:
        v = toy.vertices(poses[:Tv], betas[:Tv], trans[:Tv], scale[:Tv])
        _, peak_v = tracemalloc.get_traced_memory()
        del v
        tracemalloc.reset_peak()
        k = toy.keypoints(poses, betas, trans, scale)
        _, peak_k = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    out_v = Tv * toy.n_vertices * 3 * 8
    assert peak_v < out_v + 50e6, (peak_v, out_v)  # (was 640 MB for 77 MB)
    assert peak_k < k.nbytes + 50e6, (peak_k, k.nbytes)  # (was ~240 MB for 12 MB)
    for i in (0, 777, Tv - 1):
        np.testing.assert_allclose(toy.vertices(poses[i], betas[i], trans[i], scale[i])[0],
                                   toy.vertices(poses[:Tv], betas[:Tv], trans[:Tv], scale[:Tv])[i], atol=1e-12)  # fmt: skip
    for i in (0, 777, 12345, T - 1):
        np.testing.assert_allclose(toy.keypoints(poses[i], betas[i], trans[i], scale[i])[0], k[i], atol=1e-12)
