"""A uniform time grid for file outputs whose frames are evenly spaced (BVH's ``Frame
Time``, AMASS's ``mocap_framerate``) while poses are not: a live pipeline drops the frames
it cannot fit in time.

Each slot of the grid holds the pose nearest its time (the other poses of a slot are left
out: a pose rate above the grid's); the slots between two poses (a gap) are filled by
interpolating between those poses at the slots' own times; a silence longer than
:data:`MAX_FILL_S` is not filled: the grid restarts at the next pose, as it does at a pose
more than :data:`MAX_BACK_S` before its last slot (a clock that went back). :class:`GridResampler`
does it as the poses come (BVH), :func:`resample` for a whole take (AMASS).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mocapd.fitting import rotations as rot

MAX_FILL_S = 10.0  # a longer gap between poses restarts the grid instead of being filled
#: a pose this far before the grid's last slot is on a clock that went back (the pipeline
#: follows a camera's clock again after half a second behind): the grid restarts at it, as
#: after a long silence (each such pose was left out, until the new clock caught up)
MAX_BACK_S = 0.5
#: a file sink's grid rate (``[[outputs]] fps``, an AMASS journal's) at most this: each slot is a
#: frame written, so a grid far above the poses' rate fills the file with interpolated frames (at
#: 1e6 fps, 29 MB and 1.3 s for 40 ms of poses; a typo of 1e9 would never finish)
MAX_FPS = 1000.0
ESTIMATE_FRAMES = 30  # without a configured fps, the spacing comes from this many first poses


def grid_spacing(t_ns: Sequence[int], fps: float | None = None, frame_period_s: float | None = None) -> float:
    """The grid's spacing in seconds: ``1 / fps``, else from the timestamps (the first
    :data:`ESTIMATE_FRAMES`): their median interval counts the slots they span (a dropped
    frame is two), and the span over that count is the spacing, free of the bias a jitter
    pattern gives the median itself; 1/30 s with fewer than two distinct times.
    ``frame_period_s``: the cameras' frame period (the pipeline's, from all their frames):
    each interval counts the frames it spans in it instead (the first poses come slowly while
    the kernels compile: their median was four 60 fps frames, a 15 fps grid); one pose alone,
    that period."""
    if fps:
        return 1.0 / float(fps)
    t = np.asarray(t_ns[:ESTIMATE_FRAMES], dtype=np.float64) * 1e-9
    d = np.diff(t)
    d = d[d > 0]
    if frame_period_s:
        if not len(d):
            return 1.0 / snap_rate(1.0 / float(frame_period_s))
        n = int(np.maximum(np.round(d / float(frame_period_s)), 1).sum())
        return 1.0 / snap_rate(n / float(d.sum()))
    if not len(d):
        return 1.0 / 30.0
    n = round((t[-1] - t[0]) / float(np.median(d)))
    return 1.0 / snap_rate(n / (t[-1] - t[0]) if n >= 1 else 1.0 / float(np.median(d)))


SNAP_REL = 2e-6  # a rate this close to a whole or an NTSC (n * 1000 / 1001) rate is that rate


def snap_rate(fps: float) -> float:
    """``fps`` estimated from whole-nanosecond timestamps, as the rate it stands for when it is
    within :data:`SNAP_REL` of a whole number or of an NTSC rate (n * 1000 / 1001): 60 fps
    stamped in ns measures 59.9999988, which a reader's ``int()`` takes for 59. A real clock's
    offset (tens of ppm) is left as measured, so the grid keeps to the stamps."""
    for c in (round(fps), round(fps * 1.001) / 1.001):
        if c > 0 and abs(fps - c) <= SNAP_REL * c:
            return float(c)
    return float(fps)


class GridResampler:
    """Poses in, uniform frames out, as the poses come (a file writer streams them).

    ``push(t_ns, item)`` -> the frames that became final, each ``(a, b, w, filled, t_ns)``:
    ``w`` of the way from item ``a`` to item ``b`` at time ``t_ns`` (``a is b``, ``w = 0``
    for a pose at its slot). A slot keeps the pose nearest its time (so a frame is final
    only once a pose for a later slot came: one pose of delay); the slots between two
    poses are filled at their own times. :meth:`finish` gives the last frame.
    ``merged`` counts the poses left out (a slot had a nearer one)."""

    def __init__(self, dt_s: float) -> None:
        self.dt = float(dt_s)
        self.merged = 0
        self._t0: int | None = None  # the grid's origin (ns)
        self._slot = -1  # the slot of the candidate
        self._cand: tuple[int, object] | None = None  # (t_ns, item): nearest so far to its slot
        self._last: tuple[int, object, int] | None = None  # (t_ns, item, slot) of the last frame out

    def _slot_ns(self, k: int) -> float:
        return self._t0 + k * self.dt * 1e9

    def push(self, t_ns: int, item) -> list:
        t_ns = int(t_ns)
        if self._t0 is None:
            self._t0, self._slot, self._cand = t_ns, 0, (t_ns, item)
            return []
        k = int(np.floor((t_ns - self._t0) * 1e-9 / self.dt + 0.5))
        if (self._slot - k) * self.dt > MAX_BACK_S:  # a clock that went back: the grid restarts
            out = self._emit() if self._cand is not None else []
            k = self._slot + 1
            self._t0 = t_ns - round(k * self.dt * 1e9)
            self._last = None
            self._slot, self._cand = k, (t_ns, item)
            return out
        if k <= self._slot:
            c = self._cand
            if k == self._slot and c is not None and abs(t_ns - self._slot_ns(k)) < abs(c[0] - self._slot_ns(k)):
                self._cand = (t_ns, item)
            self.merged += 1
            return []
        out = self._emit() if self._cand is not None else []
        if (k - self._slot - 1) * self.dt > MAX_FILL_S:  # a long silence: not filled
            k = self._slot + 1
            self._t0 = t_ns - round(k * self.dt * 1e9)
            self._last = None
        self._slot, self._cand = k, (t_ns, item)
        return out

    @property
    def holds_a_frame(self) -> bool:
        """A pose waits for its slot's frame to become final."""
        return self._cand is not None

    def finish(self) -> list:
        """The frame of the last slot now (at the end of a take, or when no pose has come for
        a while: a later pose for that slot is then left out)."""
        return self._emit() if self._cand is not None else []

    def _emit(self) -> list:
        t, item = self._cand
        out = []
        if self._last is not None:
            t0, item0, s0 = self._last
            for s in range(s0 + 1, self._slot):
                ts = self._slot_ns(s)
                w = min(max((ts - t0) / (t - t0), 0.0), 1.0) if t > t0 else 0.5
                out.append((item0, item, w, True, int(round(ts))))
        out.append((item, item, 0.0, False, t))
        self._last, self._cand = (t, item, self._slot), None
        return out


