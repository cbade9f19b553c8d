"""Triangulation that knows when it cannot see depth, and outlier views judged after the final solve.

Expectations are computed here independently of mocapd.calibration.triangulate: ray angles
from the camera centres, depth scatter from OpenCV's triangulatePoints on noisy pixels.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mocapd.calibration.camera import CameraModel
from mocapd.calibration.triangulate import triangulate

SIZE = (1080, 1920)
F = 1600.0
TARGET = np.array([0.0, 1.0, 0.0])


def _cam(name, eye, target=TARGET):
    K = np.array([[F, 0, SIZE[0] / 2], [0, F, SIZE[1] / 2], [0, 0, 1]])
    return CameraModel(name, K, np.zeros(5), SIZE).look_at(eye, target)


def pair_rig(baseline_m, distance_m=3.5):
    """Two cameras baseline_m apart, both distance_m from TARGET and looking at it."""
    half = np.arcsin(baseline_m / 2 / distance_m)
    eyes = [TARGET + distance_m * np.array([np.sin(s * half), 0.0, np.cos(s * half)]) for s in (-1, 1)]
    return [_cam(f"cam{i + 1}", e) for i, e in enumerate(eyes)]


def ray_angle_deg(cams, X):
    """Largest angle between the rays from the camera centres to X (from the centres alone)."""
    d = [(X - c.center_world) / np.linalg.norm(X - c.center_world) for c in cams]
    return max(np.degrees(np.arccos(np.clip(a @ b, -1, 1))) for i, a in enumerate(d) for b in d[i + 1:])


def _project(cams, X):
    return np.stack([c.project(np.atleast_2d(X)) for c in cams])


@pytest.mark.parametrize("baseline_m", [0.05, 0.15])
def test_near_parallel_pair_is_dropped(baseline_m):
    """Two cameras 5-15 cm apart at 3.5 m: rays under 3 deg apart; the depth is undetermined
    (2.5 px of noise moves it more than 10 cm), so the point is not triangulated."""
    cams = pair_rig(baseline_m)
    assert ray_angle_deg(cams, TARGET) < 3.0
    uv = _project(cams, TARGET)
    xyz, c, used = triangulate(cams, uv, np.full((2, 1), 0.9))
    assert np.isnan(xyz).all() and c[0] == 0.0 and not used.any()
    # the same pair with the check off triangulates it, at full confidence: what the old code did
    xyz_off, c_off, _ = triangulate(cams, uv, np.full((2, 1), 0.9), full_parallax_deg=0, min_parallax_deg=0)
    np.testing.assert_allclose(xyz_off[0], TARGET, atol=1e-6)
    assert c_off[0] == pytest.approx(0.9)


def test_confidence_falls_smoothly_with_parallax():
    """Between 3 and 15 deg the confidence is the view confidence times the depth information
    relative to that at 15 deg: (sin^2(a/2) - sin^2(1.5)) / (sin^2(7.5) - sin^2(1.5)), a the
    ray angle (two views at equal distance, point on both optical axes)."""
    s2 = lambda deg: np.sin(np.radians(deg) / 2) ** 2  # noqa: E731
    out = []
    for b in (0.25, 0.4, 0.6, 0.8, 0.9):
        cams = pair_rig(b)
        a = ray_angle_deg(cams, TARGET)
        assert 3.0 < a < 15.0
        _, c, used = triangulate(cams, _project(cams, TARGET), np.full((2, 1), 0.8))
        expect = 0.8 * (s2(a) - s2(3.0)) / (s2(15.0) - s2(3.0))
        assert c[0] == pytest.approx(expect, rel=1e-6) and used.all()
        out.append(c[0])
    assert np.all(np.diff(out) > 0) and 0 < out[0] < 0.1 < 0.6 < out[-1] < 0.8


def test_well_separated_rig_keeps_full_confidence():
    """Four cameras around the person: every point keeps the mean confidence of its views, and
    conditioning() reports the rays' angle (two views, equal distances) and the depth scatter
    OpenCV's triangulation shows under 1 px of noise."""
    from mocapd.calibration.triangulate import conditioning

    rng = np.random.default_rng(0)
    eyes = [TARGET + 3.2 * np.array([np.cos(a), 0.3, np.sin(a)]) for a in np.radians([10, 95, 180, 275])]
    cams = [_cam(f"cam{i}", e) for i, e in enumerate(eyes)]
    X = TARGET + rng.uniform(-0.4, 0.4, (50, 3))
    conf = rng.uniform(0.5, 1.0, (4, 50))
    uv = _project(cams, X) + rng.normal(0, 1.0, (4, 50, 2))
    xyz, c, used = triangulate(cams, uv, conf)
    assert used.all() and np.linalg.norm(xyz - X, axis=1).max() < 0.01
    np.testing.assert_allclose(c, conf.mean(0), rtol=1e-12)

    # two views at equal distance, the point on both optical axes: parallax = the rays' angle
    pair = pair_rig(1.2)
    par, std = conditioning(pair, TARGET[None], np.ones((2, 1), bool))
    assert par[0] == pytest.approx(ray_angle_deg(pair, TARGET), rel=1e-6)
    # depth scatter of OpenCV's linear triangulation under 1 px of noise per view
    P = [c.K @ np.hstack([c.R, c.t[:, None]]) for c in pair]
    uv0 = _project(pair, TARGET)[:, 0]
    n = 4000
    noisy = uv0[:, None] + rng.normal(0, 1.0, (2, n, 2))
    Xh = cv2.triangulatePoints(P[0], P[1], noisy[0].T, noisy[1].T)
    Xcv = (Xh[:3] / Xh[3]).T - TARGET
    worst = np.sqrt(np.linalg.eigvalsh(np.cov(Xcv.T))[-1])
    assert std[0] == pytest.approx(worst, rel=0.06)
    _, std5 = conditioning(pair, TARGET[None], np.ones((2, 1), bool), noise_px=5.0)
    assert std5[0] == pytest.approx(5 * std[0])
    # one view: no parallax, depth unbounded
    par1, std1 = conditioning(pair, TARGET[None], np.array([[True], [False]]))
    assert par1[0] == 0.0 and np.isinf(std1[0])


