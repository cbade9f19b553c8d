"""CAN outputs against nodes that behave as the real ones do, on python-can's virtual bus: a
CubeMars AK motor in MIT mode answers every frame it gets with its state (enter / exit motor
mode, zero and each command), an ODrive sends a heartbeat every 100 ms and, as 0.5.x does by
default, its encoder estimates every 10 ms. What the sink reads back must be the nodes' state
now, not frames that waited on the bus since; an e-stop's IDLE must reach every ODrive node
(sent again while a heartbeat says closed loop); SocketCAN error frames (python-can receives
them by default) are no device's frames, and a bus-off is a device fault."""

import contextlib
import logging
import struct
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from mocapd.daemon.config import OutputConfig
from mocapd.daemon.sinks import HardwareSink
from mocapd.drivers.outputs import cubemars, odrive
from mocapd.drivers.outputs.hardware import can_frame_bits, make_driver
from mocapd.drivers.outputs.retarget import Retargeter

sys.path.insert(0, str(Path(__file__).parent))
from outputs_common import channels, make_pose, wait_for  # noqa: E402

BENT = make_pose(np.full((24, 3), 0.3))


@pytest.fixture(autouse=True)
def _patient_reads(monkeypatch):
    """The fakes answer from threads on a shared 2-core machine: a read waits up to 0.3 s (it
    ends with the last reply, so only a silent device costs all of it)."""
    from mocapd.drivers.outputs import hardware

    monkeypatch.setattr(hardware, "CAN_REPLY_WAIT_S", 0.3)


class _FakeNodes(threading.Thread):
    """CAN devices on a python-can virtual bus, answering on their own thread (``run``) until
    ``close``."""

    def __init__(self, channel):
        super().__init__(daemon=True)
        self.channel = channel
        self.bus = can.Bus(channel, interface="virtual")
        self.lock = threading.Lock()
        self._halt = threading.Event()

    def close(self):
        self._halt.set()
        self.join(1)
        self.bus.shutdown()


class FakeAk(_FakeNodes):
    """AK motors in MIT mode: every frame to a motor's id is answered with its state (id,
    position, velocity, torque; master id 0). In motor mode a command moves it to the
    commanded position; out of it the shaft is free (``sag`` moves it)."""

    def __init__(self, channel, ids):
        super().__init__(channel)
        self.pos = dict.fromkeys(ids, 0.0)
        self.motor_mode = dict.fromkeys(ids, False)
        self.handled = 0
        self.unpowered: set[int] = set()  # motors that take and answer nothing
        self.commands = dict.fromkeys(ids, 0)  # position commands taken in motor mode
        self.temperature = dict.fromkeys(ids, 25)  # reply byte 6 (°C)
        self.error = dict.fromkeys(ids, 0)  # reply byte 7 (0 = no fault)
        self.dlc = 8  # 6: firmware whose replies end after the torque
        self.start()

    def power(self, i, on):
        """Motor ``i`` loses its power (silent) or gets it back (in rest mode, as after power-up)."""
        with self.lock:
            if on:
                self.unpowered.discard(i)
                self.motor_mode[i] = False
            else:
                self.unpowered.add(i)

    def run(self):
        while not self._halt.is_set():
            m = self.bus.recv(0.005)
            if m is None or m.arbitration_id not in self.pos or m.is_error_frame or m.arbitration_id in self.unpowered:
                continue
            i, d = m.arbitration_id, bytes(m.data)
            with self.lock:
                if d == cubemars.ENTER_MOTOR_MODE:
                    self.motor_mode[i] = True
                elif d == cubemars.EXIT_MOTOR_MODE:
                    self.motor_mode[i] = False
                elif d == cubemars.SET_ZERO:
                    self.pos[i] = 0.0
                elif self.motor_mode[i]:
                    self.pos[i] = cubemars.unpack_command(d)[0]
                    self.commands[i] += 1
                reply = cubemars.pack_reply(i, self.pos[i], 0.0, 0.0, temperature=self.temperature[i],
                                            error=self.error[i])[:self.dlc]
                self.handled += 1
            self.bus.send(can.Message(arbitration_id=0, data=reply, is_extended_id=False))

    def sag(self, positions):
        with self.lock:
            for i, p in positions.items():
                assert not self.motor_mode[i], "only a free shaft moves by hand"
                self.pos[i] = p


def sink_on(kind, chan, n=2, **kw):
    cfg = OutputConfig(kind=kind, port=chan, interface="virtual", channels=channels(kind, n), ramp_s=0.5, **kw)
    return HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))


def test_a_cubemars_resumes_after_an_e_stop_from_where_it_sagged_not_from_stale_replies(request):
    """Each command is answered; nothing read those replies, so they waited on the bus (a
    SocketCAN socket holds the oldest few hundred, the virtual bus all of them). At the clear
    the read took the first stale reply as where the motor is: the output restarted at a
    position from before the e-stop, and the first command, at kp, snapped the motor there
    from where it had sagged under the e-stop."""
    chan = f"cmf-{request.node.name}"
    ak = FakeAk(chan, [1, 2])
    s = sink_on("cubemars", chan)
    try:
        t = 0.0
        for _ in range(150):
            s.submit(BENT)
            s._tick(t)
            t += 0.01
        assert wait_for(lambda: ak.handled >= 152)
        tracked = dict(ak.pos)
        assert all(abs(p) > 0.05 for p in tracked.values())
        s.latch.trip("test")
        for _ in range(5):
            s._tick(t)
            t += 0.01
        assert wait_for(lambda: not any(ak.motor_mode.values()))
        ak.sag({1: -1.2, 2: 1.1})  # limp under the e-stop: it moved
        s.latch.clear()
        s._tick(t)
        assert s.positions_read == 2
        assert s.safety.output == pytest.approx([-1.2, 1.1], abs=0.01)  # where it is, not tracked
        # and the queue of replies does not grow while it runs (each tick reads what came)
        for _ in range(100):
            s.submit(BENT)
            s._tick(t)
            t += 0.01
        assert wait_for(lambda: ak.handled >= 152 + 5 + 1 + 100)
        s._tick(t)
        assert s.driver.link.bus.queue.qsize() <= 4
    finally:
        s.driver.close()
        ak.close()


