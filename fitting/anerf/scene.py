"""The input of one refinement job: frames, person masks, cameras, background
and the realtime poses, at the working resolution (numpy; no torch here).

A scene can be saved as a plain npz (``kind = "mocapd.anerf.scene/1"``) so a job
can be re-run without the recording, and tests can build one directly.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mocapd.calibration.camera import CameraModel
from mocapd.fitting.types import SMPL_PARENTS

SCENE_KIND = "mocapd.anerf.scene/1"


def read_scene_header(path: str | Path) -> dict:
    """A saved scene's header; RecordingError naming the file when it is not a refine scene
    (not an npz, damaged, no header, or another kind of npz). Reads the header only."""
    import zipfile

    from mocapd.daemon.errors import RecordingError

    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # (np.load's own file
            header = json.loads(str(z["header"]))  # stays open when the zip is corrupt)
    except KeyError as e:  # an npz, but of other arrays (a replay's poses.npz, an AMASS take)
        raise RecordingError(f"{path}: not a refine scene (an npz without a scene header: a poses or AMASS "
                             "file?); refine takes a recording (.mcap, e.g. `mocapd replay --out-recording`) "
                             "or a saved scene") from e
    except (OSError, ValueError, EOFError, TypeError, AttributeError, zipfile.BadZipFile) as e:
        # (TypeError / AttributeError: an .npy under an .npz name loads as an array)
        raise RecordingError(f"{path}: not a refine scene ({type(e).__name__}: {e})") from e
    if not isinstance(header, dict) or header.get("kind") != SCENE_KIND:
        kind = header.get("kind") if isinstance(header, dict) else None
        raise RecordingError(f"{path}: not a refine scene (kind {kind!r}, expected {SCENE_KIND!r})")
    return header


@dataclass
class RefineScene:
    """F frames × C cameras at H × W.

    images: (F, C, H, W, 3) uint8 RGB. masks: (F, C, H, W) bool person masks
    (not dilated). valid: (F, C) bool, False where a camera has no frame.
    cameras: C CameraModels at this resolution (world → camera).
    background: (C, H, W, 3) uint8 RGB, the empty scene per camera.
    pose_aa (F, 24, 3), trans (F, 3), betas (F, 10), scale (F,): the realtime
    poses (posed point = scale · model point + trans). rest_joints (F, 24, 3):
    model-space rest joints with each frame's betas (the bone lengths).
    gt_joints: optional (F, 24, 3) true joints (synthetic benches only).
    """

    images: np.ndarray
    masks: np.ndarray
    valid: np.ndarray
    cameras: list[CameraModel]
    background: np.ndarray
    pose_aa: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    scale: np.ndarray
    rest_joints: np.ndarray
    timestamps_ns: np.ndarray
    parents: np.ndarray = field(default_factory=lambda: SMPL_PARENTS.copy())
    fps: float = 30.0
    gt_joints: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])

    @property
    def n_cameras(self) -> int:
        return int(self.images.shape[1])

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.images.shape[2]), int(self.images.shape[3])

    def save(self, path: str | Path) -> None:
        """Plain npz (no pickles); written to a temporary name, then renamed."""
        path = Path(path)
        cams = [
            {"name": c.name, "K": c.K.tolist(), "dist": c.dist.tolist(), "size_wh": list(c.size_wh),
             "R": c.R.tolist(), "t": c.t.tolist()}
            for c in self.cameras
        ]
        arrays = dict(
            images=self.images, masks=self.masks, valid=self.valid, background=self.background,
            pose_aa=self.pose_aa, trans=self.trans, betas=self.betas, scale=self.scale,
            rest_joints=self.rest_joints, timestamps_ns=self.timestamps_ns, parents=self.parents,
        )
        if self.gt_joints is not None:
            arrays["gt_joints"] = self.gt_joints
        header = {"kind": SCENE_KIND, "cameras": cams, "fps": self.fps, "meta": self.meta}
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, header=np.array(json.dumps(header)), **arrays)
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> RefineScene:
        header = read_scene_header(path)
        cams = [CameraModel(c["name"], np.array(c["K"]), np.array(c["dist"]), tuple(c["size_wh"]),
                            np.array(c["R"]), np.array(c["t"])) for c in header["cameras"]]
        with np.load(path, allow_pickle=False) as z:  # every member read here: closed after
            return cls(
                images=z["images"], masks=z["masks"], valid=z["valid"], cameras=cams, background=z["background"],
                pose_aa=z["pose_aa"], trans=z["trans"], betas=z["betas"], scale=z["scale"],
                rest_joints=z["rest_joints"], timestamps_ns=z["timestamps_ns"], parents=z["parents"],
                fps=float(header["fps"]), gt_joints=z["gt_joints"] if "gt_joints" in z else None,
                meta=header.get("meta", {}),
            )


# ------------------------------------------------------------------ helpers
def scale_camera(cam: CameraModel, s: float, size_wh: tuple[int, int] | None = None) -> CameraModel:
    """The same camera at an image resized by s (pixel centres kept: u' = s(u + ½) − ½).
    With size_wh, x and y are scaled by size_wh / cam.size_wh exactly (s is then unused)."""
    if size_wh is None:
        size_wh = (round(cam.size_wh[0] * s), round(cam.size_wh[1] * s))
    sx, sy = size_wh[0] / cam.size_wh[0], size_wh[1] / cam.size_wh[1]
    K = cam.K.copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return CameraModel(cam.name, K, cam.dist, (int(size_wh[0]), int(size_wh[1])), cam.R, cam.t)


def pixel_rays(cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel world rays of a (possibly distorted) camera: origin (3,) and
    unit directions (H, W, 3), through the pixel centres."""
    w, h = cam.size_wh
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    n = cam.undistort_points(np.stack([u, v], -1))  # (H, W, 2) normalised
    d_cam = np.concatenate([n, np.ones((h, w, 1))], -1)
    d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
    d_world = d_cam @ cam.R  # R^T d for row vectors
    return cam.center_world, d_world


def dilate(mask: np.ndarray, px: int) -> np.ndarray:
    """Binary dilation of (H, W) or (N, H, W) masks by an elliptic kernel of radius px."""
    if px <= 0:
        return mask.astype(bool)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    m = mask.astype(np.uint8)
    if m.ndim == 2:
        return cv2.dilate(m, k).astype(bool)
    return np.stack([cv2.dilate(x, k) for x in m]).astype(bool)


def estimate_background(images: np.ndarray, masks: np.ndarray, dilate_px: int = 8,
                        max_frames: int = 40) -> np.ndarray:
    """The empty scene of one static camera.

    images (N, H, W, 3) uint8, masks (N, H, W) person masks. Frames with no
    person in them are used when there are at least three; otherwise a
    per-pixel median over only the frames where that pixel is outside the
    (dilated) mask. Pixels the person covers in every frame are filled by
    inpainting from their surroundings. A plain median over frames where the
    person stands still would bake the person into the background, which then
    explains the person's pixels without the NeRF and stops the poses moving.
    """
    n = images.shape[0]
    present = masks.reshape(n, -1).any(-1)
    empty = np.flatnonzero(~present)
    if empty.size >= 3:
        sel = empty[np.linspace(0, empty.size - 1, min(empty.size, max_frames)).astype(int)]
        return np.median(images[sel], axis=0).astype(np.uint8)
    sel = np.linspace(0, n - 1, min(n, max_frames)).astype(int)
    imgs = images[sel].astype(np.float32)
    occ = dilate(masks[sel], dilate_px)
    imgs[occ] = np.nan
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            bg = np.nanmedian(imgs, axis=0)
    hole = np.isnan(bg).any(-1)
    bg = np.nan_to_num(bg, nan=0.0).clip(0, 255).astype(np.uint8)
    if hole.any():
        bgr = cv2.inpaint(np.ascontiguousarray(bg[..., ::-1]), hole.astype(np.uint8), 5, cv2.INPAINT_TELEA)
        bg = bgr[..., ::-1].copy()
    return bg


def mask_from_joints(cam: CameraModel, joints: np.ndarray, parents: np.ndarray, radius_m: float = 0.12) -> np.ndarray:
    """A rough person mask when perception gave none: every bone drawn as a
    thick line whose width is radius_m projected at the bone's depth."""
    w, h = cam.size_wh
    m = np.zeros((h, w), np.uint8)
    uv = cam.project(joints)
    z = cam.world_to_cam(joints)[:, 2]
    f = float(cam.K[0, 0])
    for j, p in enumerate(parents):
        if p < 0 or z[j] <= 0.05 or z[p] <= 0.05:
            continue
        r = max(1, int(round(f * radius_m / (0.5 * (z[j] + z[p])))))
        a = tuple(int(round(x)) for x in uv[p])
        b = tuple(int(round(x)) for x in uv[j])
        if max(abs(a[0]), abs(a[1]), abs(b[0]), abs(b[1])) > 10 * max(w, h):
            continue
        cv2.line(m, a, b, 1, thickness=2 * r)
        cv2.circle(m, b, r, 1, -1)
    return m.astype(bool)