def test_facing_cameras_do_not_see_depth_between_them():
    """Two cameras facing each other, the point near the line joining them: its rays are 178 deg
    apart (the largest ray angle looks ideal), yet the depth along that line is as undetermined
    as with two cameras side by side: at 2 deg of parallax it is dropped, at 40 deg kept."""
    from mocapd.calibration.triangulate import conditioning

    a, b = TARGET + [0.0, 0.0, 3.5], TARGET - [0.0, 0.0, 3.5]
    cams = [_cam("front", a, TARGET + [0.0, 0.001, 0.0]), _cam("back", b, TARGET + [0.0, 0.001, 0.0])]
    X = np.stack([TARGET + [3.5 * np.tan(np.radians(1.0)), 0.0, 0.0], TARGET + [3.5 * np.tan(np.radians(20.0)), 0, 0]])
    angles = [ray_angle_deg(cams, x) for x in X]
    assert angles[0] > 177.0 and 180 - angles[1] > 15.0
    xyz, c, used = triangulate(cams, _project(cams, X), np.ones((2, 2)))
    assert np.isnan(xyz[0]).all() and c[0] == 0.0 and not used[:, 0].any()
    np.testing.assert_allclose(xyz[1], X[1], atol=1e-6)
    assert c[1] == 1.0
    par, _ = conditioning(cams, X, np.ones((2, 2), bool))
    # 180 - the rays' angle (the 20-deg-off-axis point within the pinhole's anisotropy there)
    assert par[0] == pytest.approx(180.0 - angles[0], rel=0.02)
    assert par[1] == pytest.approx(180.0 - angles[1], rel=0.1)


def test_far_point_seen_by_a_wide_rig_is_dropped():
    """A point far away from a rig with a 1.2 m baseline: the rays meet at under 3 deg, so its
    depth is not trusted; near points of the same rig keep their confidence."""
    cams = pair_rig(1.2)
    axis = (cams[0].center_world + cams[1].center_world) / 2 - TARGET
    far = TARGET - 30.0 * axis / np.linalg.norm(axis)  # 33.5 m from the cameras, straight ahead
    assert ray_angle_deg(cams, far) < 3.0 < 15.0 < ray_angle_deg(cams, TARGET)
    X = np.stack([TARGET, far])
    xyz, c, _ = triangulate(cams, _project(cams, X), np.ones((2, 2)))
    np.testing.assert_allclose(xyz[0], TARGET, atol=1e-6)
    assert c[0] == 1.0 and c[1] == 0.0 and np.isnan(xyz[1]).all()


def test_parallax_settings_are_checked():
    cams = pair_rig(1.0)
    with pytest.raises(ValueError, match="parallax"):
        triangulate(cams, _project(cams, TARGET), None, full_parallax_deg=2.0, min_parallax_deg=5.0)


