"""Latest wins on a serial wire, and the safe-off first.

A serial link that drains slower than the sink writes (a cheap USB adapter, a controller
that throttles, an optimistic link budget) queued every tick's frame behind the last, so the
servos followed with a latency that grew to the buffer's size over the drain rate, and a
safe-off went out after all of it. Now a tick's frame is not written while more than itself is
still queued (``hardware.LatestWins``: the next tick sends the newer target; counted in
``ticks_skipped_backlog``), a queue that does not drain is still a fault, and a safe-off
discards what is queued before it goes.

Linux keeps no output count for a pseudo-terminal (TIOCOUTQ reads 0 whatever is unread), so
the backlog cases run on ``slowuart://`` (tests/fake_ports: the kernel's output queue in
front of a line that drains at a set rate, on the sink's simulated clock, with TIOCOUTQ's
and TCOFLUSH's behaviour). A pty shows what it can: its 0 skips nothing, and its flush (which
reaches the bytes not yet in the reader's line discipline) puts the safe-off ahead of them.
"""

import logging
import math
import os
import select
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from mocapd.daemon.config import OutputConfig
from mocapd.daemon.errors import DeviceIOError
from mocapd.daemon.sinks import HardwareSink
from mocapd.drivers.outputs import dynamixel, maestro, ssc32
from mocapd.drivers.outputs.hardware import LatestWins, SerialLink, make_driver
from mocapd.drivers.outputs.retarget import Retargeter

sys.path.insert(0, str(Path(__file__).parent))
from fake_ports.protocol_slowuart import DEVICES, SlowUart  # noqa: E402
from fake_ports.protocol_slowuart import Serial as SlowUartPort  # noqa: E402
from outputs_common import channels, make_pose  # noqa: E402

needs_pty = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
PERIOD = 0.02  # 50 Hz


@pytest.fixture(autouse=True)
def _fake_ports(monkeypatch):
    monkeypatch.setattr(serial, "protocol_handler_packages", [*serial.protocol_handler_packages, "fake_ports"])
    yield
    DEVICES.clear()


