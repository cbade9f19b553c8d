"""Tests that a mutation audit of drivers/outputs found missing: each one fails when the safety
property it names is broken (a clamp, a bound, a safe-off frame, a fault check), and the
expectations come from the vendors' documents (shared reference/protocols.md), not our encoders."""

import struct
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from mocapd.daemon.config import ChannelConfig, OutputConfig
from mocapd.daemon.errors import ConfigError, SafetyError
from mocapd.daemon.sinks import HardwareSink, build_sinks
from mocapd.drivers.outputs import ssc32
from mocapd.drivers.outputs.hardware import make_driver
from mocapd.drivers.outputs.retarget import Retargeter
from mocapd.drivers.outputs.safety import SafetyLayer

sys.path.insert(0, str(Path(__file__).parent))
from outputs_common import channels, make_pose  # noqa: E402


def sink(kind, chans, **kw):
    cfg = OutputConfig(kind=kind, port=kw.pop("port", "loop://"), channels=chans, **kw)
    return HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))


def drain(s) -> bytes:
    ser = s.driver.link.serial
    return ser.read(ser.in_waiting) if ser is not None else b""


def chan(index, unit, neutral, lo, hi, max_speed=1.0, joint="l_elbow"):
    return ChannelConfig(name=f"c{index}", index=index, joint=joint, unit=unit, offset=neutral, neutral=neutral,
                         min=lo, max=hi, max_speed=max_speed)


# ------------------------------------------------------------- safety layer
def test_targets_beyond_the_limits_stop_at_the_limits_in_every_state():
    """Targets far outside [min, max] (a gain too high, a wild fit): the output rises to the limit
    and stays exactly there through ramp, tracking, hold and the ease to neutral. (With the
    layer's clamps removed the random-input property test did not notice: only check_wire in
    the sink stood between the command and the wire.)"""
    lo, hi, speed = np.array([1000.0, -1.0]), np.array([2000.0, 1.0]), np.array([800.0, 2.0])
    s = SafetyLayer([1500.0, 0.0], lo, hi, speed, hold_s=0.5, watchdog_s=0.3, ramp_s=0.5, max_dt=0.05)
    t, states, outs = 0.0, set(), []
    for k in range(800):
        t = k * 0.01
        if k < 400:  # 4 s of a target beyond the top of one channel and the bottom of the other
            s.update([1e6, -1e6], "tracking", t)
        out = s.step(t)
        states.add(s.state)
        outs.append(out)
        assert (out >= lo).all() and (out <= hi).all(), (k, s.state, out)
    assert {"ramp", "tracking", "hold", "neutral"} <= states
    np.testing.assert_array_equal(outs[399], [2000.0, -1.0])  # at the limits, not past them


@pytest.mark.parametrize("neutral,lo,hi,speed", [
    ([0.0], [-1.0], [1.0], [0.0]),  # max_speed 0
    ([0.0], [-1.0], [1.0], [-5.0]),
    ([2.0], [-1.0], [1.0], [1.0]),  # neutral above max: the rest posture would be out of range
    ([-2.0], [-1.0], [1.0], [1.0]),
])
def test_the_layer_refuses_a_zero_speed_or_a_neutral_outside_the_limits(neutral, lo, hi, speed):
    """docs/outputs.md: max_speed > 0 and min <= neutral <= max, bounded by the schema and again
    by the layer (so code that builds a layer itself cannot pass worse)."""
    with pytest.raises(ValueError):
        SafetyLayer(neutral, lo, hi, speed)
    SafetyLayer([1.0], [-1.0], [1.0], [1e-3])  # the edges are fine


def test_a_stalled_tick_moves_at_most_half_a_second_of_slew():
    """A tick that comes seconds late (a stalled thread, a suspended machine) moves the output by
    at most max_speed x 0.5 s, whatever max_dt a caller asks for: the layer bounds it."""
    s = SafetyLayer([0.0], [-100.0], [100.0], [1.0], ramp_s=0.1, max_dt=10.0)
    s.update([100.0], "tracking", 0.0)
    assert s.step(0.0)[0] == 0.0
    s.update([100.0], "tracking", 5.0)  # fresh again after a 5 s stall
    assert 0.0 < s.step(5.0)[0] <= 0.5 + 1e-9


