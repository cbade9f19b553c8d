"""A synthetic camera that renders a body model in motion (``kind = "synthetic"``).

The body (``path``: ``"open"`` = the shipped open body, ``"toy"`` = the
procedural toy body, or a body-model file) stands with its soles on the floor
(y = 0), walks in place, swings its arms and turns slowly; the motion is a smooth function of time and ``seed``. Each frame
is rendered with the numpy rasterizer (z-buffer, per-vertex colour: a colour
per body part with head-light shading) and carries exact ground truth in
``Frame.meta["gt"]``:

- ``pose_aa`` (24, 3), ``trans_m`` (3,), ``betas`` (10,), ``scale``;
- ``joints_world`` (24, 3), ``keypoints_world`` (26, 3) metres (world = SMPL's, y up);
- ``keypoints_cam`` (26, 3) metres (OpenCV camera axes), ``keypoints_uv`` (26, 2)
  distorted pixels, ``keypoints_visible`` (26,) bool (in the image and at most
  ``VISIBLE_MARGIN_M`` behind the rendered surface at its pixel);
- ``mask`` (H, W) bool person mask; ``t_s`` the motion time.

``depth = true`` also fills ``Frame.depth_m`` with the rendered depth (0 = floor/background).
Without a rig calibration the camera stands on a circle around the subject:
azimuth ``orbit_deg`` (0 = in front, facing the body), ``distance_m`` away,
1.0 m high, looking at the pelvis height, field of view ``hfov_deg``.
"""

from __future__ import annotations

import logging

import numpy as np

from mocapd.daemon.errors import ModelError
from mocapd.drivers.cameras.files import _TimelineSource
from mocapd.drivers.cameras.raster import rasterize, vertex_normals, winding_sign

log = logging.getLogger("mocapd.cameras")

#: a keypoint is visible when it lies at most this far behind the rendered surface at its
#: pixel (joints sit inside the limbs; anything farther is hidden by another body part)
VISIBLE_MARGIN_M = 0.10

# one colour per SMPL joint's body part (BGR)
PART_COLORS = np.array([
    [90, 90, 200], [200, 120, 60], [60, 120, 200], [110, 110, 210], [220, 150, 80], [80, 150, 220],
    [130, 130, 215], [235, 180, 110], [110, 180, 235], [150, 150, 220], [240, 200, 140], [140, 200, 240],
    [120, 200, 200], [70, 190, 120], [120, 190, 70], [150, 210, 230], [60, 200, 100], [100, 200, 60],
    [80, 220, 140], [140, 220, 80], [110, 230, 170], [170, 230, 110], [130, 240, 190], [190, 240, 130],
], np.float64)