class FakeOdrive(_FakeNodes):
    """ODrive nodes: Set_Axis_State (``lose_idle``: that many IDLE requests are lost on their
    way, as a frame flushed from the TX queue at a bus-off is), Set_Input_Pos moves the axis in
    closed loop, a Get_Encoder_Estimates remote frame is answered at once; ``pump`` sends the
    heartbeat and, as 0.5.x does by default (encoder_rate_ms 10), the encoder estimates."""

    def __init__(self, channel, nodes):
        super().__init__(channel)
        self.state = dict.fromkeys(nodes, odrive.AXIS_STATE_IDLE)
        self.pos = dict.fromkeys(nodes, 0.0)
        self.lose_idle = 0
        self.then: list[can.Message] = []
        self.idle_asked = 0
        self.start()

    def run(self):
        while not self._halt.is_set():
            m = self.bus.recv(0.005)
            if m is None or m.is_error_frame:
                continue
            node, cmd = odrive.split_id(m.arbitration_id)
            if node not in self.state:
                continue
            with self.lock:
                if cmd == odrive.SET_AXIS_STATE:
                    want = struct.unpack_from("<I", bytes(m.data))[0]
                    if want == odrive.AXIS_STATE_IDLE:
                        self.idle_asked += 1
                        if self.lose_idle > 0:
                            self.lose_idle -= 1
                            continue
                    self.state[node] = want
                elif cmd == odrive.SET_INPUT_POS and self.state[node] == odrive.AXIS_STATE_CLOSED_LOOP:
                    self.pos[node] = struct.unpack_from("<f", bytes(m.data))[0]
                elif cmd == odrive.GET_ENCODER_ESTIMATES and m.is_remote_frame:
                    fid, data = odrive.encoder_estimates(node, self.pos[node])
                    self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
                    for extra in self.then:  # other frames on the bus meanwhile
                        self.bus.send(extra)

    def pump(self, estimates=True):
        with self.lock:
            frames = [odrive.heartbeat(n, 0, self.state[n]) for n in self.state]
            frames += [odrive.encoder_estimates(n, self.pos[n]) for n in self.state] if estimates else []
        for fid, data in frames:
            self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))


def test_an_odrive_without_heartbeat_reading_resumes_from_its_estimate_now_not_a_stale_one(request):
    """heartbeat_timeout_s = 0 reads no heartbeats, so nothing read the bus between the
    connects: at a clear the position read took the oldest cyclic estimate waiting there (from
    the start of the run) as where the axis is."""
    chan = f"odf-{request.node.name}"
    fake = FakeOdrive(chan, [1, 2])
    s = sink_on("odrive", chan, heartbeat_timeout_s=0)
    try:
        t = 0.0
        for k in range(200):
            s.submit(BENT)
            s._tick(t)
            if k % 2 == 0:
                fake.pump()  # each 20 ms: heartbeats and estimates
            t += 0.01
        s.latch.trip("test")
        s._tick(t)
        assert wait_for(lambda: set(fake.state.values()) == {odrive.AXIS_STATE_IDLE})
        with fake.lock:
            fake.pos = {1: 0.21, 2: -0.18}  # turned by hand while idle
        for _ in range(10):
            t += 0.01
            s._tick(t)
            fake.pump()
        s.latch.clear()
        t += 0.01
        s._tick(t)
        assert s.positions_read == 2
        assert s.safety.output == pytest.approx([0.21, -0.18], abs=1e-4)
        assert s.driver.link.bus.queue.qsize() <= 8  # what came since is read each tick
    finally:
        s.driver.close()
        fake.close()


def _into_closed_loop(s, fake) -> float:
    """One second of ticks on the bent pose, the fake ODrive's heartbeats every 0.1 s, until
    every node is in closed loop; the tick time reached."""
    t = 0.0
    for k in range(100):
        s.submit(BENT)
        s._tick(t)
        if k % 10 == 0:
            fake.pump(estimates=False)
        t += 0.01
    assert wait_for(lambda: set(fake.state.values()) == {odrive.AXIS_STATE_CLOSED_LOOP})
    return t


def test_an_e_stop_idle_that_does_not_reach_a_node_is_sent_again_until_its_heartbeat_says_idle(request, caplog):
    """The e-stop's Set_Axis_State IDLE went out once. One lost on its way (a TX queue flushed at
    a bus-off, a node busy rebooting its CAN) left that node in closed loop, holding its last
    position with power, under the latched e-stop, while its heartbeats said so."""
    chan = f"odf-{request.node.name}"
    fake = FakeOdrive(chan, [1, 2])
    s = sink_on("odrive", chan)
    try:
        t = _into_closed_loop(s, fake)
        fake.lose_idle = 3  # the first three IDLE requests are lost
        with caplog.at_level(logging.WARNING, logger="mocapd"):
            s.latch.trip("test")
            for k in range(100):
                s._tick(t)
                if k % 10 == 0:
                    fake.pump(estimates=False)
                time.sleep(0.001)  # the fake's thread takes the frames
                t += 0.01
        # (what the sink sent, the fake's thread takes however late a loaded machine runs it)
        assert wait_for(lambda: set(fake.state.values()) == {odrive.AXIS_STATE_IDLE}), fake.state
        assert fake.idle_asked >= 5
        msgs = [r.getMessage() for r in caplog.records]
        assert any("still in closed loop under the e-stop" in m for m in msgs), msgs
        assert s.stats()["state"] == "estop"
    finally:
        s.driver.close()
        fake.close()


def test_error_frames_are_not_read_as_a_node_s_frames_and_a_bus_off_is_a_fault(request):
    """python-can's SocketCAN bus receives error frames by default, their id the error class
    (CAN_ERR_TX_TIMEOUT 0x001 | CAN_ERR_PROT 0x008 = 0x009: node 0's Get_Encoder_Estimates;
    0x041, TX_TIMEOUT | BUSOFF: node 2's heartbeat), their data the error's details. They were
    parsed as the nodes' frames: a position read back from an error's bytes, a heartbeat with an
    "axis error". A bus-off is a device fault (reported, reconnected: what was queued is lost)."""
    chan = f"odf-{request.node.name}"
    fake = FakeOdrive(chan, [0, 2])
    cfg = OutputConfig(kind="odrive", port=chan, interface="virtual", ramp_s=0.5,
                       channels=[c.model_copy(update={"index": i}) for c, i in zip(channels("odrive", 2), (0, 2),
                                                                                   strict=True)])
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))
    noise = can.Bus(chan, interface="virtual")

    def error_frame(cls, data):
        noise.send(can.Message(arbitration_id=cls, is_error_frame=True, is_extended_id=False, data=data))

    try:
        fake.pump(estimates=False)
        with fake.lock:
            fake.pos = {0: 0.1, 2: -0.1}
            fake.state.pop(0)  # node 0 is silent for the read: no estimate from it
            fake.then = [can.Message(arbitration_id=0x009, is_error_frame=True, is_extended_id=False,
                                     data=struct.pack("<ff", 0.2, 0.0))]  # bytes that read as 0.2 turns
        s.driver.open()
        pos = s.driver.read_positions()
        assert np.isnan(pos[0]) and pos[1] == pytest.approx(-0.1, abs=1e-6), pos
        s.driver.close()
        with fake.lock:
            fake.state[0], fake.then = odrive.AXIS_STATE_IDLE, []
        s.submit(BENT)
        s._tick(0.0)
        assert s.connected and s.safety.output == pytest.approx([0.1, -0.1], abs=1e-4)
        t = 0.01
        for k in range(50):
            s.submit(BENT)
            s._tick(t)
            if k % 10 == 0:
                fake.pump(estimates=False)
                error_frame(0x001, bytes([0, 0x04, 0, 0, 0, 0, 0, 0]))  # TX timeout: node 0 "heartbeat"
            t += 0.01
        assert s.connected and s.stats()["errors"] == 0, s.last_error
        error_frame(0x040, bytes(8))  # CAN_ERR_BUSOFF
        s.submit(BENT)
        s._tick(t)
        assert not s.connected and "bus-off" in s.last_error
    finally:
        s.driver.close()
        noise.shutdown()
        fake.close()


