"""ViewAligner: each view of a frame set interpolated to the set's time (calibration/align.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.calibration.align import ALIGN_MAX_GAP_NS, ViewAligner

MS = 1_000_000
N = 26


def pattern(t_ns: float) -> np.ndarray:
    """(N, 2) keypoints moving along straight lines: 1 px/ms right, 0.5 px/ms down, per point."""
    base = np.stack([np.linspace(100, 600, N), np.linspace(50, 400, N)], axis=1)
    return base + np.array([1.0, 0.5]) * (t_ns / MS) * np.linspace(0.5, 1.5, N)[:, None]


def views(times_ns, conf=0.9):
    uv = np.stack([pattern(t) for t in times_ns])
    return uv, np.full(uv.shape[:2], conf)


def test_a_late_view_lands_on_the_set_time_between_its_two_frames():
    al = ViewAligner(min_conf=0.3)
    # a: on time at 0, 33, 66 ms; b: 12 ms late each time (free-running 30 fps cameras)
    for k, t in enumerate((0, 33 * MS, 66 * MS)):
        uv, conf = views([t, t + 12 * MS])
        out, c, moved = al(["a", "b"], uv, conf, [t, t + 12 * MS], t)
        np.testing.assert_array_equal(out[0], uv[0])  # the view at the set's time is as it came
        if k == 0:  # no previous frame of b: left as it came
            assert not moved.any() and np.array_equal(out, uv)
        else:
            assert moved.tolist() == [False, True]
            np.testing.assert_allclose(out[1], pattern(t), atol=1e-9)
            assert np.abs(uv[1] - pattern(t)).max() > 5  # (it was 12 ms of motion off)
        np.testing.assert_array_equal(c, conf)


def test_what_is_kept_is_the_observation_not_the_interpolated_value():
    """Each interpolation is between two things the view saw, at their own times."""
    al = ViewAligner()
    t_b = [5 * MS, 38 * MS, 71 * MS]
    for t_ref, tb in zip((0, 33 * MS, 66 * MS), t_b, strict=True):
        uv, conf = views([t_ref, tb])
        out, _, _ = al(["a", "b"], uv, conf, [t_ref, tb], t_ref)
    np.testing.assert_allclose(out[1], pattern(66 * MS), atol=1e-9)
    tb, ub, _, _ = al._last["b"]
    assert tb == 71 * MS and np.allclose(ub, pattern(71 * MS))


def test_a_keypoint_either_frame_did_not_see_is_left_and_the_confidence_is_the_lower():
    al = ViewAligner(min_conf=0.3)
    uv0, c0 = views([10 * MS])
    c0[0, 3] = 0.1  # unsure in the previous frame
    c0[0, 5] = 0.5
    al(["b"], uv0, c0, [10 * MS], 0)
    uv1, c1 = views([43 * MS])
    c1[0, 7] = 0.2  # unsure now
    uv1[0, 9] = np.nan
    out, c, moved = al(["b"], uv1, c1, [43 * MS], 33 * MS)
    assert moved.tolist() == [True]
    for i in (3, 7, 9):
        np.testing.assert_array_equal(out[0, i], uv1[0, i])
    assert c[0, 3] == pytest.approx(0.9) and c[0, 7] == pytest.approx(0.2) and c[0, 5] == pytest.approx(0.5)
    ok = np.setdiff1d(np.arange(N), [3, 7, 9])
    np.testing.assert_allclose(out[0, ok], pattern(33 * MS)[ok], atol=1e-9)


@pytest.mark.parametrize("case", ["gap", "previous_not_older", "on_time", "after_reset", "other_mark"])
def test_views_it_cannot_bracket_are_left_as_they_came(case):
    al = ViewAligner()
    t_prev, t_now, t_ref = 10 * MS, 43 * MS, 33 * MS
    if case == "gap":  # a camera that dropped frames: the path between is not a straight line
        t_prev = t_now - ALIGN_MAX_GAP_NS - 1
    elif case == "previous_not_older":
        t_prev = t_ref
    elif case == "on_time":
        t_now = t_ref
    al(["b"], *views([t_prev]), [t_prev], t_prev, [((640, 480), 0)])
    if case == "after_reset":
        al.reset()
    uv, conf = views([t_now])
    # (another frame size, or a looping file's next pass: the pipeline's marks)
    mark = ((640, 480), 1) if case == "other_mark" else ((640, 480), 0)
    out, c, moved = al(["b"], uv, conf, [t_now], t_ref, [mark])
    assert not moved.any() and np.array_equal(out, uv) and np.array_equal(c, conf)
    # and exactly at the gap limit it still is
    if case == "gap":
        al2 = ViewAligner()
        al2(["b"], *views([t_now - ALIGN_MAX_GAP_NS]), [t_now - ALIGN_MAX_GAP_NS], 0)
        assert al2(["b"], uv, conf, [t_now], t_ref)[2].all()


def test_mismatched_shapes_are_refused_naming_them():
    with pytest.raises(ValueError, match=r"uv \(2, 26, 2\) / conf \(2, 25\) / 2 names"):
        ViewAligner()(["a", "b"], np.zeros((2, N, 2)), np.zeros((2, N - 1)), [0, 0], 0)