class Clock:
    """The sink's clock and the fake line's: seconds, set by the test."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


@pytest.fixture
def clock():
    return Clock()


def sink_on(port, kind="maestro", n=2, **kw):
    kw.setdefault("rate_hz", 1 / PERIOD)
    kw.setdefault("ramp_s", 0.1)
    cfg = OutputConfig(kind=kind, port=port, channels=channels(kind, n), **kw)
    return HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))


def connected(s, clock):
    """Connect ``s`` at t = 0, a tick before the first one (the connect's own bytes, its enable
    and position read, have gone out by then: the first tick's frame waits for none of them)."""
    clock.t = 0.0
    s._connect(0.0)
    assert s.connected
    return PERIOD


def elbows(a):
    """Both elbows bent by ``a`` rad (the 2-channel rig's joints, euler_y)."""
    aa = np.zeros((24, 3))
    aa[18] = aa[19] = (0.0, a, 0.0)
    return make_pose(aa)


def run(s, clock, t0, seconds, pose=lambda t: elbows(0.5 * math.sin(3 * t))):
    """Tick ``s`` every PERIOD from ``t0`` for ``seconds``, a fresh pose each tick; the (time,
    command) of every tick whose frame was written, and the time next."""
    sent, t = [], t0
    for _ in range(round(seconds / PERIOD)):
        clock.t = t
        s.submit(pose(t))
        n = s.sent
        s._tick(t)
        if s.sent > n:
            sent.append((t, s.last_command.copy()))
        t = round(t + PERIOD, 9)
    return sent, t


def maestro_reads(stream: bytes) -> list[bytes]:
    """The commands a Maestro takes from ``stream`` (compact protocol): a byte with its top bit
    set starts a command (Set Target 84 and Set Speed 87 have 3 data bytes, Get Position 90
    one); a command byte that comes before the last command is complete drops that one (the
    Maestro's serial protocol error)."""
    out, cmd = [], None
    for b in stream:
        if b & 0x80:
            cmd = bytearray([b])
        elif cmd is None:
            continue
        else:
            cmd.append(b)
        need = {0x84: 4, 0x87: 4, 0x90: 2}.get(cmd[0])
        if need is None:
            cmd = None
        elif len(cmd) == need:
            out.append(bytes(cmd))
            cmd = None
    return out


def maestro_frames(stream: bytes) -> list[list[float]]:
    """The Set Target commands taken, in us, grouped per tick (a channel set again starts the
    next tick's; a tick whose command the Maestro dropped lacks that channel)."""
    frames, cur = [], {}
    for c in maestro_reads(stream):
        if c[0] != 0x84:
            continue
        if c[1] in cur:
            frames.append(cur)
            cur = {}
        cur[c[1]] = (c[2] | c[3] << 7) / 4.0
    return [[f[ch] for ch in sorted(f)] for f in [*frames, cur] if f]


def quarter(cmds):
    return (np.rint(np.asarray(cmds) * 4) / 4).tolist()


# ------------------------------------------------------------------ latest wins
def test_a_link_slower_than_the_ticks_skips_them_and_sends_each_newest_target_behind_no_stale_one(clock):
    """The adapter drains 200 bytes/s, the sink needs 400 (8-byte frames at 50 Hz). About half
    the ticks are skipped and counted; every frame written had at most its own size queued
    ahead of it (so it reached the device within two frames' time, 80 ms: the queue had grown
    by 200 bytes a second, 1 s behind after 5 s); what the device received is exactly the
    commands of the ticks that sent, in order, the last one the newest."""
    dev = SlowUart("slow", clock, bytes_per_s=200)
    s = sink_on("slowuart://slow")
    try:
        sent, _ = run(s, clock, connected(s, clock), 5.0)
        st = s.stats()
        assert s.connected and st["errors"] == 0, st["last_error"]
        assert st["commands_sent"] + st["ticks_skipped_backlog"] == 250
        assert 100 <= st["ticks_skipped_backlog"] <= 150 and len(sent) == st["commands_sent"]
        frames = 8 + len(maestro.get_errors())  # (a frame with the Get Errors it carries every 0.5 s)
        assert max(dev.queued_at_write) <= frames
        dev.run_dry()
        got = maestro_frames(bytes(dev.received))
        assert got == [quarter(c) for _, c in sent]
        assert got[-1] == quarter(s.last_command)
    finally:
        s.driver.close()


def test_when_a_backlog_drains_the_next_frame_is_the_target_of_that_tick(clock):
    """The line stops for 0.3 s (less than the stall limit): the ticks meanwhile are skipped
    while the target moves on; the first frame after it drains is that tick's command, not one
    of the skipped ticks' (nothing of theirs is queued), and it has nothing stale ahead of it."""
    dev = SlowUart("slow", clock, bytes_per_s=2000)
    s = sink_on("slowuart://slow")
    try:
        _, t = run(s, clock, connected(s, clock), 1.0)
        assert s.stats()["ticks_skipped_backlog"] == 0
        dev.stuck = True
        s.submit(elbows(0.0))
        clock.t = t
        s._tick(t)  # this frame goes (nothing queued), and stays queued
        before = s.last_command.copy()
        writes = len(dev.queued_at_write)
        _, t = run(s, clock, t + PERIOD, 0.3, pose=lambda t: elbows(0.6))
        assert s.stats()["ticks_skipped_backlog"] == 15 and len(dev.queued_at_write) == writes
        dev.stuck = False
        sent, _ = run(s, clock, t, PERIOD, pose=lambda t: elbows(0.6))
        assert len(sent) == 1 and s.stats()["errors"] == 0
        (t1, first), = sent
        assert np.abs(first - before).max() > 100  # moved on during the skipped ticks
        assert dev.queued_at_write[-1] <= 8  # at most the stuck frame's tail ahead of it
        dev.run_dry()
        assert maestro_frames(bytes(dev.received))[-2:] == [quarter(before), quarter(first)]
    finally:
        s.driver.close()


def test_the_slew_limit_holds_across_skipped_ticks(clock):
    """A step from neutral to the limit (500 us at 800 us/s) over a link that takes one frame in
    two or three ticks: each command sent is at most max_speed x the time since the last one
    sent from it (the safety layer steps every tick, and the step of a skipped tick is carried
    by the next one sent, never more), and what the device received is those commands."""
    dev = SlowUart("slow", clock, bytes_per_s=150)
    s = sink_on("slowuart://slow")
    speed = np.array([c.max_speed for c in s.cfg.channels])
    try:
        sent, _ = run(s, clock, connected(s, clock), 1.5, pose=lambda t: elbows(0.9))
        assert s.stats()["ticks_skipped_backlog"] > 30
        gaps = 0
        for (t0, c0), (t1, c1) in zip(sent, sent[1:], strict=False):
            step = np.abs(c1 - c0)
            assert (step <= speed * (t1 - t0) + 1e-6).all(), (t0, t1, c0, c1)
            gaps += t1 - t0 > 1.5 * PERIOD and bool((step > speed * PERIOD + 1).any())
        assert gaps >= 5  # skipped ticks' steps carried, at the slew limit
        np.testing.assert_allclose(s.last_command, s.retarget.hi)  # got there
        dev.run_dry()
        assert maestro_frames(bytes(dev.received)) == [quarter(c) for _, c in sent]
    finally:
        s.driver.close()


def test_a_queue_that_stops_draining_is_a_fault_and_the_sink_reconnects(clock):
    """The adapter stops (CTS held low): its queue stays as it is, every tick is skipped, and
    after 0.5 s without a byte going out it is a device fault naming the port as stuck (as a
    full buffer was, before any tick was skipped); the sink reports it, reconnects after the
    back-off, and sends again once the line runs."""
    dev = SlowUart("slow", clock, bytes_per_s=2000)
    s = sink_on("slowuart://slow")
    try:
        _, t = run(s, clock, 0.0, 0.5)
        dev.stuck = True
        t_stuck = t
        while s.connected and t < t_stuck + 2.0:
            clock.t = t
            s.submit(elbows(0.3))
            s._tick(t)
            t = round(t + PERIOD, 9)
        assert not s.connected
        assert t_stuck + 0.5 <= t - PERIOD <= t_stuck + 0.5 + 2 * PERIOD
        st = s.stats()
        assert st["errors"] == 1 and "stuck" in st["last_error"] and "none sent for 500 ms" in st["last_error"]
        assert st["ticks_skipped_backlog"] >= 24
        dev.stuck = False
        sent, _ = run(s, clock, t, 1.0)
        assert s.connected and s.stats()["reconnects"] == 1 and len(sent) > 40
    finally:
        s.driver.close()


def test_a_long_backlog_that_drains_is_no_fault(clock):
    """1500 bytes queued ahead at 1000 bytes/s (a burst the adapter takes 1.5 s to send): ticks are
    skipped for longer than the stall limit, but the queue shrinks at every look, so the link
    is no fault; sending resumes when it has drained."""
    dev = SlowUart("slow", clock, bytes_per_s=1000)
    s = sink_on("slowuart://slow")
    try:
        _, t = run(s, clock, 0.0, 0.5)
        dev.queue += bytes(1500)
        sent, t = run(s, clock, t, 2.0)
        st = s.stats()
        assert s.connected and st["errors"] == 0, st["last_error"]
        assert 70 <= st["ticks_skipped_backlog"] <= 76  # 1.5 s
        assert sent and sent[0][0] >= 1.9
    finally:
        s.driver.close()


def test_a_run_of_skipped_ticks_is_logged_once(clock, caplog):
    """Two backlogs (the line stopped 0.3 s, twice, 2 s apart): one warning each, naming the
    bytes queued and the frame, however many ticks it skipped; a second without a skip ends
    the run with one line."""
    dev = SlowUart("slow", clock, bytes_per_s=2000)
    s = sink_on("slowuart://slow")
    try:
        with caplog.at_level(logging.INFO, logger="mocapd.daemon.sinks"):
            t = run(s, clock, connected(s, clock), 0.5)[1]
            for _ in range(2):
                dev.stuck = True
                t = run(s, clock, t, 0.3)[1]
                dev.stuck = False
                t = run(s, clock, t, 2.0)[1]
        msgs = [r.getMessage() for r in caplog.records]
        warn = [m for m in msgs if "does not keep up" in m]
        assert len(warn) == 2 and "more than this tick's 8-byte frame" in warn[0]
        assert sum("keeps up again: 14 tick(s) skipped" in m for m in msgs) == 2, msgs
        assert s.stats()["ticks_skipped_backlog"] == 28
    finally:
        s.driver.close()


def test_loop_urls_skip_nothing():
    """loop://'s out_waiting is its echo not read back, not bytes on their way out: no backlog
    is read there (None), and a sink nobody reads sends every tick."""
    s = sink_on("loop://")
    try:
        run(s, Clock(), 0.0, 1.0)
        assert s.stats()["ticks_skipped_backlog"] == 0 and s.sent == 50
        assert s.driver.link.queued() is None and s.driver.link.serial.out_waiting > 400
        assert s.driver.link.discard_queued() == 0 and s.driver.link.serial.out_waiting > 400  # echo kept
    finally:
        s.driver.close()


# ---------------------------------------------------------------- safe-off first
def test_an_estop_after_a_backlog_is_the_next_thing_the_maestro_reads(clock):
    """The line stopped with frames queued; the e-stop discards them and its targets 0 are the
    very next bytes out (they went out after every stale target). The frame cut by the
    discard is dropped by the Maestro's parser; the last targets it takes are 0."""
    dev = SlowUart("slow", clock, bytes_per_s=330)
    s = sink_on("slowuart://slow")
    try:
        _, t = run(s, clock, 0.0, 1.0)
        assert len(dev.queue) > 0 and s.stats()["ticks_skipped_backlog"] > 0
        s.latch.trip("test")
        clock.t = t
        s._tick(t)
        assert s.safe_offs == 1 and dev.discarded > 0
        off = maestro.encode_targets("compact", [1, 2], [0, 0])
        dev.run_dry()
        assert bytes(dev.received[dev.flushed_at[-1]:]) == off
        assert maestro_frames(bytes(dev.received))[-1] == [0.0, 0.0]
    finally:
        s.driver.close()


def test_an_ssc32_estop_after_a_backlog_cancels_the_cut_move_first(clock):
    """An SSC-32 reads a move up to its CR: the discard cuts the move going out, so ESC (cancel)
    goes first, then the pulses off. Without a cut (nothing queued) the off is as before."""
    dev = SlowUart("slow", clock, bytes_per_s=600)
    s = sink_on("slowuart://slow", kind="ssc32", baudrate=115200)
    try:
        _, t = run(s, clock, 0.0, 1.0)
        assert s.stats()["ticks_skipped_backlog"] > 0
        s.latch.trip("test")
        clock.t = t
        s._tick(t)
        dev.run_dry()
        assert bytes(dev.received[dev.flushed_at[-1]:]) == b"\x1b#1P0#2P0\r"
        # what the SSC-32 executes: each CR ends a command, ESC drops what came before it in one
        done = [c.rsplit(ssc32.CANCEL.decode(), 1)[-1] for c in dev.received.decode("ascii").split("\r")[:-1]]
        assert done[-1] == "#1P0#2P0" and all(c.endswith("T20") for c in done[:-1])
    finally:
        s.driver.close()


def servo_reads(stream: bytes, max_len: int = 1024) -> list[tuple[int, bytes]]:
    """The packets a Protocol 2.0 servo takes from ``stream``, modelled on the worse case: it
    looks for the header, reads the length and then that many bytes, whatever they are; a bad
    CRC drops them all, and it looks for the next header after them. A length below 3 or
    beyond its buffer (``max_len``) drops the header: it looks on from the next byte."""
    out, i = [], 0
    while (j := stream.find(dynamixel.HEADER, i)) >= 0 and j + 7 <= len(stream):
        n = int.from_bytes(stream[j + 5:j + 7], "little")
        if n < 3 or n > max_len:
            i = j + 1
            continue
        end = j + 7 + n
        if end > len(stream):
            break
        pkt = stream[j:end]
        if int.from_bytes(pkt[-2:], "little") == dynamixel.crc16(pkt[:-2]):
            out.append((pkt[4], dynamixel.unstuff(pkt[7:-2])))
        i = end
    return out


@pytest.mark.parametrize("n", [1, 3, 6, 20])
def test_a_dynamixel_torque_off_is_read_however_the_discard_cut_the_packet_before_it(n):
    """The discard may cut a Sync Write of goal positions anywhere; the servo then reads the
    off's bytes as the rest of it. The off goes out off_copies() times: at every cut a whole
    one is read after the cut packet. (One copy is lost at some cuts: the copies are needed.)"""
    ids = list(range(1, n + 1))
    cfg = OutputConfig(kind="dynamixel", port="loop://", channels=channels("dynamixel", n))
    drv = make_driver(cfg)
    goal = drv.encode(np.array([c.max for c in cfg.channels]))
    off = dynamixel.sync_torque(ids, False, 64)
    torque_off = (dynamixel.BROADCAST_ID, bytes([dynamixel.SYNC_WRITE, 64, 0, 1, 0]) + bytes(
        v for i in ids for v in (i, 0)))
    k = drv.off_copies()
    assert k == 1 + math.ceil((len(goal) - 7) / len(off))
    lost_with_one = 0
    for cut in range(1, len(goal)):
        assert torque_off in servo_reads(goal[:cut] + off * k), cut
        lost_with_one += torque_off not in servo_reads(goal[:cut] + off)
    assert lost_with_one > 0
    assert servo_reads(goal + off) == [servo_reads(goal)[0], torque_off]  # no cut: one is enough


def test_a_dynamixel_estop_after_a_backlog_discards_it_and_sends_the_copies(clock):
    """A chain whose line stopped with goal packets queued: the e-stop's discard cuts them and
    the torque-off goes out off_copies() times at once; with nothing queued (the link idle)
    once. The servo's parser takes a torque-off either way."""
    dev = SlowUart("slow", clock, bytes_per_s=2000)
    s = sink_on("slowuart://slow", kind="dynamixel", n=3, baudrate=57600, status_period_s=0)
    off = dynamixel.sync_torque([1, 2, 3], False, 64)
    torque_off = (dynamixel.BROADCAST_ID, bytes([dynamixel.SYNC_WRITE, 64, 0, 1, 0, 1, 0, 2, 0, 3, 0]))
    try:
        _, t = run(s, clock, 0.0, 0.5)
        dev.stuck = True
        _, t = run(s, clock, t, 0.1)
        s.latch.trip("test")
        clock.t = t
        s._tick(t)
        dev.run_dry()
        assert dev.discarded > 0
        assert bytes(dev.received[dev.flushed_at[-1]:]) == off * s.driver.off_copies() and s.driver.off_copies() > 1
        assert servo_reads(bytes(dev.received))[-1] == torque_off
        dev.stuck = False
        s.latch.clear()
        _, t = run(s, clock, t + PERIOD, 0.5)
        dev.run_dry()
        s.latch.trip("again")
        clock.t = t
        s._tick(t)
        dev.run_dry()
        assert bytes(dev.received[dev.flushed_at[-1]:]) == off  # nothing was cut
    finally:
        s.driver.close()


# ------------------------------------------------------------ pseudo-terminals
@needs_pty
def test_a_pty_shows_no_backlog_so_nothing_is_skipped():
    """Linux keeps no output count for a pty: out_waiting reads 0 with 8 KB unread, so a sink on
    a pty nobody reads skips nothing (the backlog needs a real adapter's count to be seen)."""
    master, slave = os.openpty()
    s = sink_on(os.ttyname(slave))
    try:
        run(s, Clock(), 0.0, 1.0)
        s.driver.link.write(bytes(8000))
        assert s.driver.link.queued() == 0
        assert s.stats()["ticks_skipped_backlog"] == 0 and s.sent == 50
    finally:
        s.driver.close()
        os.close(master)
        os.close(slave)


def _read_all(fd, quiet=0.2) -> bytes:
    got = b""
    while select.select([fd], [], [], quiet)[0]:
        try:
            chunk = os.read(fd, 65536)
        except OSError:
            break
        if not chunk:
            break
        got += chunk
    return got


@needs_pty
def test_an_estop_on_a_pty_goes_ahead_of_the_stale_targets_it_holds():
    """12 KB of targets written to a pty nobody reads (a backlog as a stalled adapter holds it),
    then the e-stop: the flush drops what the pty still holds for the reader beyond its line
    discipline's 4 KB buffer (which it cannot reach), so the reader gets the targets 0 after
    at most 4 KB of stale bytes, and nothing stale after them (it got all 12 KB first)."""
    master, slave = os.openpty()
    s = sink_on(os.ttyname(slave), rate_hz=100)
    try:
        clock = Clock()
        run(s, clock, 0.0, 15.0)  # 750 ticks x 8 bytes (+ the connect's 12)
        sent = s.driver.link.bytes_sent
        assert sent > 6000
        s.driver.link.write(bytes([0x84, 1, 0x70, 0x2E]) * 1500)  # and 6 KB more: 1500 us targets
        sent = s.driver.link.bytes_sent
        time.sleep(0.1)  # the pty hands what it can to the reader's line discipline
        s.latch.trip("test")
        s._tick(clock.t + 0.01)
        assert s.safe_offs == 1
        got = _read_all(master)
        off = maestro.encode_targets("compact", [1, 2], [0, 0])
        assert got.endswith(off) and got.count(off) == 1
        assert len(got) - len(off) <= 4096 < sent
        assert maestro_frames(got)[-1] == [0.0, 0.0]
    finally:
        s.driver.close()
        os.close(master)
        os.close(slave)


# --------------------------------------------------------------------- the gate
class _Counted:
    """A link whose queue is what the test says (the gate alone)."""

    url, baudrate = "test", 115200

    def __init__(self):
        self.q = 0

    def queued(self):
        return self.q


def test_the_gate_admits_a_frame_behind_at_most_its_own_size_and_faults_only_without_progress():
    link = _Counted()
    g = LatestWins(link)
    assert g.stall_s == 0.5
    assert g.admit(10, 0.0)
    link.q = 10
    assert g.admit(10, 0.01)  # one frame ahead: goes
    link.q = 11
    assert not g.admit(10, 0.02)
    link.q = 11
    assert not g.admit(10, 0.3)
    assert not g.admit(10, 0.51)  # 0.49 s without progress
    link.q = 11
    with pytest.raises(DeviceIOError, match="stuck: 11 bytes queued to go out and none sent for 500 ms"):
        g.admit(10, 0.52)
    link.q = 400
    for k in range(100):  # draining 1 byte per look, for 2 s: no fault
        assert not g.admit(10, 1.0 + 0.02 * k)
        link.q -= 1
    assert LatestWins(SerialLink("x", 9600)).stall_s == pytest.approx(2 * 512 * 10 / 9600)
    link.q = None  # a port that keeps no count
    assert g.admit(10, 5.0)


def test_the_docs_quote_the_copies_and_the_stall_limit_the_code_uses():
    """docs/outputs.md: 6 servos at 57600 baud send 3 x 26 bytes of torque-off after a cut (13.5
    ms), and a queue stalls after 0.5 s, 1.07 s at 9600 baud."""
    cfg = OutputConfig(kind="dynamixel", port="loop://", baudrate=57600, channels=channels("dynamixel", 6))
    drv = make_driver(cfg)
    off = len(dynamixel.sync_torque(list(range(1, 7)), False, 64))
    ms = 1000 * drv.off_copies() * off * 10 / 57600
    docs = " ".join((Path(__file__).parent.parent / "docs" / "outputs.md").read_text().split())
    assert f"57600 baud: {drv.off_copies()} × {off} bytes, {ms:.1f} ms" in docs
    assert "0.5 s while ticks wait on it" in docs
    assert f"{LatestWins(SerialLink('x', 9600)).stall_s:.2f} s at 9600" in docs


class SleepingClock(Clock):
    """A :class:`Clock` that a sleep moves on (the time a wait waits, with none of it real)."""

    def sleep(self, s: float) -> None:
        self.t += max(0.0, s)


def test_a_reply_wait_counts_the_bytes_queued_ahead_of_its_request(monkeypatch):
    """A status read or a position query written behind a backlog: its reply cannot start before
    the queue ahead has gone out, so the wait is the reply's own plus that wire time (a servo
    counted silent when it was not). The line drains 500 queued bytes at 2500 B/s (0.2 s); the
    query's own timeout is 10 ms; nothing answers. On a simulated clock that the query's waits
    move on (a loaded machine's late wake-ups took it past the bound on the real one)."""
    from types import SimpleNamespace

    from mocapd.drivers.outputs import hardware

    clock = SleepingClock()
    monkeypatch.setattr(hardware, "time", SimpleNamespace(monotonic=clock, sleep=clock.sleep))
    dev = SlowUart("ahead", clock, bytes_per_s=2500)
    link = SerialLink("slowuart://ahead", baudrate=25000)  # 2500 bytes/s at 10 bits a byte
    link.open()
    try:
        dev.queue += bytes(500)
        t0 = clock()
        assert link.query(b"?", 0.01, lambda b: True) == b""
        waited = clock() - t0
        assert 0.21 <= waited < 0.211, waited  # 0.01 + 500 * 10 / 25000 = 0.21 s
        dev.drain()
        assert not dev.queue  # (the line sent it all meanwhile, the request too)
        t0 = clock()
        link.query(b"?", 0.01, lambda b: True)  # nothing ahead: its own 10 ms
        assert 0.01 <= clock() - t0 < 0.011, clock() - t0
    finally:
        link.close()


def test_closing_a_port_that_does_not_drain_holds_the_sink_thread_at_most_a_second(caplog):
    """A tty's close waits for its queue to drain (30 s on most adapters): after a stall fault
    that held the sink's thread, e-stop handling included. The close now goes on in the
    background after SERIAL_CLOSE_WAIT_S, said once; the port is released when it ends."""
    from mocapd.drivers.outputs import hardware

    dev = SlowUart("stuck", time.monotonic, bytes_per_s=100)
    dev.close_gate = gate = threading.Event()
    link = SerialLink("slowuart://stuck", baudrate=1000)
    link.open()
    port = link.serial
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="mocapd.drivers.outputs.hardware"):
        link.close()
    waited = time.monotonic() - t0
    assert hardware.SERIAL_CLOSE_WAIT_S - 0.05 <= waited < hardware.SERIAL_CLOSE_WAIT_S + 2.0
    assert not link.is_open and port.is_open  # still closing, in the background
    assert [r.getMessage() for r in caplog.records if "goes on in the background" in r.getMessage()]
    gate.set()
    deadline = time.monotonic() + 5
    while port.is_open and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not port.is_open
    dev.close_gate = None
    t0 = time.monotonic()
    link.open()  # a port that closes at once: no wait, nothing said
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mocapd.drivers.outputs.hardware"):
        link.close()
    assert time.monotonic() - t0 < hardware.SERIAL_CLOSE_WAIT_S and not caplog.records


