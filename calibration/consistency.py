"""Whether one calibrated view still agrees with the others: a camera knocked or re-aimed
after its calibration keeps its stale pose, and its keypoints then land away from where the
other views put the body.

:func:`view_disagreement_px` is the robust measure: the held view's keypoints against where
the other views place them (their triangulation projected into it; with one other view, that
view's rays, which project to its epipolar lines), the median over the keypoints seen, each
left/right group (arms, legs, face) scored the better of its two labellings (a detector that
took the left leg for the right one is no moved camera). Used by the pipeline
to hold a camera out of the fusion after a cut in its pictures, and to let it rejoin once it
agrees again (``Pipeline._check_held``; the thresholds and the demo's numbers are in
docs/architecture.md, "Daemon, a camera moved after its calibration").
"""

from __future__ import annotations

import numpy as np

from mocapd.calibration.camera import CameraModel
from mocapd.fitting.types import LR_GROUPS, LR_MIRROR

#: fewer keypoints seen by the held view and placed by the others than this: no judgement
MIN_KEYPOINTS = 6

_GROUPS = [(np.array([a for a, _ in g]), np.array([b for _, b in g])) for g in LR_GROUPS]


def _nearest_on_ray(cam_o: CameraModel, uv_o: np.ndarray, cam_h: CameraModel, uv_h: np.ndarray) -> np.ndarray:
    """(N, 3) world: for each keypoint, the point of view ``o``'s ray nearest to view ``h``'s
    ray (NaN where the rays are parallel or the point lies behind either camera)."""
    def rays(cam, uv):
        xn = cam.undistort_points(uv)
        d = np.concatenate([xn, np.ones((len(xn), 1))], axis=1) @ cam.R  # world directions
        return cam.center_world, d / np.linalg.norm(d, axis=1, keepdims=True)

    c1, d1 = rays(cam_o, uv_o)
    c2, d2 = rays(cam_h, uv_h)
    w = c1 - c2
    b = np.sum(d1 * d2, axis=1)
    den = 1.0 - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * (d2 @ w) - (d1 @ w)) / den  # along ray o
        t = (d2 @ w - b * (d1 @ w)) / den  # along ray h
    out = c1 + s[:, None] * d1
    bad = ~(np.isfinite(s) & (s > 0) & (t > 0) & (den > 1e-9))
    out[bad] = np.nan
    return out


def view_disagreement_px(cam: CameraModel, uv: np.ndarray, conf: np.ndarray, others: list[CameraModel],
                         others_uv: np.ndarray, others_conf: np.ndarray, *, min_conf: float = 0.3,
                         triangulate=None) -> float | None:
    """How far (pixels, in ``cam``'s image) one view's keypoints lie from where the other
    views place them, the median over the keypoints seen (each left/right group of the view
    scored the better of its two labellings). None: fewer than :data:`MIN_KEYPOINTS`
    keypoints to judge by.

    cam, uv (N, 2) distorted pixels, conf (N,): the view judged. others: the views it is
    judged against, others_uv (M, N, 2), others_conf (M, N) (their own left/right swaps
    already undone). With two or more others they are triangulated (``triangulate``,
    :func:`mocapd.calibration.triangulate.triangulate` unless given) and projected into
    ``cam``; with one, each keypoint is compared with the point of that view's ray nearest its
    own ray: its distance to that view's epipolar line, which says nothing of a move along the
    line (a depth change explains it: a rig of two views cannot see such a move by geometry
    alone, and the pipeline asks the camera's picture too). A keypoint counts where its
    confidence is at least ``min_conf`` in the view and in the others used."""
    uv = np.asarray(uv, dtype=np.float64)
    conf = np.asarray(conf, dtype=np.float64)
    ouv = np.asarray(others_uv, dtype=np.float64)
    ocf = np.asarray(others_conf, dtype=np.float64)
    n = len(uv)
    if uv.shape != (n, 2) or conf.shape != (n,):
        raise ValueError(f"view_disagreement_px: uv must be (N, 2) and conf (N,), got {uv.shape} and {conf.shape}")
    m_o = len(others)
    if m_o < 1 or ouv.shape != (m_o, n, 2) or ocf.shape != (m_o, n):
        raise ValueError(f"view_disagreement_px: {m_o} other view(s) need others_uv ({m_o}, {n}, 2) "
                         f"and others_conf ({m_o}, {n}), got {ouv.shape} and {ocf.shape}")
    seen = (conf >= min_conf) & np.isfinite(uv).all(-1)
    if m_o >= 2:
        if triangulate is None:
            from mocapd.calibration.triangulate import triangulate
        xyz, c3, _ = triangulate(list(others), ouv, np.where(ocf >= min_conf, ocf, 0.0), min_views=2)
        xyz = np.asarray(xyz, dtype=np.float64)
        placed = np.isfinite(xyz).all(-1) & (np.asarray(c3) > 0)
        placed &= cam.world_to_cam(np.where(placed[:, None], xyz, 0.0))[:, 2] > 0
        proj = np.full((n, 2), np.nan)
        if placed.any():
            proj[placed] = cam.project(xyz[placed])

        def residual(uv_h, seen_h):
            return np.where(seen_h, np.linalg.norm(uv_h - proj, axis=1), np.nan)
    else:
        ok_o = (ocf[0] >= min_conf) & np.isfinite(ouv[0]).all(-1)

        def residual(uv_h, seen_h):
            r = np.full(n, np.nan)
            m = ok_o & seen_h
            if m.any():
                x = _nearest_on_ray(others[0], ouv[0][m], cam, uv_h[m])
                fine = np.isfinite(x).all(-1)
                if fine.any():
                    idx = np.flatnonzero(m)[fine]
                    r[idx] = np.linalg.norm(cam.project(x[fine]) - uv_h[idx], axis=1)
            return r

    d = residual(uv, seen)
    df = residual(uv[LR_MIRROR], seen[LR_MIRROR])
    for a, b in _GROUPS:
        g = np.concatenate([a, b])
        both = np.isfinite(d[g]) & np.isfinite(df[g])
        if both.sum() >= 2 and df[g][both].mean() < d[g][both].mean():
            d[g] = df[g]
    valid = np.isfinite(d)
    if valid.sum() < MIN_KEYPOINTS:
        return None
    return float(np.median(d[valid]))
