"""Dynamixel health: Sync Read of Hardware Error Status every status_period_s.

A fake servo chain on a pseudo-terminal (the driver opens the tty like a U2D2's) parses the
Protocol 2.0 packets it receives, keeps goal positions and torque per id, and answers Sync Read
with one status packet per id in order, the way X-series servos do: Present Position (132, 4
bytes) where the servo is (it reaches each goal at once), Hardware Error Status (70) its
error bits. A servo after a silent one in a Sync Read's id list does not answer either (each
servo answers after the one listed before it: ROBOTIS, DynamixelSDK issue #364), unless the
chain's ``chained`` is False."""

import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mocapd.daemon.config import OutputConfig
from mocapd.daemon.sinks import HardwareSink
from mocapd.drivers.outputs import dynamixel
from mocapd.drivers.outputs.hardware import RETURN_DELAY_S, make_driver
from mocapd.drivers.outputs.retarget import Retargeter

sys.path.insert(0, str(Path(__file__).parent))
from outputs_common import (  # noqa: E402
    FakeServoBus,
    WireSpeedServoBus,
    channels,
    make_pose,
    on_the_chains_clock,
    wait_for,
)

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")


@pytest.fixture
def bus():
    b = FakeServoBus([1, 2, 3])
    yield b
    b.close()


def sink_on(bus, **kw):
    """(status_timeout_ms: 50 by default; tests where every servo answers give more, since the
    read returns as soon as the replies are in and the fake's thread may be starved on a busy
    machine: the sink's clock runs ~20x faster than real time here)"""
    kw.setdefault("status_timeout_ms", 50.0)
    cfg = OutputConfig(kind="dynamixel", port=bus.port, baudrate=1_000_000, channels=channels("dynamixel", 3),
                       ramp_s=0.1, **kw)
    return HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))


def run(sink, t0, seconds, dt=0.01):
    t = t0
    while t < t0 + seconds - 1e-9:
        sink.submit(make_pose(np.full((24, 3), 0.3)))
        sink._tick(t)
        t += dt
        time.sleep(0.0005)  # the fake reads the tty in its own thread
    return t


