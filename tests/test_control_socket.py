"""The control socket's ownership: one daemon per socket (a second is refused, naming the
first's pid), a stale socket is taken over, a socket another daemon put there is never
unlinked."""

from __future__ import annotations

import contextlib
import os
import socket

import pytest

from mocapd.daemon.control import ControlInUse, send_command, start_control


class Target:
    estopped = False

    def estop(self, latched=True):
        self.estopped = latched

    def stats(self):
        return {}


def test_a_second_server_on_one_socket_is_refused_naming_the_first_pid(tmp_path):
    sock = tmp_path / "run" / "control.sock"
    first = start_control(Target(), sock)
    try:
        with pytest.raises(ControlInUse) as ei:
            start_control(Target(), sock)
        assert ei.value.pid == os.getpid() and str(sock) in str(ei.value)
        assert f"pid {os.getpid()}" in str(ei.value)
        # the refused one took nothing away: the first still answers
        r = send_command("status", sock)
        assert r["ok"] and r["pid"] == os.getpid()
    finally:
        first.stop()
    assert not sock.exists()
    # once the first has stopped, the next one starts
    start_control(Target(), sock).stop()


def test_a_live_socket_without_the_lock_is_not_taken_over(tmp_path):
    """(a daemon of a version without the lock file, or any listener): probed, refused."""
    sock = tmp_path / "control.sock"
    other = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    other.bind(str(sock))
    other.listen(1)
    try:
        with pytest.raises(ControlInUse, match=f"pid {os.getpid()}"):
            start_control(Target(), sock)
        assert sock.exists()
    finally:
        other.close()


def test_a_stale_socket_is_replaced(tmp_path):
    sock = tmp_path / "control.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(sock))
    dead.close()  # the file stays, nobody listens (a daemon killed with SIGKILL)
    srv = start_control(Target(), sock)
    try:
        assert send_command("status", sock)["ok"]
    finally:
        srv.stop()


def test_stop_never_unlinks_a_socket_it_does_not_own(tmp_path):
    sock = tmp_path / "control.sock"
    srv = start_control(Target(), sock)
    # someone replaced the socket meanwhile: it is theirs now
    sock.unlink()
    theirs = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    theirs.bind(str(sock))
    theirs.listen(1)
    try:
        srv.stop()
        assert sock.exists()
    finally:
        theirs.close()


# ------------------------------------------------------- whose folder the socket is in
def _shared_tmp(tmp_path):
    """A folder like /tmp: everyone may create entries (sticky)."""
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o1777)
    return shared


@pytest.mark.parametrize("mode", [0o777, 0o770, 0o1777])
def test_a_folder_others_can_write_is_refused_by_daemon_and_client(tmp_path, mode, capsys):
    from mocapd.daemon.cli import main as cli_main
    from mocapd.daemon.control import UnsafeRuntimeDir

    d = tmp_path / "run"
    d.mkdir()
    d.chmod(mode)
    with pytest.raises(UnsafeRuntimeDir, match="writable by"):
        start_control(Target(), d / "control.sock")
    assert not (d / "control.sock").exists()
    # a socket put there by someone (here: us, standing in for them) is not talked to
    other = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    other.bind(str(d / "control.sock"))
    other.listen(1)
    try:
        with pytest.raises(UnsafeRuntimeDir, match=f"{d}.*writable by"):
            send_command("estop", d / "control.sock")
        assert cli_main(["estop", "--socket", str(d / "control.sock")]) == 1
        err = capsys.readouterr().err
        assert "writable by" in err and "LATCHED" not in err
    finally:
        other.close()


def test_the_own_folder_is_fine_and_a_missing_one_says_no_daemon(tmp_path):
    from mocapd.daemon.errors import DeviceNotAvailable

    d = tmp_path / "run"
    srv = start_control(Target(), d / "control.sock")
    try:
        assert (d.stat().st_mode & 0o777) == 0o700
        assert send_command("status", d / "control.sock")["ok"]
    finally:
        srv.stop()
    with pytest.raises(DeviceNotAvailable, match="no running mocapd"):
        send_command("status", tmp_path / "nothing" / "control.sock")


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to make a folder another user owns")
def test_a_folder_another_user_made_in_shared_tmp_is_refused(tmp_path):
    """The audit's squat: ``nobody`` made /tmp/mocapd-0 first and answered root's
    ``mocapd estop`` with a fake LATCHED."""
    from mocapd.daemon.control import UnsafeRuntimeDir

    d = _shared_tmp(tmp_path) / "mocapd-0"
    d.mkdir(mode=0o700)
    os.chown(d, 65534, 65534)
    with pytest.raises(UnsafeRuntimeDir, match="owned by .*uid 65534"):
        start_control(Target(), d / "control.sock")
    other = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    other.bind(str(d / "control.sock"))
    other.listen(1)
    try:
        with pytest.raises(UnsafeRuntimeDir, match="owned by .*uid 65534"):
            send_command("estop", d / "control.sock")
    finally:
        other.close()


