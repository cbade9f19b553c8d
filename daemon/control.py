"""Local control of a running daemon: e-stop (and the person followed) over a Unix socket, and SIGUSR1.

The daemon (``mocapd.daemon.service``) calls :func:`start_control` with its
:class:`~mocapd.daemon.sinks.SinkFanout` once the sinks exist, and
:func:`install_estop_signal` from the main thread. Then:

- ``kill -USR1 <pid>`` latches the e-stop (the handler only sets a flag);
- ``mocapd estop`` / ``mocapd estop --clear`` / ``mocapd estop --status``
  talk to the socket ``<runtime dir>/control.sock``;
- ``mocapd person --next`` / ``--reacquire`` / ``mocapd person`` (several people in
  view) ask the pipeline to follow someone else, or to choose again by the start rule, and
  say whom it follows.

Runtime dir: ``$MOCAPD_RUNTIME_DIR``, else ``$RUNTIME_DIRECTORY`` (systemd
``RuntimeDirectory=``), else ``$XDG_RUNTIME_DIR/mocapd``, else
``/tmp/mocapd-<uid>``; created 0700, the socket is 0600 (only the daemon's
user can stop or clear). A folder that another user owns or that others can write is refused
by the daemon and by the client (:func:`check_runtime_dir`): in a shared ``/tmp`` anyone can
make ``/tmp/mocapd-<uid>`` first and answer ``mocapd estop`` themselves. One daemon per socket
(``control.lock`` beside it, flock'd): a second is refused (:class:`ControlInUse`).

Wire format: the client sends one line of JSON ``{"cmd": "estop" | "clear" |
"status"}`` or ``{"cmd": "person", "action": "next" | "reacquire"}`` and reads one line
of JSON back: ``{"ok": true, "estop": bool, "reason": str, "trips": int, "sinks":
{...stats...}}`` (and ``"person"``: the pipeline's ``stats()["person"]``, where it has one:
``check`` bool and ``off`` (why not), ``followed`` [x, y, z] world metres or null, ``views``,
``pending``, ``requests``, ``switches``, ``sets_checked`` (sets of two or more calibrated views, the
only ones a request is taken on), ``last`` {id, action, result: switched | kept |
reacquired | nobody, message, followed}) or ``{"ok": false, "error": str}``. The
reply to a clear also has ``"cleared": bool``: a clear does not take while an e-stop input
(``estop_input``) is active; then ``estop`` stays true and ``reason`` says which input. The
reply to a person request also has ``"requested": {"id": int, "action": str}``: the
pipeline takes it at its next frame set and decides over the sets after (a ``next`` within
``PERSON_SWITCH_S``); its outcome is ``person.last`` once ``last.id`` is that id (a later
``id`` there: it was replaced by a later request). A daemon without a person check (one
camera, no calibrated rig) refuses it (``ok: false``, the reason).
"""

from __future__ import annotations

import fcntl
import itertools
import json
import logging
import os
import re
import signal
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path

from mocapd.daemon.errors import DeviceNotAvailable, MocapError

log = logging.getLogger(__name__)
SOCKET_NAME = "control.sock"
# the daemon's metrics address as it listens (`[metrics] port = 0`: any free port), beside its
# socket, for `mocapd status`
METRICS_URL_NAME = "metrics.url"
# held (flock) by the daemon that serves the socket beside it, for its whole life; holds its pid
LOCK_NAME = "control.lock"
# a `mocapd replay` driving hardware serves e-stop / clear / status at replay-<pid>.sock (a
# second one of the same process: replay-<pid>-<n>.sock) in the same runtime folder; it takes
# no control.lock (it is no daemon: one daemon per folder still holds), `mocapd estop` reaches
# it beside the daemon
REPLAY_SOCKET_RE = re.compile(r"replay-(\d+)(?:-\d+)?\.sock")
_replay_sockets = itertools.count()
# how long a reply waits for the main loop to apply an e-stop or a clear (the client waits 2 s)
SETTLE_S = 1.5
# {"cmd": "person", "action": ...}: what the pipeline's person check can be asked
# (Pipeline.request_person)
PERSON_ACTIONS = ("next", "reacquire")


def runtime_dir() -> Path:
    for var in ("MOCAPD_RUNTIME_DIR", "RUNTIME_DIRECTORY"):
        if os.environ.get(var):
            return Path(os.environ[var].split(":")[0])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "mocapd"
    return Path(f"/tmp/mocapd-{os.getuid()}")


