"""E-stop over the control socket, the ``mocapd estop`` verb and SIGUSR1."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mocapd.daemon.cli import main as cli_main
from mocapd.daemon.config import OutputConfig
from mocapd.daemon.control import install_estop_signal, send_command, start_control
from mocapd.daemon.errors import DeviceNotAvailable
from mocapd.daemon.sinks import HardwareSink, SinkFanout, estop_input_active
from mocapd.drivers.outputs.hardware import make_driver
from mocapd.drivers.outputs.retarget import Retargeter

sys.path.insert(0, str(Path(__file__).parent))
from outputs_common import channels, make_pose  # noqa: E402


def fanout():
    cfg = OutputConfig(kind="maestro", port="loop://", channels=channels("maestro", 2))
    return SinkFanout([HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))])


def test_control_socket_estop_clear_status(tmp_path):
    fan = fanout()
    sock = tmp_path / "run" / "control.sock"
    srv = start_control(fan, sock)
    try:
        assert oct(sock.stat().st_mode & 0o777) == "0o600"
        assert send_command("status", sock)["estop"] is False
        r = send_command("estop", sock)
        assert r["ok"] and r["estop"] and fan.sinks[0].latch.tripped and "maestro" in r["sinks"]
        assert send_command("bogus", sock)["ok"] is False
        with pytest.raises(DeviceNotAvailable, match="already"):
            start_control(fan, sock)
        assert send_command("clear", sock)["estop"] is False and not fan.sinks[0].latch.tripped
        # the verb, as a separate process
        env = dict(os.environ)
        run = [sys.executable, "-m", "mocapd.daemon.cli", "estop", "--socket", str(sock)]
        r = subprocess.run(run, capture_output=True, text=True, env=env, timeout=30)
        assert r.returncode == 0 and "LATCHED" in r.stdout and fan.latch.tripped
        r = subprocess.run(run + ["--clear"], capture_output=True, text=True, env=env, timeout=30)
        assert r.returncode == 0 and "clear" in r.stdout and not fan.latch.tripped
    finally:
        srv.stop()
    assert not sock.exists()
    r = subprocess.run([sys.executable, "-m", "mocapd.daemon.cli", "estop", "--socket", str(sock)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "no running mocapd" in r.stderr


def test_control_with_callbacks_and_pipeline_like_target(tmp_path):
    calls = []

    class P:  # the daemon's Pipeline shape
        estopped = False

        def estop(self, latched=True):
            self.estopped = latched

        def clear_estop(self):
            self.estopped = False

        def stats(self):
            return {"sinks": {"a": {"drops": 0}}}

    p = P()
    srv = start_control(p, tmp_path / "c.sock", on_estop=lambda: (calls.append("e"), p.estop()))
    try:
        assert send_command("estop", tmp_path / "c.sock")["estop"] is True and calls == ["e"]
        r = send_command("clear", tmp_path / "c.sock")
        assert r["estop"] is False and r["sinks"] == {"a": {"drops": 0}}
    finally:
        srv.stop()


def test_sigusr1_latches_every_sink():
    fan = fanout()
    s = fan.sinks[0]
    restore = install_estop_signal(fan)
    try:
        s._tick(0.0)
        os.kill(os.getpid(), signal.SIGUSR1)
        time.sleep(0.05)
        assert fan.estopped
        s.submit(make_pose(np.zeros((24, 3))))
        s._tick(0.01)
        assert s.safety.state == "estop" and s.safe_offs == 1
    finally:
        restore()
        s.driver.close()


def test_estop_input_modes(tmp_path):
    f = tmp_path / "value"
    assert not estop_input_active(str(f), "exists")
    assert estop_input_active(str(f), "high") and estop_input_active(str(f), "low")  # unreadable: fail safe
    f.write_text("1\n")
    assert estop_input_active(str(f), "exists") and estop_input_active(str(f), "high")
    assert not estop_input_active(str(f), "low")
    f.write_text("0\n")
    assert not estop_input_active(str(f), "high") and estop_input_active(str(f), "low")


def test_control_survives_failing_callbacks_and_reports_bind_errors(tmp_path):
    fan = fanout()

    def broken():
        raise AttributeError("no pipeline yet")

    srv = start_control(fan, tmp_path / "c.sock", status_extra=broken)
    try:
        r = send_command("status", tmp_path / "c.sock")
        assert r["ok"] is False and "no pipeline yet" in r["error"]
        fan.sinks[0].latch.clear()
        srv.status_extra = None
        assert send_command("status", tmp_path / "c.sock")["ok"]  # still serving
    finally:
        srv.stop()
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    if os.geteuid() != 0:  # root may write anywhere
        with pytest.raises(DeviceNotAvailable):
            start_control(fan, ro / "x" / "c.sock")
    with pytest.raises(DeviceNotAvailable):
        start_control(fan, tmp_path / ("x" * 120) / "c.sock")  # longer than sun_path


def test_an_operator_shell_finds_the_system_service(tmp_path, monkeypatch):
    """The shipped unit listens in its RuntimeDirectory (/run/mocapd); a shell that has no
    RUNTIME_DIRECTORY (and another XDG_RUNTIME_DIR) looked only in its own folder, so
    `mocapd estop` said "no running mocapd" to a running service."""
    import mocapd.daemon.control as control

    service = tmp_path / "run-mocapd" / "control.sock"
    monkeypatch.setattr(control, "SERVICE_SOCKET", service)
    for var in ("MOCAPD_RUNTIME_DIR", "RUNTIME_DIRECTORY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "operator"))
    assert control.client_socket_paths() == [tmp_path / "operator" / "mocapd" / "control.sock", service]
    with pytest.raises(DeviceNotAvailable, match="run-mocapd"):  # names every place it looked
        send_command("status")
    fan = fanout()
    srv = start_control(fan, service)
    try:
        assert send_command("estop")["estop"] is True and fan.latch.tripped
        # a runtime folder named on purpose is the only place looked at: a --clear meant for
        # one's own daemon must never reach the service
        monkeypatch.setenv("MOCAPD_RUNTIME_DIR", str(tmp_path / "mine"))
        assert control.client_socket_paths() == [tmp_path / "mine" / "control.sock"]
        with pytest.raises(DeviceNotAvailable, match="mine"):
            send_command("clear")
        assert fan.latch.tripped
    finally:
        srv.stop()


def input_sink(tmp_path, name="maestro"):
    """A Maestro sink on loop:// with an ``exists`` e-stop input, ticked by hand (a fake clock)."""
    cfg = OutputConfig(kind="maestro", name=name, port="loop://", estop_input=str(tmp_path / "ESTOP"),
                       channels=channels("maestro", 2))
    return HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))


