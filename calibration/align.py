"""Bring the views of one frame set to one instant before they are triangulated.

Cameras without hardware sync (webcams) capture at any phase to each other, and the frame
grouper pairs each camera's nearest frames: at 30 fps the views of one set are up to half a
period (16.7 ms) apart. Triangulating them as one instant puts a moving wrist where none of the
views saw it (at 2 m/s, ~3 cm between the views' instants). The set stands for its earliest
frame's time (its timestamp), so every later view is interpolated back to that instant,
keypoint by keypoint, between its previous frame and this one: two observations that bracket
the set's time, so it is an interpolation, never an extrapolation, and it costs no latency
(both frames are already here).

What is kept per camera is its own observation at its own time (after the left/right swap
correction, before any alignment), so a view is always interpolated between two things it saw.
A keypoint is moved only where both frames saw it (confidence above ``min_conf``); it then takes
the lower of the two confidences. A view is left as it came when it has no previous frame, when
its previous frame is not older than the set's time, when the two frames are more than
``max_gap_ns`` apart (a camera that dropped frames or came back: the path between them is not a
straight line), or when the two frames' ``marks`` differ (the pipeline's: the frame size, whose
pixels are not the other size's, and a looping file's pass, whose first frame does not follow
the last). The pipeline forgets every camera's frame when tracking restarts (a clock jump,
another person, a looped file's wrap).
"""

from __future__ import annotations

import numpy as np

#: two frames of one camera farther apart than this are not interpolated between (a 10 fps
#: camera's period; a 30 fps camera that dropped two frames)
ALIGN_MAX_GAP_NS = 100_000_000


class ViewAligner:
    """Per-camera memory of the last observation and the interpolation to a set's time."""

    def __init__(self, min_conf: float = 0.0, max_gap_ns: int = ALIGN_MAX_GAP_NS):
        self.min_conf = float(min_conf)
        self.max_gap_ns = int(max_gap_ns)
        self._last: dict[str, tuple[int, np.ndarray, np.ndarray, object]] = {}

    def reset(self) -> None:
        self._last.clear()

    def __call__(self, names: list[str], uv: np.ndarray, conf: np.ndarray, times_ns, t_ref_ns: int, marks=None):
        """(uv (C,N,2), conf (C,N), moved (C,) bool): each view at ``t_ref_ns``, as far as its
        previous frame allows; then this set's observations are remembered. ``marks``: one
        comparable value per view; a view is interpolated only from a frame with the same."""
        uv = np.asarray(uv, dtype=np.float64)
        conf = np.asarray(conf, dtype=np.float64)
        if uv.ndim != 3 or uv.shape[-1] != 2 or conf.shape != uv.shape[:2] or len(names) != len(uv):
            raise ValueError(f"align: uv {uv.shape} / conf {conf.shape} / {len(names)} names do not match")
        times = [int(t) for t in times_ns]
        marks = [None] * len(names) if marks is None else list(marks)
        t_ref = int(t_ref_ns)
        out_uv, out_conf = uv.copy(), conf.copy()
        moved = np.zeros(len(names), bool)
        for c, name in enumerate(names):
            prev = self._last.get(name)
            t = times[c]
            if prev is None or t <= t_ref:
                continue
            tp, up, cp, mark = prev
            if not (tp < t_ref and t - tp <= self.max_gap_ns) or mark != marks[c]:
                continue
            w = (t_ref - tp) / (t - tp)
            ok = ((conf[c] > self.min_conf) & (cp > self.min_conf) & np.isfinite(uv[c]).all(-1)
                  & np.isfinite(up).all(-1))  # fmt: skip
            if not ok.any():
                continue
            out_uv[c, ok] = up[ok] + w * (uv[c, ok] - up[ok])
            out_conf[c, ok] = np.minimum(conf[c, ok], cp[ok])
            moved[c] = True
        for c, name in enumerate(names):
            self._last[name] = (times[c], uv[c].copy(), conf[c].copy(), marks[c])
        return out_uv, out_conf, moved