# ------------------------------------------------------------------------ DBC
EXAMPLES = Path(__file__).resolve().parent.parent / "config" / "examples"


def head_config(chan, **kw):
    from mocapd.daemon.config import load_config

    cfg = load_config(EXAMPLES / "can_dbc_head.toml").outputs[0]
    return cfg.model_copy(update={"port": chan, "interface": "virtual", "dbc": str(EXAMPLES / "pan_tilt_head.dbc"),
                                  **kw})


def test_a_dbc_head_s_e_stop_sends_its_safe_off_signals_over_the_last_command(request):
    """The example head has an Enable signal ("0 = let them go limp"); an e-stop only stopped
    the frames, and a board that holds its last one kept the head powered on its last angles.
    With ``safe_off_signals = { Enable = 0 }`` the safe-off (e-stop, stop) is one frame: the last
    command with those signals set; after a clear the frames carry ``static_signals`` again."""
    import cantools

    chan = f"dbc-{request.node.name}"
    rx = can.Bus(chan, interface="virtual")
    db = cantools.database.load_file(str(EXAMPLES / "pan_tilt_head.dbc"))
    cfg = head_config(chan)
    assert cfg.safe_off_signals == {"Enable": 0.0}  # as the example gives it
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))

    def frames():
        out = []
        while (m := rx.recv(0.02)) is not None:
            out.append(db.decode_message(m.arbitration_id, bytes(m.data)))
        return out

    try:
        aa = np.zeros((24, 3))
        aa[15] = [0.2, 0.4, 0.0]  # head: chin down a little, turned to the left
        t = 0.0
        for _ in range(100):
            s.submit(make_pose(aa))
            s._tick(t)
            t += 0.02
        last = frames()[-1]
        assert last["Enable"] == 1 and last["Pan"] > 5 and last["Tilt"] > 5
        s.latch.trip("test")
        for _ in range(5):
            s._tick(t)
            t += 0.02
        (off,) = frames()  # one frame, then nothing
        assert off["Enable"] == 0
        assert (off["Pan"], off["Tilt"]) == (pytest.approx(last["Pan"], abs=0.02), pytest.approx(last["Tilt"], abs=0.02))
        s.latch.clear()
        for _ in range(3):
            s.submit(make_pose(aa))
            s._tick(t)
            t += 0.02
        assert [f["Enable"] for f in frames()] == [1, 1, 1]
        s._shutdown(0.2)  # a clean stop: the ease to neutral, then the off
        got = frames()
        assert got[-1]["Enable"] == 0 and all(f["Enable"] == 1 for f in got[:-1])
    finally:
        rx.shutdown()
        s.driver.close()


@pytest.mark.parametrize("off, where, why", [
    ({"Enabl": 0.0}, "safe_off_signals.Enabl", "has no signal 'Enabl'"),
    ({"Enable": 2.0}, "outputs[0]", "Enable"),
])
def test_dbc_safe_off_signals_that_the_message_cannot_carry_are_config_errors(tmp_path, off, where, why):
    from mocapd.daemon.config import load_config
    from mocapd.daemon.errors import ConfigError

    text = (EXAMPLES / "can_dbc_head.toml").read_text()
    assert "safe_off_signals = { Enable = 0.0 }" in text
    text = text.replace("safe_off_signals = { Enable = 0.0 }",
                        "safe_off_signals = { " + ", ".join(f"{k} = {v}" for k, v in off.items()) + " }")
    (tmp_path / "head.toml").write_text(text)
    (tmp_path / "pan_tilt_head.dbc").write_bytes((EXAMPLES / "pan_tilt_head.dbc").read_bytes())
    with pytest.raises(ConfigError) as e:
        load_config(tmp_path / "head.toml", check_files=True)
    msg = "\n".join(f"{p[2]}: {p[3]}" for p in e.value.problems) if e.value.problems else str(e.value)
    assert where in msg and why in msg, msg


# ------------------------------------------------------------------- CubeMars silent
def test_a_cubemars_motor_that_stops_answering_is_a_fault_and_motor_mode_is_entered_again(request):
    """A motor that lost power (a brown-out at a load spike) answered nothing, and nothing
    noticed: mocapd went on sending commands to it, all healthy in its stats, and a motor back
    from power-up sits in rest mode, limp, ignoring them (only enter-motor-mode brings it back,
    sent at a connect). Now a motor silent for ``reply_timeout_s`` while in motor mode is a
    device fault: reported, reconnected, motor mode entered again. Under an e-stop (motor mode
    exited, nothing sent) silence is no fault."""
    chan = f"cmf-{request.node.name}"
    ak = FakeAk(chan, [1, 2])
    s = sink_on("cubemars", chan, reply_timeout_s=0.5)
    try:
        t, alive = 0.0, [ak]

        def run(n):
            nonlocal t
            for _ in range(n):
                s.submit(BENT)
                s._tick(t)
                for m in alive:  # the motors' thread has taken the tick's frames (the sink's clock is simulated)
                    wait_for(lambda m=m: m.bus.queue.empty(), 1.0)
                time.sleep(0.0002)
                t += 0.01

        run(100)
        assert s.stats()["errors"] == 0 and all(ak.motor_mode.values())
        ak._halt.set()  # both lose power: silent, and back in rest mode when they come back
        ak.join(1)
        alive.clear()
        with ak.lock:
            ak.motor_mode = dict.fromkeys(ak.motor_mode, False)
        run(80)
        assert s.stats()["errors"] >= 1 and "no reply to its commands" in s.last_error, s.last_error
        ak2 = FakeAk(chan, [1, 2])  # powered again
        alive.append(ak2)
        try:
            with ak2.lock:
                ak2.pos = dict(ak.pos)
            run(200)
            assert all(ak2.motor_mode.values()), (s.stats(), ak2.handled)  # the reconnect entered motor mode again
            errors = s.stats()["errors"]
            s.latch.trip("test")
            run(100)  # exited: no frames go, none come back, no fault
            assert s.stats()["errors"] == errors and s.connected
        finally:
            ak2.close()
    finally:
        s.driver.close()
        ak.bus.shutdown()