def test_packets_split_from_a_noisy_stream_and_bad_crc_is_skipped():
    a, b = dynamixel.status(1, 0, b"\x00"), dynamixel.status(2, 0x80, b"\x04")
    bad = bytearray(dynamixel.status(3, 0, b"\x00"))
    bad[-1] ^= 0xFF
    stream = b"\x00\x12" + a + bytes(bad) + b + dynamixel.status(4, 0, b"\x00")[:6]
    pkts, rest = dynamixel.split_packets(stream)
    assert pkts == [(1, dynamixel.STATUS, b"\x00\x00"), (2, dynamixel.STATUS, b"\x80\x04")]
    assert rest == dynamixel.status(4, 0, b"\x00")[:6]  # an incomplete packet waits for its bytes
    assert dynamixel.sync_read(70, 1, [1, 2]) == dynamixel.packet(0xFE, 0x82, bytes([70, 0, 1, 0, 1, 2]))
    # the doc vector's framing (Ping) goes through the same splitter
    assert dynamixel.split_packets(bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E"))[0] == [(1, 1, b"")]
    assert dynamixel.describe_hardware_error(0b100100) == "overheating, overload"


def test_hardware_error_and_status_error_names_follow_the_e_manual():
    """X-series Hardware Error Status (70): bit 0 input voltage, 2 overheating, 3 motor encoder,
    4 electrical shock, 5 overload; bits 1, 6, 7 unused on the X series (bit 1 is a motor hall
    sensor error on other models): a set bit the table does not name is said by its number,
    never dropped (0x03 read as "input voltage" alone). Protocol 2.0 status Error: bit 7 the
    alert, bits 0-6 the error number 1..7."""
    assert dynamixel.describe_hardware_error(0x01) == "input voltage"
    assert dynamixel.describe_hardware_error(0x03) == "input voltage, bit 1"
    assert dynamixel.describe_hardware_error(0x08 | 0x10) == "motor encoder, electrical shock"
    assert dynamixel.describe_hardware_error(0x40) == "bit 6"
    assert dynamixel.describe_hardware_error(0) == "0x00"
    assert dynamixel.describe_status_error(0x80) == "alert"
    assert dynamixel.describe_status_error(0x80 | 0x07) == "access error, alert"
    assert dynamixel.describe_status_error(0x01) == "result fail"
    assert dynamixel.describe_status_error(0x09) == "error 9"


def test_a_stream_cut_anywhere_gives_the_same_packets_once_the_rest_comes():
    """A serial read ends wherever the UART's buffer did: cut at every byte (inside the header
    too, and inside a stuffed FF FF FD FD of the params), the bytes kept for later plus the
    next read give every packet exactly once."""
    a = dynamixel.status(1, 0, b"\xff\xff\xfd\x07")  # (stuffed: FF FF FD FD 07)
    b = dynamixel.status(2, 0x80, b"\x04")
    assert b"\xff\xff\xfd\xfd" in a
    stream = b"\x00" + a + b"\xff\xff" + b
    want = [(1, dynamixel.STATUS, b"\x00\xff\xff\xfd\x07"), (2, dynamixel.STATUS, b"\x80\x04")]
    for cut in range(len(stream) + 1):
        first, rest = dynamixel.split_packets(stream[:cut])
        second, left = dynamixel.split_packets(rest + stream[cut:])
        assert first + second == want and left == b"", cut
    got, buf = [], b""  # and one byte per read
    for byte in stream:
        pkts, buf = dynamixel.split_packets(buf + bytes([byte]))
        got += pkts
    assert got == want


def test_healthy_servos_are_read_and_commanded(bus):
    s = sink_on(bus, status_timeout_ms=200.0)
    try:
        run(s, 0.0, 1.6)
        assert wait_for(lambda: all(len(g) >= 150 for g in bus.goals.values()))
        st = s.stats()
        assert st["connected"] and st["errors"] == 0 and st["commands_sent"] == 160
        assert bus.sync_reads == 4  # t = 0, 0.5, 1.0, 1.5
        assert set(bus.torque.values()) == {1}
    finally:
        s._shutdown(0.1)
    assert wait_for(lambda: set(bus.torque.values()) == {0})


def test_one_servos_hardware_error_is_reported_and_the_others_go_on(bus, caplog):
    """A hardware error of one servo (it has switched its own torque off) reconnected the whole
    chain, again and again until the servo was rebooted: every other servo was re-enabled and
    ramped from where it was each time. Now the servo is named with its error (once, in the
    log; in stats as the sink's device_fault while it lasts), the others keep being driven on
    the same connection, and mocapd does not switch it on again by itself: rebooted by a
    person, it stays off until an e-stop clear, which enables every servo."""
    s = sink_on(bus, status_timeout_ms=200.0)
    try:
        t = run(s, 0.0, 0.6)
        bus.overheat(2)
        with caplog.at_level("WARNING"):
            t = run(s, t, 1.6)  # three health reads after the fault
        st = s.stats()
        assert st["connected"] and st["reconnects"] == 0 and st["errors"] == 0, s.last_error
        assert st["device_faults"] == 1
        assert st["device_fault"].startswith("Dynamixel id 2: hardware error (overheating)"), st["device_fault"]
        said = [r.getMessage() for r in caplog.records if "Dynamixel id 2" in r.getMessage()]
        assert len(said) == 1 and "the other servos go on" in said[0], said
        assert f"sink {s.name}: " in _status_of(s) and "; device fault: Dynamixel id 2: hardware error" in _status_of(s)
        sent = {i: len(g) for i, g in bus.goals.items()}
        t = run(s, t, 0.5)
        assert wait_for(lambda: all(len(bus.goals[i]) >= sent[i] + 40 for i in (1, 3)))
        assert bus.torque == {1: 1, 2: 0, 3: 1}  # (no Torque Enable again: a reconnect would send one)
        bus.hw_error[2] = 0  # rebooted by a person: its torque stays off
        t = run(s, t, 1.1)
        assert bus.torque[2] == 0 and s.stats()["reconnects"] == 0
        assert "id 2: no hardware error now (rebooted)" in s.stats()["device_fault"]
        assert "mocapd estop --clear" in s.stats()["device_fault"]
        s.estop("test")
        t = run(s, t, 0.3)
        assert wait_for(lambda: set(bus.torque.values()) == {0})
        s.latch.clear()
        t = run(s, t, 1.1)
        assert wait_for(lambda: bus.torque == {1: 1, 2: 1, 3: 1})  # the clear enabled every servo
        assert s.stats()["device_fault"] == "" and s.stats()["device_faults"] == 1
    finally:
        s._shutdown(0.1)


def test_a_servo_in_hardware_error_answering_with_an_instruction_error_is_reported_in_hardware_error(bus, caplog):
    """A status packet with an error in its low bits (here an instruction error, no data) and
    the alert bit (7) set: the alert says the servo is in hardware error whatever the instruction's
    result (Protocol 2.0). It counted only as a miss: the servo was reported silent after
    status_misses reads, as if it had not answered, and its hardware error never."""
    s = sink_on(bus, status_timeout_ms=200.0)
    try:
        t = run(s, 0.0, 0.6)
        bus.overheat(2)
        bus.status_error[2] = 2  # instruction error
        with caplog.at_level("WARNING"):
            t = run(s, t, 1.6)  # three health reads after the fault
        st = s.stats()
        assert st["connected"] and st["reconnects"] == 0 and st["errors"] == 0, s.last_error
        assert st["device_fault"].startswith("Dynamixel id 2: hardware error"), st["device_fault"]
        assert "silent" not in st["device_fault"] and "status instruction error" not in st["device_fault"]
        said = [r.getMessage() for r in caplog.records if "Dynamixel id 2" in r.getMessage()]
        assert len(said) == 1 and "hardware error" in said[0], said
        sent = {i: len(g) for i, g in bus.goals.items()}
        t = run(s, t, 0.5)
        assert wait_for(lambda: all(len(bus.goals[i]) >= sent[i] + 40 for i in (1, 3)))
    finally:
        s._shutdown(0.1)


def test_the_preview_page_is_told_of_a_servos_hardware_error(bus):
    """What the daemon hands the preview page of its outputs (sink_states): the faulted servo
    while it lasts, nothing once it is back."""
    from mocapd.daemon.sinks import sink_states

    s = sink_on(bus, status_timeout_ms=200.0)
    try:
        t = run(s, 0.0, 0.6)
        assert sink_states([s]) == [{"name": s.name, "kind": "dynamixel", "connected": True, "device_fault": ""}]
        bus.overheat(2)
        t = run(s, t, 0.6)
        st = sink_states([s])[0]
        assert st["connected"] is True and st["device_fault"].startswith("Dynamixel id 2: hardware error"), st
    finally:
        s._shutdown(0.1)


def _status_of(sink):
    """What `mocapd status` prints of ``sink`` (its stats through the metrics scrape)."""
    from prometheus_client import generate_latest

    from mocapd.daemon.metrics import PipelineMetrics, format_status, parse_exposition

    m = PipelineMetrics(lambda: {"sinks": {sink.name: sink.stats()}})
    line = [ln for ln in format_status(parse_exposition(generate_latest(m.registry).decode())).splitlines()
            if ln.startswith(f"sink {sink.name}: ")]
    assert len(line) == 1
    return line[0]


def test_a_servo_still_in_error_at_an_estop_clear_stays_reported(bus):
    s = sink_on(bus, status_timeout_ms=200.0)
    try:
        t = run(s, 0.0, 0.6)
        bus.overheat(3)
        t = run(s, t, 0.6)
        s.estop("test")
        t = run(s, t, 0.3)
        s.latch.clear()
        t = run(s, t, 1.1)
        st = s.stats()
        assert st["connected"] and st["reconnects"] == 0
        assert st["device_fault"].startswith("Dynamixel id 3: hardware error (overheating)")
        assert bus.torque == {1: 1, 2: 1, 3: 0}  # (the fake refuses torque on, as the servo does)
    finally:
        s._shutdown(0.1)


def test_a_servo_rebooted_between_an_enable_and_the_next_health_read_is_not_taken_as_enabled(bus):
    """An e-stop clear sends Torque Enable to every servo; one still in hardware error refuses it.
    Rebooted by a person before the next health read, it reports no error then: that alone read
    as "its torque was switched on with the others" while it was off. While a servo is faulted
    the health read spans Torque Enable (64) to Hardware Error Status (70), and its torque
    settles it: off, it stays reported until the next e-stop clear."""
    s = sink_on(bus, status_timeout_ms=200.0)
    try:
        t = run(s, 0.0, 0.6)
        bus.overheat(3)
        t = run(s, t, 0.6)  # t = 1.2: read at 1.0 found it
        assert s.stats()["device_fault"].startswith("Dynamixel id 3: hardware error")
        s.estop("test")
        t = run(s, t, 0.2)  # t = 1.4, the next read at 1.5
        assert wait_for(lambda: set(bus.torque.values()) == {0})
        s.latch.clear()
        reads = bus.sync_reads
        t = run(s, t, 0.02)  # the enable (servo 3 refuses it), no health read yet
        assert wait_for(lambda: bus.torque == {1: 1, 2: 1, 3: 0}) and bus.sync_reads == reads
        bus.reboot(3)
        t = run(s, t, 1.1)
        st = s.stats()
        assert bus.torque[3] == 0 and st["reconnects"] == 0
        assert "id 3: no hardware error now (rebooted)" in st["device_fault"], st["device_fault"]
        assert bus.health_reads[-1] == (64, 7)  # a servo faulted: the read spans Torque Enable too
        s.estop("test")
        t = run(s, t, 0.3)
        s.latch.clear()
        t = run(s, t, 1.1)
        assert wait_for(lambda: bus.torque == {1: 1, 2: 1, 3: 1})
        assert s.stats()["device_fault"] == ""
        assert bus.health_reads[-1] == (64, 7)  # the torque on: its register read with the error's
        s.estop("test")
        t = run(s, t, 0.6)
        assert bus.health_reads[-1] == (70, 1)  # off and none faulted: the one byte
    finally:
        s._shutdown(0.1)


def test_a_servo_whose_power_dipped_is_found_limp_and_the_chain_enabled_again(bus, caplog):
    """A brown-out restarts a servo: torque off, no hardware error, and it answers again before
    status_misses reads were missed. Its goals went on being sent and did nothing: the limb hung
    limp while the sink said it drove it. The health read takes Torque Enable with the error
    while the torque is on; off while it should be on is a device fault, and the reconnect
    switches it on again from where it is (a Goal Position write of its present position first)."""
    s = sink_on(bus, status_timeout_ms=200.0)
    try:
        t = run(s, 0.0, 0.6)
        assert wait_for(lambda: bus.torque == {1: 1, 2: 1, 3: 1})
        with caplog.at_level(logging.WARNING):
            bus.reboot(2)
            bus.present[2] = 1500  # it sagged while limp
            t = run(s, t, 0.6)  # the read at 1.0 finds it
            assert s.stats()["reconnects"] >= 1 or s.stats()["errors"] >= 1, s.stats()
            t = run(s, t, 1.5)  # the reconnect's back-off, then the enable
        assert "Dynamixel id 2: torque off though it was switched on" in caplog.text
        assert wait_for(lambda: bus.torque == {1: 1, 2: 1, 3: 1})
        assert 1500 in bus.goals[2]  # held where it was, then ramped
        assert s.stats()["device_fault"] == ""
    finally:
        s._shutdown(0.1)


def test_a_silent_servo_is_reported_after_status_misses_reads_and_the_others_go_on(bus, caplog):
    """... named with what to check, a Status Return Level of 0 too (such a servo answers no
    read) with the key that stops the reads. One silent servo reconnected the whole chain every
    1.5 s to 5 s, for as long as it was silent, each time re-enabling and ramping the others:
    now it is the sink's device_fault and the others go on. When it answers again (its power
    back: its torque is off) the chain is enabled again, by one reconnect."""
    bus.silent.add(3)
    s = sink_on(bus, status_misses=3)
    try:
        t = run(s, 0.0, 0.9)  # reads at 0 and 0.5: two misses
        assert s.stats()["device_fault"] == "" and s.stats()["errors"] == 0
        with caplog.at_level("WARNING"):
            t = run(s, t, 1.6)  # the third, and more
        st = s.stats()
        assert st["connected"] and st["reconnects"] == 0 and st["errors"] == 0, s.last_error
        assert st["device_fault"].startswith("Dynamixel id 3: no status reply to 3 reads in a row")
        assert "Status Return Level" in st["device_fault"] and "status_period_s = 0" in st["device_fault"]
        assert st["device_faults"] == 1
        assert len([r for r in caplog.records if "id 3: no status reply" in r.getMessage()]) == 1
        sent = len(bus.goals[1])
        t = run(s, t, 0.3)
        assert wait_for(lambda: len(bus.goals[1]) >= sent + 25)
        bus.silent.clear()
        bus.torque[3] = 0  # (its power back)
        t = run(s, t, 1.2)
        st = s.stats()
        assert st["connected"] and st["reconnects"] == 1 and "id 3 answers again" in s.last_error
        assert st["device_fault"] == "" and wait_for(lambda: bus.torque == {1: 1, 2: 1, 3: 1})
    finally:
        s._shutdown(0.1)


def test_a_silent_servo_that_answers_again_under_an_e_stop_is_no_longer_reported(bus):
    """A servo reported silent (its cable out, its power off) answers again while the e-stop
    holds the chain's torque off (a person at the rig has plugged it back in): its report must
    end there. The reconnect that follows enables nothing under the latch (an enable clears the
    silent servos' reports too, which hid a report left behind after a return without an
    e-stop), so the sink's device_fault and mocapd status would go on naming it silent, and
    every health read would find it "back" again, for as long as the e-stop held. Another
    servo's own fault (a hardware error) stays reported, and nothing switches a torque on."""
    bus.silent.add(3)
    s = sink_on(bus, status_misses=3, status_timeout_ms=100.0)
    try:
        t = run(s, 0.0, 0.3)
        bus.overheat(1)
        t = run(s, t, 1.0)  # health reads at 0.5 (id 1's error) and 1.0 (id 3's third miss)
        assert set(s.driver.device_faults) == {1, ("silent", 3)}, s.driver.device_faults
        s.estop("test")
        t = run(s, t, 0.3)
        assert wait_for(lambda: set(bus.torque.values()) == {0})
        bus.silent.clear()  # plugged in again
        for _ in range(300):  # (at most 3 s of the sink's clock: a health read every 0.5 s)
            if "id 3 answers again" in (s.last_error or ""):
                break
            t = run(s, t, 0.01)
        assert "id 3 answers again" in (s.last_error or ""), (s.last_error, s.stats())
        t = run(s, t, 1.1)  # the reconnect (its safe-off), and two health reads on it
        assert set(s.driver.device_faults) == {1}, s.driver.device_faults
        st = s.stats()
        assert st["connected"], s.last_error
        assert st["device_fault"].startswith("Dynamixel id 1: hardware error (overheating)"), st["device_fault"]
        assert "id 3" not in st["device_fault"] and "id 3" not in _status_of(s)
        assert "id 1: hardware error" in _status_of(s)
        assert st["reconnects"] == 1 and bus.torque == {1: 0, 2: 0, 3: 0}  # (one reconnect; no enable)
    finally:
        s._shutdown(0.1)


def test_a_chain_of_which_no_servo_answers_is_a_fault(bus):
    bus.silent.update({1, 2, 3})
    s = sink_on(bus, status_misses=3)
    try:
        run(s, 0.0, 1.05)  # the third read at 1.0 s
        assert not s.stats()["connected"] and s.stats()["errors"] >= 1
        assert "no servo answered 3 status reads in a row" in s.last_error
        assert "baud rate" in s.last_error and "Status Return Level" in s.last_error
    finally:
        s._shutdown(0.1)


def test_a_servo_that_stays_silent_is_retried_with_a_growing_backoff(bus):
    """The back-off reset after 1 s of sending, but a silent servo takes 3 x 0.5 s to be
    found, so the reset always won: retried every 0.1 s for ever, its torque switched on
    again each time (audit). A connection now counts as healthy only after running clean
    for longer than its driver needs to find the fault. (A chain silent as a whole: one
    silent servo of several is reported, the others go on.)"""
    bus.silent.update({1, 2, 3})
    s = sink_on(bus, status_misses=3)
    waits = []
    orig = s._lost

    def lost(e, now):
        orig(e, now)
        waits.append(s._next_retry - now)

    s._lost = lost
    try:
        run(s, 0.0, 14.0, dt=0.02)
    finally:
        s._shutdown(0.1)
    assert len(waits) >= 3 and waits[:3] == pytest.approx([0.1, 0.2, 0.4])
    assert waits == sorted(waits) and waits[-1] >= 3.2 - 1e-9 and len(waits) <= 7  # was 0.1 s every time


def test_status_reads_off_sends_only(bus):
    s = sink_on(bus, status_period_s=0)
    try:
        run(s, 0.0, 1.0)
        time.sleep(0.05)
        assert bus.sync_reads == 0 and s.stats()["errors"] == 0
    finally:
        s._shutdown(0.1)


def chain_on_its_clock(monkeypatch, bus, rate_hz):
    """A Dynamixel sink at 57600 baud on ``bus`` (a wire-speed chain, one channel per servo),
    ticked at ``rate_hz`` on the chain's simulated clock: (sink, its config)."""
    cfg = OutputConfig(kind="dynamixel", port=bus.port, baudrate=57600, channels=channels("dynamixel", len(bus.ids)),
                       ramp_s=0.1, rate_hz=rate_hz)
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))
    on_the_chains_clock(monkeypatch, bus, s.driver)
    return s, cfg