# ------------------------------------------------------------------ Maestro
def test_a_slow_maestro_channel_gets_set_speed_1_not_0_which_is_unlimited():
    """Set Speed 0 means "no speed limit" on a Maestro (Pololu user's guide). A channel slower
    than 25 us/s (speed < 1 in 0.25 us per 10 ms) must get the slowest limit, 1: 87 ch 01 00."""
    s = sink("maestro", [chan(3, "us", 1500.0, 1000.0, 2000.0, max_speed=10.0)])
    s._tick(0.0)
    assert drain(s)[:4] == bytes.fromhex("87 03 01 00")
    s.driver.close()


# ------------------------------------------------------------------- SSC-32
def test_ssc32_estop_sends_pulses_off_and_nothing_more():
    """E-stop on an SSC-32: #<ch>P0 for every channel (pulses off), once, then silence."""
    s = sink("ssc32", [chan(i, "us", 1500.0, 1000.0, 2000.0, 800.0) for i in (1, 2, 7)], rate_hz=50)
    t = 0.0
    for _ in range(5):
        s.submit(make_pose(np.full((24, 3), 0.3)))
        s._tick(t)
        t += 0.02
    assert drain(s).endswith(b"T20\r")  # group moves so far
    s.estop("test")
    s._tick(t)
    assert drain(s) == b"#1P0#2P0#7P0\r"
    for _ in range(5):
        t += 0.02
        s.submit(make_pose(np.full((24, 3), 0.3)))
        s._tick(t)
        assert drain(s) == b""
    s.driver.close()


def test_ssc32_channel_and_pulse_range_edges():
    """Channels 0..31 and pulses 500..2500 us (SSC-32U user guide): 32 and 499 us are refused, by
    the encoder and by the config, the edges go out."""
    assert ssc32.group_move([0, 31], [500, 2500]) == b"#0P500#31P2500\r"
    with pytest.raises(ValueError):
        ssc32.group_move([32], [1500])
    with pytest.raises(ConfigError):
        build_sinks([OutputConfig(kind="ssc32", port="loop://",
                                  channels=[chan(32, "us", 1500.0, 1000.0, 2000.0)])])
    d = sink("ssc32", [chan(0, "us", 1500.0, 1000.0, 2000.0)]).driver
    with pytest.raises(SafetyError):
        d.encode(np.array([499.0]))
    with pytest.raises(SafetyError):
        d.encode(np.array([2500.6]))  # rounds to 2501
    assert d.encode(np.array([500.0])).startswith(b"#0P500T")


# ---------------------------------------------------------------- Dynamixel
@pytest.mark.parametrize("unit,per_turn", [("rad", 2 * np.pi), ("turns", 1.0), ("deg", 360.0)])
def test_dynamixel_units_put_the_doc_vector_on_the_wire(unit, per_turn):
    """Sync Write Goal Position, ID 1 = 150 and ID 2 = 170 counts (4096 a turn), from channels in
    each unit: FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87."""
    chans = [chan(i, unit, c * per_turn / 4096, 0.0, per_turn * 4095 / 4096) for i, c in ((1, 150), (2, 170))]
    s = sink("dynamixel", chans, baudrate=1_000_000, status_period_s=0)
    s._tick(0.0)
    assert drain(s).endswith(bytes.fromhex(
        "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87"))
    s.driver.close()


@pytest.mark.parametrize("unit,max_speed,rpm", [("deg", 137.4, 22.9), ("rad", 3.0, 3.0 * 60 / (2 * np.pi)),
                                                ("turns", 0.5, 30.0)])
def test_dynamixel_profile_velocity_is_max_speed_in_0_229_rpm_units(unit, max_speed, rpm):
    """X series Profile Velocity (address 112, 4 bytes) counts 0.229 rpm: the on-device speed limit
    must be max_speed in those units, whichever unit the channel is in (rad/s -> rpm x 60/2pi)."""
    per_turn = {"deg": 360.0, "rad": 2 * np.pi, "turns": 1.0}[unit]
    s = sink("dynamixel", [chan(1, unit, per_turn / 2, 0.0, per_turn * 0.9, max_speed=max_speed)],
             baudrate=1_000_000, status_period_s=0)
    s._tick(0.0)
    data = drain(s)
    s.driver.close()
    assert data[:8] == bytes.fromhex("FF FF FD 00 FE 0C 00 83")  # Sync Write, 1 servo x 4 bytes
    assert data[8:12] == bytes([112, 0, 4, 0]) and data[12] == 1
    assert int.from_bytes(data[13:17], "little") == int(rpm / 0.229 + 1e-6)



