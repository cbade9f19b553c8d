"""bench/views.py: a subset's poses are scored with each frame's own shape."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tests.scripts import load_script  # noqa: E402


class _Held:
    """A held-out view that records what it is asked to score (one error per frame)."""

    def __init__(self):
        self.betas = None

    def errors(self, body, timestamps_ns, pose_aa, betas, trans, scale):
        self.betas = np.array(betas)
        return np.ones((len(timestamps_ns), 26))


def _poses(path: Path, per_frame: bool) -> np.ndarray:
    T = 4
    rows = np.arange(T * 10, dtype=np.float64).reshape(T, 10) * 0.01
    rows[2] = np.nan  # (a row without a pose)
    poses = np.zeros((T, 72))
    poses[2] = np.nan
    arrays = {"poses": poses, "betas": rows[3], "trans": np.zeros((T, 3)), "scale": np.ones(T),
              "timestamps_ns": np.arange(T) * 16_666_667}
    if per_frame:
        arrays["betas_per_frame"] = rows
    np.savez(path, **arrays)
    return rows


def test_each_frame_is_scored_with_its_own_shape_where_the_poses_file_has_it(tmp_path):
    """POSES.npz's ``betas`` is the last pose's shape; a streaming fit settles its shape over the
    first frames, so scoring every frame with the last one's put the early frames' keypoints
    where that body's are, not where the fit's were. ``betas_per_frame`` holds each row's own:
    used where present; a file without it is scored with ``betas`` as before."""
    views = load_script("bench/views.py", "bench_views")
    rows = _poses(tmp_path / "p.npz", per_frame=True)
    held = _Held()
    r = views.score(None, tmp_path / "p.npz", held)
    np.testing.assert_array_equal(held.betas, rows[[0, 1, 3]])
    assert r["n"] > 0
    _poses(tmp_path / "old.npz", per_frame=False)
    views.score(None, tmp_path / "old.npz", held)
    np.testing.assert_array_equal(held.betas, np.broadcast_to(rows[3], (3, 10)))