def socket_path(rdir: str | Path | None = None) -> Path:
    return Path(rdir) / SOCKET_NAME if rdir is not None else runtime_dir() / SOCKET_NAME


# the shipped unit's RuntimeDirectory=mocapd: where the service listens, whoever asks
SERVICE_SOCKET = Path("/run/mocapd") / SOCKET_NAME


def replay_socket_path(rdir: str | Path | None = None) -> Path:
    """Where this process's next replay serves its control socket: ``replay-<pid>.sock`` in the
    runtime folder (``replay-<pid>-<n>.sock`` for a later one of the same process)."""
    n = next(_replay_sockets)
    name = f"replay-{os.getpid()}.sock" if n == 0 else f"replay-{os.getpid()}-{n}.sock"
    return Path(rdir if rdir is not None else runtime_dir()) / name


def client_socket_paths() -> list[Path]:
    """Where a client looks for a running daemon, in order: this environment's runtime folder
    (a daemon started from this shell), then the system service's (an operator's shell has
    neither RUNTIME_DIRECTORY nor the service's XDG_RUNTIME_DIR). A folder named on purpose
    ($MOCAPD_RUNTIME_DIR, $RUNTIME_DIRECTORY) is the only place: an e-stop --clear meant for
    one's own daemon must never reach the service."""
    own = socket_path()
    named = any(os.environ.get(v) for v in ("MOCAPD_RUNTIME_DIR", "RUNTIME_DIRECTORY"))
    return [own] + ([SERVICE_SOCKET] if SERVICE_SOCKET != own and not named else [])


class ControlRefused(DeviceNotAvailable):
    """The daemon must not run with this control socket (a fault of the set-up, not a device
    that may come back): the service refuses to start."""


class UnsafeRuntimeDir(ControlRefused):
    """The runtime folder is owned by another user or writable by others: whoever can write
    there can replace the socket and answer ``mocapd estop`` with a fake "LATCHED"."""


def _user(uid: int) -> str:
    try:
        import pwd

        return f"{pwd.getpwuid(uid).pw_name} (uid {uid})"
    except (ImportError, KeyError):
        return f"uid {uid}"


def _root_controlled(d: Path) -> bool:
    """``d`` is a folder only root can create entries in (``/run``, ``/var/run``): a folder
    placed in it was placed by root or with its leave (systemd's RuntimeDirectory=)."""
    try:
        st = os.stat(d)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == 0 and not st.st_mode & 0o022


def check_runtime_dir(d: Path, client: bool = False) -> os.stat_result:
    """Refuse (:class:`UnsafeRuntimeDir`) a control folder someone else could write to.

    The daemon's folder must be its own user's and writable by nobody else (no group or other
    write bit). A client (``mocapd estop``) also trusts a folder owned by root, or placed in a
    folder only root can write (the system service's ``/run/mocapd``, owned by its user), but
    never one that someone else made in a shared folder like ``/tmp`` (``/tmp/mocapd-<uid>``
    is a predictable name)."""
    uid = os.geteuid()
    why = None
    try:
        lst = os.lstat(d)
        st = os.stat(d)
    except OSError as e:
        raise UnsafeRuntimeDir(f"control folder {d}: {e.strerror}") from e
    if stat.S_ISLNK(lst.st_mode) and lst.st_uid not in (uid, 0):
        why = f"is a symbolic link owned by {_user(lst.st_uid)}"
    elif not stat.S_ISDIR(st.st_mode):
        why = "is not a folder"
    elif st.st_mode & 0o022:
        who = "everyone" if st.st_mode & 0o002 else "its group"
        why = f"is writable by {who} (mode {stat.S_IMODE(st.st_mode):04o})"
    elif st.st_uid != uid and not (client and (st.st_uid == 0 or _root_controlled(d.parent))):
        why = f"is owned by {_user(st.st_uid)}, not {_user(uid)}"
    if why is not None:
        raise UnsafeRuntimeDir(
            f"control folder {d} {why}: someone else could replace the control socket there; "
            f"refusing to use it (make it {_user(uid).split(' ')[0]}'s with mode 0700, or set "
            f"MOCAPD_RUNTIME_DIR)")
    return st