def _run_ticks(s, ak):
    """``run(n)``: n ticks of the sink on a simulated clock (10 ms apart), each waiting until
    the motors' thread has taken its frames."""
    t = [0.0]

    def run(n):
        for _ in range(n):
            s.submit(BENT)
            s._tick(t[0])
            wait_for(lambda: ak.bus.queue.empty(), 1.0)  # (the sink's clock is simulated)
            time.sleep(0.0002)
            t[0] += 0.01

    return run


@pytest.fixture
def ak(request):
    """Two AK motors (ids 1, 2) on a virtual channel of this test's own; closed after it."""
    ak = FakeAk(f"cm-{request.node.name}", [1, 2])
    yield ak
    ak.close()


@contextlib.contextmanager
def _cubemars_on(ak, **kw):
    """A CubeMars sink on ``ak``'s channel, with its ``run`` (``_run_ticks``); closed after."""
    s = sink_on("cubemars", ak.channel, **kw)
    try:
        yield s, _run_ticks(s, ak)
    finally:
        s.driver.close()


def test_one_silent_cubemars_motor_is_reported_and_the_others_go_on(ak, caplog):
    """One motor of two loses its power: the sink reconnected every ~0.6 s for as long as it was
    silent, entering motor mode again and ramping the other each time. Now it is the sink's
    device_fault (warned once) and the other goes on, on the same connection; when it answers
    again (in rest mode, limp: it ignores commands) the sink reconnects once, which enters motor
    mode from where each motor is."""
    with _cubemars_on(ak, reply_timeout_s=0.5) as (s, run):
        run(50)
        assert s.stats()["errors"] == 0 and all(ak.motor_mode.values())
        ak.power(2, False)
        with caplog.at_level(logging.WARNING):
            run(100)
        st = s.stats()
        assert st["connected"] and st["reconnects"] == 0 and st["errors"] == 0, s.last_error
        assert st["device_fault"].startswith("CubeMars motor 2: no reply to its commands"), st["device_fault"]
        assert len([r for r in caplog.records if "CubeMars motor 2" in r.getMessage()]) == 1
        taken = ak.commands[1]
        run(30)
        assert ak.commands[1] >= taken + 25  # the other motor goes on being driven
        ak.power(2, True)
        run(60)
        st = s.stats()
        assert st["reconnects"] == 1 and "CubeMars motor 2 answers again" in s.last_error, s.last_error
        assert st["device_fault"] == "" and all(ak.motor_mode.values())


def test_a_silent_cubemars_motor_that_answers_again_leaves_the_faults_at_once_and_the_others_stay(ak):
    """A motor reported silent that answers again (its power back) is out of the sink's
    device_fault from the tick that hears it, while the sink waits out its back-off to
    reconnect (and for as long as that reconnect fails): the status named it silent beside
    the error saying it answers again, until a reconnect's enter motor mode happened to clear
    every report. Another motor's own fault (its error code) stays reported meanwhile."""
    with _cubemars_on(ak, reply_timeout_s=0.5, mit_reply_status=True) as (s, run):
        run(30)
        with ak.lock:
            ak.error[1] = 1  # motor 1 over temperature: its own fault, the link goes on
        ak.power(2, False)
        run(80)
        assert set(s.driver.device_faults) == {("error", 1), ("silent", 2)}, s.driver.device_faults
        assert s.connected and s.stats()["reconnects"] == 0, s.last_error
        ak.power(2, True)
        for _ in range(100):  # (at most 1 s of the sink's clock; it answers the next command)
            if "CubeMars motor 2 answers again" in (s.last_error or ""):
                break
            run(1)
        assert "CubeMars motor 2 answers again" in (s.last_error or ""), s.last_error
        assert not s.connected  # (the reconnect that enters motor mode waits for its back-off)
        assert set(s.driver.device_faults) == {("error", 1)}, s.driver.device_faults
        st = s.stats()
        assert st["device_fault"].startswith("CubeMars motor 1: error code 1 (over temperature)"), st["device_fault"]
        assert "motor 2" not in st["device_fault"]
        run(60)
        assert s.stats()["reconnects"] == 1 and all(ak.motor_mode.values()), s.last_error


def test_a_cubemars_motor_off_at_the_start_is_reported_and_entered_once_it_answers(ak):
    """A motor without power at the connection answers no enter motor mode: reported, the other
    goes on; powered, it answers the commands in rest mode (ignoring them): one reconnect
    enters motor mode."""
    ak.power(2, False)
    with _cubemars_on(ak, reply_timeout_s=0.5) as (s, run):
        run(100)
        st = s.stats()
        assert st["connected"] and st["reconnects"] == 0, s.last_error
        assert st["device_fault"].startswith("CubeMars motor 2: no reply to enter motor mode"), st["device_fault"]
        assert ak.motor_mode == {1: True, 2: False} and ak.commands[1] > 50
        ak.power(2, True)
        run(60)
        assert s.stats()["reconnects"] == 1 and ak.motor_mode == {1: True, 2: True}, s.last_error
        assert s.stats()["device_fault"] == ""