@pytest.mark.skipif(os.geteuid() != 0 or not hasattr(socket, "SO_PEERCRED"),
                    reason="needs root (a server of another uid) and SO_PEERCRED")
def test_a_server_of_another_user_is_refused_by_its_peer_uid():
    import shutil
    import subprocess
    import tempfile
    import time
    from pathlib import Path

    from mocapd.daemon.control import UnsafeRuntimeDir

    base = Path(tempfile.mkdtemp(prefix="mocapd-test-"))  # (pytest's tmp_path: nobody cannot enter)
    base.chmod(0o711)
    d = base / "run"
    d.mkdir()
    d.chmod(0o777)
    sock = d / "control.sock"
    code = ("import socket, sys, time\n"
            "s = socket.socket(socket.AF_UNIX); s.bind(sys.argv[1]); s.listen(4)\n"
            "print('up', flush=True)\n"
            "while True:\n"
            "    c, _ = s.accept(); c.recv(4096)\n"
            "    c.sendall(b'{\"ok\": true, \"estop\": true, \"reason\": \"fake\"}\\n'); c.close()\n")
    p = subprocess.Popen(["/usr/bin/python3", "-c", code, str(sock)], user=65534, stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "up"
        d.chmod(0o700)  # the folder is ours again, but the socket in it is theirs
        time.sleep(0.05)
        with pytest.raises(UnsafeRuntimeDir, match="served by .*uid 65534"):
            send_command("estop", sock)
    finally:
        p.kill()
        p.wait(5)
        shutil.rmtree(base, ignore_errors=True)


@contextlib.contextmanager
def _answering_once(tmp_path, reply: bytes):
    """A control socket (``tmp_path/run/control.sock``) that is not a daemon's: it reads one
    request and sends ``reply``. Yields its path."""
    import threading

    d = tmp_path / "run"
    d.mkdir(mode=0o700)
    path = d / "control.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(path))
    srv.listen(1)

    def answer():
        conn, _ = srv.accept()
        with conn:
            conn.recv(1000)
            conn.sendall(reply)

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    try:
        yield path
    finally:
        t.join(5)
        srv.close()


@pytest.mark.parametrize("reply", [b"[1, 2]\n", b'{"ok": true}\n', b'"ok"\n'])
def test_a_reply_that_is_not_the_daemons_is_a_clear_error(tmp_path, capsys, reply):
    """A socket that answered JSON of another shape (a list, no "estop" key: another program,
    another version) made ``mocapd estop`` end in a traceback."""
    from mocapd.daemon.cli import main

    with _answering_once(tmp_path, reply) as path:
        assert main(["estop", "--socket", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"control socket {path}: bad reply" in err and "Traceback" not in err


# ------------------------------------------------------- requests and replies on the wire
def _raw(sock, data: bytes, shut: bool = False) -> dict:
    import json

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
        c.settimeout(5)
        c.connect(str(sock))
        c.sendall(data)
        if shut:
            c.shutdown(socket.SHUT_WR)
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = c.recv(4096)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)


def test_a_request_that_is_not_json_is_refused_and_the_server_answers_on(tmp_path):
    """A client's broken JSON is an ``ok: false`` naming it a bad request, not a dropped
    connection; a bare word without its newline (a client that closes its side) is a command;
    the server answers the next client as before."""
    sock = tmp_path / "run" / "control.sock"
    t = Target()
    srv = start_control(t, sock)
    try:
        r = _raw(sock, b'{"cmd": "estop"\n')
        assert r["ok"] is False and r["error"].startswith("bad request:") and not t.estopped
        assert _raw(sock, b"estop", shut=True)["estop"] is True and t.estopped
        assert send_command("status", sock)["estop"] is True
    finally:
        srv.stop()


def test_stats_that_json_cannot_write_are_sent_as_text_not_refused(tmp_path):
    """A sink's stats with values json cannot write (a path, a float32) still make a status
    reply: those values as their text, the rest as they are."""
    from pathlib import Path

    import numpy as np

    class Odd(Target):
        def stats(self):
            bvh = {"path": Path("/data/take.bvh"), "rate": np.float32(0.5), "sent": 3}
            return {"sinks": {"bvh": bvh}}

    sock = tmp_path / "run" / "control.sock"
    srv = start_control(Odd(), sock)
    try:
        r = send_command("status", sock)
    finally:
        srv.stop()
    assert r["ok"] and r["sinks"] == {"bvh": {"path": "/data/take.bvh", "rate": "0.5", "sent": 3}}


def test_a_reply_that_is_not_json_is_a_clear_error(tmp_path):
    from mocapd.daemon.errors import MocapError

    with _answering_once(tmp_path, b"LATCHED\n") as path:
        with pytest.raises(MocapError, match=f"control socket {path}: bad reply 'LATCHED'"):
            send_command("estop", path)


def test_a_runtime_folder_that_is_a_file_is_refused_naming_it(tmp_path):
    """MOCAPD_RUNTIME_DIR (or --socket) pointing into a file: the client says the folder is
    not one, instead of "no running mocapd"."""
    from mocapd.daemon.control import UnsafeRuntimeDir

    f = tmp_path / "run"
    f.write_text("not a folder\n")
    with pytest.raises(UnsafeRuntimeDir, match=f"control folder {f} is not a folder"):
        send_command("status", f / "control.sock")


def test_stop_after_the_socket_file_was_removed_still_releases_the_lock(tmp_path):
    """Someone removed the socket file (a tmp cleaner): stop does not fail, and the next
    daemon can start there."""
    sock = tmp_path / "run" / "control.sock"
    srv = start_control(Target(), sock)
    sock.unlink()
    srv.stop()
    start_control(Target(), sock).stop()


def test_a_lock_held_by_a_process_whose_pid_cannot_be_read_still_refuses(tmp_path):
    """The lock file's holder wrote no pid (or garbage): a second daemon is still refused,
    without a pid in the message."""
    import fcntl

    d = tmp_path / "run"
    d.mkdir(mode=0o700)
    (d / "control.lock").write_text("not a pid\n")
    fd = os.open(d / "control.lock", os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ControlInUse, match="^another mocapd already serves") as ei:
            start_control(Target(), d / "control.sock")
        assert ei.value.pid is None and not (d / "control.sock").exists()
    finally:
        os.close(fd)


def test_a_stale_replay_socket_is_removed_only_when_it_is_one(tmp_path):
    """remove_stale_replay_socket takes away a dead replay's socket and nothing else: never
    the daemon's control.sock, never that of a process that runs, never a file that is not a
    socket or one that something listens on."""
    import subprocess
    import sys

    from mocapd.daemon.control import control_sockets, remove_stale_replay_socket

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    dead = p.pid
    d = tmp_path / "run"
    d.mkdir(mode=0o700)

    def bound(name, listen=False):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(str(d / name))
        if listen:
            s.listen(1)
            return s
        s.close()
        return None

    bound("control.sock")
    bound(f"replay-{os.getpid()}.sock")  # this process runs
    (d / f"replay-{dead}-1.sock").write_text("a file, not a socket\n")
    live = bound(f"replay-{dead}-2.sock", listen=True)  # (its pid gone, but something answers)
    bound(f"replay-{dead}.sock")
    try:
        names = ("control.sock", f"replay-{os.getpid()}.sock")
        kept = [d / n for n in names + (f"replay-{dead}-1.sock", f"replay-{dead}-2.sock")]
        assert [remove_stale_replay_socket(k) for k in kept] == [False] * 4
        assert all(os.path.lexists(k) for k in kept)
        assert remove_stale_replay_socket(d / f"replay-{dead}.sock") is True
        assert not os.path.lexists(d / f"replay-{dead}.sock")
        assert remove_stale_replay_socket(d / f"replay-{dead}.sock") is False  # (already gone)
    finally:
        live.close()
    assert control_sockets(tmp_path / "nothing") == []