class ControlInUse(ControlRefused):
    """Another live daemon serves this control socket: this one must not run beside it (the
    operator's ``mocapd estop`` would reach only one of them)."""

    def __init__(self, path: Path, pid: int | None):
        self.path, self.pid = path, pid
        who = f"another mocapd (pid {pid})" if pid else "another mocapd"
        super().__init__(f"{who} already serves the control socket {path}: refusing to start a second "
                         f"daemon there (mocapd estop could not stop both); stop it or give this one "
                         f"its own MOCAPD_RUNTIME_DIR")


def _exists(p: Path) -> bool:
    try:
        return p.exists()
    except OSError:  # a folder this user may not look into: nothing of its own there
        return False


class ControlServer:
    """Serves e-stop / clear / status on a Unix stream socket (own thread).

    ``target`` is a :class:`~mocapd.daemon.sinks.SinkFanout` or anything with
    ``estop(latched=True)``, ``clear_estop()`` (or ``estop(latched=False)``),
    ``estopped`` and ``stats()`` (the daemon's Pipeline), and for ``person`` requests
    ``request_person(action) -> {"id", "action"}`` (raising MocapError when it cannot).
    ``on_estop`` / ``on_clear``, when given, are called instead (e.g. the service's own
    request flags); they run in the control thread and must not block.
    """

    def __init__(self, target, path: str | Path | None = None,
                 status_extra: Callable[[], dict] | None = None,
                 on_estop: Callable[[], None] | None = None,
                 on_clear: Callable[[], None] | None = None, lock: bool = True) -> None:
        self.fanout = target
        self.lock = lock  # take control.lock beside the socket (a daemon); a replay's takes none
        self.path = Path(path) if path is not None else socket_path()
        self.status_extra = status_extra
        self.on_estop, self.on_clear = on_estop, on_clear
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock_fd: int | None = None
        self._bound: tuple[int, int] | None = None  # (st_dev, st_ino) of the socket this server bound

    def start(self) -> ControlServer:
        """Bind and serve. Raises :class:`ControlInUse` when another live daemon serves this
        socket (or holds its lock), DeviceNotAvailable when it cannot be served (folder not
        writable, path too long)."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            check_runtime_dir(self.path.parent)
            if self.lock:
                self._lock_fd = _take_lock(self.path.parent / LOCK_NAME, self.path)
            s = None
            try:
                if os.path.lexists(self.path):
                    state, pid = _probe(self.path)
                    if state == "alive":  # (a daemon of a version without the lock)
                        raise ControlInUse(self.path, pid)
                    self.path.unlink()  # a dead daemon's: nobody listens, and we hold the lock
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                old = os.umask(0o177)
                try:
                    s.bind(str(self.path))
                finally:
                    os.umask(old)
                st = os.lstat(self.path)
                self._bound = (st.st_dev, st.st_ino)
            except BaseException:
                if s is not None:  # (a bind that failed: a path too long, a folder gone)
                    s.close()
                self._release_lock()
                raise
        except OSError as e:
            raise DeviceNotAvailable(f"control socket {self.path}: {e}") from e
        s.listen(4)
        s.settimeout(0.25)
        self._sock = s
        self._thread = threading.Thread(target=self._serve, name="control", daemon=True)
        self._thread.start()
        log.info("control socket %s", self.path)
        return self

    def _release_lock(self) -> None:
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            os.close(fd)  # (the file stays: unlinking a lock file races the next taker)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            with conn:
                conn.settimeout(1.0)
                try:
                    line = _readline(conn)
                    reply = self.handle(line)
                except Exception as e:  # a bad request or a failing callback must not end the server
                    log.warning("control socket: %s", e)
                    reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                try:
                    conn.sendall((json.dumps(reply) + "\n").encode())
                except OSError:
                    pass

    def handle(self, line: str) -> dict:
        try:
            msg = json.loads(line) if line.strip().startswith("{") else {"cmd": line.strip()}
        except json.JSONDecodeError as e:
            return {"ok": False, "error": f"bad request: {e}"}
        cmd = msg.get("cmd")
        t = self.fanout
        requested = None
        if cmd == "person":
            action = msg.get("action")
            if action not in PERSON_ACTIONS:
                return {"ok": False, "error": f"person: action {action!r}: one of {', '.join(PERSON_ACTIONS)}"}
            ask = getattr(t, "request_person", None)
            if ask is None:
                return {"ok": False, "error": "person: this daemon cannot switch the person it follows"}
            try:
                requested = ask(action)
            except MocapError as e:
                return {"ok": False, "error": str(e)}
            log.info("person %s requested by control socket (request %s)", action, requested.get("id"))
        elif cmd == "estop":
            if self.on_estop is not None:
                self.on_estop()
                self._settle(t, True)
            else:
                t.estop(latched=True)
            log.warning("e-stop latched by control socket")
        elif cmd == "clear":
            if self.on_clear is not None:
                self.on_clear()
                self._settle(t, False)
            elif hasattr(t, "clear_estop"):
                t.clear_estop()
            else:
                t.estop(latched=False)
        elif cmd != "status":
            return {"ok": False, "error": f"unknown command {cmd!r} (estop, clear, status, person)"}
        latch = getattr(t, "latch", None)
        st = t.stats() if hasattr(t, "stats") else {}
        sinks = st.get("sinks", st) if isinstance(st, dict) else {}
        estop = bool(getattr(t, "estopped", latch.tripped if latch else False))
        out = {"ok": True, "pid": os.getpid(), "estop": estop, "reason": _reason(latch, sinks) if estop else "",
               "trips": latch.trips if latch else 0, "sinks": _jsonable(sinks)}
        if isinstance(st, dict) and isinstance(st.get("person"), dict):
            out["person"] = _jsonable(st["person"])
        if requested is not None:
            out["requested"] = _jsonable(requested)
        if cmd == "clear":
            out["cleared"] = not estop
            if estop:  # an e-stop input still active: the clear did not take
                out["reason"] = out["reason"] or "still latched"
                log.warning("e-stop clear by control socket refused: %s", out["reason"])
            else:
                log.warning("e-stop cleared by control socket")
        if self.status_extra is not None:
            out.update(self.status_extra())
        return out

    @staticmethod
    def _settle(t, want: bool, timeout_s: float = SETTLE_S) -> None:
        """Wait (bounded) until the daemon has applied a request its main loop carries out
        (``on_estop`` / ``on_clear`` only ask), so the reply says the state that now holds,
        not the one before. A clear that does not take (an e-stop input still active) is
        answered with the latched state after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while bool(getattr(t, "estopped", want)) != want and time.monotonic() < end:
            time.sleep(0.01)

    def stop(self) -> None:
        self._stop.set()
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(2.0)
        # only the socket this server bound: never one another daemon put there since
        bound, self._bound = self._bound, None
        try:
            st = os.lstat(self.path)
            if bound is not None and (st.st_dev, st.st_ino) == bound:
                self.path.unlink()
        except OSError:
            pass
        self._release_lock()