def wire(sink) -> bytes:
    ser = sink.driver.link.serial
    return ser.read(ser.in_waiting) if ser is not None else b""


def test_a_clear_does_not_take_while_an_estop_input_is_active(tmp_path, capsys):
    """`mocapd estop --clear` with the e-stop input still active cleared the latch: Set Speed and
    targets went out for up to 5 ticks until the (50 ms) input poll tripped it again. The clear
    is refused, the reply says the e-stop is still latched and why, and nothing reaches the device."""
    (tmp_path / "ESTOP").touch()
    s = input_sink(tmp_path)
    other = HardwareSink(OutputConfig(kind="maestro", name="arm", port="loop://", channels=channels("maestro", 2)),
                         make_driver(OutputConfig(kind="maestro", port="loop://", channels=channels("maestro", 2))),
                         Retargeter(channels("maestro", 2)))
    fan = SinkFanout([s, other])
    srv = start_control(fan, tmp_path / "c.sock")
    try:
        t = 0.0
        for _ in range(20):
            for k in fan.sinks:
                k.submit(make_pose(np.zeros((24, 3))))
                k._tick(t)
            t += 0.01
        assert fan.estopped and "ESTOP" in fan.latch.reason
        wire(s), wire(other)  # the safe-off of each
        r = send_command("clear", tmp_path / "c.sock")
        assert r["ok"] and r["estop"] is True and r["cleared"] is False
        assert str(tmp_path / "ESTOP") in r["reason"] and "still active" in r["reason"]
        assert fan.estopped and fan.clear_estop() is False
        # the verb says so: exit status 1 (it exited 0), the reason on stderr
        assert cli_main(["estop", "--socket", str(tmp_path / "c.sock"), "--clear"]) == 1
        err = capsys.readouterr().err
        assert "clear refused" in err and str(tmp_path / "ESTOP") in err and fan.estopped
        (said,) = [ln for ln in err.splitlines() if ln.startswith("mocapd estop:")]
        assert said.count("clear refused") == 1, said  # (the latch's reason said it a second time)
        for _ in range(10):  # no sink leaves its e-stop: not even the one without an input
            for k in fan.sinks:
                k.submit(make_pose(np.zeros((24, 3))))
                k._tick(t)
            t += 0.01
            assert wire(s) == b"" and wire(other) == b""
        # the input released: the clear takes, Set Speed (enable) then targets go out again
        (tmp_path / "ESTOP").unlink()
        assert cli_main(["estop", "--socket", str(tmp_path / "c.sock"), "--clear"]) == 0
        assert "refused" not in capsys.readouterr().err and not fan.estopped
        r = send_command("clear", tmp_path / "c.sock")
        assert r["estop"] is False and r["cleared"] is True and r["reason"] == ""
        s.submit(make_pose(np.zeros((24, 3))))
        s._tick(t)
        out = wire(s)
        assert out[:1] == b"\x87" and b"\x84" in out
    finally:
        srv.stop()
        for k in fan.sinks:
            k.driver.close()


