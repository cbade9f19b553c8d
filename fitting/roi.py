"""Person regions: a rotated square (centre, size, rotation) and its one affine crop.

Convention: image pixel centres at integer coordinates (OpenCV's). A region's
crop has the body upright: crop "up" (−y) points along ``up`` (the body's
hip→shoulder direction in the image).  ``crop_to_image`` maps crop pixel
coordinates to image pixels; ``warpAffine`` with ``WARP_INVERSE_MAP`` samples
the crop from the image in one pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Roi:
    """centre (x, y) px, side length px, rotation (radians, image "up" → body up; 0 = upright)."""

    cx: float
    cy: float
    size: float
    rotation: float = 0.0

    @property
    def center(self) -> np.ndarray:
        return np.array([self.cx, self.cy])

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Image-space unit vectors of the crop's +x and +y (down) axes."""
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        ex = np.array([c, s])
        ey = np.array([-s, c])
        return ex, ey

    def crop_to_image(self, crop_size: int) -> np.ndarray:
        """(2, 3) affine: crop pixel (a, b) → image pixel."""
        ex, ey = self.axes()
        k = self.size / crop_size
        # crop pixel a -> q = (a + 0.5) / S - 0.5 ; P = c + size * (qa ex + qb ey)
        A = np.zeros((2, 3))
        A[:, 0] = k * ex
        A[:, 1] = k * ey
        A[:, 2] = self.center + k * (0.5 - crop_size / 2) * (ex + ey)
        return A

    def image_to_crop(self, crop_size: int) -> np.ndarray:
        return cv2.invertAffineTransform(self.crop_to_image(crop_size))

    def crop(
        self, image: np.ndarray, crop_size: int, border=0, antialias: bool = False
    ) -> np.ndarray:
        """One affine warp of the region into a (crop_size, crop_size) image.

        ``antialias``: when the region is more than twice the crop, the image is
        first shrunk by an integer factor with area averaging (bilinear sampling
        alone aliases at strong down-scaling); the warp itself stays one affine map."""
        A = self.crop_to_image(crop_size)
        f = int(self.size / crop_size / 1.5) if antialias else 1
        if f >= 2:
            h, w = image.shape[:2]
            small = cv2.resize(image, (w // f, h // f), interpolation=cv2.INTER_AREA)
            # pixel centres: small (i) <-> full (f i + (f - 1) / 2)
            A = A.copy()
            A[:, 2] = (A[:, 2] - (f - 1) / 2) / f
            A[:, :2] = A[:, :2] / f
            image = small
        return cv2.warpAffine(
            image,
            A,
            (crop_size, crop_size),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=border,
        )

    def points_to_image(self, uv_crop: np.ndarray, crop_size: int) -> np.ndarray:
        A = self.crop_to_image(crop_size)
        uv = np.asarray(uv_crop, np.float64)
        return uv @ A[:, :2].T + A[:, 2]

    def vectors_to_image(self, xy: np.ndarray) -> np.ndarray:
        """Rotate crop-axis vectors (..., 2) into image axes (no scale)."""
        ex, ey = self.axes()
        xy = np.asarray(xy, np.float64)
        return xy[..., :1] * ex + xy[..., 1:2] * ey

    def corners(self) -> np.ndarray:
        ex, ey = self.axes()
        h = self.size / 2
        return np.array(
            [
                self.center + h * (sx * ex + sy * ey)
                for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
            ]
        )


def rotation_from_up(up: np.ndarray) -> float:
    """Rotation that makes the crop's up axis (−y) follow the image vector ``up``."""
    # crop -y in image = -ey = (s, -c); want = up/|up|  ->  s = ux, -c = uy
    return float(np.arctan2(up[0], -up[1]))


def roi_from_points(center: np.ndarray, scale_point: np.ndarray, enlarge: float) -> Roi:
    """MediaPipe's rule: centre, rotation from centre→scale point, side = 2 |d| * enlarge."""
    d = np.asarray(scale_point, np.float64) - np.asarray(center, np.float64)
    r = float(np.hypot(*d))
    return Roi(float(center[0]), float(center[1]), 2.0 * r * enlarge, rotation_from_up(d))


def roi_from_body(
    uv: np.ndarray,
    conf: np.ndarray,
    min_conf: float = 0.3,
    torso_factor: float = 2.1,
    enlarge: float = 1.15,
) -> Roi | None:
    """Region from the body's own geometry (Halpe-26 keypoints in image pixels).

    Centre: mid-hips; up: mid-hips → mid-shoulders; radius: the larger of
    ``torso_factor`` × torso length (a standing body reaches about two torso
    lengths from the hips) and the farthest confident keypoint from the centre.
    Never the bounding box of the confident keypoints alone (it collapses onto
    a few points when parts of the body are unsure).
    """
    uv = np.asarray(uv, np.float64)
    ok = np.asarray(conf) >= min_conf
    hips = [11, 12]
    sh = [5, 6]
    if not (ok[hips].any() and ok[sh].any()):
        return None
    hip = uv[hips][ok[hips]].mean(axis=0) if ok[hips].all() else uv[hips][ok[hips]][0]
    shl = uv[sh][ok[sh]].mean(axis=0) if ok[sh].all() else uv[sh][ok[sh]][0]
    up = shl - hip
    torso = float(np.hypot(*up))
    if torso < 1e-6:
        return None
    # centre between hips and shoulders shifted a bit down (legs are longer than head+neck)
    center = hip + 0.1 * up
    reach = np.hypot(*(uv[ok] - center).T).max() if ok.any() else 0.0
    radius = max(torso_factor * torso, reach)
    return Roi(float(center[0]), float(center[1]), 2.0 * radius * enlarge, rotation_from_up(up))