def test_a_cubemars_error_code_is_a_fault_of_that_motor_and_the_others_go_on(ak, caplog):
    """With mit_reply_status, an 8-byte reply's byte 7 (the motor's error code) is read: motor 2
    over temperature is the sink's device_fault by name, warned once, while motor 1 goes on
    being driven on the same connection (no reconnect); its temperature (byte 6) is in the
    stats; the fault ends with the first reply whose code is 0."""
    with _cubemars_on(ak, reply_timeout_s=0.5, mit_reply_status=True) as (s, run):
        run(30)
        st = s.stats()
        assert st["errors"] == 0 and st["device_fault"] == "", s.last_error
        assert st["motor_1_temperature_c"] == 25 and st["motor_2_temperature_c"] == 25
        with ak.lock:
            ak.temperature[2], ak.error[2] = 96, 1
        with caplog.at_level(logging.WARNING):
            run(40)
        st = s.stats()
        assert st["connected"] and st["reconnects"] == 0 and st["errors"] == 0, s.last_error
        assert st["device_fault"] == "CubeMars motor 2: error code 1 (over temperature), 96 °C", st["device_fault"]
        assert st["device_faults"] == 1 and st["motor_2_temperature_c"] == 96
        assert len([r for r in caplog.records if "CubeMars motor 2: error code 1" in r.getMessage()]) == 1
        taken = ak.commands[1]
        run(30)
        assert ak.commands[1] >= taken + 25  # the other motor goes on being driven
        with ak.lock:
            ak.temperature[2], ak.error[2] = 60, 0
        run(10)
        st = s.stats()
        assert st["device_fault"] == "" and st["reconnects"] == 0 and st["motor_2_temperature_c"] == 60
        with ak.lock:  # a code the manual's table has not: said so, not "error code 9 (error code 9)"
            ak.error[2] = 9
        run(10)
        assert s.stats()["device_fault"] == "CubeMars motor 2: error code 9 (not in the manual's table), 60 °C"


def test_a_silent_cubemars_motor_shows_no_stale_temperature_and_codes_are_read_without_a_timeout(ak):
    """A motor that falls silent takes its last temperature out of the stats (it was shown as
    if current); with reply_timeout_s = 0 (silence not checked) the error codes are still read."""
    with _cubemars_on(ak, reply_timeout_s=0.5, mit_reply_status=True) as (s, run):
        run(30)
        assert s.stats()["motor_2_temperature_c"] == 25
        ak.power(2, False)
        run(80)
        st = s.stats()
        assert st["device_fault"].startswith("CubeMars motor 2: no reply"), st["device_fault"]
        assert "motor_2_temperature_c" not in st and st["motor_1_temperature_c"] == 25
    ak.power(2, True)
    with ak.lock:
        ak.error[2] = 4
    with _cubemars_on(ak, reply_timeout_s=0, mit_reply_status=True) as (s, run):
        run(30)
        st = s.stats()
        assert st["device_fault"] == "CubeMars motor 2: error code 4 (under voltage), 25 °C", st["device_fault"]
        assert st["connected"] and st["reconnects"] == 0


def test_cubemars_reply_status_is_off_by_default_and_short_replies_carry_none(ak):
    """The manual gives the MIT reply's DLC as 6 and the encoding of bytes 6-7 only for servo
    mode: decoding them is opted into (mit_reply_status). Off, an error code is not read (no
    fault, no temperature); on, a 6-byte reply carries neither and its position still counts."""
    with ak.lock:
        ak.error[2] = 2
    with _cubemars_on(ak, reply_timeout_s=0.5) as (s, run):
        run(30)
        st = s.stats()
        assert st["device_fault"] == "" and not any(k.endswith("_temperature_c") for k in st), st
    with ak.lock:
        ak.dlc = 6
    with _cubemars_on(ak, reply_timeout_s=0.5, mit_reply_status=True) as (s, run):
        run(30)
        st = s.stats()
        assert st["connected"] and st["errors"] == 0 and st["device_fault"] == "", (s.last_error, st["device_fault"])
        assert not any(k.endswith("_temperature_c") for k in st) and ak.commands[1] > 20


def test_an_error_class_is_logged_once_not_at_every_reconnect(request, caplog):
    """A node that is off leaves the frames unacknowledged: "no ACK" error frames come at every
    connection, and the missing heartbeat reconnects it every few seconds (a line each time was
    the log spam the fault runs were made against): each class is logged once, then counted."""
    from mocapd.drivers.outputs.hardware import CanLink

    chan = f"odf-{request.node.name}"
    noise = can.Bus(chan, interface="virtual")
    link = CanLink(chan, "virtual", 1_000_000)
    try:
        with caplog.at_level(logging.WARNING, logger="mocapd"):
            for _ in range(3):
                link.open()
                noise.send(can.Message(arbitration_id=0x020, is_error_frame=True, is_extended_id=False,
                                       data=bytes(8)))
                assert link.receive(None) == []
                link.close()
        lines = [r.getMessage() for r in caplog.records if "error frame" in r.getMessage()]
        assert len(lines) == 1 and "no ACK" in lines[0], lines
        assert link.error_frames == 3
    finally:
        link.close()
        noise.shutdown()


# ------------------------------------------------------------- one sender per id
def test_an_id_another_process_sends_is_refused_at_open_and_retried(request, monkeypatch):
    """Two mocapd processes on one bus (the daemon as a service and a replay of a take, both
    with the ODrive knee): both commanded node 3, and when the daemon's e-stop idled it the
    replay's fault handling asked for closed loop again. SocketCAN lets any process send, so
    each id a sink sends is claimed for its process (an abstract Unix socket, which a
    systemd service's PrivateTmp does not hide); the second is refused (reported, retried)
    until the first lets go. (python-can's virtual bus is one process's: here the claim is
    made for it as for a real one.)"""
    from mocapd.drivers.outputs import hardware

    monkeypatch.setattr(hardware, "UNCLAIMED_INTERFACES", ())
    chan = f"claim-{request.node.name}"
    first = sink_on("odrive", chan, n=1, heartbeat_timeout_s=0)  # node 1
    second = sink_on("odrive", chan, n=1, heartbeat_timeout_s=0)  # node 1 too
    cfg = OutputConfig(kind="odrive", port=chan, interface="virtual", heartbeat_timeout_s=0, ramp_s=0.5,
                       channels=[channels("odrive", 1)[0].model_copy(update={"index": 2})])
    beside = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))  # node 2: beside them
    try:
        first._tick(0.0)
        second._tick(0.0)
        beside._tick(0.0)
        assert first.connected and beside.connected and not second.connected
        assert "sent by another process" in second.last_error and "0x02c" in second.last_error
        first._shutdown(0.05)  # it lets go
        second._tick(1.0)  # the retry
        assert second.connected, second.last_error
    finally:
        for s in (first, second, beside):
            s.driver.close()