def test_a_clean_stop_on_a_backlogged_link_reaches_neutral_before_the_off():
    """A stop (no e-stop) eases to neutral, and the safe-off discards what is queued: on a
    backlogged link the ease's last steps were skipped or still queued, and the discard took
    them (the last target the Maestro took was ~1521 us, not the 1500 neutral). The ease now
    sends neutral itself and lets the queue drain (within the stop's time) before the off.
    Real time: the line drains 250 bytes a second."""
    dev = SlowUart("stop", time.monotonic, bytes_per_s=250)
    cfg = OutputConfig(kind="maestro", port="slowuart://stop", channels=channels("maestro", 2), rate_hz=50,
                       ramp_s=0.1)
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels), clock=time.monotonic)
    s._connect(time.monotonic())
    assert s.connected
    end = time.monotonic() + 0.6
    while time.monotonic() < end:
        s.submit(elbows(0.6))
        s._tick(time.monotonic())
        time.sleep(PERIOD)
    assert s.stats()["ticks_skipped_backlog"] > 0
    s._shutdown(2.0)
    dev.run_dry()
    frames = maestro_frames(bytes(dev.received))
    assert frames[-1] == [0.0, 0.0]  # the off
    neutral = [c.neutral for c in cfg.channels]
    assert frames[-2] == pytest.approx(neutral, abs=0.25), frames[-4:]  # (quarter-us units)
    assert dev.discarded == 0


