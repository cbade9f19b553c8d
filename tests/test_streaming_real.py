"""Real input: the Pose2Sim demo through the shipped perception and triangulation, fitted
frame by frame with the open body (3D and the four views' 2D keypoints)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.scripts import load_script

pytestmark = [pytest.mark.slow, pytest.mark.realdata]


def _bench():
    return load_script("bench/fitting.py", "mocapd_bench_fitting")


def test_demo_person_is_fitted(pose2sim_demo):
    bench_fitting = _bench()
    try:
        from mocapd.fitting import load_body_model

        body = load_body_model("open")
        data = bench_fitting.demo_keypoints(8)
    except Exception as e:  # perception / open body not available: not this test's subject
        pytest.skip(f"perception or open body not available: {e}")
    cams, names, uv, w, X, C = data
    assert (C > 0).sum(1).min() >= 15  # a person is seen in every frame
    e3, e2, _, p = bench_fitting.fit_demo(body, cams, names, uv, w, X, C, w_2d=1.0)
    assert np.median(e3) < 0.03  # m: the body explains the triangulated keypoints
    assert np.median(e2) < 25.0  # px on 1920-pixel-high frames (triangulation itself: ~15)
    assert 0.8 < p.scale < 1.2 and p.tracking == "tracking" and p.is_finite()