def test_the_claim_is_seen_by_another_process(tmp_path):
    import subprocess

    from mocapd.daemon.errors import DeviceNotAvailable
    from mocapd.drivers.outputs.hardware import claim_can_ids

    code = ("import sys; from mocapd.drivers.outputs.hardware import claim_can_ids\n"
            "held = claim_can_ids('socketcan', 'mocapd-test-can9', {(False, 0x2C)})\n"
            "print('ready', flush=True); sys.stdin.readline()\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        with pytest.raises(DeviceNotAvailable, match="0x02c is sent by another process"):
            claim_can_ids("socketcan", "mocapd-test-can9", {(False, 0x2B), (False, 0x2C)})
        held = claim_can_ids("socketcan", "mocapd-test-can9", {(False, 0x2B)})  # (the refused claim let go)
        assert len(held) == 1
        held[0].close()
    finally:
        proc.stdin.close()
        proc.wait(10)
    held = claim_can_ids("socketcan", "mocapd-test-can9", {(False, 0x2C)})  # gone with the process
    held[0].close()


# ------------------------------------------------------------------ NaN, no person
@pytest.mark.parametrize("kind", ["odrive", "cubemars", "dbc"])
def test_nan_poses_and_a_missing_person_put_only_finite_commands_within_limits_on_the_bus(request, kind):
    """Poses with NaN, inf and 1e300 angles, "lost" ones and gaps with no pose at all, decoded
    back from the bus (CAN Simple float32, the MIT fields, the DBC signals): every command
    finite, within [min, max], and within the slew limit of the one before."""
    import cantools

    chan = f"nan-{request.node.name}"
    rx = can.Bus(chan, interface="virtual")
    if kind == "dbc":
        cfg = head_config(chan, ramp_s=0.2)
        db = cantools.database.load_file(str(EXAMPLES / "pan_tilt_head.dbc"))
    else:
        cfg = OutputConfig(kind=kind, port=chan, interface="virtual", channels=channels(kind, 2), ramp_s=0.2,
                           **({"reply_timeout_s": 0} if kind == "cubemars" else {"heartbeat_timeout_s": 0}))
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))
    lo, hi, speed = s.retarget.lo, s.retarget.hi, s.retarget.max_speed

    def decode(m):
        d = bytes(m.data)
        if kind == "odrive":
            return struct.unpack_from("<f", d)[0] if odrive.split_id(m.arbitration_id)[1] == odrive.SET_INPUT_POS \
                else None
        if kind == "cubemars":
            return None if d[:7] == b"\xff" * 7 else cubemars.unpack_command(d)[0]
        v = db.decode_message(m.arbitration_id, d)
        return (v["Pan"], v["Tilt"])

    rng = np.random.default_rng(7)
    bad = [np.nan, np.inf, -np.inf, 1e300]
    t, prev = 0.0, None
    try:
        for k in range(400):
            r = rng.random() if k < 300 else 1.0  # (and at the end the person is gone)
            if r < 0.15:
                aa = rng.normal(scale=0.6, size=(24, 3))
                aa[rng.integers(24)] = bad[rng.integers(4)]
                s.submit(make_pose(aa))
            elif r < 0.25:
                s.submit(make_pose(rng.normal(scale=0.6, size=(24, 3)), tracking="lost"))
            elif r < 0.7 or k >= 300:  # no pose this tick
                pass
            else:
                s.submit(make_pose(rng.normal(scale=0.6, size=(24, 3))))
            s._tick(t)
            got = [x for m in iter(lambda: rx.recv(0), None) if (x := decode(m)) is not None]
            if kind == "dbc" and got:
                got = [np.array(got[-1])]
            elif got:
                got = [np.array(got)]  # one per channel, in order
            for v in got:
                assert np.isfinite(v).all() and (v >= lo - 0.02).all() and (v <= hi + 0.02).all(), v
                if prev is not None:
                    assert (np.abs(v - prev) <= speed * s.safety.max_dt + 0.02).all(), (v, prev)
                prev = v
            t += 1.0 / cfg.rate_hz
        assert s.safety.rejected > 0 and s.safety.state == "neutral"
        assert prev == pytest.approx(s.retarget.neutral, abs=0.02)
    finally:
        rx.shutdown()
        s.driver.close()


@pytest.mark.parametrize("dbc_unit, ok", [("deg", True), ("rad", False), ("°", True), ("radians", False),
                                          ("", True), ("Nm", True)])
def test_a_dbc_channel_in_another_unit_than_its_signal_is_a_config_error(tmp_path, dbc_unit, ok):
    """A channel in degrees writing a signal the DBC gives in radians sent 57 times the angle (the
    channel's unit sets its gain); with the signal's range set wide or not at all nothing caught
    it. A signal whose unit is none of the angle units (or none at all) is not compared."""
    from mocapd.daemon.config import load_config
    from mocapd.daemon.errors import ConfigError

    dbc = (EXAMPLES / "pan_tilt_head.dbc").read_text().replace('[-90|90] "deg"', f'[0|0] "{dbc_unit}"')
    (tmp_path / "pan_tilt_head.dbc").write_text(dbc, encoding="utf-8")
    (tmp_path / "head.toml").write_text((EXAMPLES / "can_dbc_head.toml").read_text())
    if ok:
        load_config(tmp_path / "head.toml", check_files=True)
        return
    with pytest.raises(ConfigError) as e:
        load_config(tmp_path / "head.toml", check_files=True)
    msg = "\n".join(f"{p[2]}: {p[3]}" for p in e.value.problems) if e.value.problems else str(e.value)
    assert "'pan'" in msg and "deg" in msg and repr(dbc_unit) in msg, msg


def test_a_stop_s_idle_that_does_not_reach_a_node_is_sent_again_before_the_link_closes(request, caplog,
                                                                                       monkeypatch):
    """A clean stop (SIGTERM, systemctl stop) eases to neutral, sends IDLE once and closes: one
    lost on its way left the node in closed loop, powered, after mocapd had exited. The close
    now waits for each node's next heartbeat (at most STOP_CONFIRM_S), sending IDLE again to
    one that still says closed loop. (STOP_CONFIRM_S raised from 0.35 s to 10 s here: the
    heartbeats come from this test's thread, which a loaded machine may hold up past 0.35 s;
    the wait ends at the nodes' answers.)"""
    from mocapd.drivers.outputs import hardware

    monkeypatch.setattr(hardware, "STOP_CONFIRM_S", 10.0)
    chan = f"odf-{request.node.name}"
    fake = FakeOdrive(chan, [1, 2])
    s = sink_on("odrive", chan)
    beat = threading.Event()

    def heartbeats():  # the nodes' own 100 ms heartbeats while the stop blocks the test's thread
        while not beat.wait(0.1):
            fake.pump(estimates=False)

    hb = threading.Thread(target=heartbeats, daemon=True)
    try:
        _into_closed_loop(s, fake)
        fake.lose_idle = 1
        hb.start()
        with caplog.at_level(logging.WARNING, logger="mocapd"):
            s._shutdown(0.1)
        assert wait_for(lambda: set(fake.state.values()) == {odrive.AXIS_STATE_IDLE}, 5.0), fake.state
        assert any("still in closed loop" in r.getMessage() for r in caplog.records)
    finally:
        beat.set()
        s.driver.close()
        fake.close()


