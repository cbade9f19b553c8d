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