def motion(t_s: float | np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The synthetic motion at time(s) ``t_s``: pose_aa (..., 24, 3) and trans_m (..., 3)."""
    t = np.asarray(t_s, np.float64)
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi, 6)
    f = 0.7 + 0.2 * rng.random()                                  # gait frequency, Hz
    w = 2 * np.pi * f * t
    pose = np.zeros(t.shape + (24, 3))
    swing = np.sin(w + ph[0])
    pose[..., 1, 0] = -0.45 * swing                                # hips flex about x (opposite)
    pose[..., 2, 0] = 0.45 * swing
    pose[..., 4, 0] = 0.6 * np.clip(np.sin(w + ph[0] + 1.2), 0, None)   # knees bend only forward
    pose[..., 5, 0] = 0.6 * np.clip(-np.sin(w + ph[0] + 1.2), 0, None)
    pose[..., 16, 2] = -1.15 + 0.15 * np.sin(0.5 * w + ph[1])     # arms down from the T-pose
    pose[..., 17, 2] = 1.15 - 0.15 * np.sin(0.5 * w + ph[2])
    pose[..., 16, 1] = 0.35 * swing                                # arm swing against the legs
    pose[..., 17, 1] = 0.35 * swing
    pose[..., 18, 1] = -0.5 - 0.3 * np.sin(w + ph[3])              # elbows
    pose[..., 19, 1] = 0.5 + 0.3 * np.sin(w + ph[4])
    pose[..., 3, 1] = 0.1 * np.sin(w + ph[5])                      # spine twist
    pose[..., 15, 0] = 0.1 * np.sin(0.3 * w)                       # nod
    pose[..., 0, 1] = 0.5 * np.sin(0.15 * 2 * np.pi * t + ph[1])   # slow turn of the whole body
    trans = np.zeros(t.shape + (3,))
    trans[..., 0] = 0.25 * np.sin(0.2 * 2 * np.pi * t + ph[2])
    trans[..., 2] = 0.15 * np.sin(0.13 * 2 * np.pi * t + ph[3])
    trans[..., 1] = 0.02 * np.abs(np.sin(w + ph[0]))              # bob
    return pose, trans


def load_body(spec: str | None):
    """The body to render: "open" (falls back to the toy body, with a warning, when the
    open model is not built), "toy", or a body-model path. Raises ModelError."""
    from mocapd.fitting import load_body_model

    if spec in (None, "", "open"):
        try:
            return load_body_model("open")
        except ModelError as e:
            log.warning("synthetic camera: %s; rendering the procedural toy body instead", e)
            spec = "toy"
    if spec == "toy":
        from mocapd.fitting.toy_body import make_toy_body

        return make_toy_body()
    return load_body_model(spec)


def _background(cam) -> np.ndarray:
    """A grey studio wall and a 0.5 m checker floor (the plane y = 0) seen by ``cam``
    (computed once: only the body moves)."""
    w, h = cam.size_wh
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(cam.K).T @ cam.R   # world directions
    c = cam.center_world
    img = np.empty((h, w, 3), np.uint8)
    img[:] = (150 - 40 * y / max(1, h - 1)).astype(np.uint8)[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -c[1] / rays[..., 1]
    floor = (rays[..., 1] < 0) & np.isfinite(t) & (t < 40)
    px = c[0] + t * rays[..., 0]
    pz = c[2] + t * rays[..., 2]
    check = ((np.floor(px / 0.5) + np.floor(pz / 0.5)) % 2 == 0)
    img[floor & check] = (120, 125, 130)
    img[floor & ~check] = (75, 80, 85)
    return img


class SyntheticCamera(_TimelineSource):
    """Renders the body model; ground truth in ``Frame.meta["gt"]``."""

    kind = "synthetic"

    def __init__(self, cfg, camera_model=None, *, body=None):
        super().__init__(cfg, camera_model)
        self._body_arg = body
        self.body = None
        self._bg = None
        self._index = 0
        self._colors = None
        self._cull = 0
        self._lift = np.zeros(3)

    def _default_model(self):
        from mocapd.calibration.camera import CameraModel

        c = self.cfg
        a = np.deg2rad(c.orbit_deg)
        eye = np.array([c.distance_m * np.sin(a), 1.0, c.distance_m * np.cos(a)])
        return CameraModel.from_fov(self.name, (c.width, c.height), c.hfov_deg).look_at(eye, [0.0, 0.9, 0.0])

    def _ground_offset(self) -> np.ndarray:
        """Lift that puts the rest body's soles on the floor (y = 0), whatever the
        model's own origin (the toy stands on y = 0, the open body on its pelvis)."""
        return np.array([0.0, -float(np.asarray(self.body.v_template)[:, 1].min()), 0.0])

    def _open_internal(self) -> None:
        if self.body is None:
            self.body = self._body_arg if self._body_arg is not None else load_body(self.cfg.path)
            self._cull = winding_sign(self.body.v_template, self.body.faces)
            self._lift = self._ground_offset()
            part = np.asarray(self.body.weights).argmax(1)
            self._colors = PART_COLORS[part % len(PART_COLORS)]
        if self._given_model is None and self._device_model is None:
            self._device_model = self._default_model()
        self._bg = _background(self.camera_model)

    def render(self, t_s: float) -> tuple[np.ndarray, np.ndarray, dict]:
        """Image (H, W, 3), depth (H, W) and ground truth at motion time ``t_s``."""
        cam = self.camera_model
        body = self.body
        pose, trans = motion(t_s, self.cfg.seed)
        trans = trans + self._lift
        betas = np.zeros(10)                                      # the mean shape
        v = body.vertices(pose.reshape(72), None, trans[None])[0]
        j = body.joints(pose.reshape(72), None, trans[None])[0]
        kp = body.keypoints(pose.reshape(72), None, trans[None])[0]
        v_cam = cam.world_to_cam(v)
        uv = cam.project_cam(v_cam)
        n_cam = vertex_normals(v_cam, body.faces)
        view = -v_cam / np.maximum(np.linalg.norm(v_cam, axis=1, keepdims=True), 1e-9)
        shade = 0.35 + 0.65 * np.abs((n_cam * view).sum(1))
        img, depth, fid = rasterize(uv, v_cam[:, 2], body.faces, self._colors * shade[:, None],
                                    cam.size_wh, self._bg, cull=self._cull)
        kp_cam = cam.world_to_cam(kp)
        kp_uv = cam.project_cam(kp_cam)
        w, h = cam.size_wh
        xi = np.clip(np.round(kp_uv[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.round(kp_uv[:, 1]).astype(int), 0, h - 1)
        inside = (kp_uv[:, 0] >= 0) & (kp_uv[:, 0] <= w - 1) & (kp_uv[:, 1] >= 0) & (kp_uv[:, 1] <= h - 1)
        surf = depth[yi, xi]
        visible = inside & (kp_cam[:, 2] > 0) & ((surf == 0) | (kp_cam[:, 2] <= surf + VISIBLE_MARGIN_M))
        gt = {"pose_aa": pose, "trans_m": trans, "betas": betas, "scale": 1.0, "joints_world": j,
              "keypoints_world": kp, "keypoints_cam": kp_cam, "keypoints_uv": kp_uv,
              "keypoints_visible": visible, "mask": fid >= 0, "t_s": float(t_s), "body": body.name}
        return img, depth, gt

    def _next_image(self):
        i, pts = self._count_frame()
        if self._late(pts):
            return None, pts, {"index": i}
        img, depth, gt = self.render(pts / 1e9)
        self._pending_depth = depth if self.cfg.depth else None
        return img, pts, {"index": i, "gt": gt}

    def _read_internal(self, timeout: float):
        raw = super()._read_internal(timeout)
        if raw is not None and getattr(self, "_pending_depth", None) is not None:
            raw = raw._replace(depth_m=self._pending_depth)
            self._pending_depth = None
        return raw

    def _close_internal(self) -> None:
        pass
