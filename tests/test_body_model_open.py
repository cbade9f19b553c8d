"""The shipped open body (models/open_body.npz): layout, rest pose, SMPL pose meaning, shape space."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mocapd.fitting import load_body_model
from mocapd.fitting.body_model import OPEN_BODY_PATH
from mocapd.fitting.types import HALPE_INDEX as H
from mocapd.fitting.types import SMPL_JOINTS, SMPL_PARENTS

J = {n: i for i, n in enumerate(SMPL_JOINTS)}


@pytest.fixture(scope="module")
def body():
    return load_body_model("open")


def test_file_layout_and_size():
    assert OPEN_BODY_PATH.stat().st_size < 6e6
    with np.load(OPEN_BODY_PATH, allow_pickle=False) as z:
        assert str(z["kind"]) == "mocapd-body-model" and str(z["name"]) == "open"
        for k in ("v_template", "shapedirs", "J_regressor", "weights", "kp_regressor"):
            assert z[k].dtype == np.float32, k
        assert "posedirs" not in z.files
        prov = json.loads(str(z["provenance"]))
        assert prov["wheel"] == "anny-0.6.2-py3-none-any.whl" and len(prov["wheel_sha256"]) == 64
        assert "CC0" in str(z["licence"])


def test_arrays(body):
    V = body.n_vertices
    assert V > 10000 and body.n_betas == 10 and body.posedirs is None
    assert body.shapedirs.shape == (V, 3, 10)
    assert body.J_regressor.shape == (24, V) and body.kp_regressor.shape == (26, V)
    np.testing.assert_array_equal(body.parents, SMPL_PARENTS)
    np.testing.assert_allclose(body.weights.sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(body.J_regressor.sum(1), 1.0, atol=1e-4)
    np.testing.assert_allclose(body.kp_regressor.sum(1), 1.0, atol=1e-4)
    assert body.faces.max() < V and len(body.faces) > 2 * V - 100


def test_zero_pose_is_smpl_t_pose(body):
    j = body.rest_joints()
    k = body.rest_keypoints()
    np.testing.assert_allclose(j[J["pelvis"]], 0.0, atol=1e-6)  # pelvis at the origin
    # y up: head above neck above pelvis above knees above ankles
    assert j[J["head"], 1] > j[J["neck"], 1] > j[J["spine3"], 1] > 0 > j[J["l_knee"], 1]
    assert j[J["l_knee"], 1] > j[J["l_ankle"], 1]
    assert k[H["head"], 1] > k[H["nose"], 1] > k[H["neck"], 1]
    # facing +z: nose, eyes and toes in front of the head / ankles; heels behind
    assert k[H["nose"], 2] > j[J["head"], 2] + 0.05
    assert k[H["l_big_toe"], 2] > k[H["l_ankle"], 2] + 0.08 > k[H["l_heel"], 2] + 0.08
    # body's left is +x; arms horizontal along +-x (T-pose)
    for side, s in (("l", 1.0), ("r", -1.0)):
        assert s * k[H[f"{side}_eye"], 0] > 0.01 and s * k[H[f"{side}_ear"], 0] > 0.05
        chain = [J[f"{side}_shoulder"], J[f"{side}_elbow"], J[f"{side}_wrist"], J[f"{side}_hand"]]
        assert np.all(s * np.diff(j[chain, 0]) > 0.05)
        np.testing.assert_allclose(j[chain, 1], j[chain[0], 1], atol=0.01)
        np.testing.assert_allclose(j[chain, 2], j[chain[0], 2], atol=0.01)
        # legs straight down
        np.testing.assert_allclose(
            j[J[f"{side}_ankle"], [0, 2]], j[J[f"{side}_hip"], [0, 2]], atol=0.01
        )
    # symmetric
    np.testing.assert_allclose(j[J["l_wrist"]] * [-1, 1, 1], j[J["r_wrist"]], atol=2e-3)


def test_keypoints_o_joints_equal_skinned_regressor(body):
    rng = np.random.default_rng(0)
    poses = rng.normal(scale=0.4, size=(3, 72))
    betas = rng.normal(size=(3, 10))
    kp = body.keypoints(poses, betas, trans=[0.2, 0.0, 3.0], scale=1.05)
    v = body.vertices(poses, betas, trans=[0.2, 0.0, 3.0], scale=1.05)
    np.testing.assert_allclose(kp, np.einsum("kv,tvc->tkc", body.kp_regressor, v), atol=1e-9)
    assert body.kp_pairs.kp_index.size < 26 * 8


def test_smpl_pose_meaning(body):
    rest = body.rest_joints()

    def posed(**rot):
        p = np.zeros((24, 3))
        for name, aa in rot.items():
            p[J[name]] = aa
        return body.joints(p)[0]

    # +z about l_shoulder lifts the left arm; -z about r_shoulder lifts the right arm
    assert posed(l_shoulder=[0, 0, 0.7])[J["l_wrist"], 1] > rest[J["l_wrist"], 1] + 0.2
    assert posed(r_shoulder=[0, 0, -0.7])[J["r_wrist"], 1] > rest[J["r_wrist"], 1] + 0.2
    # l_elbow 90 deg about -y: the forearm turns from +x to +z (forward), length kept
    p = posed(l_elbow=[0, -np.pi / 2, 0])
    fore = rest[J["l_wrist"]] - rest[J["l_elbow"]]
    np.testing.assert_allclose(p[J["l_wrist"]] - p[J["l_elbow"]],
                               [-fore[2], fore[1], fore[0]], atol=1e-9)  # fmt: skip
    assert p[J["l_wrist"], 2] > rest[J["l_elbow"], 2] + 0.2
    # knee flexion is +x: the shin swings backward (-z)
    p = posed(l_knee=[np.pi / 2, 0, 0])
    assert p[J["l_ankle"], 2] < p[J["l_knee"], 2] - 0.3
    # hip flexion is -x: the thigh swings forward
    assert posed(l_hip=[-np.pi / 2, 0, 0])[J["l_knee"], 2] > 0.3
    # the skin follows: wrist keypoint near the wrist joint after the elbow bend
    pose = np.zeros((24, 3))
    pose[J["l_elbow"]] = [0, -np.pi / 2, 0]
    kp = body.keypoints(pose)[0]
    assert np.linalg.norm(kp[H["l_wrist"]] - body.joints(pose)[0, J["l_wrist"]]) < 0.04


def test_shape_space(body):
    s0 = body.stature_m()
    assert 1.6 < s0 < 1.8
    assert body.stature_m(np.array([2.0])) > s0 + 0.1  # beta 0: taller
    assert body.stature_m(np.array([-2.0])) < s0 - 0.1
    # joints move with shape
    assert body.rest_joints(np.array([2.0]))[J["head"], 1] > body.rest_joints()[J["head"], 1] + 0.05
    # every component changes the mesh
    for b in range(10):
        e = np.zeros(10)
        e[b] = 1.0
        assert np.abs(body.shaped_vertices(e) - body.v_template).max() > 1e-3


def test_anatomical_lengths(body):
    bl = body.bone_lengths()
    assert 0.22 < bl[J["l_elbow"]] < 0.36  # upper arm
    assert 0.20 < bl[J["l_wrist"]] < 0.32  # forearm
    assert 0.35 < bl[J["l_knee"]] < 0.5  # thigh
    assert 0.35 < bl[J["l_ankle"]] < 0.5  # shin
    k = body.rest_keypoints()
    shoulder_w = np.linalg.norm(k[H["l_shoulder"]] - k[H["r_shoulder"]])
    assert 0.28 < shoulder_w < 0.45


def test_batch_shapes(body):
    assert body.keypoints(np.zeros((5, 72)), np.zeros(10)).shape == (5, 26, 3)
    assert body.joints(np.zeros(72)).shape == (1, 24, 3)
    assert body.global_transforms(np.zeros((2, 24, 3))).shape == (2, 24, 4, 4)
    assert body.rest_keypoints(np.zeros(10)).shape == (26, 3)