@pytest.mark.parametrize("max_speed", [50_000.0, 1e10])
def test_a_dynamixel_max_speed_beyond_profile_velocity_s_range_writes_its_top(max_speed):
    """X series Profile Velocity takes 0..32767 (0.229 rpm units); a channel's max_speed beyond
    it (a rig tuned "fast" in deg/s) is written as 32767, the fastest limit the servo has: a value
    over 32767 was a data range error the servo ignored (no on-device limit left), and from
    ~5.9e9 deg/s int.to_bytes raised OverflowError in enable(), a tick fault on every connect
    that latched the e-stop."""
    s = sink("dynamixel", [chan(1, "deg", 180.0, 0.0, 359.0, max_speed=max_speed)], baudrate=1_000_000,
             status_period_s=0)
    s._tick(0.0)
    data = drain(s)
    s.driver.close()
    assert s.connected and s.errors == 0 and not s.latch.tripped
    assert data[:8] == bytes.fromhex("FF FF FD 00 FE 0C 00 83") and data[8:12] == bytes([112, 0, 4, 0])
    assert int.from_bytes(data[13:17], "little") == 32767


# ---------------------------------------------------------- serial transport
def test_a_full_loop_buffer_is_a_reported_device_fault_not_a_crash():
    """docs/outputs.md: on loop:// nothing reads the buffer, so after a while each write fails
    (queue Full) and the sink reconnects. The failure is not an OSError: it must still be a
    device fault (reported, retried), never an exception out of the sink's loop."""
    s = sink("maestro", channels("maestro", 4), rate_hz=100)
    t, lost = 0.0, False
    for _ in range(400):  # 16 bytes a tick: the 4096-byte loop buffer is full after ~256 ticks
        s._tick(t)  # must not raise
        t += 0.01
        if not s.connected:
            lost = True
            break
    assert lost and s.errors == 1 and "Full" in s.last_error
    t += 0.2  # the 0.1 s back-off is over: a fresh loop:// (empty buffer)
    s._tick(t)
    assert s.connected
    s.driver.close()


# -------------------------------------------------------------------- ODrive
def test_odrive_silent_node_is_a_fault_after_heartbeat_timeout_s_not_later(request):
    """No heartbeat from a node for heartbeat_timeout_s is a device fault: with 0.3 s the sink
    reports it within a tick of 0.3 s, and not before."""
    ch = f"hbt-{request.node.name}"
    rx = can.Bus(ch, interface="virtual")
    try:
        s = sink("odrive", channels("odrive", 1), port=ch, interface="virtual", heartbeat_timeout_s=0.3)
        t, first_error = 0.0, None
        while t < 2.0 and first_error is None:
            s._tick(t)
            if s.errors:
                first_error = t
            t = round(t + 0.01, 2)
        s.driver.close()
    finally:
        rx.shutdown()
    assert first_error is not None and 0.3 <= first_error <= 0.32, first_error
    assert "no heartbeat" in s.last_error


def test_odrive_idle_frames_on_estop_match_the_cansimple_layout(request):
    """Set_Axis_State (cmd 0x007) = IDLE (1) as uint32 LE for each node on e-stop."""
    ch = f"idle-{request.node.name}"
    rx = can.Bus(ch, interface="virtual")
    try:
        s = sink("odrive", channels("odrive", 2), port=ch, interface="virtual", heartbeat_timeout_s=0)
        s._tick(0.0)
        while rx.recv(0.05) is not None:
            pass
        s.estop("test")
        s._tick(0.01)
        got = []
        while (m := rx.recv(0.05)) is not None:
            got.append((m.arbitration_id, struct.unpack_from("<I", bytes(m.data))[0]))
        s.driver.close()
    finally:
        rx.shutdown()
    assert got == [(1 << 5 | 0x07, 1), (2 << 5 | 0x07, 1)]