def test_a_cubemars_budget_counts_the_replies_its_motors_put_on_the_bus(request):
    """The bus carries each command and the motor's answer to it: a budget of the commands
    alone said a rig fitted that filled twice what it said. Counted on the wire: every frame
    one tick puts on the virtual bus, and every frame that comes back."""
    chan = f"cmb-{request.node.name}"
    ak = FakeAk(chan, [1, 2, 3])
    tap = can.Bus(chan, interface="virtual")
    s = sink_on("cubemars", chan, n=3)
    try:
        t = 0.0
        for _ in range(3):  # connect: enter motor mode, first commands
            s.submit(BENT)
            s._tick(t)
            t += 0.01
        assert wait_for(lambda: ak.handled >= 6)
        while tap.recv(0.05) is not None:
            pass
        s.submit(BENT)
        s._tick(t)
        assert wait_for(lambda: ak.handled >= 9)
        sent, back = [], []
        while (m := tap.recv(0.1)) is not None:
            (back if m.arbitration_id == 0 else sent).append(m)
        assert len(sent) == len(back) == 3
        b = s.driver.budget(250.0)
        assert b.units_per_frame == sum(can_frame_bits(m.dlc) for m in sent)
        assert b.reply_bps == pytest.approx(250.0 * sum(can_frame_bits(m.dlc) for m in back))
        assert b.utilisation == pytest.approx(250.0 * (b.units_per_frame + b.reply_bps / 250.0) / 1_000_000)
        assert "from the devices" in b.line()
    finally:
        s.driver.link.close()
        tap.shutdown()
        ak.close()


def test_an_odrive_budget_counts_its_nodes_heartbeats():
    b = sink_on("odrive", "odb", n=4).driver.budget(100.0)
    assert b.reply_bps == pytest.approx(4 * can_frame_bits(8) * 10)  # 100 ms each, 8 bytes at most
    assert b.utilisation == pytest.approx((100.0 * b.units_per_frame + b.reply_bps) / 1_000_000)


def _cubemars_cfg(name, chan, n, rate_hz):
    return OutputConfig(kind="cubemars", name=name, port=chan, interface="virtual", rate_hz=rate_hz,
                        channels=[c.model_copy(update={"index": i + 1}) for i, c in enumerate(channels("cubemars", n))])


def test_outputs_that_each_fit_a_can_bus_but_not_together_are_noted_and_warned(caplog):
    """Two CubeMars outputs on can0, each 81 % of it at 250 Hz: alone each fits, together they
    need 162 % of one wire. check-config notes it; building the sinks warns (as an output that
    does not fit its own link warns at open). On two buses nothing is said."""
    from mocapd.daemon.sinks import build_sinks
    from mocapd.drivers.outputs.hardware import budget_notes

    arms = _cubemars_cfg("arms", "cbus0", 12, 250.0)
    legs = _cubemars_cfg("legs", "cbus0", 12, 250.0)
    assert make_driver(arms).budget().fits
    notes = budget_notes([arms, legs])
    assert len(notes) == 1 and "outputs on CAN bus cbus0 (virtual) do not fit it together" in notes[0]
    assert "arms 810" in notes[0] and "legs 810" in notes[0] and "162%" in notes[0]
    other = _cubemars_cfg("legs", "cbus1", 12, 250.0)
    assert budget_notes([arms, other]) == []
    with caplog.at_level(logging.WARNING, logger="mocapd.daemon.sinks"):
        build_sinks([arms, legs])
    assert "do not fit it together" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mocapd.daemon.sinks"):
        build_sinks([arms, other])
    assert "do not fit" not in caplog.text


def test_nodes_that_never_take_the_e_stop_idle_are_a_device_fault_and_the_off_is_sent_again(
    request, caplog
):
    """Every IDLE is lost (CAN Simple off, another axis id): the heartbeats say closed loop under
    the e-stop past heartbeat_timeout_s. That is a device fault naming the node and what to
    check; the link is reconnected and the off sent again; the latch holds throughout."""
    chan = f"odf-{request.node.name}"
    fake = FakeOdrive(chan, [1, 2])
    s = sink_on("odrive", chan, heartbeat_timeout_s=0.3)
    try:
        t = _into_closed_loop(s, fake)
        fake.lose_idle = 10**6
        s.latch.trip("test")
        with caplog.at_level(logging.WARNING, logger="mocapd"):
            for k in range(100):  # up to 1 s of ticks, heartbeats every 0.05 s
                s._tick(t)
                if k % 5 == 0:
                    fake.pump(estimates=False)
                time.sleep(0.001)  # the fake's thread takes the frames
                t += 0.01
                if not s.connected:
                    break
        assert not s.connected, "the node's refusal was no fault"
        assert "ODrive node 1 stays in closed loop" in s.last_error
        assert "takes no Set_Axis_State (CAN Simple off, or its axis id)" in s.last_error
        assert any("reconnecting" in r.getMessage() for r in caplog.records)
        assert s.latch.tripped and s.stats()["state"] == "estop"
        asked = fake.idle_asked
        s._tick(t + 0.5)  # past the back-off: the reconnect under the latch sends the off again
        assert s.connected and s.latch.tripped
        assert wait_for(lambda: fake.idle_asked >= asked + 2)  # IDLE to both nodes again
    finally:
        s.driver.close()
        fake.close()


def test_outputs_on_one_can_bus_with_different_bitrates_are_noted():
    """A bus has one bitrate: two outputs on it that give it two are noted (one of them would
    open the bus at the wrong rate: error frames, a bus-off); on two buses nothing is said."""
    from mocapd.drivers.outputs.hardware import budget_notes

    arms = _cubemars_cfg("arms", "cbus0", 2, 50.0)
    legs = _cubemars_cfg("legs", "cbus0", 2, 50.0).model_copy(update={"baudrate": 500_000})
    notes = budget_notes([arms, legs])
    assert notes == [
        "outputs on CAN bus cbus0 (virtual) give it different bitrates: arms 1000000, "
        "legs 500000 (a bus has one)"
    ], notes
    assert budget_notes([arms, legs.model_copy(update={"port": "cbus1"})]) == []


def test_an_odrive_limit_a_float32_cannot_carry_is_a_config_error_naming_it():
    """Set_Input_Pos carries a float32: a channel max of 1e40 turns cannot be sent at all. It is
    refused when the output is built, naming the output, the limit and why, not at the first
    command to reach it (a struct error in the sink's thread)."""
    from mocapd.daemon.errors import ConfigError

    chans = [c.model_copy(update={"max": 1e40}) for c in channels("odrive", 2)]
    cfg = OutputConfig(kind="odrive", port="ofl0", interface="virtual", channels=chans)
    with pytest.raises(
        ConfigError,
        match=r"output odrive: channel max values \[1e\+40, 1e\+40\] cannot be sent as "
        r"odrive commands: float too large to pack",
    ):
        make_driver(cfg)