def interpolate_rotvecs(a: np.ndarray, b: np.ndarray, w) -> np.ndarray:
    """Axis-angle rotations (..., 3) ``w`` of the way from ``a`` to ``b`` (quaternion nlerp
    along the shorter arc; ``w`` broadcasts against the leading axes), each in the form
    nearest ``a``'s (continuous with the frame before it)."""
    q = rot.quat_nlerp(rot.rotvec_to_quat(a), rot.rotvec_to_quat(b), np.asarray(w, dtype=np.float64)[..., None])
    return rot.rotvec_nearest(rot.quat_to_rotvec(q), a)


def resample(t_ns: Sequence[int], dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:class:`GridResampler` over poses at ``t_ns`` (in order) -> ``(a, b, w, filled,
    t_out)`` arrays, one entry per output frame, ``a``/``b`` indices into ``t_ns``."""
    g = GridResampler(dt_s)
    frames = []
    for i, t in enumerate(t_ns):
        frames += g.push(t, i)
    frames += g.finish()
    if not frames:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros(0), np.zeros(0, dtype=bool), e
    a, b, w, filled, t_out = zip(*frames, strict=True)
    return (np.array(a, dtype=np.int64), np.array(b, dtype=np.int64), np.array(w, dtype=np.float64),
            np.array(filled, dtype=bool), np.array(t_out, dtype=np.int64))  # fmt: skip