def test_status_reads_wait_for_the_replies_at_the_factory_baud_rate(monkeypatch):
    """Six servos at 57600 baud need 19 ms to answer a Sync Read (its own 3.5 ms on the wire,
    then 6 x 2.6 ms): the driver waits for them (not the 10 ms of status_timeout_ms) and counts
    every reply to this read, not late ones of the last (those were taken as current, and the
    next command went out into the replies). On the chain's simulated clock (the driver's
    too): the replies come when the wire would deliver them, whatever the machine's load."""
    ids = [1, 2, 3, 4, 5, 6]
    bus = WireSpeedServoBus(ids, 57600)
    cfg = OutputConfig(kind="dynamixel", port=bus.port, baudrate=57600, channels=channels("dynamixel", 6),
                       ramp_s=0.1, status_period_s=0.2)  # status_timeout_ms: the default 10 ms
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))
    on_the_chains_clock(monkeypatch, bus, s.driver)
    try:
        assert s.driver.status_wait_s(6) == pytest.approx(1.5 * (200 / 57600 + 6 * (120 / 57600 + 500e-6)) + 5e-3)
        t, dt = 0.0, 0.01
        for _ in range(4):  # four reads, each answered in full before the sink goes on
            reads = bus.sync_reads
            for _ in range(20):  # 0.2 s of ticks, each tick's dt passing on the chain's clock too
                s.submit(make_pose(np.full((24, 3), 0.3)))
                s._tick(t)
                bus.sleep(dt)
                t += dt
            assert bus.sync_reads == reads + 1
            assert s.driver._misses == dict.fromkeys(ids, 0), s.driver._misses
        assert bus.position_reads == 1 and s.positions_read == 6  # at the connection, at the same wire speed
        assert s.stats()["errors"] == 0 and s.stats()["connected"], s.last_error
    finally:
        monkeypatch.undo()
        s._shutdown(0.1)
        bus.close()