# ------------------------------------------------- a view 1.3 times the threshold off
def _ring(n):
    """n cameras on a 3 m circle around TARGET, 1.6 m high (a mocap rig), no distortion."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False) + 0.2
    return [_cam(f"cam{i}", [3.0 * np.cos(t), 1.6, 3.0 * np.sin(t)]) for i, t in enumerate(a)]


def _offset(uv, view, k, deg):
    """uv with one view moved k times the outlier threshold (3 % of 1920 px) in the image
    directions deg (one per point; 90 = up/down)."""
    a = np.radians(deg)
    out = uv.copy()
    out[view] += k * 0.03 * 1920 * np.stack([np.cos(a), np.sin(a)], -1)
    return out


@pytest.mark.parametrize("n_cams", [4, 5])
def test_view_beyond_the_threshold_is_dropped(n_cams):
    """One view 1.3 times the outlier threshold (57.6 px) from where the point is, in a
    direction the other views see: not used, and the point is where the others put it. It
    used to be kept: the solve with all views moves about a quarter of the way towards it,
    so it reprojected within the threshold of the point it had pulled (0.95 times it)."""
    cams = _ring(n_cams)
    rng = np.random.default_rng(1)
    X = TARGET + rng.uniform(-0.3, 0.3, (24, 3))
    deg = np.r_[np.linspace(60, 120, 12), np.linspace(240, 300, 12)]
    xyz, _, used = triangulate(cams, _offset(_project(cams, X), 1, 1.3, deg), None)
    assert not used[1].any() and used[[i for i in range(n_cams) if i != 1]].all()
    np.testing.assert_allclose(xyz, X, atol=1e-6)  # the others are exact here
    # the threshold still means pixels: a view 0.8 times it off is kept
    _, _, used = triangulate(cams, _offset(_project(cams, X), 1, 0.8, np.linspace(0, 360, 24)), None)
    assert used.all()


def test_an_error_only_one_other_view_witnesses_counts_as_a_two_view_disagreement():
    """Four cameras in a ring: a horizontal error of cam1 is seen only by the camera facing it
    (for the two others it is depth, and they face each other too), so it is a disagreement
    between two views that neither can be blamed for, judged as two views are: by how much
    leaving the view out lowers the squared reprojection errors, 1/sqrt(2) of the 1.3
    thresholds of disagreement, 0.92 (kept). At 1.6 thresholds it is 1.13: dropped."""
    cams = _ring(4)
    X = np.repeat(TARGET[None], 2, axis=0)
    deg = np.array([0.0, 180.0])
    _, _, used = triangulate(cams, _offset(_project(cams, X), 1, 1.3, deg), None)
    assert used.all()
    xyz, _, used = triangulate(cams, _offset(_project(cams, X), 1, 1.6, deg), None)
    assert not used[1].any() and used[[0, 2, 3]].all()
    np.testing.assert_allclose(xyz, X, atol=1e-6)


def test_no_view_used_lies_beyond_the_threshold_of_the_point_returned():
    """Whatever the consensus chose, a view farther than the threshold from the final point
    (projected here with the camera model, independently) is not counted as used: the inlier
    test used to be made before the final solve moved the point."""
    rng = np.random.default_rng(2)
    thr = 0.03 * 1920
    for n_cams in (3, 4):  # (with 3, the error from the final point decides; with 4, see above)
        cams = _ring(n_cams)
        X = TARGET + rng.uniform(-0.4, 0.4, (300, 3))
        uv = _project(cams, X) + rng.normal(0, 6.0, (n_cams, 300, 2))
        k = rng.uniform(0.9, 2.0, 300)
        a = rng.uniform(0, 2 * np.pi, 300)
        v = rng.integers(0, n_cams, 300)
        uv[v, np.arange(300)] += (k * thr)[:, None] * np.stack([np.cos(a), np.sin(a)], -1)
        conf = rng.uniform(0.4, 1.0, (n_cams, 300))
        xyz, _, used = triangulate(cams, uv, conf)
        for c, cam in enumerate(cams):
            m = used[c]
            e = np.linalg.norm(cam.project(xyz[m]) - uv[c, m], axis=1)
            assert e.max() < thr, (n_cams, c, e.max())


def test_equal_parallax_limits_are_a_step_not_a_ramp():
    """min_parallax_deg == full_parallax_deg > 0: a point whose rays meet under it is dropped,
    one over it keeps its views' confidence whole (no ramp between)."""
    narrow, wide = pair_rig(0.15), pair_rig(1.0)  # ~2.5 and ~16 degrees at 3.5 m
    assert ray_angle_deg(narrow, TARGET) < 5.0 < ray_angle_deg(wide, TARGET) < 20.0
    kw = dict(full_parallax_deg=5.0, min_parallax_deg=5.0)
    xyz, c, used = triangulate(narrow, _project(narrow, TARGET), np.full((2, 1), 0.9), **kw)
    assert np.isnan(xyz).all() and c[0] == 0.0 and not used.any()
    xyz, c, used = triangulate(wide, _project(wide, TARGET), np.full((2, 1), 0.9), **kw)
    np.testing.assert_allclose(xyz[0], TARGET, atol=1e-6)
    assert c[0] == pytest.approx(0.9) and used.all()


def test_one_camera_or_one_view_per_point_triangulates_nothing():
    """One camera (a rig whose other cameras are gone), or every point seen in one view only:
    NaN points with confidence 0 and no view used, not a depth made up from one ray. A single
    point may be given as (C, 2)."""
    cams = pair_rig(1.0)
    uv = _project(cams, TARGET)  # (2, 1, 2)
    xyz, c, used = triangulate(cams[:1], uv[:1, 0])
    assert xyz.shape == (1, 3) and np.isnan(xyz).all() and c.tolist() == [0.0] and not used.any()
    X = np.array([TARGET, TARGET + [0.2, 0.0, 0.0]])
    uv2 = _project(cams, X)
    uv2[0, 1] = np.nan
    uv2[1, 0] = np.nan
    xyz, c, used = triangulate(cams, uv2)
    assert np.isnan(xyz).all() and (c == 0).all() and not used.any()
    xyz, c, used = triangulate(cams, uv[:, 0])  # (C, 2): one point
    np.testing.assert_allclose(xyz, [TARGET], atol=1e-6)