# ------------------------------------------------------- Dynamixel health
class ScriptedServoBus:
    """The project's fake servo chain at wire speed on its simulated clock (WireSpeedServoBus in
    tests/outputs_common.py: no thread to be starved on a loaded machine) answering each
    Sync Read by a script: ``plan(read_no, id)`` -> None (silent) or (error byte, hardware error
    byte[, seconds it answers later than the wire allows])."""

    def __new__(cls, ids, plan):
        from outputs_common import WireSpeedServoBus

        from mocapd.drivers.outputs import dynamixel

        class Bus(WireSpeedServoBus):
            chained = False  # (the script says of each servo whether it answers)

            def reply(self, k, i, addr, n):
                hw = dynamixel.HARDWARE_ERROR_ADDRESS - addr  # its offset in the bytes read
                if not 0 <= hw < n:
                    return super().reply(k, i, addr, n)
                a = plan(k, i)
                if a is None:
                    return None
                data = bytearray(self.registers(i, addr, n))  # (a read that spans Torque Enable too)
                data[hw] = a[1]
                return dynamixel.status(i, a[0], bytes(data)), (*a, 0.0)[2]

        return Bus(ids, 1_000_000)


def dxl_driver(bus, monkeypatch, **kw):
    """A driver on ``bus`` and its simulated clock (the status wait: the default 10 ms of it)."""
    from outputs_common import on_the_chains_clock

    cfg = OutputConfig(kind="dynamixel", port=bus.port, baudrate=1_000_000, channels=channels("dynamixel", 3),
                       status_period_s=0.5, **kw)
    d = make_driver(cfg)
    on_the_chains_clock(monkeypatch, bus, d)
    d.open()
    return d


@pytest.mark.skipif(not hasattr(__import__("os"), "openpty"), reason="needs a pseudo-terminal")
def test_a_servo_that_answers_between_silences_is_not_counted_silent_in_a_row(monkeypatch):
    """status_misses (3) counts silent reads IN A ROW: an answer resets the count. Servo 3 silent,
    silent, answers, silent, silent: no fault; then one more silent read is the third in a row."""
    from mocapd.daemon.errors import DeviceIOError

    bus = ScriptedServoBus([1, 2, 3], lambda k, i: None if i in (3, 1) and k in (0, 1, 3, 4, 5) else (0, 0))
    d = dxl_driver(bus, monkeypatch, status_misses=3)
    try:
        for k in range(5):
            d.poll_status(0.5 * k)
        assert d._misses[3] == 2 and d._misses[2] == 0 and d.device_faults == {}
        d.poll_status(2.5)  # (two of the three: reported, the chain goes on)
        assert [k for k in d.device_faults] == [("silent", 1), ("silent", 3)]
        assert d.device_faults[("silent", 3)].startswith("Dynamixel id 3: no status reply to 3 reads in a row")
        with pytest.raises(DeviceIOError, match="id 1 answers again"):
            d.poll_status(3.0)
        d.close()  # (the sink's reconnect: an enable switches every servo on, servo 3 too)
        d.open()
        d.enable()
        assert d.device_faults == {}  # servo 3 answering now is no reason to enable the chain again
        d.poll_status(3.5)
    finally:
        d.close()
        bus.close()


@pytest.mark.skipif(not hasattr(__import__("os"), "openpty"), reason="needs a pseudo-terminal")
@pytest.mark.parametrize("err,name", [(0x07, "access error"), (0x01, "result fail"), (0x02, "instruction error")])
def test_a_status_packet_error_on_the_health_read_is_a_fault(err, name, monkeypatch):
    """A servo that answers the Hardware Error Status read with an error in its status packet
    (Protocol 2.0 Error field: 7 access error, e.g. a series without address 70) has not told
    us its health: no reading, as a silent read, and status_misses of them in a row is the
    servo reported silent, naming the error (one such reply, a CRC error of a noisy bus,
    reconnected the whole chain at once); a faulted servo's error reply does not say it has
    recovered."""
    bus = ScriptedServoBus([1, 2, 3], lambda k, i: (0x80, 4) if i == 2 and k == 0 else (err, 0) if i == 2
                           else (0, 0))
    d = dxl_driver(bus, monkeypatch, status_misses=3)
    try:
        d.poll_status(0.0)  # servo 2 overheated (alert, bit 2)
        assert d.device_faults[2].startswith("Dynamixel id 2: hardware error (overheating)")
        d.poll_status(0.5)
        d.poll_status(1.0)
        assert d._misses[2] == 2 and d.device_faults[2].startswith("Dynamixel id 2: hardware error")
        d.poll_status(1.5)
        assert d.device_faults[("silent", 2)].startswith(f"Dynamixel id 2: status {name} on reading address 70, "
                                                         "3 reads in a row")
        assert d.device_faults[2].startswith("Dynamixel id 2: hardware error")  # (not known to be gone)
    finally:
        d.close()
        bus.close()


