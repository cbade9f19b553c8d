"""The one safety layer between retargeted commands and any motor.

Every hardware sink (serial servos, CAN actuators, DBC outputs) builds a
:class:`SafetyLayer` from its channels and sends only what :meth:`SafetyLayer.step`
returns; no config key turns any of this off (the keys only tune it, within
bounds the schema enforces). What it guarantees, per channel and per tick:

- **no NaN/inf on the wire**: a pose with any non-finite command is rejected
  whole (counted) and does not feed the watchdog; outputs are finite always;
- **limits**: every output lies in [min, max];
- **slew**: |out(t) - out(t_prev)| <= max_speed * min(t - t_prev, max_dt),
  also across state changes (loss, e-stop clear);
- **tracking loss** (a pose says ``tracking == "lost"``) and **watchdog** (no
  fresh pose for ``watchdog_s``): hold the current output for ``hold_s``, then
  ease to neutral at ``ease_fraction * max_speed``; when tracking returns from
  neutral, a recovery ramp blends back to the target over ``ramp_s``;
- **emergency stop**: an :class:`EstopLatch` (lock-free, safe to trip from a
  signal handler) latches until cleared; while tripped ``step`` returns None
  and the sink puts the hardware in its safe-off state (torque off, idle, no
  pulses). After a clear, output resumes from where the sink reads the actuators to be
  (:meth:`SafetyLayer.resume_from`), else from the last command sent, ramped;
- **start-up ramp**: output starts at neutral (or where the sink read the actuators to
  be: :meth:`SafetyLayer.reset`, :meth:`SafetyLayer.resume_from`) and blends to the
  target over ``ramp_s`` from the first fresh target (also after a reconnect, since the
  device may have rebooted, and after an e-stop clear). A hold inside a ramp
  pauses it: with fresh targets back, the rest of the ramp runs from the held
  output over the time the ramp had left;
- **no wrap jumps**: a channel whose command is an angle (``period`` > 0: command units
  per turn) takes, of its raw command's representatives ``raw + k * period``, the one
  nearest the previous fresh target (unclamped), then the clamp: an angle crossing
  ±180° goes on past it, and a turn past a limit holds there. With no previous target
  (start, after a loss, an e-stop, a reset) it takes the representative within
  [min, max] nearest the output (:func:`unwrap`).

:func:`check_wire` is the last guard right before encoding: it raises
:class:`~mocapd.daemon.errors.SafetyError` on anything outside the limits.
"""

from __future__ import annotations

import numpy as np

from mocapd.daemon.errors import SafetyError

STATES = ("ramp", "tracking", "hold", "neutral", "estop")


class EstopLatch:
    """Emergency-stop latch shared by all sinks of a daemon.

    ``trip()`` only assigns attributes (no locks), so it is safe from a signal
    handler; readers poll ``tripped`` every tick. A trip (of a latch not already
    tripped) bumps ``generation``, so sinks see that a stop happened even if it was
    cleared between two of their ticks (``clear()`` leaves it as it is).

    A tripped latch always has a ``reason`` (not tripped: ""): a trip writes its reason
    before it raises the flag, and ``clear()`` is one assignment (the flag), so a trip
    from a signal handler or another thread at any point of a clear, or a clear inside a
    trip, cannot leave the flag up with the reason emptied (clear() emptied the reason
    after lowering the flag, and a trip between the two lost its reason).
    """

    def __init__(self) -> None:
        self._tripped = False
        self.generation = 0
        self.trips = 0
        self._reason = ""

    @property
    def tripped(self) -> bool:
        return self._tripped

    @property
    def reason(self) -> str:
        """Why the latch is tripped ("" when it is not)."""
        return self._reason if self._tripped else ""

    def trip(self, reason: str = "estop") -> None:
        self._reason = reason or "estop"
        if not self._tripped:
            self.trips += 1
            self.generation += 1
        self._tripped = True

    def clear(self) -> None:
        self._tripped = False  # (the reason stays behind, unread: see ``reason``)