def test_a_port_that_keeps_no_count_is_not_flushed_before_the_off(clock):
    """rfc2217:// and socket:// say nothing of their queue, but rfc2217's reset_output_buffer
    flushes the server's: whether a command was cut could not be known, so the SSC-32 got no ESC
    (and a Dynamixel one off, which a cut Sync Write can swallow). Such a port is not flushed:
    the off goes out behind what is queued, whole."""
    dev = SlowUart("nocount", clock, bytes_per_s=600)
    s = sink_on("slowuart://nocount", kind="ssc32", baudrate=115200)
    try:
        connected(s, clock)
        s.driver.link._counted = False  # (as rfc2217:// and socket:// are)
        dev.queue += b"#1P1600#2P1600T20\r" * 10
        s.latch.trip("test")
        clock.t = 0.1
        s._tick(0.1)
        assert s.safe_offs == 1 and dev.discarded == 0 and not dev.flushed_at
        dev.run_dry()
        assert bytes(dev.received).endswith(b"T20\r#1P0#2P0\r")
    finally:
        s.driver.close()


# ------------------------------------------------------------ a port that fails
def test_an_estop_on_a_port_that_refuses_the_discard_still_sends_the_off_behind_the_queue(clock, caplog):
    """The discard before a safe-off fails (tcflush refused: an adapter half gone): that is
    logged naming the port, and the off is written all the same, behind what is queued (no cut:
    nothing of it is lost to a flush), and the sink is not thrown off its link by it."""
    dev = SlowUart("noflush", clock, bytes_per_s=330)
    s = sink_on("slowuart://noflush")
    try:
        _, t = run(s, clock, 0.0, 1.0)
        assert len(dev.queue) > 0

        def refuse():
            raise serial.SerialException("tcflush failed: [Errno 5] Input/output error")

        s.driver.link.serial.reset_output_buffer = refuse
        s.latch.trip("test")
        clock.t = t
        with caplog.at_level(logging.WARNING, logger="mocapd"):
            s._tick(t)
        assert s.safe_offs == 1 and s.connected and s.stats()["errors"] == 0
        assert dev.discarded == 0 and not dev.flushed_at
        assert any("slowuart://noflush: could not discard the queued output" in r.getMessage()
                   and "Input/output error" in r.getMessage() for r in caplog.records)
        dev.run_dry()
        off = maestro.encode_targets("compact", [1, 2], [0, 0])
        assert bytes(dev.received).endswith(off)
        assert maestro_frames(bytes(dev.received))[-1] == [0.0, 0.0]
    finally:
        s.driver.close()


