"""Temporal filtering and the tracking state.

:class:`OneEuroFilter` is the One Euro filter of Casiez, Roussel and Vogel
(CHI 2012), vectorised over any array shape: each element gets its own
adaptive cutoff ``min_cutoff + beta * |dx/dt|``. Time comes from the values'
capture timestamps (integer ns), never from the wall clock, so a replay gives
the same answer as the live run and two replays give the same bytes.

:class:`JumpGate` holds out, for a frame, a 3D keypoint that moved farther since its last
accepted position than a body part can in that time (a detector that put a foot on the
other foot in one view, a triangulation that paired the wrong rays), before the filter
would smear the jump over the next frames.

:class:`TrackingState` turns "was there a good pose in this frame" into the
state every sink receives with each pose: ``tracking``, ``lost`` (no good
pose for ``lost_after_s``) and ``reacquired`` (the first good pose after a
loss; the next one is ``tracking`` again); its :meth:`TrackingState.lost_at` is the one
rule for "gone long enough that what came before is stale".
"""

from __future__ import annotations

import math

import numpy as np


def _alpha(cutoff_hz: np.ndarray | float, dt_s: float) -> np.ndarray | float:
    """Smoothing factor of a first-order low-pass at ``cutoff_hz`` for a step ``dt_s``."""
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff_hz, dtype=np.float64))
    return 1.0 / (1.0 + tau / dt_s)


class OneEuroFilter:
    """One Euro filter over arrays of a fixed shape.

    min_cutoff_hz: cutoff at zero speed (lower = smoother when still).
    beta: speed coefficient (higher = less lag when moving).
    d_cutoff_hz: cutoff of the derivative's own low-pass.

    ``__call__(x, t_ns, valid=None)``: ``x`` any shape (float); ``valid`` an
    optional boolean mask broadcastable to ``x`` (e.g. ``conf > 0`` as
    ``(26, 1)`` for ``(26, 3)`` keypoints). Invalid elements keep their last
    output and are started afresh when they become valid again, so a keypoint
    that vanished does not drag the filter when it returns.
    """

    def __init__(self, min_cutoff_hz: float = 1.0, beta: float = 0.0, d_cutoff_hz: float = 1.0):
        if min_cutoff_hz <= 0 or d_cutoff_hz <= 0 or beta < 0:
            raise ValueError("OneEuroFilter needs min_cutoff_hz > 0, d_cutoff_hz > 0, beta >= 0")
        self.min_cutoff_hz = float(min_cutoff_hz)
        self.beta = float(beta)
        self.d_cutoff_hz = float(d_cutoff_hz)
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None
        self._seen: np.ndarray | None = None
        self._t_ns: int | None = None

    def __call__(self, x, t_ns: int, valid=None) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        v = np.isfinite(x)
        if valid is not None:
            v = v & np.broadcast_to(np.asarray(valid, dtype=bool), x.shape)
        if self._x is None or self._x.shape != x.shape:
            self._x = np.where(v, x, np.nan)
            self._dx = np.zeros_like(x)
            self._seen = v.copy()
            self._t_ns = int(t_ns)
            return self._x.copy()
        dt = (int(t_ns) - self._t_ns) * 1e-9
        if dt <= 0:  # same or older timestamp: nothing to integrate
            return self._x.copy()
        fresh = v & ~self._seen  # (re)appearing elements start at their value
        upd = v & self._seen
        dx = np.where(upd, (x - np.nan_to_num(self._x)) / dt, 0.0)
        dx_hat = self._dx + _alpha(self.d_cutoff_hz, dt) * (dx - self._dx)
        cutoff = self.min_cutoff_hz + self.beta * np.abs(dx_hat)
        a = _alpha(cutoff, dt)
        x_hat = np.nan_to_num(self._x) + a * (x - np.nan_to_num(self._x))
        new_x = np.where(upd, x_hat, np.where(fresh, x, self._x))
        self._dx = np.where(upd, dx_hat, 0.0)
        self._x = new_x
        self._seen = v.copy()
        self._t_ns = int(t_ns)
        return new_x.copy()


