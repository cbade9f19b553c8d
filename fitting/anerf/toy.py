"""A tiny synthetic scene of articulated coloured capsules (numpy ray casting),
for tests and the CPU bench when no body model / synthetic camera is at hand.

The "person" is a capsule per SMPL bone, coloured per bone and shaded by which
side of the bone a point lies on (so twists are visible). The truth is known;
the realtime estimate is the truth plus noise.
"""

from __future__ import annotations

import numpy as np

from mocapd.calibration.camera import CameraModel
from mocapd.fitting.types import SMPL_PARENTS

# Approximate model-space rest joints of an adult SMPL-like skeleton (metres,
# y up, facing +z, left = +x); used only when no body model is given.
TOY_REST_JOINTS = np.array([
    [0.00, 0.00, 0.00], [0.06, -0.09, 0.00], [-0.06, -0.09, 0.00], [0.00, 0.11, -0.02],
    [0.10, -0.47, 0.00], [-0.10, -0.47, 0.00], [0.00, 0.24, 0.00], [0.09, -0.87, -0.04],
    [-0.09, -0.87, -0.04], [0.00, 0.30, 0.02], [0.11, -0.93, 0.08], [-0.11, -0.93, 0.08],
    [0.00, 0.51, -0.01], [0.08, 0.41, 0.00], [-0.08, 0.41, 0.00], [0.00, 0.60, 0.04],
    [0.18, 0.44, -0.01], [-0.18, 0.44, -0.01], [0.44, 0.42, -0.03], [-0.44, 0.42, -0.03],
    [0.69, 0.43, -0.03], [-0.69, 0.43, -0.03], [0.77, 0.42, -0.04], [-0.77, 0.42, -0.04],
])  # fmt: skip

# bone radius (metres) per child joint
_RADIUS = np.array([0, .08, .08, .11, .06, .06, .11, .05, .05, .11, .04, .04,
                    .06, .06, .06, .09, .06, .06, .045, .045, .04, .04, .035, .035])  # fmt: skip


def look_at_camera(name: str, eye, target, size_wh=(48, 48), hfov_deg: float = 40.0) -> CameraModel:
    """A pinhole camera at ``eye`` looking at ``target`` with world y up (OpenCV axes)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    cam = CameraModel.from_fov(name, size_wh, hfov_deg)
    return cam.with_pose(R, -R @ eye)


def ring_cameras(n: int, size_wh=(48, 48), radius_m: float = 3.2, height_m: float = 0.1, hfov_deg: float = 40.0):
    """n cameras on a circle around the origin, looking at it."""
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        cams.append(look_at_camera(f"cam{i}", [radius_m * np.sin(a), height_m, radius_m * np.cos(a)],
                                   [0.0, -0.15, 0.0], size_wh, hfov_deg))
    return cams


def toy_motion(n_frames: int, seed: int = 0) -> np.ndarray:
    """(F, 24, 3) axis-angle: a smooth walk-like swing of arms, legs and spine."""
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi)
    t = np.arange(n_frames) / 30.0
    aa = np.zeros((n_frames, 24, 3))
    s = np.sin(2 * np.pi * 0.8 * t + ph)
    aa[:, 0, 1] = 0.3 * np.sin(2 * np.pi * 0.3 * t + ph)  # root yaw
    aa[:, 1, 0] = 0.5 * s  # hips
    aa[:, 2, 0] = -0.5 * s
    aa[:, 4, 0] = 0.4 * (1 + s)  # knees
    aa[:, 5, 0] = 0.4 * (1 - s)
    aa[:, 16, 2] = -0.9 + 0.3 * s  # shoulders down from the T
    aa[:, 17, 2] = 0.9 + 0.3 * s
    aa[:, 18, 1] = 0.6 + 0.3 * s  # elbows
    aa[:, 19, 1] = -0.6 + 0.3 * s
    aa[:, 6, 1] = 0.2 * s  # spine twist
    return aa


def posed_frames(pose_aa: np.ndarray, rest: np.ndarray, trans: np.ndarray, scale: np.ndarray):
    """Joint positions (F, 24, 3) and global rotations (F, 24, 3, 3) (torch FK, no grad)."""
    import torch

    from mocapd.fitting.anerf.fk import forward_kinematics, rotvec_to_rotmat_np

    with torch.no_grad():
        R, X = forward_kinematics(
            torch.as_tensor(rotvec_to_rotmat_np(pose_aa)), torch.as_tensor(rest, dtype=torch.float64),
            SMPL_PARENTS, torch.as_tensor(trans, dtype=torch.float64), torch.as_tensor(scale, dtype=torch.float64),
        )
    return X.numpy(), R.numpy()


def _ray_capsules(o: np.ndarray, d: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.ndarray) -> np.ndarray:
    """First hit distance (N, K) of rays o (3,), d (N, 3) with capsules a→b (K, 3) of
    radius r (K,); inf where a ray misses. Cylinder body, then the nearer end cap."""
    ba = b - a  # (K, 3)
    oa = o[None] - a  # (K, 3)
    baba = (ba * ba).sum(-1)  # (K,)
    bard = d @ ba.T  # (N, K)
    baoa = (ba * oa).sum(-1)  # (K,)
    rdoa = d @ oa.T  # (N, K)
    oaoa = (oa * oa).sum(-1)
    A = baba - bard**2
    B = baba * rdoa - baoa * bard
    C = baba * oaoa - baoa**2 - r**2 * baba
    H = B**2 - A * C
    with np.errstate(all="ignore"):
        t_body = (-B - np.sqrt(np.maximum(H, 0))) / A
        y = baoa + t_body * bard
        body = (H >= 0) & (y > 0) & (y < baba) & (A > 1e-12)
        # caps: the sphere at a (y <= 0) or at b
        oc = np.where((y <= 0)[..., None], oa[None], (o[None] - b)[None])  # (N, K, 3)
        bc = (d[:, None, :] * oc).sum(-1)
        cc = (oc * oc).sum(-1) - r**2
        hc = bc**2 - cc
        t_cap = -bc - np.sqrt(np.maximum(hc, 0))
    t = np.where(body, t_body, np.where((H >= 0) & (hc > 0), t_cap, np.inf))
    return np.where(t > 0, t, np.inf)


def render_capsules(cam: CameraModel, joints: np.ndarray, rots: np.ndarray, bg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the capsule person; returns (RGB uint8 (H, W, 3), mask (H, W) bool)."""
    from mocapd.fitting.anerf.scene import pixel_rays

    o, d = pixel_rays(cam)
    h, w = d.shape[:2]
    d = d.reshape(-1, 3)
    kids = np.arange(1, 24)
    par = SMPL_PARENTS[kids]
    t = _ray_capsules(o, d, joints[par], joints[kids], _RADIUS[kids])  # (N, 23)
    k = np.argmin(t, -1)
    tk = t[np.arange(d.shape[0]), k]
    hit = np.isfinite(tk)
    kk = kids[k[hit]]
    p = o + d[hit] * tk[hit, None]
    local = np.einsum("nab,na->nb", rots[SMPL_PARENTS[kk]], p - joints[SMPL_PARENTS[kk]])
    shade = np.where(local[:, 0] + 0.3 * local[:, 2] > 0, 1.0, 0.65)
    palette = np.random.default_rng(7).uniform(0.25, 0.95, (24, 3))
    col = bg.reshape(-1, 3).astype(float)
    col[hit] = palette[kk] * shade[:, None] * 255
    return col.reshape(h, w, 3).clip(0, 255).astype(np.uint8), hit.reshape(h, w)


