"""Which views of a calibrated rig see the same person (several people in view).

Each camera follows a person on its own (:class:`mocapd.fitting.perception.PersonKeypointDetector`);
with several people in view the cameras can follow different ones (on Pose2Sim's
``Demo_MultiPerson`` two views start on one person and two on the other), and a
triangulation of them mixes the two bodies. :func:`choose_views` finds the views whose
keypoints are one body through the calibration and picks the person the rig follows.

The check uses points a left/right label swap does not move: the centre keypoints and
the midpoint of each left/right pair (a view that swapped the legs still sees the same
person), triangulated from a subset of views without outlier rejection; a view agrees
when its median reprojection error is under ``tol_frac`` of the person's size in it.
"""

from __future__ import annotations

from itertools import combinations
from typing import NamedTuple

import numpy as np

from mocapd.calibration.camera import CameraModel
from mocapd.calibration.triangulate import reprojection_error, triangulate
from mocapd.fitting.roi import Roi, roi_from_body
from mocapd.fitting.types import HALPE_INDEX, N_KP

_PAIRS = ("eye", "ear", "shoulder", "elbow", "wrist", "hip", "knee", "ankle", "big_toe", "small_toe", "heel")
_CENTRE = ("nose", "neck", "hip")
#: (a, b) Halpe indices: the swap-free points are the midpoints (a == b: the keypoint itself)
BODY_POINTS = tuple((HALPE_INDEX[n], HALPE_INDEX[n]) for n in _CENTRE) + tuple(
    (HALPE_INDEX["l_" + n], HALPE_INDEX["r_" + n]) for n in _PAIRS)
_HIPS = BODY_POINTS.index((HALPE_INDEX["l_hip"], HALPE_INDEX["r_hip"]))
_SHOULDERS = BODY_POINTS.index((HALPE_INDEX["l_shoulder"], HALPE_INDEX["r_shoulder"]))


class Choice(NamedTuple):
    """The views that see the followed person (indices into the views given), its centre
    (world metres: mid-hips, else mid-shoulders) and each given view's median error (px)
    against the chosen views' triangulation (NaN: no keypoints)."""

    views: tuple[int, ...]
    centre: np.ndarray
    error_px: np.ndarray
    points: np.ndarray  # (P, 3) the swap-free points triangulated from ``views`` (NaN: not seen)