class LoggedWireBus(WireSpeedServoBus):
    """A wire-speed chain that logs on its clock when each goal frame and each torque write
    reached it, and when each health read's last reply is due."""

    def __init__(self, ids, baud):
        self.goal_times: list[float] = []
        self.torque_times: list[float] = []
        self.read_ends: list[float] = []  # (the last reply's due time; the send time for a silent chain)
        self.read_ids: list[list[int]] = []  # the ids each health read listed, in order
        super().__init__(ids, baud)

    def _handle(self, inst, p):
        if inst == dynamixel.SYNC_WRITE:
            addr = int.from_bytes(p[:2], "little")
            (self.goal_times if addr == 116 else self.torque_times if addr == 64 else []).append(self.now)
        n = len(self.replies)
        super()._handle(inst, p)
        if inst == dynamixel.SYNC_READ and int.from_bytes(p[:2], "little") != 132:
            self.read_ends.append(max([t for t, _ in self.replies[n:]], default=self.now))
            self.read_ids.append(list(p[4:]))


def _ticks_on_the_chains_clock(s, bus, t, dt, n):
    """``n`` ticks ``dt`` apart: per tick (chain time it spent, health reads it sent, a position
    read in it); the tick's bytes taken in by the chain before it is looked at."""
    out = []
    for _ in range(n):
        s.submit(make_pose(np.full((24, 3), 0.3)))
        before, reads, positions = bus.now, bus.sync_reads, bus.position_reads
        s._tick(t)
        spent = bus.now - before
        bus._take_what_was_written()  # (a request the tick wrote: its replies scheduled from now)
        out.append((spent, bus.sync_reads - reads, bus.position_reads != positions))
        bus.sleep(dt)
        t += dt
    return out, t