def _reason(latch, sinks) -> str:
    """Why the e-stop is latched: the latch's reason, else (a target without one, the service's
    pipeline proxy) the first hardware sink's ``estop_reason``."""
    if latch is not None and latch.reason:
        return latch.reason
    for st in sinks.values() if isinstance(sinks, dict) else ():
        if isinstance(st, dict) and st.get("estop_reason"):
            return str(st["estop_reason"])
    return ""


def _jsonable(x):
    try:
        json.dumps(x)
        return x
    except (TypeError, ValueError):
        return json.loads(json.dumps(x, default=str))


def _readline(conn: socket.socket, limit: int = 65536) -> str:
    buf = b""
    while b"\n" not in buf and len(buf) < limit:
        chunk = conn.recv(4096)
        if not chunk:
            break
        buf += chunk
    return buf.split(b"\n", 1)[0].decode("utf-8", "replace")


def _peer_pid(s: socket.socket) -> int | None:
    """The pid of the process at the other end of a connected Unix socket (Linux SO_PEERCRED)."""
    cred = _peer_cred(s)
    return cred[0] if cred and cred[0] > 0 else None


def _peer_cred(s: socket.socket) -> tuple[int, int, int] | None:
    """(pid, uid, gid) of the peer of a connected Unix socket, None where the platform has no
    SO_PEERCRED."""
    opt = getattr(socket, "SO_PEERCRED", None)
    if opt is None:
        return None
    try:
        return struct.unpack("3i", s.getsockopt(socket.SOL_SOCKET, opt, struct.calcsize("3i")))
    except OSError:
        return None


