"""Value objects and constants of the fitting side: keypoints and body poses.

Conventions (docs/architecture.md): metres, radians, seconds; timestamps are
integer ns of ``time.monotonic_ns()`` at capture; camera frame is OpenCV's
(x right, y down, z forward); body/world frame is SMPL's (y up).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HALPE_26 = (
    "nose", "l_eye", "r_eye", "l_ear", "r_ear", "l_shoulder", "r_shoulder",
    "l_elbow", "r_elbow", "l_wrist", "r_wrist", "l_hip", "r_hip", "l_knee",
    "r_knee", "l_ankle", "r_ankle", "head", "neck", "hip", "l_big_toe",
    "r_big_toe", "l_small_toe", "r_small_toe", "l_heel", "r_heel",
)  # fmt: skip
N_KP = 26
HALPE_INDEX = {n: i for i, n in enumerate(HALPE_26)}
# left/right keypoint pairs that a 2D detector can exchange in one view, as the groups it
# exchanges together (the fusion's swap correction; calibrate sync's scoring)
LR_GROUP_NAMES = ("legs", "arms", "face")
LR_GROUPS = [[(HALPE_INDEX["l_" + n], HALPE_INDEX["r_" + n]) for n in parts] for parts in (
    ("hip", "knee", "ankle", "big_toe", "small_toe", "heel"), ("shoulder", "elbow", "wrist"), ("eye", "ear"))]


def _lr_mirror() -> np.ndarray:
    perm = np.arange(N_KP)
    for group in LR_GROUPS:
        for left, right in group:
            perm[left], perm[right] = right, left
    perm.flags.writeable = False
    return perm


#: (N_KP,) ``x[LR_MIRROR]`` is Halpe-26 ``x`` with every left/right group exchanged (the labels a
#: detector that swapped them all would give; its own inverse)
LR_MIRROR = _lr_mirror()

# Bones of the Halpe skeleton for drawing: (parent, child) keypoint indices.
HALPE_BONES = (
    (17, 18), (18, 19), (0, 18), (0, 1), (0, 2), (1, 3), (2, 4),
    (18, 5), (18, 6), (5, 7), (7, 9), (6, 8), (8, 10),
    (19, 11), (19, 12), (11, 13), (13, 15), (12, 14), (14, 16),
    (15, 20), (15, 22), (15, 24), (16, 21), (16, 23), (16, 25),
)  # fmt: skip

SMPL_JOINTS = (
    "pelvis", "l_hip", "r_hip", "spine1", "l_knee", "r_knee", "spine2",
    "l_ankle", "r_ankle", "spine3", "l_foot", "r_foot", "neck", "l_collar",
    "r_collar", "head", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow",
    "l_wrist", "r_wrist", "l_hand", "r_hand",
)  # fmt: skip
N_JOINTS = 24
SMPL_PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21], dtype=np.int64
)
N_BETAS = 10

TRACKING_STATES = ("tracking", "lost", "reacquired")


def _ro(a, shape: tuple, name: str, dtype=np.float64) -> np.ndarray:
    a = np.asarray(a, dtype=dtype)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    a = a.copy() if a.flags.writeable else a
    a.flags.writeable = False
    return a


@dataclass(frozen=True, slots=True)
class Keypoints2p5D:
    """Perception output for one frame of one camera.

    uv_px: (26, 2) pixels in the original (distorted) image.
    rel_depth: (26,) depth of each keypoint relative to the pelvis, in the
        model's own scale-normalised unit (metric scale unknown).
    conf: (26,) confidence in [0, 1]; 0 = not given by the model.
    world_m: optional (26, 3) model-metric root-relative keypoints (BlazePose
        world landmarks, in the camera's axes), used by lifting when present.
    mask: optional (H, W) float32 person mask in [0, 1], full image size.
    presence: person-presence score of the model in [0, 1].
    timings_ms: per-step times (crop, inference, decode, ...).
    """

    camera: str
    timestamp_ns: int
    uv_px: np.ndarray
    rel_depth: np.ndarray
    conf: np.ndarray
    world_m: np.ndarray | None = None
    mask: np.ndarray | None = None
    presence: float = 1.0
    seq: int = 0
    timings_ms: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "uv_px", _ro(self.uv_px, (N_KP, 2), "uv_px"))
        object.__setattr__(self, "rel_depth", _ro(self.rel_depth, (N_KP,), "rel_depth"))
        object.__setattr__(self, "conf", _ro(self.conf, (N_KP,), "conf"))
        if self.world_m is not None:
            object.__setattr__(self, "world_m", _ro(self.world_m, (N_KP, 3), "world_m"))


@dataclass(frozen=True, slots=True)
class Keypoints3D:
    """Metric 3D keypoints.

    xyz_m: (26, 3) metres, in ``frame`` ("camera:<name>" — OpenCV axes — or "world").
    conf: (26,) in [0, 1].
    uv_px: optional (C, 26, 2) per-view 2D keypoints that produced them, with
        ``uv_conf`` (C, 26) and ``cameras`` naming the views.
    """

    timestamp_ns: int
    xyz_m: np.ndarray
    conf: np.ndarray
    frame: str = "world"
    cameras: tuple[str, ...] = ()
    uv_px: np.ndarray | None = None
    uv_conf: np.ndarray | None = None
    seq: int = 0
    timings_ms: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "xyz_m", _ro(self.xyz_m, (N_KP, 3), "xyz_m"))
        object.__setattr__(self, "conf", _ro(self.conf, (N_KP,), "conf"))
        if self.uv_px is not None:
            c = len(self.cameras)
            object.__setattr__(self, "uv_px", _ro(self.uv_px, (c, N_KP, 2), "uv_px"))
            object.__setattr__(self, "uv_conf", _ro(self.uv_conf, (c, N_KP), "uv_conf"))


@dataclass(frozen=True, slots=True)
class BodyPose:
    """One fitted SMPL-layout body pose.

    pose_aa: (24, 3) local axis-angle per SMPL joint, radians.
    betas: (B,) shape coefficients, B the body model's own number (``BodyModel.n_betas``: 10
        for the open body and SMPL files).
    trans_m: (3,) global translation, metres, in ``frame``.
    scale: global scale applied about the origin of the model (1.0 = as built).
    joints_m: (24, 3) posed joint positions, metres, in ``frame``.
    keypoints_m: (26, 3) model keypoints, metres, in ``frame``.
    tracking: one of TRACKING_STATES.
    """

    timestamp_ns: int
    pose_aa: np.ndarray
    betas: np.ndarray
    trans_m: np.ndarray
    scale: float
    joints_m: np.ndarray
    keypoints_m: np.ndarray
    tracking: str = "tracking"
    frame: str = "world"
    seq: int = 0
    timings_ms: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "pose_aa", _ro(self.pose_aa, (N_JOINTS, 3), "pose_aa"))
        b = np.asarray(self.betas)
        if b.ndim != 1 or b.size == 0:
            raise ValueError(f"betas must have shape (B,) with B >= 1, got {b.shape}")
        object.__setattr__(self, "betas", _ro(b, b.shape, "betas"))
        object.__setattr__(self, "trans_m", _ro(self.trans_m, (3,), "trans_m"))
        object.__setattr__(self, "joints_m", _ro(self.joints_m, (N_JOINTS, 3), "joints_m"))
        object.__setattr__(self, "keypoints_m", _ro(self.keypoints_m, (N_KP, 3), "keypoints_m"))
        object.__setattr__(self, "scale", float(self.scale))
        if self.tracking not in TRACKING_STATES:
            raise ValueError(f"tracking must be one of {TRACKING_STATES}, got {self.tracking!r}")

    def is_finite(self) -> bool:
        return bool(
            np.isfinite(self.pose_aa).all()
            and np.isfinite(self.trans_m).all()
            and np.isfinite(self.scale)
            and np.isfinite(self.betas).all()
        )