# ------------------------------------------------------------ a link that fails
def test_a_can_bus_that_fails_to_open_is_reported_and_lets_go_of_the_ids_it_claimed():
    """The interface is not there (no such SocketCAN device, or no CAN in the kernel): the
    connect is a device fault naming the bus, retried, and the ids its claim took are let go
    (held, the next attempt's own claim, or another mocapd's once the bus is up, was refused as
    "sent by another process" for as long as this one ran)."""
    from mocapd.daemon.errors import DeviceNotAvailable
    from mocapd.drivers.outputs.hardware import CanLink, claim_can_ids

    cfg = OutputConfig(kind="odrive", port="mocapd-nocan0", interface="socketcan", heartbeat_timeout_s=0,
                       channels=channels("odrive", 1), ramp_s=0.5)
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))
    try:
        s._tick(0.0)
        assert not s.connected and s.stats()["errors"] == 1
        assert "DeviceNotAvailable: CAN socketcan:mocapd-nocan0: " in s.last_error, s.last_error
        ids = s.driver.link.claim_ids
        assert ids and not s.driver.link._claims
        held = claim_can_ids("socketcan", "mocapd-nocan0", ids)  # (another sender's claim: not refused)
        assert len(held) == len(ids)
        for h in held:
            h.close()
        s._tick(1.0)  # the retry claims again, and fails the same way (not "sent by another process")
        assert not s.connected and "another process" not in s.last_error
    finally:
        s.driver.close()
    # the link itself lets go, whoever opened it (not only a sink, whose failed connect closes it)
    link = CanLink("mocapd-nocan0", "socketcan", 1_000_000)
    link.claim_ids = set(ids)
    with pytest.raises(DeviceNotAvailable, match="CAN socketcan:mocapd-nocan0"):
        link.open()
    assert not link._claims and not link.is_open
    held = claim_can_ids("socketcan", "mocapd-nocan0", ids)
    for h in held:
        h.close()


def _enobufs(n):
    """A bus.send that refuses ``n`` times (None: always) with ENOBUFS, the interface's TX queue
    full, as python-can's SocketCAN bus raises it, and sends the rest."""
    import errno

    refused = {"n": 0}

    def wrap(real):
        def send(msg, timeout=None):
            if n is None or refused["n"] < n:
                refused["n"] += 1
                raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
            return real(msg, timeout)
        return send

    return wrap, refused


def test_a_full_tx_queue_is_waited_for_and_one_that_stays_full_is_a_fault(request, monkeypatch):
    """ENOBUFS (SocketCAN's TX queue full: a tick's burst to a dozen nodes) is tried again until
    the queue takes the frame, which then goes out; a queue that stays full for SEND_TIMEOUT_S
    (a bus nothing ACKs) is a device fault naming it, and the sink reconnects."""
    from mocapd.drivers.outputs import hardware

    chan = f"txq-{request.node.name}"
    listener = can.Bus(chan, interface="virtual")
    link = hardware.CanLink(chan, "virtual", 1_000_000)
    try:
        monkeypatch.setattr(hardware, "SEND_TIMEOUT_S", 30.0)  # (however slowly a loaded machine retries)
        link.open()
        wrap, refused = _enobufs(3)
        link.bus.send = wrap(link.bus.send)
        link.write(0x23, b"\x01\x02")
        assert refused["n"] == 3 and link.frames_sent == 1
        m = listener.recv(5.0)
        assert m is not None and m.arbitration_id == 0x23 and bytes(m.data) == b"\x01\x02"
    finally:
        link.close()
        listener.shutdown()

    monkeypatch.setattr(hardware, "SEND_TIMEOUT_S", 0.01)
    s = sink_on("odrive", chan, n=1, heartbeat_timeout_s=0)
    try:
        s._tick(0.0)
        assert s.connected
        wrap, refused = _enobufs(None)
        s.driver.link.bus.send = wrap(s.driver.link.bus.send)
        s.submit(BENT)
        s._tick(0.01)
        assert not s.connected and refused["n"] >= 2
        assert f"CAN {chan}: send failed: TX queue full for 10 ms" in s.last_error, s.last_error
        s._tick(1.0)  # a fresh bus: the retry connects
        assert s.connected and s.stats()["reconnects"] == 1
    finally:
        s.driver.close()


def test_a_bus_that_fails_to_receive_is_a_fault_naming_it(request):
    """recv failing (the interface taken down: ENETDOWN) is a DeviceIOError naming the bus, what
    the sink reports and reconnects on; never the OSError itself."""
    import errno

    from mocapd.daemon.errors import DeviceIOError
    from mocapd.drivers.outputs.hardware import CanLink

    chan = f"rxf-{request.node.name}"
    link = CanLink(chan, "virtual", 1_000_000)
    link.open()
    try:
        def recv(timeout=None):
            raise can.CanOperationError("Error receiving: Network is down", errno.ENETDOWN)

        link.bus.recv = recv
        with pytest.raises(DeviceIOError, match=f"CAN {chan}: receive failed: .*Network is down"):
            link.receive()
    finally:
        link.close()


def test_a_stop_whose_heartbeat_read_fails_still_closes_the_link(request, monkeypatch):
    """A clean stop's close waits for the nodes' heartbeats after the IDLE; a bus that fails to
    receive then (unplugged as the daemon stops) ends that wait: the stop goes on, the IDLE
    having been sent, and the bus is shut and its ids let go (a later start finds them free)."""
    from mocapd.drivers.outputs import hardware

    monkeypatch.setattr(hardware, "UNCLAIMED_INTERFACES", ())
    chan = f"odc-{request.node.name}"
    fake = FakeOdrive(chan, [1, 2])
    s = sink_on("odrive", chan)
    try:
        _into_closed_loop(s, fake)
        bus = s.driver.link.bus

        def recv(timeout=None):
            raise can.CanOperationError("Error receiving: No such device", 19)

        bus.recv = recv
        s._shutdown(0.1)
        assert not s.connected and s.driver.link.bus is None and not s.driver.link._claims
        assert wait_for(lambda: set(fake.state.values()) == {odrive.AXIS_STATE_IDLE}, 5.0), fake.state
        held = hardware.claim_can_ids("virtual", chan, s.driver.link.claim_ids)
        for h in held:
            h.close()
    finally:
        s.driver.close()
        fake.close()
