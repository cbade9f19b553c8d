"""The safety layer under random and adversarial input (hypothesis)."""

import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocapd.daemon.errors import SafetyError
from mocapd.drivers.outputs.safety import EstopLatch, SafetyLayer, check_wire

NEUTRAL = np.array([1500.0, 0.0, 10.0])
LO = np.array([1000.0, -1.0, 0.0])
HI = np.array([2000.0, 1.0, 20.0])
SPEED = np.array([800.0, 2.0, 5.0])
EPS = 1e-9


def layer(**kw):
    args = dict(hold_s=0.5, watchdog_s=0.3, ramp_s=1.0, ease_fraction=0.25, max_dt=0.05)
    args.update(kw)
    return SafetyLayer(NEUTRAL, LO, HI, SPEED, **args)


adversarial = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e12, 1e12),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0, 1500.0, 2000.0, 1000.0]),
)
event = st.one_of(
    st.tuples(st.just("pose"), st.lists(adversarial, min_size=3, max_size=3),
              st.sampled_from(["tracking", "lost", "reacquired"])),
    st.tuples(st.just("silence"), st.none(), st.none()),
    st.tuples(st.just("estop"), st.none(), st.none()),
    st.tuples(st.just("clear"), st.none(), st.none()),
)
steps = st.lists(st.tuples(st.floats(0.0, 0.3), event), min_size=1, max_size=200)


def run_and_check(s: SafetyLayer, seq, t0=0.0):
    t = t0
    last = NEUTRAL.copy()  # the hardware starts at neutral
    outs = []
    for dt, (kind, cmds, tracking) in seq:
        t += dt
        if kind == "pose":
            s.update(np.array(cmds), tracking, t)
        elif kind == "estop":
            s.latch.trip("test")
        elif kind == "clear":
            s.latch.clear()
        out = s.step(t)
        if out is None:
            assert s.latch.tripped
            outs.append(None)
            continue
        assert np.isfinite(out).all(), out
        assert (out >= LO - EPS).all() and (out <= HI + EPS).all(), out
        assert (np.abs(out - last) <= SPEED * min(dt, s.max_dt) + 1e-6).all(), (out, last, dt)
        last = out
        outs.append(out)
    return outs


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(steps)
def test_every_command_within_limits_and_slew(seq):
    run_and_check(layer(), seq)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(0.001, 0.05), st.booleans()), min_size=10, max_size=300),
       st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3))
def test_flapping_tracking(flaps, target):
    seq = [(dt, ("pose", target, "tracking" if ok else "lost")) for dt, ok in flaps]
    run_and_check(layer(), seq)


def test_nan_pose_is_rejected_and_does_not_feed_watchdog():
    s = layer(ramp_s=0.1)
    t = 0.0
    for _ in range(300):  # track a target for 3 s
        t += 0.01
        s.update([1900.0, 0.9, 19.0], "tracking", t)
        s.step(t)
    assert s.state == "tracking"
    held = s.output.copy()
    for _ in range(40):  # only NaN poses now: watchdog fires after 0.3 s, then hold
        t += 0.01
        assert not s.update([np.nan, 0.0, 0.0], "tracking", t)
        out = s.step(t)
    assert s.rejected == 40 and s.state == "hold"
    np.testing.assert_array_equal(out, held)


def test_loss_holds_then_eases_to_neutral_at_limited_speed():
    s = layer(ramp_s=0.1, hold_s=0.5, ease_fraction=0.25)
    t = 0.0
    for _ in range(200):
        t += 0.01
        s.update([1900.0, 0.9, 19.0], "tracking", t)
        s.step(t)
    np.testing.assert_allclose(s.output, [1900.0, 0.9, 19.0])
    t_loss = t + 0.01
    prev = s.output.copy()
    seen_hold = seen_ease = False
    while t < t_loss + 10.0:
        t += 0.01
        s.update([1900.0, 0.9, 19.0], "lost", t)
        out = s.step(t)
        if abs(t - t_loss - 0.5) < 0.015:
            pass  # the tick at the boundary may be either
        elif t - t_loss < 0.5:
            assert s.state == "hold"
            np.testing.assert_array_equal(out, prev)
            seen_hold = True
        else:
            assert s.state == "neutral"
            assert (np.abs(out - prev) <= 0.25 * SPEED * 0.01 + 1e-9).all()
            seen_ease = True
        prev = out
    assert seen_hold and seen_ease
    np.testing.assert_allclose(s.output, NEUTRAL)


