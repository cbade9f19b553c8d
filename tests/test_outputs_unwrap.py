"""Angles past ±180°: a channel's command stays continuous (unwrapped against the previous
target), a turn past a limit holds at the limit, and an anchor (start, loss, e-stop) takes
the representative within the limits nearest the output."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from mocapd.daemon.config import ChannelConfig, OutputConfig
from mocapd.daemon.sinks import HardwareSink
from mocapd.drivers.outputs.hardware import make_driver
from mocapd.drivers.outputs.retarget import Retargeter
from mocapd.drivers.outputs.safety import SafetyLayer, unwrap

sys.path.insert(0, str(Path(__file__).parent))
from outputs_common import make_pose  # noqa: E402


def wrapped(deg):
    """An angle as the retargeter hands it over: in (-180, 180]."""
    return (deg + 180.0) % 360.0 - 180.0 if (deg + 180.0) % 360.0 else 180.0


def layer(lo, hi, neutral=0.0, speed=90.0, period=360.0, **kw):
    return SafetyLayer([neutral], [lo], [hi], [speed], hold_s=0.5, watchdog_s=0.3, ramp_s=0.1,
                       max_dt=0.05, period=[period], **kw)


def turn(s, degs, t=0.0, dt=0.02, tracking="tracking"):
    """Feed the angles (deg, unwrapped) as wrapped raw commands, one per tick; outputs."""
    outs = []
    for d in degs:
        t += dt
        s.update([wrapped(d)], tracking, t)
        outs.append(float(s.step(t)[0]))
    return np.array(outs), t


def test_unwrap_picks_the_representative_nearest_the_reference_or_in_range():
    np.testing.assert_allclose(unwrap([-175.0], [360.0], [170.0]), [185.0])
    np.testing.assert_allclose(unwrap([-175.0], [0.0], [170.0]), [-175.0])  # not an angle: as it is
    np.testing.assert_allclose(unwrap([10.0], [360.0], [725.0]), [730.0])
    # anchored: within [lo, hi] nearest the reference, else nearest the range
    np.testing.assert_allclose(unwrap([-100.0], [360.0], [0.0], [0.0], [359.0]), [260.0])
    np.testing.assert_allclose(unwrap([0.2], [1.0], [1.9], [-2.0], [2.0]), [1.2])  # 2.2 is beyond 2
    np.testing.assert_allclose(unwrap([190.0], [360.0], [0.0], [-170.0], [170.0]), [-170.0])  # -170 on the edge


def test_a_turn_past_180_stays_continuous_within_wide_limits():
    """Limits ±300°: 170° → 190° goes on to 190°; wrapped it was -170° and the slew swept the
    channel 340° back."""
    s = layer(-300.0, 300.0, speed=1000.0)
    outs, _ = turn(s, np.linspace(150.0, 250.0, 101))
    assert np.all(np.diff(outs) >= -1e-9)  # never turned back
    assert outs[-1] == pytest.approx(250.0)


def test_a_turn_past_a_limit_holds_at_the_limit_and_does_not_leap_to_the_other():
    """A turntable of ±170° and a person turning round twice: the output holds at +170° (it
    jumped to the other limit at the wrap, the slew sweeping it across the whole range)."""
    s = layer(-170.0, 170.0, speed=400.0)
    outs, t = turn(s, np.linspace(0.0, 720.0, 721))
    assert outs.min() >= -1e-9 and np.all(np.diff(outs) >= -1e-9)
    assert outs[-1] == pytest.approx(170.0)
    # and turning back unwinds it: the output leaves the limit only once the angle is back below it
    back, _ = turn(s, np.linspace(720.0, 100.0, 621), t)
    assert np.all(np.diff(back) <= 1e-9)
    k = np.argmax(back < 170.0 - 1e-6)
    assert np.linspace(720.0, 100.0, 621)[k] < 170.0
    assert back[-1] == pytest.approx(100.0, abs=1.0)


def test_a_multi_turn_actuator_follows_the_person_s_turns_up_to_its_limits():
    """An ODrive in turns with ±2 turns: 1.5 turns of the person are 1.5 turns of the output."""
    s = layer(-2.0, 2.0, speed=10.0, period=1.0)
    t = 0.0
    out = None
    for k in range(301):  # 0 .. 1.5 turns, handed over wrapped to (-0.5, 0.5]
        t += 0.02
        x = 1.5 * k / 300
        s.update([(x + 0.5) % 1.0 - 0.5], "tracking", t)
        out = s.step(t)
    assert out[0] == pytest.approx(1.5, abs=1e-6)


def test_after_a_loss_the_target_is_anchored_to_the_output_within_the_limits():
    """Wound past +170° (held at the limit), then tracking lost long enough to go neutral: the
    next fresh target is taken within the limits near the output, not 2 turns away."""
    s = layer(-170.0, 170.0, speed=2000.0)
    _, t = turn(s, np.linspace(0.0, 720.0 + 30.0, 200))  # 30° after two turns
    assert s.output[0] == pytest.approx(170.0)
    for _ in range(100):  # 2 s without a fresh pose: hold, then ease to neutral
        t += 0.02
        s.step(t)
    assert s.state == "neutral"
    outs, _ = turn(s, [30.0] * 100, t)
    assert outs[-1] == pytest.approx(30.0)


def test_an_estop_clear_anchors_afresh():
    s = layer(-170.0, 170.0, speed=2000.0)
    _, t = turn(s, np.linspace(0.0, 400.0, 200))  # wound 400°: held at 170°
    s.latch.trip("test")
    s.step(t + 0.02)
    s.latch.clear()
    outs, _ = turn(s, [40.0] * 100, t + 0.04)
    assert outs[-1] == pytest.approx(40.0)  # 400° anchored near the output: 40°, within the limits


def test_a_bad_period_is_refused():
    with pytest.raises(ValueError, match="period"):
        layer(-1.0, 1.0, period=-1.0)
    with pytest.raises(ValueError, match="period"):
        layer(-1.0, 1.0, period=math.nan)


def test_retargeter_periods_are_per_turn_for_angles_and_zero_for_vector_components():
    kw = dict(index=0, joint="pelvis", unit="deg", neutral=0.0, min=-90.0, max=90.0, max_speed=10.0)
    chans = [ChannelConfig(name="a", angle="twist", **kw), ChannelConfig(name="b", angle="euler_z", gain=-2.0, **kw),
             ChannelConfig(name="c", angle="swing_x", **kw), ChannelConfig(name="d", angle="axis", **kw)]
    np.testing.assert_allclose(Retargeter(chans).period, [360.0, 4 * math.pi, 0.0, 0.0])


def test_a_turntable_on_the_root_yaw_never_sweeps_across_on_the_wire():
    """End to end: a Maestro channel on the pelvis' yaw (twist about y, 1 us per degree, limits
    ±170° = 1330..1670 us) and a person turning round once: the pulses on the wire rise to
    1670 us and stay there (wrapped, they fell towards 1330 us at 180°)."""
    from test_outputs_hardware import decode_compact, drain

    ch = ChannelConfig(name="yaw", index=0, joint="pelvis", angle="twist", axis=(0.0, 1.0, 0.0), unit="us",
                       gain=180.0 / math.pi, offset=1500.0, neutral=1500.0, min=1330.0, max=1670.0,
                       max_speed=2000.0)
    cfg = OutputConfig(kind="maestro", port="loop://", channels=[ch], rate_hz=50, ramp_s=0.1)
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))
    try:
        t = 0.0
        us = []
        for k in range(400):  # one turn in 8 s
            aa = np.zeros((24, 3))
            yaw = math.radians(360.0 * k / 399)
            aa[0] = (0.0, (yaw + math.pi) % (2 * math.pi) - math.pi, 0.0)  # as a fit reports it
            s.submit(make_pose(aa))
            s._tick(t)
            t += 0.02
            us += [f[0] for f in decode_compact(drain(s), speeds={})]
        us = np.array(us)
        assert np.all(np.diff(us) >= -0.25)
        assert us[-1] == pytest.approx(1670.0)
    finally:
        s.driver.close()