def test_a_sink_reads_its_estop_input_before_leaving_its_estop(tmp_path):
    """The latch cleared by any path (here directly) while the input is active: the sink reads the
    input at once, not at its next 50 ms poll, so no enable and no command goes out in between."""
    (tmp_path / "ESTOP").touch()
    s = input_sink(tmp_path)
    try:
        for k in range(20):
            s.submit(make_pose(np.zeros((24, 3))))
            s._tick(k * 0.01)
        assert s.latch.tripped and wire(s)[:1] == b"\x84"  # connected under the latch: safe-off
        s.latch.clear()
        for k in range(20, 30):  # 10 ms ticks: within one 50 ms poll period
            s.submit(make_pose(np.zeros((24, 3))))
            s._tick(k * 0.01)
            assert s.latch.tripped and wire(s) == b""
        assert s.sent == 0
    finally:
        s.driver.close()


def test_a_refused_clear_through_the_daemon_says_why(tmp_path):
    """The service's target (a pipeline proxy) has no latch of its own: the reason comes from the
    hardware sinks' stats (it was always ""), and the reply says the clear did not take."""
    s = input_sink(tmp_path)
    (tmp_path / "ESTOP").touch()
    fan = SinkFanout([s])
    s._tick(0.0)

    class Proxy:  # the shape of service._PipelineProxy: estopped, estop, clear_estop, stats
        @property
        def estopped(self):
            return fan.estopped

        def estop(self, latched=True):
            fan.estop(latched)

        def clear_estop(self):
            fan.clear_estop()

        def stats(self):
            return {"sinks": fan.stats()}

    px = Proxy()
    srv = start_control(px, tmp_path / "c.sock", on_clear=px.clear_estop)
    try:
        r = send_command("clear", tmp_path / "c.sock", timeout=5.0)
        assert r["estop"] is True and r["cleared"] is False
        assert str(tmp_path / "ESTOP") in r["reason"] and r["sinks"]["maestro"]["estop_reason"] == r["reason"]
    finally:
        srv.stop()
        s.driver.close()


def test_a_refused_clear_leaves_the_service_and_its_preview_latched():
    """The sinks refuse a clear while an e-stop input is active (the pipeline's clear_estop
    returns False): the service must not mark itself (and the preview page) clear."""
    from mocapd.daemon.service import Service

    class Pipe:
        def __init__(self, ok):
            self.ok = ok

        def clear_estop(self):
            return self.ok

    class Preview:
        def __init__(self):
            self.calls = []

        def set_estop(self, v):
            self.calls.append(v)

    svc = Service(None, exit_when_done=False)
    svc.estop_latched, svc.preview = True, Preview()
    svc.pipeline = Pipe(False)
    svc.clear_estop()
    assert svc.estop_latched is True and svc.preview.calls == []
    svc.pipeline = Pipe(True)
    svc.clear_estop()
    assert svc.estop_latched is False and svc.preview.calls == [False]