def test_the_tick_that_sends_the_health_read_does_not_wait_for_its_replies(monkeypatch):
    """The health read held up the output: every status_period_s a tick waited in the Sync Read
    for the replies (6 servos at 57600 baud: the 7-byte read's ~33 ms on the wire) before its
    goal frame went out, two late frames at 60 Hz. Now the read goes out behind a tick's goal
    frame and that tick returns at once, before any servo has answered; the next tick collects
    the replies before it writes anything (a half-duplex bus), waiting only for what is still
    on the wire. On the chain's simulated clock."""
    ids = [1, 2, 3, 4, 5, 6]
    bus = LoggedWireBus(ids, 57600)
    s, cfg = chain_on_its_clock(monkeypatch, bus, rate_hz=60.0)
    try:
        dt = 1 / 60
        ticks, t = _ticks_on_the_chains_clock(s, bus, 0.0, dt, 75)  # 1.25 s: reads at 0, 0.5, 1.0
        assert s.stats()["errors"] == 0 and s.stats()["connected"], s.last_error
        sent = [k for k, (_, reads, _) in enumerate(ticks) if reads]
        assert len(sent) == 3 and bus.sync_reads == 3
        for k in sent[1:]:  # (the first is the connection's tick: its Present Position read blocks)
            assert ticks[k][0] == 0.0, f"tick {k} waited {ticks[k][0] * 1000:.1f} ms for the replies"
        assert bus.health_reads and s.driver._misses == dict.fromkeys(ids, 0)
        # every goal frame after a read reached the chain after its last reply: the next tick
        # waited for the rest of them (not the whole wait), then wrote
        for end in bus.read_ends:
            after = [g for g in bus.goal_times if g > end - 1e-3]
            assert after and after[0] >= end - 1e-12
        for k in sent[1:]:  # (the connection's read goes out behind the enable's Sync Writes too: later)
            if k + 1 < len(ticks):
                assert 0.0 < ticks[k + 1][0] < 33e-3 - dt + 1e-3
        # (the ticks in between wait for nothing)
        assert all(sp == 0.0 for k, (sp, _, pos) in enumerate(ticks) if k not in sent and k - 1 not in sent
                   and not pos)
    finally:
        monkeypatch.undo()
        s._shutdown(0.1)
        bus.close()