def test_watchdog_without_any_pose_goes_neutral():
    s = layer(ramp_s=0.1)
    t = 0.0
    for _ in range(100):
        t += 0.01
        s.update([2000.0, 1.0, 20.0], "tracking", t)
        s.step(t)
    for _ in range(1000):  # 10 s of silence
        t += 0.01
        s.step(t)
    np.testing.assert_allclose(s.output, NEUTRAL)


def test_startup_ramp_from_neutral():
    s = layer(ramp_s=1.0)
    t, outs = 0.0, []
    for _ in range(300):
        t += 0.01
        s.update([2000.0, 1.0, 20.0], "tracking", t)
        outs.append(s.step(t))
    outs = np.array(outs)
    assert np.abs(outs[0] - NEUTRAL).max() <= SPEED.max() * 0.01
    # halfway through the ramp: at most half way to the target
    assert (outs[49] - NEUTRAL <= 0.5 * (np.array([2000.0, 1.0, 20.0]) - NEUTRAL) + 1e-6).all()
    np.testing.assert_allclose(outs[-1], [2000.0, 1.0, 20.0])


def test_estop_latches_until_cleared_then_resumes_with_ramp():
    latch = EstopLatch()
    s = SafetyLayer(NEUTRAL, LO, HI, SPEED, ramp_s=0.5, latch=latch)
    t = 0.0
    for _ in range(100):
        t += 0.01
        s.update([1800.0, 0.5, 15.0], "tracking", t)
        s.step(t)
    before = s.output.copy()
    latch.trip("test")
    for _ in range(50):  # poses keep coming: still stopped
        t += 0.01
        s.update([1000.0, -1.0, 0.0], "tracking", t)
        assert s.step(t) is None
    assert latch.trips == 1
    latch.clear()
    t += 0.01
    s.update([1000.0, -1.0, 0.0], "tracking", t)
    out = s.step(t)
    assert (np.abs(out - before) <= SPEED * 0.01 + 1e-9).all()  # resumes from the last command
    assert s.state == "ramp"


def test_estop_trip_and_clear_between_ticks_is_seen():
    latch = EstopLatch()
    s = SafetyLayer(NEUTRAL, LO, HI, SPEED, ramp_s=0.5, latch=latch)
    s.update([1800.0, 0.5, 15.0], "tracking", 0.0)
    s.step(0.0)
    s.update([1800.0, 0.5, 15.0], "tracking", 2.0)
    s.step(2.0)
    assert s.state == "tracking"
    latch.trip()
    latch.clear()
    s.update([1800.0, 0.5, 15.0], "tracking", 2.01)
    s.step(2.01)
    assert s.state == "ramp"  # the stop restarted the ramp even though it was never seen tripped


def _interrupted(latch, run, code, k, interrupt) -> bool:
    """Run ``run()`` with ``interrupt()`` called once, before the k-th bytecode executed in
    ``code`` (as a signal handler or another thread may run between any two); -> whether
    ``run`` had that many bytecodes."""
    n, hit = 0, False

    def local(frame, event, arg):
        nonlocal n, hit
        if event == "opcode":
            if n == k and not hit:
                hit = True
                interrupt()
            n += 1
        return local

    def glob(frame, event, arg):
        if frame.f_code is code:
            frame.f_trace_opcodes = True
            return local
        return None

    old = sys.gettrace()
    sys.settrace(glob)
    try:
        run()
    finally:
        sys.settrace(old)
    return hit