class JumpGate:
    """Per-keypoint plausibility of the motion between frames.

    ``__call__(xyz (N, 3), conf (N,), t_ns) -> (N,) bool``: True where a seen keypoint
    (conf > 0, finite) lies farther from its last accepted position than
    ``max(max_jump_m, max_speed_mps * dt)``; those are held out of the frame (the caller
    drops them) and the reference stays. A keypoint held out ``hold_frames`` frames in a
    row is accepted on the next (it really is there: the reference was the wrong one), and
    one not accepted for more than ``max_gap_s`` has no reference (after a loss or a
    dropout anything is possible). Times are capture times, so a replay gives the same answer.
    """

    def __init__(self, max_jump_m: float = 0.3, max_speed_mps: float = 6.0, hold_frames: int = 3,
                 max_gap_s: float = 0.25) -> None:  # fmt: skip
        if max_jump_m <= 0 or max_speed_mps < 0 or hold_frames < 0 or max_gap_s <= 0:
            raise ValueError("JumpGate needs max_jump_m > 0, max_speed_mps >= 0, hold_frames >= 0, max_gap_s > 0")
        self.max_jump_m = float(max_jump_m)
        self.max_speed_mps = float(max_speed_mps)
        self.hold_frames = int(hold_frames)
        self.max_gap_s = float(max_gap_s)
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None  # last accepted positions (NaN: none)
        self._t: np.ndarray | None = None  # their capture times (ns)
        self._held: np.ndarray | None = None  # frames held out in a row

    def __call__(self, xyz, conf, t_ns: int) -> np.ndarray:
        xyz = np.asarray(xyz, dtype=np.float64)
        seen = (np.asarray(conf) > 0) & np.isfinite(xyz).all(-1)
        if self._x is None or self._x.shape != xyz.shape:
            self._x = np.full(xyz.shape, np.nan)
            self._t = np.zeros(xyz.shape[0], dtype=np.int64)
            self._held = np.zeros(xyz.shape[0], dtype=np.int64)
        dt = (int(t_ns) - self._t) * 1e-9
        known = np.isfinite(self._x).all(-1) & (dt > 0) & (dt <= self.max_gap_s)
        limit = np.maximum(self.max_jump_m, self.max_speed_mps * dt)
        dist = np.linalg.norm(np.where(seen[:, None], xyz, 0.0) - np.nan_to_num(self._x), axis=-1)
        far = seen & known & (dist > limit) & (self._held < self.hold_frames)
        self._held = np.where(far, self._held + 1, 0)
        acc = seen & ~far
        self._x[acc] = xyz[acc]
        self._t[acc] = int(t_ns)
        return far


class TrackingState:
    """tracking / lost / reacquired, from per-frame "good pose" decisions.

    ``update(t_ns, good) -> str | None``: the state to send with this frame's
    pose, or ``None`` while nothing has ever been tracked. A frame without a
    good pose keeps ``tracking`` until ``lost_after_s`` has passed since the
    last good one (short dropouts are bridged), then ``lost``. The rule is
    :meth:`lost_at`, judged on time alone: a good frame ``lost_after_s`` or more
    after the last good one is ``reacquired`` also when no frame came in between
    (a camera that went away and came back).
    """

    def __init__(self, lost_after_s: float = 0.5):
        self.lost_after_s = float(lost_after_s)
        self.reset()

    def reset(self) -> None:
        self.state: str | None = None
        self._last_good_ns: int | None = None
        self.frames = 0
        self.good_frames = 0
        self.losses = 0
        self.reacquisitions = 0

    def lost_at(self, t_ns: int) -> bool:
        """Whether the person counts as lost at ``t_ns``: something was tracked, and no
        good frame came for ``lost_after_s`` (or the state already is ``lost``). A good
        frame at ``t_ns`` is then a reacquisition, and what the last good frames left
        behind (a warm start, a filter's state) is stale."""
        if self._last_good_ns is None:
            return False
        return self.state == "lost" or (int(t_ns) - self._last_good_ns) * 1e-9 >= self.lost_after_s

    def update(self, t_ns: int, good: bool) -> str | None:
        self.frames += 1
        lost = self.lost_at(t_ns)
        if lost and self.state != "lost":
            self.state = "lost"
            self.losses += 1
        if good:
            self.good_frames += 1
            self._last_good_ns = int(t_ns)
            if self.state == "lost":
                self.state = "reacquired"
                self.reacquisitions += 1
            else:
                self.state = "tracking"
        return self.state

    @property
    def ratio(self) -> float:
        """Fraction of frames so far with a good pose."""
        return self.good_frames / self.frames if self.frames else 0.0