@pytest.mark.parametrize("n,rate", [(3, 30.0), (6, 60.0)])
def test_a_silent_servo_no_longer_makes_every_health_read_wait_out_the_reply_wait(monkeypatch, n, rate):
    """A silent servo made every health read wait all of status_wait_s (the last reply never
    comes), the tick's goal frame held up meanwhile: 3 servos at 57600 baud 26 ms, 6 servos 43 ms,
    every status_period_s. Now the read goes out behind a frame: at 30 Hz with 3 servos the wait
    has passed by the next tick and no tick waits at all; at 60 Hz with 6 the tick after the read
    waits only what is left of it. The silent servo is still reported after status_misses reads."""
    ids = list(range(1, n + 1))
    bus = LoggedWireBus(ids, 57600)
    bus.silent.add(n)
    s, cfg = chain_on_its_clock(monkeypatch, bus, rate_hz=rate)
    try:
        dt = 1 / rate
        ticks, t = _ticks_on_the_chains_clock(s, bus, 0.0, dt, int(1.6 * rate))  # reads at 0, 0.5, 1.0, 1.5
        st = s.stats()
        assert st["connected"] and st["errors"] == 0, s.last_error
        assert st["device_fault"].startswith(f"Dynamixel id {n}: no status reply to 3 reads in a row"), st
        sent = [k for k, (_, reads, _) in enumerate(ticks) if reads]
        # (four health reads; once the third has reported it, the silent servo is read alone, its
        # probe half a period later, and left out of the fourth)
        assert len(sent) == 5 and [len(ids) for ids in bus.read_ids] == [n, n, n, 1, n - 1]
        assert bus.read_ids[3] == [n]
        wait = s.driver.status_wait_s(n, 7) + len(s.driver.encode(np.array([c.neutral for c in cfg.channels]))) \
            * 10 / 57600
        connection = sent[0] + 1  # (its read behind the enable's Sync Writes too: 20 ms more on the wire)
        ticks[connection] = (0.0, 0, True)
        for k, (spent, _, pos) in enumerate(ticks):
            if pos:  # (the connection's Present Position read: blocking, before any goal)
                continue
            if k - 1 in sent:
                assert spent <= max(0.0, wait - dt) + 1e-3, f"tick {k} waited {spent * 1000:.1f} ms"
            else:
                assert spent == 0.0, f"tick {k} waited {spent * 1000:.1f} ms"
        if wait < dt:
            assert all(spent == 0.0 for spent, _, pos in ticks if not pos)
    finally:
        monkeypatch.undo()
        s._shutdown(0.1)
        bus.close()


def _chain_with_a_silent_servo(monkeypatch, silent, rate=60.0):
    """Six servos at 57600 baud, ``silent`` without power, ticked at ``rate`` until the third
    health read (1.0 s) has reported it: (sink, bus, t)."""
    ids = [1, 2, 3, 4, 5, 6]
    bus = LoggedWireBus(ids, 57600)
    bus.silent.add(silent)
    s, cfg = chain_on_its_clock(monkeypatch, bus, rate_hz=rate)
    _, t = _ticks_on_the_chains_clock(s, bus, 0.0, 1 / rate, int(1.1 * rate))  # reads at 0, 0.5, 1.0
    st = s.stats()
    assert st["connected"] and st["errors"] == 0, s.last_error
    assert st["device_fault"].startswith(f"Dynamixel id {silent}: no status reply to 3 reads in a row"), st
    return s, bus, t


@pytest.mark.parametrize("silent", [6, 3, 1])
def test_a_servo_reported_silent_is_read_alone_and_no_tick_waits_for_it(monkeypatch, silent):
    """One silent servo of six (57600 baud, 60 Hz) made the tick after every health read wait the
    whole reply wait for it (34 ms, two tick periods, the other five servos' goals held up),
    every 0.5 s for as long as it was silent. Once it is reported, the health read lists the
    live servos only (its wait ends with the last one's reply) and the silent one is read alone,
    once a period, half a period after it: no tick waits a period. And servos answer a Sync Read
    in the order of its list, each after the one before, so none after a silent one answers
    (the fake chain as ROBOTIS says): listed first or in the middle, it made the servos after it
    silent too (reported with it; listed first, the whole chain a fault). It goes last."""
    s, bus, t = _chain_with_a_silent_servo(monkeypatch, silent)
    live = [i for i in range(1, 7) if i != silent]
    try:
        n = len(bus.read_ids)
        ticks, t = _ticks_on_the_chains_clock(s, bus, t, 1 / 60, 120)  # 2 s more
        st = s.stats()
        assert st["connected"] and st["errors"] == 0 and st["device_faults"] == 1, (s.last_error, st)
        later = bus.read_ids[n:]
        assert all(ids == live or ids == [silent] for ids in later), later
        assert later.count([silent]) >= 3 and later.count(live) >= 3
        assert all(a != b for a, b in zip(later, later[1:], strict=False))  # (a probe between two health reads)
        worst = max(spent for spent, _, pos in ticks if not pos)
        assert worst < 1 / 60, f"a tick waited {worst * 1000:.1f} ms"
        assert all(s.driver._misses[i] == 0 for i in live) and s.driver._misses[silent] >= 6
    finally:
        monkeypatch.undo()
        s._shutdown(0.1)
        bus.close()


def test_a_silent_servo_read_alone_is_found_when_its_power_is_back_and_rejoins(monkeypatch):
    """Left out of the health read, the silent servo is still read (alone, once a period): its
    power back (torque off), it is found within a period and the chain is enabled again (one
    reconnect, as before), and it is listed in the health read again."""
    s, bus, t = _chain_with_a_silent_servo(monkeypatch, 3)
    try:
        _, t = _ticks_on_the_chains_clock(s, bus, t, 1 / 60, 30)
        back = bus.now
        bus.silent.clear()
        bus.torque[3] = 0  # (its power back)
        ticks, t = _ticks_on_the_chains_clock(s, bus, t, 1 / 60, 45)  # 0.75 s
        st = s.stats()
        assert st["connected"] and st["reconnects"] == 1 and "id 3 answers again" in s.last_error, st
        assert st["device_fault"] == "" and bus.torque == dict.fromkeys(range(1, 7), 1)
        assert bus.torque_times[-1] - back < 0.5 + 0.2  # (a period, the back-off, the ramp's start)
        _, t = _ticks_on_the_chains_clock(s, bus, t, 1 / 60, 36)
        assert sorted(bus.read_ids[-1]) == [1, 2, 3, 4, 5, 6] and s.driver._misses[3] == 0
    finally:
        monkeypatch.undo()
        s._shutdown(0.1)
        bus.close()


