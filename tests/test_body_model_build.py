"""The numpy steps of tools/build_open_body.py: bone -> SMPL weight mapping and T-pose re-posing."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.fitting.toy_body import make_toy_body
from mocapd.fitting.types import SMPL_JOINTS, SMPL_PARENTS
from tests.scripts import load_script

J = {n: i for i, n in enumerate(SMPL_JOINTS)}


@pytest.fixture(scope="module")
def build():
    return load_script("tools/build_open_body.py", "build_open_body")


def test_map_weights(build):
    names = (
        ["Root"] + list(build.SMPL_FROM_BONE.values()) + ["index_01_l", "thumb_02_r", "breast_l"]
    )
    parents = (
        [-1] + [0] * 24 + [names.index("hand_l"), names.index("hand_r"), names.index("spine_03")]
    )
    nb = len(names)
    d = {
        "bone_labels": np.array(names),
        "bone_parents": np.array(parents),
        "vertex_bone_indices": np.stack([np.arange(nb), np.zeros(nb, int)], 1),
        "vertex_bone_weights": np.stack([np.ones(nb), np.zeros(nb)], 1),
    }
    W, joint_bone = build.map_weights(d, SMPL_JOINTS, SMPL_PARENTS)
    assert [names[b] for b in joint_bone] == [build.SMPL_FROM_BONE[n] for n in SMPL_JOINTS]
    owner = W.argmax(1)
    np.testing.assert_allclose(W.sum(1), 1.0)
    assert owner[0] == J["pelvis"]  # Root -> nearest mapped ancestor (none): pelvis
    assert owner[names.index("upperarm_l")] == J["l_shoulder"]
    assert owner[names.index("hand_l")] == J["l_wrist"]
    assert owner[names.index("middle_01_l")] == J["l_hand"]  # finger bones -> hand joint
    assert owner[names.index("index_01_l")] == J["l_hand"]
    assert owner[names.index("thumb_02_r")] == J["r_hand"]
    assert owner[names.index("breast_l")] == J["spine3"]  # other bones -> mapped ancestor


def test_repose_recovers_t_pose(build):
    toy = make_toy_body()
    a_pose = np.zeros((24, 3))
    a_pose[J["l_shoulder"]] = [0, 0, -0.8]  # arms ~46 deg below horizontal
    a_pose[J["r_shoulder"]] = [0, 0, 0.8]
    a_pose[J["l_elbow"]] = [0, 0.3, 0]
    a_pose[J["l_hip"]] = [0, 0, 0.15]  # legs apart
    a_pose[J["r_hip"]] = [0, 0, -0.15]
    verts = toy.vertices(a_pose) + [0.0, 0.3, 0.0]
    joints = toy.joints(a_pose) + [0.0, 0.3, 0.0]
    vt, jt = build.repose(verts, joints, toy.weights, SMPL_PARENTS, J)
    jt = jt[0]
    rest = toy.rest_joints() - toy.rest_joints()[0]
    np.testing.assert_allclose(jt[0], 0.0, atol=1e-12)  # pelvis at the origin
    for side, s in (("l", 1.0), ("r", -1.0)):  # arm segments along +-x
        for a, b in (("shoulder", "elbow"), ("elbow", "wrist"), ("wrist", "hand")):
            d = jt[J[f"{side}_{b}"]] - jt[J[f"{side}_{a}"]]
            np.testing.assert_allclose(d / np.linalg.norm(d), [s, 0, 0], atol=1e-9)
        d = jt[J[f"{side}_ankle"]] - jt[J[f"{side}_hip"]]  # legs vertical
        np.testing.assert_allclose(d / np.linalg.norm(d), [0, -1, 0], atol=1e-9)
    # bone lengths kept; torso and head untouched
    for j in range(1, 24):
        p = SMPL_PARENTS[j]
        assert np.linalg.norm(jt[j] - jt[p]) == pytest.approx(np.linalg.norm(rest[j] - rest[p]))
    torso = [J[n] for n in ("spine1", "spine2", "spine3", "neck", "head", "l_collar", "l_shoulder")]
    np.testing.assert_allclose(jt[torso], rest[torso], atol=1e-9)
    # rigid skin of the torso comes back exactly; the whole skin stays close
    v_rest = toy.v_template - toy.rest_joints()[0]
    still = [J[n] for n in ("pelvis", "spine1", "spine2", "spine3", "neck", "head", "l_collar")]
    torso_skin = toy.weights[:, still].sum(1) > 1 - 1e-12
    assert torso_skin.sum() > 50
    np.testing.assert_allclose(vt[0][torso_skin], v_rest[torso_skin], atol=1e-9)
    assert np.abs(vt[0] - v_rest).max() < 0.08