def smooth_background(size_wh, seed: int) -> np.ndarray:
    """A smooth coloured background (H, W, 3) uint8."""
    import cv2

    w, h = size_wh
    rng = np.random.default_rng(seed)
    small = rng.uniform(40, 200, (4, 4, 3)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)


def make_toy_scene(n_frames: int = 6, n_cameras: int = 3, size_wh=(48, 48), rot_noise_rad: float = 0.12,
                   trans_noise_m: float = 0.03, noisy_joints=(1, 2, 4, 5, 16, 17, 18, 19), seed: int = 0,
                   rest: np.ndarray | None = None, noisy_frames=None):
    """(scene, true_pose_aa, true_trans): the realtime estimate is the truth plus noise
    (on every frame, or only on ``noisy_frames``)."""
    from mocapd.fitting.anerf.scene import RefineScene

    rng = np.random.default_rng(seed)
    rest = TOY_REST_JOINTS if rest is None else rest
    pose = toy_motion(n_frames, seed)
    trans = np.zeros((n_frames, 3))
    trans[:, 2] = np.linspace(-0.2, 0.2, n_frames)
    scale = np.ones(n_frames)
    cams = ring_cameras(n_cameras, size_wh)
    X, R = posed_frames(pose, rest, trans, scale)
    bgs = np.stack([smooth_background(size_wh, seed + 10 + c) for c in range(n_cameras)])
    imgs = np.zeros((n_frames, n_cameras, size_wh[1], size_wh[0], 3), np.uint8)
    masks = np.zeros((n_frames, n_cameras, size_wh[1], size_wh[0]), bool)
    for f in range(n_frames):
        for c, cam in enumerate(cams):
            imgs[f, c], masks[f, c] = render_capsules(cam, X[f], R[f], bgs[c])
    noisy = pose.copy()
    noise = rng.normal(0, rot_noise_rad, (n_frames, len(noisy_joints), 3))
    from mocapd.fitting.anerf.fk import rotmat_to_rotvec_np, rotvec_to_rotmat_np

    Rn = rotvec_to_rotmat_np(noise) @ rotvec_to_rotmat_np(pose[:, list(noisy_joints)])
    noisy[:, list(noisy_joints)] = rotmat_to_rotvec_np(Rn)
    trans_n = trans + rng.normal(0, trans_noise_m, trans.shape)
    if noisy_frames is not None:
        keep = np.setdiff1d(np.arange(n_frames), np.asarray(noisy_frames, int))
        noisy[keep], trans_n[keep] = pose[keep], trans[keep]
    scene = RefineScene(
        images=imgs, masks=masks, valid=np.ones((n_frames, n_cameras), bool), cameras=cams, background=bgs,
        pose_aa=noisy, trans=trans_n, betas=np.zeros((n_frames, 10)), scale=scale,
        rest_joints=np.repeat(rest[None], n_frames, 0), timestamps_ns=(np.arange(n_frames) * 33_333_333),
        fps=30.0, gt_joints=X, meta={"source": "toy capsules"},
    )
    return scene, pose, trans