def check_wire(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Last guard before the wire: finite and within [lo, hi], else SafetyError."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape != lo.shape or not np.isfinite(v).all() or (v < lo).any() or (v > hi).any():
        raise SafetyError(f"refused to send unsafe command {v!r} (limits {lo!r}..{hi!r})")
    return v


def unwrap(raw, period, ref, lo=None, hi=None) -> np.ndarray:
    """Per channel, the representative ``raw + k * period`` (k whole) nearest ``ref``; a channel
    with ``period`` 0 keeps ``raw``. With ``lo``, ``hi``: the representative within [lo, hi]
    nearest ``ref``, or, none being in range, the one nearest the range (ties: nearest ``ref``).
    (C,) arrays; ``ref`` finite."""
    raw = np.asarray(raw, dtype=np.float64)
    period = np.broadcast_to(np.asarray(period, dtype=np.float64), raw.shape)
    wraps = period > 0
    p = np.where(wraps, period, 1.0)
    r = np.where(wraps, raw + np.rint((np.asarray(ref, dtype=np.float64) - raw) / p) * p, raw)
    if lo is None:
        return r
    down = r - np.ceil((r - hi) / p) * p  # the largest representative <= hi
    up = r + np.ceil((lo - r) / p) * p  # the smallest >= lo
    alt = np.where(r > hi, down, np.where(r < lo, up, r))

    def off(x):  # how far outside [lo, hi]
        return np.maximum(lo - x, 0.0) + np.maximum(x - hi, 0.0)

    return np.where(wraps & (off(alt) < off(r)), alt, r)


class SafetyLayer:
    """Per-channel limits, slew, loss/watchdog policy, e-stop and ramps.

    neutral, lo, hi, max_speed: (C,) arrays in command units (and units/s). ``period``: (C,)
    command units per turn of a channel whose command is an angle (its raw commands are
    unwrapped: :func:`unwrap`), 0 for one that is not; default none wraps. Times are seconds on any monotonic clock, passed in by the caller, so the
    layer is deterministic under test.
    """

    def __init__(
        self,
        neutral,
        lo,
        hi,
        max_speed,
        *,
        hold_s: float = 0.5,
        watchdog_s: float = 0.3,
        ramp_s: float = 2.0,
        ease_fraction: float = 0.25,
        max_dt: float = 0.1,
        latch: EstopLatch | None = None,
        period=None,
    ) -> None:
        self.neutral = np.array(neutral, dtype=np.float64)
        self.lo = np.array(lo, dtype=np.float64)
        self.hi = np.array(hi, dtype=np.float64)
        self.max_speed = np.array(max_speed, dtype=np.float64)
        n = self.neutral.shape
        if not (self.lo.shape == self.hi.shape == self.max_speed.shape == n) or len(n) != 1:
            raise ValueError("neutral, lo, hi, max_speed must be (C,) arrays of one length")
        arrs = (self.neutral, self.lo, self.hi, self.max_speed)
        if not all(np.isfinite(a).all() for a in arrs):
            raise ValueError("safety limits must be finite")
        if (self.lo >= self.hi).any() or (self.neutral < self.lo).any() or (self.neutral > self.hi).any():
            raise ValueError("need lo < hi and neutral within [lo, hi]")
        if (self.max_speed <= 0).any():
            raise ValueError("max_speed must be > 0")
        self.period = np.zeros(n) if period is None else np.array(period, dtype=np.float64)
        if self.period.shape != n or not np.isfinite(self.period).all() or (self.period < 0).any():
            raise ValueError("period must be a (C,) array of finite values >= 0 (0: no wrap)")
        # bounds the schema also enforces; repeated here so code cannot pass worse ones
        self.hold_s = float(np.clip(hold_s, 0.0, 10.0))
        self.watchdog_s = float(np.clip(watchdog_s, 1e-3, 2.0))
        self.ramp_s = float(np.clip(ramp_s, 0.1, 30.0))
        self.ease_fraction = float(np.clip(ease_fraction, 1e-3, 1.0))
        self.max_dt = float(np.clip(max_dt, 1e-3, 0.5))
        self.latch = latch if latch is not None else EstopLatch()
        self.rejected = 0  # poses refused for non-finite commands
        self.accepted = 0
        self.reset(None)

    # ------------------------------------------------------------------ state
    def reset(self, t: float | None, start_from=None) -> None:
        """Start as at power-up: output at ``start_from`` (default neutral), ramp to the target."""
        src = self.neutral if start_from is None else np.asarray(start_from, dtype=np.float64)
        if src.shape != self.neutral.shape or not np.isfinite(src).all():
            src = self.neutral
        self.output = np.clip(src, self.lo, self.hi).copy()
        self.state = "ramp"
        self._t_prev = t
        self._ramp_t0 = t
        self._ramp_from = self.output.copy()
        self._ramp_waiting = True  # the ramp's clock starts with the first fresh target
        self._ramp_len = self.ramp_s  # the blend's duration from _ramp_t0 (less after a pause)
        self._ramp_left: float | None = None  # a ramp paused by a hold: the seconds it had left
        self._ramp_a = 0.0
        self._target: np.ndarray | None = None
        self._t_target = -np.inf
        self._target_lost = True
        self._loss_start: float | None = None
        self._estop_gen = self.latch.generation
        self._unwrap_ref: np.ndarray | None = None  # the last fresh target, unwrapped, unclamped
        self._clear_rejoin()

    def _clear_rejoin(self) -> None:
        # channels rejoining alone (rejoin): each its own ramp, from where it is, over ramp_s
        # from its first fresh target (NaN: not started yet)
        self._rejoin = np.zeros(self.neutral.shape, dtype=bool)
        self._rejoin_t0 = np.full(self.neutral.shape, np.nan)
        self._rejoin_from = self.output.copy()

    def rejoin(self, t: float, mask, start_from) -> None:
        """Channels ``mask`` (bool (C,)) take up again alone (an actuator that dropped out and is
        back, the others tracking on): their output restarts at ``start_from`` (where they are,
        read from the device; a non-finite entry is not rejoined), each ramped to the target
        over ``ramp_s`` from the first fresh target, as at a connect, the other channels as
        they were. A hold or a loss meanwhile restarts their ramp from where they are then."""
        m = np.asarray(mask, dtype=bool)
        src = np.asarray(start_from, dtype=np.float64)
        if m.shape != self.output.shape or src.shape != self.output.shape:
            raise ValueError("rejoin: mask and start_from must be (C,) arrays")
        m = m & np.isfinite(src)
        self.output[m] = np.clip(src[m], self.lo[m], self.hi[m])
        self._rejoin |= m
        self._rejoin_t0[m] = np.nan
        self._rejoin_from[m] = self.output[m]

    def resume_from(self, t: float, start_from) -> None:
        """Leaving an e-stop: the output restarts where the actuators are (``start_from``, read
        from the device; non-finite entries keep the last output), ramped to the target."""
        src = np.asarray(start_from, dtype=np.float64)
        if src.shape == self.output.shape:
            self.output = np.clip(np.where(np.isfinite(src), src, self.output), self.lo, self.hi)
        self._estop_gen = self.latch.generation
        self._start_ramp(t)
        self._loss_start = None
        self._unwrap_ref = None
        self._clear_rejoin()  # (every channel ramps from here)

    def update(self, commands, tracking: str, t: float) -> bool:
        """Offer a fresh pose's raw commands (C,). Returns False if rejected (non-finite)."""
        c = np.asarray(commands, dtype=np.float64)
        if c.shape != self.neutral.shape or not np.isfinite(c).all() or not np.isfinite(t):
            self.rejected += 1
            return False
        self.accepted += 1
        # an angle past +-180 deg goes on past it: the representative nearest the previous fresh
        # target, then the clamp (a turn past a limit holds there; wrapped, it leapt to the other
        # limit, and the slew swept the actuator across its range). No previous one (start, after
        # a loss, an e-stop, a reset): the representative in [lo, hi] nearest the output
        ref = self._unwrap_ref
        if (ref is not None and not self._target_lost and t - self._t_target <= self.watchdog_s
                and not self.latch.tripped and self.state != "estop"):  # fmt: skip
            c = unwrap(c, self.period, ref)
        else:
            c = unwrap(c, self.period, self.output, self.lo, self.hi)
        self._target = np.clip(c, self.lo, self.hi)
        self._t_target = float(t)
        self._target_lost = tracking == "lost"
        self._unwrap_ref = None if self._target_lost else c
        return True

    def step(self, t: float) -> np.ndarray | None:
        """The command to send at time t (C,), or None while the e-stop is latched."""
        t = float(t)
        if self._t_prev is None:
            self._t_prev = t
            self._ramp_t0 = t
        dt = min(max(t - self._t_prev, 0.0), self.max_dt)
        self._t_prev = max(t, self._t_prev)

        if self.latch.tripped:
            self.state = "estop"
            self._unwrap_ref = None
            return None
        if self.state == "estop" or self.latch.generation != self._estop_gen:
            # cleared (possibly between two ticks): resume from the last command, ramped
            self._estop_gen = self.latch.generation
            self._start_ramp(t)
            self._loss_start = None

        fresh = (
            self._target is not None
            and not self._target_lost
            and (t - self._t_target) <= self.watchdog_s
        )
        speed = self.max_speed
        if fresh:
            if self.state == "neutral":
                self._start_ramp(t)  # tracking back after easing away: blend in again
            if self._ramp_waiting:
                # the first target since the ramp began (start-up, reconnect, e-stop clear): the
                # blend runs over ramp_s from here, from where the output is. Anchored to the
                # connect time, a target that came within hold_s of it found the blend part-way
                # done, and the output jumped to the blend point at full slew
                self._ramp_waiting = False
                self._ramp_t0 = t
                self._ramp_from = self.output.copy()
                self._ramp_len = self.ramp_s
                self._ramp_a = 0.0
            elif self._ramp_left is not None:
                # back from a hold inside the ramp: the ramp goes on from where the output was
                # held, over the time it had left. Its clock ran on through the hold before, so
                # the blend point had moved on and the output went there at full slew
                self._ramp_t0 = t
                self._ramp_from = self.output.copy()
                self._ramp_len = self._ramp_left
                self._ramp_left = None
                self._ramp_a = 0.0
            self._loss_start = None
            goal = self._target
            in_ramp = self._ramp_t0 is not None and t - self._ramp_t0 < self._ramp_len
            self.state = "ramp" if in_ramp else "tracking"
        else:
            self._unwrap_ref = None  # a loss: the next target starts afresh from the output
            if self._loss_start is None:
                self._loss_start = t
            if self.state == "ramp" and not self._ramp_waiting and self._ramp_left is None:
                # a hold inside the ramp pauses it (the output is frozen): what is left of the
                # ramp runs when fresh targets come back
                self._ramp_left = (1.0 - self._ramp_a) * self._ramp_len
            if t - self._loss_start < self.hold_s:
                goal = self.output
                self.state = "hold"
            else:
                goal = self.neutral
                speed = self.max_speed * self.ease_fraction
                self.state = "neutral"

        if self._ramp_t0 is not None and self.state in ("ramp", "tracking"):
            a = (t - self._ramp_t0) / self._ramp_len if self._ramp_len > 0 else 1.0
            self._ramp_a = min(max(a, 0.0), 1.0)  # how far the blend got (a hold pauses it there)
            if a < 1.0:
                goal = self._ramp_from + max(a, 0.0) * (goal - self._ramp_from)
        if self._rejoin.any():
            r = self._rejoin
            if self.state in ("ramp", "tracking"):
                start = r & np.isnan(self._rejoin_t0)  # its first fresh target: the ramp starts here
                self._rejoin_t0[start] = t
                self._rejoin_from[start] = self.output[start]
                a = np.clip((t - self._rejoin_t0) / self.ramp_s, 0.0, 1.0)
                goal = np.where(r, self._rejoin_from + a * (goal - self._rejoin_from), goal)
                self._rejoin &= a < 1.0
            else:  # held or easing with the others: its ramp starts again when targets come back
                self._rejoin_t0[r] = np.nan
        goal = np.clip(goal, self.lo, self.hi)
        lim = speed * dt
        out = self.output + np.clip(goal - self.output, -lim, lim)
        out = np.clip(out, self.lo, self.hi)
        if not np.isfinite(out).all():  # cannot happen with finite inputs; never let it out
            out = np.where(np.isfinite(out), out, self.output)
        self.output = out
        return out.copy()

    def _start_ramp(self, t: float) -> None:
        self._clear_rejoin()  # (every channel ramps from here)
        self._ramp_t0 = t
        self._ramp_from = self.output.copy()
        self._ramp_waiting = True
        self._ramp_len = self.ramp_s
        self._ramp_left = None
        self._ramp_a = 0.0
        self.state = "ramp"

    def at_neutral(self, tol: float = 1e-9) -> bool:
        return bool(np.all(np.abs(self.output - self.neutral) <= tol))

    def ease_to_neutral(self, t: float) -> np.ndarray:
        """One slew-limited step towards neutral at full max_speed (used by a clean stop)."""
        dt = min(max(t - (self._t_prev if self._t_prev is not None else t), 0.0), self.max_dt)
        self._t_prev = t
        lim = self.max_speed * dt
        self.output = np.clip(self.output + np.clip(self.neutral - self.output, -lim, lim), self.lo, self.hi)
        return self.output.copy()

    def stats(self) -> dict:
        return {"state": self.state, "rejected_nonfinite": self.rejected, "accepted": self.accepted,
                "estop": self.latch.tripped}