def test_a_tripped_latch_always_has_a_reason_whatever_interleaves():
    """A trip from a signal handler between clear()'s two assignments (the flag down, then
    the reason emptied) left the latch tripped with no reason (mocapd estop, the status page and
    the log said nothing of why); a clear() (another thread) inside trip() did the same. The
    trip, at any bytecode of a clear, and a clear at any bytecode of a trip: tripped always
    has a reason (and an untripped latch none)."""
    for run_name, other in (("clear", "trip"), ("trip", "clear")):
        for k in range(200):
            latch = EstopLatch()
            if run_name == "clear":
                latch.trip("first")
            run = getattr(latch, run_name)
            interrupt = (lambda la=latch: la.trip("SIGUSR1")) if other == "trip" else latch.clear
            if not _interrupted(latch, run, getattr(EstopLatch, run_name).__code__, k, interrupt):
                break
            assert latch.reason if latch.tripped else latch.reason == "", (run_name, k, latch.reason)
        assert k > 2  # (the tracing did reach the method's bytecodes)
    latch = EstopLatch()
    latch.trip("")
    assert latch.tripped and latch.reason == "estop"


def test_check_wire_refuses_unsafe():
    check_wire(NEUTRAL, LO, HI)
    for bad in ([np.nan, 0, 10], [1500, 2, 10], [1500, 0, -1], [np.inf, 0, 0]):
        with pytest.raises(SafetyError):
            check_wire(np.array(bad, float), LO, HI)


def test_bad_limits_refused():
    with pytest.raises(ValueError):
        SafetyLayer([0.0], [1.0], [0.5], [1.0])
    with pytest.raises(ValueError):
        SafetyLayer([0.0], [-1.0], [1.0], [np.inf])
    # out-of-range tuning is clamped to the safe bounds, never disables anything
    s = SafetyLayer([0.0], [-1.0], [1.0], [1.0], watchdog_s=1e9, hold_s=1e9, ramp_s=0.0)
    assert s.watchdog_s <= 2.0 and s.hold_s <= 10.0 and s.ramp_s >= 0.1


@pytest.mark.parametrize("first", [0.0, 0.3, 0.45, 0.6])
def test_start_up_ramp_runs_ramp_s_from_the_first_target(first):
    """The blend was anchored to the connect time: a first pose within hold_s of it (cameras
    still warming up) found the ramp part-way done, and the output jumped to the blend point at
    full slew (50 us a tick instead of 2.5). It starts from neutral when the first target comes
    and takes ramp_s, whenever that is."""
    neutral, target, ramp_s = 1500.0, 2000.0, 2.0
    s = SafetyLayer([neutral], [1000.0], [2000.0], [5000.0], hold_s=0.5, watchdog_s=0.3, ramp_s=ramp_s,
                    max_dt=0.05)
    s.reset(0.0)
    outs = []
    for k in range(400):
        t = k * 0.01
        if t >= first - 1e-9:
            s.update([target], "tracking", t)
        outs.append((t, float(s.step(t)[0])))
    assert all(v == neutral for t, v in outs if t <= first + 1e-9)
    step = max(b[1] - a[1] for a, b in zip(outs[:-1], outs[1:], strict=True))
    assert step <= (target - neutral) / ramp_s * 0.01 + 1e-6  # the ramp's rate, never the slew limit
    done = next(t for t, v in outs if v >= target - 1e-9)
    assert done == pytest.approx(first + ramp_s, abs=0.011)