def _probe(path: Path) -> tuple[str, int | None]:
    """("alive", pid or None) when something listens at ``path``; ("stale", None) when nobody
    does (connection refused) or nothing is there. Anything else (a timeout: a busy daemon's
    full backlog) counts as alive: a socket is never taken away on a guess."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(str(path))
        return "alive", _peer_pid(s)
    except (ConnectionRefusedError, FileNotFoundError):
        return "stale", None
    except OSError:
        return "alive", None
    finally:
        s.close()


def _take_lock(lock: Path, sock: Path) -> int:
    """Take the control lock beside the socket (flock, non-blocking) and write our pid into it;
    raise ControlInUse naming the holder's pid when another process holds it. The kernel drops
    the lock when its holder dies, so a crashed daemon never blocks the next one."""
    fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            pid = int(os.pread(fd, 32, 0).decode().strip() or 0) or None
        except (OSError, ValueError):
            pid = None
        os.close(fd)
        raise ControlInUse(sock, pid) from None
    except OSError:
        os.close(fd)
        raise
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def start_control(target, path: str | Path | None = None, status_extra=None, on_estop=None,
                  on_clear=None, lock: bool = True) -> ControlServer:
    """What the daemon calls once its sinks exist; ``.stop()`` the result at shutdown.

    Raises :class:`ControlInUse` when another daemon already serves that socket (``lock=False``,
    a replay's own socket: only when something listens there)."""
    return ControlServer(target, path, status_extra, on_estop, on_clear, lock).start()


def install_estop_signal(fanout, signum: int = signal.SIGUSR1) -> Callable[[], None]:
    """SIGUSR1 latches the e-stop. Main thread only. Returns a function restoring the old handler.

    The handler only trips the lock-free latch (attribute writes), which the
    sink threads poll every tick. (The daemon's service handles SIGUSR1 in its
    own signal capture and calls ``Pipeline.estop``; this is for other hosts.)"""
    latch = fanout.latch

    def _handler(_sig, _frame):
        latch.trip("SIGUSR1")

    old = signal.signal(signum, _handler)
    return lambda: signal.signal(signum, old)


def ask_daemon(verb: str, cmd: str, path: str | Path | None = None, **fields) -> dict | None:
    """:func:`send_command` for a CLI verb: the daemon's reply when it took the command, else
    None with what went wrong on stderr as ``mocapd <verb>: ...`` (no daemon there, or its
    refusal)."""
    import sys

    try:
        reply = send_command(cmd, path, **fields)
    except DeviceNotAvailable as e:
        print(f"mocapd {verb}: {e}", file=sys.stderr)
        return None
    if not reply.get("ok"):
        print(f"mocapd {verb}: daemon refused: {reply.get('error')}", file=sys.stderr)
        return None
    return reply


def control_sockets(folder: Path) -> list[Path]:
    """The control sockets in a runtime folder: the daemon's ``control.sock`` (where there is
    one), then each replay's ``replay-<pid>.sock``, by pid."""
    out = [folder / SOCKET_NAME] if _exists(folder / SOCKET_NAME) else []
    try:
        names = os.listdir(folder)
    except OSError:  # no folder, or one this user may not look into
        names = []
    reps = [(int(m.group(1)), n) for n in names if (m := REPLAY_SOCKET_RE.fullmatch(n))]
    return out + [folder / n for _, n in sorted(reps)]


def estop_targets(clear: bool = False) -> tuple[list[Path], list[Path]]:
    """The control sockets ``mocapd estop`` talks to (without ``--socket``), and those a clear
    leaves alone. An e-stop (or ``--status``) goes to every socket of every folder of
    :func:`client_socket_paths` (the daemon's and each replay's: whatever drives hardware
    here must stop); a clear only to those of the first folder that has any (one's own before
    the system service's, as a daemon is found: a clear meant for one's own daemon or replay
    must not lift the service's e-stop)."""
    found = [control_sockets(p.parent) for p in client_socket_paths()]
    if not clear:
        return [p for f in found for p in f], []
    first = next((i for i, f in enumerate(found) if f), len(found))
    return (found[first] if first < len(found) else []), [p for f in found[first + 1:] for p in f]


def replay_pid(path: Path) -> int | None:
    """The pid a replay's socket is named by (``replay-<pid>.sock``), None for another name."""
    m = REPLAY_SOCKET_RE.fullmatch(Path(path).name)
    return int(m.group(1)) if m else None


def remove_stale_replay_socket(path: Path) -> bool:
    """Remove a replay's socket that nobody listens on and whose process is gone (a replay
    killed outright leaves it behind); True when it was removed. A daemon's ``control.sock``
    is never removed here (its next daemon replaces it, under its lock)."""
    pid = replay_pid(path)
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
        return False  # that process runs: not ours to take its socket away
    except ProcessLookupError:
        pass
    except OSError:  # (another user's process: it runs)
        return False
    try:
        st = os.lstat(path)
        if not stat.S_ISSOCK(st.st_mode) or _probe(path)[0] != "stale":
            return False
        now = os.lstat(path)
        if (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
            return False
        path.unlink()
    except OSError:
        return False
    return True


def is_stale(e: BaseException) -> bool:
    """A :func:`send_command` failure that means nobody serves that socket any more (nothing
    there, connection refused), not one that could not be reached."""
    return isinstance(e, DeviceNotAvailable) and isinstance(e.__cause__, (FileNotFoundError, ConnectionRefusedError))


def send_all(cmd: str, paths: list[Path], timeout: float = 2.0) -> list[tuple[Path, dict | None, MocapError | None]]:
    """:func:`send_command` to every socket of ``paths`` at once (one thread each: a slow one
    does not hold up the others' e-stop); (path, reply, None) or (path, None, the error), in
    the order of ``paths``."""
    out: list = [None] * len(paths)

    def one(i: int, p: Path) -> None:
        try:
            out[i] = (p, send_command(cmd, p, timeout=timeout), None)
        except MocapError as e:
            out[i] = (p, None, e)
        except Exception as e:  # noqa: BLE001 - every socket gets its answer or its error
            out[i] = (p, None, MocapError(f"control socket {p}: {type(e).__name__}: {e}"))

    ts = [threading.Thread(target=one, args=(i, p), daemon=True) for i, p in enumerate(paths)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(timeout + 5.0)
    return [r if r is not None else (p, None, MocapError(f"control socket {p}: no answer"))
            for p, r in zip(paths, out, strict=True)]


def send_command(cmd: str, path: str | Path | None = None, timeout: float = 2.0, **fields) -> dict:
    """Send one command (and its ``fields``: ``action=`` for ``person``) to a running daemon;
    raises DeviceNotAvailable when none listens,
    :class:`UnsafeRuntimeDir` when the socket's folder or its server is not to be trusted
    (see :func:`check_runtime_dir`; the server's uid by SO_PEERCRED where there is one).
    Without ``path``: the first of :func:`client_socket_paths` that exists."""
    if path is None:
        tried = client_socket_paths()
        path = next((c for c in tried if _exists(c)), None)
        if path is None:
            raise DeviceNotAvailable("no running mocapd at " + " or ".join(map(str, tried))
                                     + " (--socket names another)")
    p = Path(path)
    try:
        folder = check_runtime_dir(p.parent, client=True)
    except UnsafeRuntimeDir as e:
        if not _exists(p.parent):  # (nothing there at all: say so, as before)
            raise DeviceNotAvailable(f"no running mocapd at {p} (no folder {p.parent})") from e
        raise
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    try:
        s.connect(str(p))
        cred = _peer_cred(s)
        if cred is not None and cred[1] not in (os.geteuid(), 0, folder.st_uid):
            raise UnsafeRuntimeDir(f"control socket {p} is served by {_user(cred[1])} (pid {cred[0]}), "
                                   f"not by {_user(folder.st_uid)} who owns its folder: not a mocapd to "
                                   f"trust; refusing to talk to it")
        s.sendall((json.dumps({**fields, "cmd": cmd}) + "\n").encode())
        line = _readline(s)
    except (FileNotFoundError, ConnectionRefusedError) as e:
        raise DeviceNotAvailable(f"no running mocapd at {p} ({e.strerror})") from e
    except OSError as e:
        raise DeviceNotAvailable(f"control socket {p}: {e}") from e
    finally:
        s.close()
    try:
        reply = json.loads(line)
    except json.JSONDecodeError as e:
        raise MocapError(f"control socket {p}: bad reply {line!r}") from e
    # the daemon's shape (handle()): a refusal {"ok": false, ...}, else the e-stop state too
    if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool) or (
            reply["ok"] and not isinstance(reply.get("estop"), bool)):
        raise MocapError(f"control socket {p}: bad reply {line!r} (not a mocapd control reply)")
    return reply
