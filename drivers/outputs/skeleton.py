"""Skeleton helpers shared by the animation outputs (VMC, BVH): global rotations,
rest offsets recovered from a posed BodyPose, and frame conversions.

A BodyPose holds local rotations ``pose_aa`` and posed joints ``joints_m``
(= scale * model joints + trans). Since J_i - J_p = scale * G_p @ (rest_i - rest_p),
the rest offsets follow from one pose without the body model:
``offset_i = G_p^T (J_i - J_p) / scale``.
"""

from __future__ import annotations

import numpy as np

from mocapd.fitting import rotations as rot
from mocapd.fitting.types import SMPL_PARENTS

# OpenCV camera axes (x right, y down, z forward) -> SMPL-style y up: rotate 180 deg about x
CAMERA_TO_YUP = np.diag([1.0, -1.0, -1.0])
LEAVES = tuple(i for i in range(24) if i not in set(SMPL_PARENTS.tolist()))  # feet, head, hands


def global_rotmats(pose_aa: np.ndarray) -> np.ndarray:
    """(24, 3) local axis-angle → (24, 3, 3) global rotations (root's includes the global orientation)."""
    R = rot.rotvec_to_rotmat(np.asarray(pose_aa, dtype=np.float64).reshape(24, 3))
    G = np.empty_like(R)
    for i in range(24):
        p = SMPL_PARENTS[i]
        G[i] = R[i] if p < 0 else G[p] @ R[i]
    return G


def to_yup(pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pose_aa, joints_m, trans_m) of a BodyPose in a y-up frame: camera frames are turned 180° about x."""
    aa = np.array(pose.pose_aa, dtype=np.float64)
    J = np.array(pose.joints_m, dtype=np.float64)
    tr = np.array(pose.trans_m, dtype=np.float64)
    if str(pose.frame).startswith("camera"):
        C = CAMERA_TO_YUP
        aa[0] = rot.rotmat_to_rotvec(C @ rot.rotvec_to_rotmat(aa[0]))
        # the root turns about the pelvis, which sits at scale * J0 + trans (J0: the model's
        # rest pelvis, not always at the origin: SMPL's is ~(0, -0.24, 0.03) m), so the
        # turned trans is C trans + (C - I) scale J0 = C pelvis - (pelvis - trans)
        tr = C @ J[0] - (J[0] - tr)
        J = J @ C.T
    return aa, J, tr


def rest_offsets(pose_aa: np.ndarray, joints_m: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """(24, 3) rest offsets of each joint from its parent (model units; root row = 0)."""
    G = global_rotmats(pose_aa)
    J = np.asarray(joints_m, dtype=np.float64)
    off = np.zeros((24, 3))
    for i in range(1, 24):
        p = SMPL_PARENTS[i]
        off[i] = G[p].T @ (J[i] - J[p]) / (scale if scale else 1.0)
    return off