def test_a_port_that_cannot_say_its_queue_is_a_fault_named_and_the_sink_reconnects(clock):
    """out_waiting (TIOCOUTQ) failing with EIO, as a USB adapter unplugged mid-run gives it: the
    tick's send is a device fault that names the port and says the device is gone; the sink
    reports it (its thread goes on), and reconnects once the port answers again."""
    dev = SlowUart("gone", clock, bytes_per_s=2000)
    s = sink_on("slowuart://gone")
    real = SlowUartPort.out_waiting
    gone = {"now": False}

    def out_waiting(port):
        if gone["now"]:
            raise OSError(5, "Input/output error")
        return real.fget(port)

    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(SlowUartPort, "out_waiting", property(out_waiting))
            _, t = run(s, clock, 0.0, 0.3)
            assert s.connected and s.sent > 0
            gone["now"] = True
            _, t = run(s, clock, t, 0.1)
            st = s.stats()
            assert not s.connected and st["errors"] >= 1
            assert "slowuart://gone: out_waiting failed" in st["last_error"], st["last_error"]
            assert "the device is gone" in st["last_error"]
            gone["now"] = False
            sent, _ = run(s, clock, t, 1.0)
            assert s.connected and s.stats()["reconnects"] == 1 and len(sent) > 30
        assert dev.received  # (the line ran)
    finally:
        s.driver.close()


def test_a_clean_stops_wait_for_the_queue_ends_when_the_port_cannot_say_it(clock):
    """wait_drained (a clean stop's wait for the ease to go out) on a port whose out_waiting
    fails: the wait ends at the first failure (it asked again and again until the stop's time
    ran out, on a port that would never answer), and the off is still written."""
    SlowUart("mute", clock, bytes_per_s=2000)
    s = sink_on("slowuart://mute")
    try:
        connected(s, clock)
        asked = []

        def out_waiting(port):
            asked.append(1)
            raise OSError(5, "Input/output error")

        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(SlowUartPort, "out_waiting", property(out_waiting))
            s.driver.wait_drained(clock() + 0.5, clock)  # (the clock stands still: only a failure ends it early)
            assert len(asked) == 1
            s.driver.safe_off()  # (its discard cannot ask either: logged, the off written behind)
        assert bytes(DEVICES["mute"].queue).endswith(maestro.encode_targets("compact", [1, 2], [0, 0]))
    finally:
        s.driver.close()