def test_the_whole_chain_silent_after_one_servo_was_reported_is_a_fault(monkeypatch):
    """A servo reported silent is left out of the health read: the rest of the chain going silent
    (the bus's power, the adapter) is still every servo silent, a device fault (reconnect)."""
    s, bus, t = _chain_with_a_silent_servo(monkeypatch, 6)
    try:
        bus.silent.update(range(1, 7))
        _ticks_on_the_chains_clock(s, bus, t, 1 / 60, 96)  # 1.6 s: three health reads more
        assert s.stats()["errors"] >= 1 and "no servo answered 3 status reads in a row" in s.last_error
    finally:
        monkeypatch.undo()
        s._shutdown(0.1)
        bus.close()


def test_an_estop_while_the_replies_are_on_the_wire_sends_its_off_after_them(monkeypatch):
    """The torque-off of an e-stop that trips while a health read's replies are still coming waits
    for them (at most what is left of the read's wait): written into them on the half-duplex bus
    it would be garbled, and a servo would keep its torque on."""
    ids = [1, 2, 3, 4, 5, 6]
    bus = LoggedWireBus(ids, 57600)
    s, cfg = chain_on_its_clock(monkeypatch, bus, rate_hz=100.0)
    try:
        ticks, t = _ticks_on_the_chains_clock(s, bus, 0.0, 0.01, 50)
        ticks, t = _ticks_on_the_chains_clock(s, bus, t, 0.01, 1)  # t = 0.5: the read goes out
        assert ticks[0][1] == 1
        s.latch.trip("test")
        ticks, t = _ticks_on_the_chains_clock(s, bus, t, 0.01, 3)
        assert bus.torque_times and bus.torque_times[-1] >= bus.read_ends[-1] - 1e-12
        assert set(bus.torque.values()) == {0} and s.stats()["errors"] == 0, s.last_error
        assert s.driver._misses == dict.fromkeys(ids, 0)  # (its replies read, not counted silent)
    finally:
        monkeypatch.undo()
        s._shutdown(0.1)
        bus.close()


def test_a_late_reply_to_the_read_behind_a_frame_is_not_the_next_reads_answer(monkeypatch):
    """Servo 3 answers every health read 0.3 s late, after its wait: with the read sent behind a
    goal frame, its late reply is in the port's input by the next read (0.5 s on) and must be
    dropped before that one goes out, not taken as its answer: the servo is silent, reported after
    status_misses reads."""

    class LateBus(LoggedWireBus):
        def reply(self, read_no, i, addr, n):
            r = super().reply(read_no, i, addr, n)
            return (r[0], 0.3) if r is not None and i == 3 and addr != 132 else r

    bus = LateBus([1, 2, 3], 57600)
    cfg = OutputConfig(kind="dynamixel", port=bus.port, baudrate=57600, channels=channels("dynamixel", 3),
                       ramp_s=0.1, rate_hz=30.0)
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))
    on_the_chains_clock(monkeypatch, bus, s.driver)
    try:
        _ticks_on_the_chains_clock(s, bus, 0.0, 1 / 30, 48)  # reads at 0, 0.5, 1.0, 1.5
        assert bus.sync_reads == 5  # (and servo 3 alone at 1.25, once it was reported)
        st = s.stats()
        assert st["connected"] and st["errors"] == 0, s.last_error
        assert st["device_fault"].startswith("Dynamixel id 3: no status reply to 3 reads in a row"), st
        assert s.driver._misses[1] == 0 and s.driver._misses[3] >= 3
    finally:
        monkeypatch.undo()
        s._shutdown(0.1)
        bus.close()


def test_the_safe_off_goes_out_when_the_port_fails_to_read_a_health_reads_replies(bus):
    """The e-stop's torque-off waits for a health read's replies still on the wire; a port that
    fails to read them then must not keep the off from being written."""
    from mocapd.daemon.errors import DeviceIOError

    s = sink_on(bus, status_timeout_ms=200.0)
    try:
        t = run(s, 0.0, 0.3)
        assert wait_for(lambda: bus.torque == {1: 1, 2: 1, 3: 1})
        d = s.driver
        d._next_status = 0.0
        d.poll_status(t)
        assert d.send(np.array([c.neutral for c in s.cfg.channels]), t) and d._reading is not None

        def gone():
            raise DeviceIOError("serial port: read failed")

        d.link.read_available = gone
        d.safe_off()
        assert wait_for(lambda: set(bus.torque.values()) == {0})
    finally:
        s._shutdown(0.1)


def test_the_docs_quote_the_wait_the_code_computes():
    """docs/outputs.md and the status_wait_s docstring said 28 ms for 6 servos at 57600 baud:
    the replies alone (15.5 ms), without the Sync Read's own wire time the code (rightly)
    counts. They say the code's 33.5 ms, with its arithmetic."""
    import re

    from mocapd.drivers.outputs.hardware import DynamixelDriver

    cfg = OutputConfig(kind="dynamixel", port="loop://", baudrate=57600, channels=channels("dynamixel", 6))
    want = f"{1000 * make_driver(cfg).status_wait_s(6):.1f} ms"
    assert want == "33.5 ms"
    docs = (Path(__file__).parent.parent / "docs" / "outputs.md").read_text()
    text = " ".join(docs.split())
    said = re.search(r"For 6 servos at 57600 baud.*?waited at most", text).group(0)
    assert said.endswith(f"= {want} waited at most") and "28 ms" not in text
    doc = " ".join(DynamixelDriver.status_wait_s.__doc__.split())
    assert f"= {want} waited at most" in doc and "28 ms" not in doc