def test_the_ramp_after_an_estop_clear_waits_for_a_target_too():
    s = layer()
    s.reset(0.0)
    t = 0.0
    for _ in range(200):  # tracking at the target, ramp long done
        t += 0.01
        s.update([2000.0, 1.0, 20.0], "tracking", t)
        s.step(t)
    s.latch.trip("test")
    for _ in range(100):  # 1 s latched: the last target is stale by the clear
        t += 0.01
        assert s.step(t) is None
    s.latch.clear()
    t_back = t + 0.4  # silent, within hold_s, after the clear
    while t < t_back:
        t += 0.01
        s.step(t)
    before, goal = s.output.copy(), np.array([1500.0, 0.0, 17.0])  # ramp rate below the slew limit
    t0 = t + 0.01
    for k in range(10):  # the 1 s ramp from the first target on, not slew-limited towards 40 % of the way
        s.update(goal, "tracking", t0 + 0.01 * k)
        out = s.step(t0 + 0.01 * k)
        assert np.allclose(out, before + 0.01 * k * (goal - before), atol=1e-6), k


@pytest.mark.parametrize("gap", [(0.5, 1.0), (0.2, 0.55), (1.2, 1.7)])
def test_a_hold_inside_the_start_up_ramp_pauses_it(gap):
    """Poses stop during the ramp (watchdog -> hold) and come back within hold_s: the ramp's
    clock ran on through the hold, so the blend point had moved on and the output went there
    at full slew (a 50 us step where the ramp rate is 2.5 us a tick). The ramp pauses while
    holding and goes on from the held output over the time it had left."""
    neutral, target, ramp_s, tick = 1500.0, 2000.0, 2.0, 0.01
    s = SafetyLayer([neutral], [1000.0], [2000.0], [5000.0], hold_s=0.5, watchdog_s=0.3, ramp_s=ramp_s,
                    max_dt=0.05)
    s.reset(0.0)
    outs, states = [], []
    for k in range(400):
        t = k * tick
        if not gap[0] - 1e-9 <= t < gap[1] - 1e-9:
            s.update([target], "tracking", t)
        outs.append((t, float(s.step(t)[0])))
        states.append(s.state)
    assert "hold" in states and "neutral" not in states
    steps = [b[1] - a[1] for a, b in zip(outs[:-1], outs[1:], strict=True)]
    assert max(steps) <= (target - neutral) / ramp_s * tick + 1e-6  # the ramp's rate, never the slew limit
    assert min(steps) >= -1e-9  # and never back
    held = sum(1 for st_ in states if st_ == "hold")
    done = next(t for t, v in outs if v >= target - 1e-9)
    assert done == pytest.approx(ramp_s + held * tick, abs=0.021)  # the ramp took ramp_s of motion


def test_a_channel_rejoining_alone_is_ramped_alone_from_where_it_is():
    """One actuator back after dropping out alone (an ODrive node asked for closed loop again on
    its own): its output restarts where it is and blends to the target over ramp_s from the next
    fresh target, as at a connect; the other channels track on as they were, not ramped again.
    A non-finite position rejoins nothing."""
    target = np.array([1800.0, 0.5, 15.0])
    a, b = layer(ramp_s=1.0), layer(ramp_s=1.0)
    t = 0.0
    for s in (a, b):
        for k in range(100):  # 2.5 s: ramped in, tracking
            s.update(target, "tracking", k * 0.025)
            s.step(k * 0.025)
    t = 100 * 0.025
    a.rejoin(t, np.array([True, False, False]), np.array([1200.0, np.nan, np.nan]))
    a.rejoin(t, np.array([False, True, False]), np.array([np.nan, np.nan, np.nan]))  # (no reading: nothing)
    assert a.output[0] == 1200.0
    outs = []
    for _ in range(60):
        for s in (a, b):
            s.update(target, "tracking", t)
            out = s.step(t)
        outs.append((a.output.copy(), b.output.copy()))
        t += 0.025
    # the others as they were (b: no rejoin), channel 0 blended: part-way at half of ramp_s
    assert all(np.array_equal(x[1:], y[1:]) for x, y in outs)
    half = outs[19][0][0]  # 0.5 s into its ramp
    assert 1200.0 + 0.4 * 600 < half < 1200.0 + 0.6 * 600  # the slew alone (800/s): at the target already
    assert outs[-1][0][0] == pytest.approx(1800.0)  # done after ramp_s
    assert np.isfinite(out).all()