@pytest.mark.skipif(not hasattr(__import__("os"), "openpty"), reason="needs a pseudo-terminal")
def test_a_servo_power_cycled_after_a_hardware_error_waits_for_the_estop_clear(monkeypatch):
    """Servo 2 overheats, then a person switches it off (silent for 3 reads) and on again: it
    answers with no hardware error and its torque off. A servo silent for a while is enabled
    again by a reconnect when it answers (its power came back), but one that was in hardware
    error is not: its recovery waits for an e-stop clear whichever way it was rebooted."""
    plan = {0: (0x80, 4), 1: None, 2: None, 3: None}
    bus = ScriptedServoBus([1, 2, 3], lambda k, i: plan.get(k, (0, 0)) if i == 2 else (0, 0))
    d = dxl_driver(bus, monkeypatch, status_misses=3)
    try:
        for k in range(5):
            d.poll_status(0.5 * k)  # (no reconnect at the fifth: it answers again)
        assert list(d.device_faults) == [2]
        assert d.device_faults[2].startswith("Dynamixel id 2: no hardware error now (rebooted)")
        assert "mocapd estop --clear" in d.device_faults[2]
    finally:
        d.close()
        bus.close()


@pytest.mark.skipif(not hasattr(__import__("os"), "openpty"), reason="needs a pseudo-terminal")
def test_the_alert_bit_alone_reports_the_servo_and_faults_nothing(monkeypatch):
    """The status packet's alert bit (Error bit 7) says the servo's Hardware Error Status is
    set, whatever the byte read (a series whose register is elsewhere): servo 2 is reported,
    warned once, and no read raises (the chain goes on)."""
    bus = ScriptedServoBus([1, 2, 3], lambda k, i: (0x80, 0) if i == 2 else (0, 0))
    d = dxl_driver(bus, monkeypatch)
    try:
        for k in range(3):
            d.poll_status(0.5 * k)
        assert list(d.device_faults) == [2] and d.device_fault_reports == 1
        assert d.device_faults[2].startswith("Dynamixel id 2: hardware error (alert bit set)")
    finally:
        d.close()
        bus.close()


@pytest.mark.skipif(not hasattr(__import__("os"), "openpty"), reason="needs a pseudo-terminal")
def test_a_reply_that_comes_after_the_wait_is_not_the_answer_to_the_next_read(monkeypatch):
    """Servo 3 always answers 0.3 s late, after the driver has stopped waiting (0.1 s): each read
    finds it silent, and the third read in a row reports it. Its late reply must be dropped
    before the next read, not taken as that read's answer (docs/outputs.md). (On the chain's
    simulated clock: the late reply is in the port's input queue 0.2 s before the next read,
    however late a loaded machine runs the test; servos 1 and 2 always within the wait.)"""
    bus = ScriptedServoBus([1, 2, 3], lambda k, i: (0, 0, 0.3) if i == 3 else (0, 0))
    d = dxl_driver(bus, monkeypatch, status_timeout_ms=100.0, status_misses=3)
    try:
        for k in range(2):
            d.poll_status(0.5 * k)
            bus.sleep(0.5)  # the late reply is in the buffer before the next read
        assert d._misses[3] == 2 and d._misses[1] == 0
        d.poll_status(1.0)
        assert d.device_faults[("silent", 3)].startswith("Dynamixel id 3: no status reply to 3 reads in a row")
        assert bus.sync_reads == 3
    finally:
        d.close()
        bus.close()


def test_an_estop_sends_the_safe_off_before_a_health_read_that_fails():
    """The tick an e-stop trips, the safe-off goes out on the link as it is, before the driver's
    health read: a read that fails then (a Dynamixel gone silent) closes the link after the off,
    not before it (was: the read first, so the off waited for the reconnect's)."""
    from mocapd.daemon.errors import DeviceError

    s = sink("maestro", channels("maestro", 2))
    calls, sent = [], []
    s._tick(0.0)
    s._tick(0.02)
    assert s.connected
    real_off = s.driver.safe_off

    def off():
        real_off()
        calls.append("safe_off")
        sent.append(drain(s))

    def failing_read(now):
        calls.append("poll")
        raise DeviceError("status read: no reply")

    s.driver.safe_off, s.driver.poll_status = off, failing_read
    drain(s)
    s.latch.trip("test")
    s._tick(0.04)
    assert calls == ["safe_off", "poll"], calls
    assert s.safe_offs == 1 and not s.connected  # off sent, then the fault reported
    assert sent[0]  # the off's bytes reached the port
