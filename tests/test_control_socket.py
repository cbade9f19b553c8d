"""The control socket's ownership: one daemon per socket (a second is refused, naming the
first's pid), a stale socket is taken over, a socket another daemon put there is never
unlinked."""

from __future__ import annotations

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


@pytest.mark.parametrize("reply", [b"[1, 2]\n", b'{"ok": true}\n', b'"ok"\n'])
def test_a_reply_that_is_not_the_daemons_is_a_clear_error(tmp_path, capsys, reply):
    """A socket that answered JSON of another shape (a list, no "estop" key: another program,
    another version) made ``mocapd estop`` end in a traceback."""
    import threading

    from mocapd.daemon.cli import main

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
        assert main(["estop", "--socket", str(path)]) == 2
    finally:
        t.join(5)
        srv.close()
    err = capsys.readouterr().err
    assert f"control socket {path}: bad reply" in err and "Traceback" not in err