def test_fault_detect_s_counts_the_health_reads_real_length(monkeypatch):
    """While the chain's torque is on the health read spans Torque Enable..Hardware Error Status
    (7 bytes a servo), but fault_detect_s counted a 1-byte read's reply wait: at 57600 baud for 6
    servos 33.5 ms, the 7-byte read's 42.8 ms, so the sink took a connection for healthy (its
    back-off reset) before the status_misses reads that find a silent servo could have ended.
    On the chain's clock: the wait each health read is given, status_misses of them a period
    apart, fit in fault_detect_s."""
    ids = [1, 2, 3, 4, 5, 6]
    bus = WireSpeedServoBus(ids, 57600)
    cfg = OutputConfig(kind="dynamixel", port=bus.port, baudrate=57600, channels=channels("dynamixel", 6),
                       ramp_s=0.1, status_period_s=0.2)
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))
    on_the_chains_clock(monkeypatch, bus, s.driver)
    health = []  # the wait each health read was given (behind a goal frame: counted from its send)
    try:
        t = 0.0
        for _ in range(40):
            s.submit(make_pose(np.full((24, 3), 0.3)))
            s._tick(t)
            if s.driver._reading is not None and (not health or health[-1][0] is not s.driver._reading):
                health.append((s.driver._reading, s.driver._reading["wait"]))
            bus.sleep(0.01)
            t += 0.01
        # (the connection's read waits for the enable's Sync Writes ahead of it too; the read that
        # finds a silent servo is the status_misses-th)
        health = [w for _, w in health][1:]
        assert health and bus.health_reads and {n for _, n in bus.health_reads} == {7}
        # (and its replies collected at the tick after: one tick period, rate_hz, more)
        tick = 1.0 / cfg.rate_hz
        assert s.driver.fault_detect_s() >= cfg.status_misses * cfg.status_period_s + max(health) + tick - 1e-12
        assert s.driver.fault_detect_s() == pytest.approx(cfg.status_misses * cfg.status_period_s + max(health)
                                                          + tick)
    finally:
        monkeypatch.undo()
        s._shutdown(0.1)
        bus.close()


class WireTallyBus(WireSpeedServoBus):
    """A wire-speed chain that tallies, on its clock, the bits each packet takes on the bus: the
    driver's packets as they reach it, each servo's status packet and the return delay before
    it (the bus idle: the bits it could have carried)."""

    def __init__(self, ids, baud):
        self.baud = baud
        self.tally: list[tuple[float, float]] = []  # (chain time, bits)
        super().__init__(ids, baud)

    def _handle(self, inst, p):
        self.tally.append((self.now, (10 + len(p)) * 10.0))  # (header 4, id, length 2, inst: 8; CRC 2)
        n = len(self.replies)
        super()._handle(inst, p)
        for _, pkt in self.replies[n:]:
            self.tally.append((self.now, len(pkt) * 10.0 + RETURN_DELAY_S * self.baud))


def test_the_dynamixel_link_budget_counts_the_health_read_the_chain_sees(monkeypatch):
    """The link budget counted the goal frames only: the health read (its Sync Read, each
    servo's status packet and return delay, every status_period_s) was left out, 10 % of a
    6-servo chain's use at 57600 baud and 60 Hz. The budget's bit rate now matches what a
    wire-speed chain sees over 3 s of ticks, to 1 %."""
    ids = [1, 2, 3, 4, 5, 6]
    bus = WireTallyBus(ids, 57600)
    s, cfg = chain_on_its_clock(monkeypatch, bus, rate_hz=60.0)
    try:
        dt = 1 / 60
        _, t = _ticks_on_the_chains_clock(s, bus, 0.0, dt, 30)  # (the connection: its enable, its reads)
        start = len(bus.tally)
        _ticks_on_the_chains_clock(s, bus, t, dt, 180)  # 3 s: six health reads
        assert s.stats()["errors"] == 0 and s.stats()["connected"], s.last_error
        # (per second of ticks at rate_hz: a tick that waited for replies made the chain's clock run on)
        seen = sum(b for _, b in bus.tally[start:]) / (180 * dt)
    finally:
        monkeypatch.undo()
        s._shutdown(0.1)
        bus.close()
    b = s.driver.budget()
    health = s.driver.status_bps()
    assert health > 0.08 * seen  # (the health read is a tenth of it: a budget without it is off)
    assert b.bits_per_s == pytest.approx(seen, rel=0.01), (b.line(), seen)
    assert "of status reads" in b.line()
    # status reads off: the goal frames alone
    off = make_driver(cfg.model_copy(update={"status_period_s": 0.0})).budget()
    assert off.bits_per_s == pytest.approx(b.bits_per_s - health)


def test_a_health_read_due_when_an_e_stop_comes_is_read_under_it_at_once(bus):
    """The health read found due while the torque is on waits to go out behind the next goal
    frame; an e-stop comes first (no goal frame follows: the torque goes off). The read goes out
    on its own right after the off, its replies waited for: a servo that overheated meanwhile is
    reported under the e-stop, not a status period later (nor never, while the read waited for
    a goal frame that the e-stop holds back)."""
    s = sink_on(bus, status_timeout_ms=200.0)
    try:
        t = run(s, 0.0, 0.3)
        assert s.connected and set(bus.torque.values()) == {1}
        drv = s.driver
        due = max(t, drv._next_status)
        drv.poll_status(due)  # (what the tick at `due` does before its goal frame: the read is asked for)
        assert drv._ask is not None and drv._reading is None
        bus.overheat(2)
        reads = bus.sync_reads
        s.estop("test")
        s._tick(due)
        assert s.safe_offs == 1 and drv._ask is None
        assert bus.sync_reads == reads + 1  # (answered before poll_status returned: it waited for the replies)
        assert 2 in drv.device_faults and "overheating" in drv.device_faults[2], drv.device_faults
        assert wait_for(lambda: set(bus.torque.values()) == {0})
    finally:
        s._shutdown(0.1)
