"""A uniform time grid for file outputs whose frames are evenly spaced (BVH's ``Frame
Time``, AMASS's ``mocap_framerate``) while poses are not: a live pipeline drops the frames
it cannot fit in time.

Each pose goes to the grid slot nearest its timestamp. The slots a gap skipped are filled
by interpolating between the poses around it; a pose that falls in a slot already written
is left out (a pose rate above the grid's); a silence longer than :data:`MAX_FILL_S` is not
filled: the grid restarts at the next pose.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mocapd.fitting import rotations as rot

MAX_FILL_S = 10.0  # a longer gap between poses restarts the grid instead of being filled
ESTIMATE_FRAMES = 30  # without a configured fps, the spacing comes from this many first poses


def grid_spacing(t_ns: Sequence[int], fps: float | None = None) -> float:
    """The grid's spacing in seconds: ``1 / fps``, else from the timestamps (the first
    :data:`ESTIMATE_FRAMES`): their median interval counts the slots they span (a dropped
    frame is two), and the span over that count is the spacing, free of the bias a jitter
    pattern gives the median itself; 1/30 s with fewer than two distinct times."""
    if fps:
        return 1.0 / float(fps)
    t = np.asarray(t_ns[:ESTIMATE_FRAMES], dtype=np.float64) * 1e-9
    d = np.diff(t)
    d = d[d > 0]
    if not len(d):
        return 1.0 / 30.0
    n = round((t[-1] - t[0]) / float(np.median(d)))
    return (t[-1] - t[0]) / n if n >= 1 else float(np.median(d))


class TimeGrid:
    """Slots for timestamps that come in order: :meth:`place` says how far each advances."""

    def __init__(self, dt_s: float) -> None:
        self.dt = float(dt_s)
        self._t0: int | None = None  # the grid's origin (ns)
        self.slot = -1  # the last slot placed

    def place(self, t_ns: int) -> int:
        """How many slots the pose at ``t_ns`` advances the grid: 1 = the next one, k > 1 =
        it lands k - 1 slots after it (those are to be filled), 0 = in the slot already
        placed (leave it out)."""
        t_ns = int(t_ns)
        if self._t0 is None:
            self._t0, self.slot = t_ns, 0
            return 1
        k = round((t_ns - self._t0) * 1e-9 / self.dt)
        if k <= self.slot:
            return 0
        if (k - self.slot - 1) * self.dt > MAX_FILL_S:  # a long silence: not filled
            k = self.slot + 1
            self._t0 = t_ns - round(k * self.dt * 1e9)
        n, self.slot = k - self.slot, k
        return n


def interpolate_rotvecs(a: np.ndarray, b: np.ndarray, w) -> np.ndarray:
    """Axis-angle rotations (..., 3) ``w`` of the way from ``a`` to ``b`` (quaternion nlerp
    along the shorter arc; ``w`` broadcasts against the leading axes)."""
    q = rot.quat_nlerp(rot.rotvec_to_quat(a), rot.rotvec_to_quat(b), np.asarray(w, dtype=np.float64)[..., None])
    return rot.quat_to_rotvec(q)


def resample_plan(t_ns: Sequence[int], dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The uniform frames for poses at ``t_ns`` (in order): ``(a, b, w, filled)``, one entry
    per output frame: it is ``w`` of the way from pose ``a`` to pose ``b`` (``a == b``,
    ``w = 0`` for a pose at its own slot), ``filled`` where it was interpolated. Poses left
    out (a slot already taken) appear in no frame."""
    g = TimeGrid(dt_s)
    a, b, w, filled = [], [], [], []
    last = -1
    for i, t in enumerate(t_ns):
        n = g.place(t)
        if n == 0:
            continue
        for m in range(1, n):
            a.append(last), b.append(i), w.append(m / n), filled.append(True)
        a.append(i), b.append(i), w.append(0.0), filled.append(False)
        last = i
    return (np.array(a, dtype=np.int64), np.array(b, dtype=np.int64), np.array(w, dtype=np.float64),
            np.array(filled, dtype=bool))  # fmt: skip