def body_points(uv: np.ndarray, conf: np.ndarray, min_conf: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(C, 26, 2), (C, 26) → swap-free points (C, P, 2) and their confidence (C, P):
    a pair counts only where both of its keypoints are confident."""
    uv = np.asarray(uv, np.float64)
    conf = np.asarray(conf, np.float64)
    a = np.array([p[0] for p in BODY_POINTS])
    b = np.array([p[1] for p in BODY_POINTS])
    pts = 0.5 * (uv[:, a] + uv[:, b])
    w = np.minimum(conf[:, a], conf[:, b])
    ok = (w > min_conf) & np.isfinite(pts).all(-1)
    return np.where(ok[..., None], pts, np.nan), np.where(ok, w, 0.0)


def person_size_px(uv: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """(C,) the extent (longer side of the box) of each view's confident keypoints."""
    out = np.zeros(len(uv))
    for c in range(len(uv)):
        p = uv[c][(conf[c] > 0) & np.isfinite(uv[c]).all(-1)]
        if len(p) >= 2:
            out[c] = float((p.max(0) - p.min(0)).max())
    return out


def _errors(cams, pts, w, views) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate the swap-free points from ``views`` alone (every view kept) → the
    points (P, 3) and every view's median reprojection error against them (C,)."""
    sub = list(views)
    xyz, _, _ = triangulate([cams[i] for i in sub], pts[sub], w[sub], min_views=2, max_error_px=1e12,
                            full_parallax_deg=0.0, min_parallax_deg=0.0, refine_iters=2)
    err = reprojection_error(cams, xyz, pts, w)
    med = np.full(len(cams), np.nan)
    for c in range(len(cams)):
        e = err[c][np.isfinite(err[c])]
        if len(e) >= 3:
            med[c] = float(np.median(e))
    return xyz, med


def _centre(xyz: np.ndarray) -> np.ndarray:
    for i in (_HIPS, _SHOULDERS):
        if np.isfinite(xyz[i]).all():
            return xyz[i]
    ok = np.isfinite(xyz).all(-1)
    return xyz[ok].mean(0) if ok.any() else np.full(3, np.nan)


def aim_point(cams: list[CameraModel]) -> np.ndarray:
    """The point nearest every camera's optical axis (least squares): where the rig looks,
    the middle of its capture volume."""
    A = np.zeros((3, 3))
    rhs = np.zeros(3)
    for cam in cams:
        d = np.asarray(cam.R, np.float64)[2]  # the optical axis (camera z) in the world
        d = d / np.linalg.norm(d)
        M = np.eye(3) - np.outer(d, d)
        A += M
        rhs += M @ np.asarray(cam.center_world, np.float64)
    return np.linalg.lstsq(A, rhs, rcond=None)[0]


def choose_views(
    cams: list[CameraModel],
    uv: np.ndarray,
    conf: np.ndarray,
    *,
    prefer: np.ndarray | None = None,
    prefer_radius_m: float = 0.3,
    aim: np.ndarray | None = None,
    switch: bool = True,
    avoid: np.ndarray | None = None,
    avoid_radius_m: float = 0.3,
    tol_frac: float = 0.05,
    min_tol_px: float = 15.0,
    min_points: int = 4,
) -> Choice | None:
    """The largest set of views (two at least) whose keypoints are one person.

    uv (C, 26, 2) pixels, conf (C, 26) (0 = missing; a view without keypoints is all 0).
    A view agrees with a set of views when its median error against their triangulation is
    at most ``max(min_tol_px, tol_frac × the person's size in it)``. Among the sets of views
    that agree: with ``prefer`` (the centre of the person the rig follows, world metres),
    the largest whose centre is within ``prefer_radius_m`` of it, so the rig keeps its
    person while another is seen by more views; else (start, re-acquisition, or the followed
    person not seen consistently, with ``switch``) the largest, ties to the one nearest
    ``aim`` (the rig's :func:`aim_point`), then to the smallest error. With ``avoid`` (world
    metres: the person followed so far, when the operator asks for another) a set whose centre
    is within ``avoid_radius_m`` of it is never chosen. None when no two views agree (on anyone
    but ``avoid``), or (``switch=False``) none that agree are near ``prefer``.
    """
    uv = np.asarray(uv, np.float64)
    conf = np.asarray(conf, np.float64)
    C = len(cams)
    pts, w = body_points(uv, conf)
    seen = [c for c in range(C) if (w[c] > 0).sum() >= min_points]
    tol = np.maximum(min_tol_px, tol_frac * person_size_px(uv, conf))
    found: list[tuple[tuple[int, ...], np.ndarray, np.ndarray, np.ndarray]] = []
    for k in range(len(seen), 1, -1):
        for sub in combinations(seen, k):
            if any(set(sub) <= set(f[0]) for f in found):
                continue  # inside a larger set that agrees
            xyz, med = _errors(cams, pts, w, sub)
            if all(np.isfinite(med[i]) and med[i] <= tol[i] for i in sub):
                found.append((sub, _centre(xyz), med, xyz))
        if len(found) == 1 and len(found[0][0]) == len(seen):
            break  # every view agrees: the common case, one triangulation
    found = [f for f in found if np.isfinite(f[1]).all()]
    if avoid is not None and np.isfinite(avoid).all():
        found = [f for f in found if np.linalg.norm(f[1] - avoid) > avoid_radius_m]
    if not found:
        return None

    def err(f):
        return float(np.nanmean(f[2][list(f[0])]))

    if prefer is not None and np.isfinite(prefer).all():
        near = [f for f in found if np.linalg.norm(f[1] - prefer) <= prefer_radius_m]
        if near:
            return Choice(*max(near, key=lambda f: (len(f[0]), -err(f))))
        if not switch:
            return None

    def off_aim(f):
        return float(np.linalg.norm(f[1] - aim)) if aim is not None else 0.0

    return Choice(*max(found, key=lambda f: (len(f[0]), -off_aim(f), -err(f))))


def body_from_points(points: np.ndarray) -> np.ndarray:
    """(P, D) swap-free points → (26, D) Halpe keypoints (both keypoints of a pair at their
    midpoint; NaN where unknown): enough for a region (:func:`mocapd.fitting.roi.roi_from_body`)."""
    points = np.asarray(points, np.float64)
    out = np.full((26, points.shape[-1]), np.nan)
    for (a, b), p in zip(BODY_POINTS, points, strict=True):
        out[a] = p
        out[b] = p
    return out


def region_in_view(cam: CameraModel, body: np.ndarray, size_wh) -> Roi | None:
    """The region of ``body`` ((26, 3) world, NaN unknown: :func:`body_from_points`) in the view
    of ``cam`` with frames of ``size_wh``: None when fewer than 4 of its points are known, one is
    behind or at the camera, or the region's centre is more than a quarter frame outside it."""
    ok = np.isfinite(body).all(-1)
    if ok.sum() < 4 or (cam.world_to_cam(body[ok])[:, 2] <= 0.05).any():
        return None
    b2 = np.full((N_KP, 2), np.nan)
    b2[ok] = cam.project(body[ok])
    roi = roi_from_body(np.nan_to_num(b2), ok.astype(np.float64), min_conf=0.5)
    w, h = size_wh
    if roi is None or not (-0.25 * w <= roi.cx <= 1.25 * w and -0.25 * h <= roi.cy <= 1.25 * h):
        return None
    return roi
