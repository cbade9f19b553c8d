"""sd_notify(3) without libsystemd: datagrams to ``$NOTIFY_SOCKET``.

A path starting with ``@`` is a Linux abstract socket. When ``NOTIFY_SOCKET``
is unset (not under systemd) every call is a no-op that sends nothing.
The watchdog interval is half of ``WATCHDOG_USEC`` (when ``WATCHDOG_PID``,
if set, is this process).
"""

from __future__ import annotations

import logging
import os
import re
import socket
import time

log = logging.getLogger(__name__)


def one_line(text: str) -> str:
    """A STATUS= text on one line: the datagram's assignments are newline-separated, so a newline
    in it (an output's name, a refused reload's problem quoting a file) ended the status and sent
    the rest as assignments of their own. Each line break, with the spaces around it, becomes one space."""
    return re.sub(r"\s*[\r\n]+\s*", " ", text).strip()


class Notifier:
    """Send sd_notify state lines. ``env`` defaults to ``os.environ``."""

    def __init__(self, env: dict | None = None):
        env = os.environ if env is None else env
        path = env.get("NOTIFY_SOCKET") or None
        self._addr: str | None = None
        self._sock: socket.socket | None = None
        if path:
            self._addr = "\0" + path[1:] if path.startswith("@") else path
        self._watchdog_s: float | None = None
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        if usec and (not pid or pid == str(os.getpid())):
            try:
                self._watchdog_s = int(usec) / 1e6 / 2.0
            except ValueError:
                log.warning("ignoring malformed WATCHDOG_USEC=%r", usec)
        self.sent: list[str] = []  # for logs and tests: every message sent

    @property
    def enabled(self) -> bool:
        return self._addr is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """Seconds between WATCHDOG=1 pings (half of WATCHDOG_USEC), or None."""
        return self._watchdog_s if self.enabled else None

    def send(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; False if not under systemd or it failed."""
        if not self._addr:
            return False
        msg = "\n".join(lines)
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(msg.encode("utf-8"), self._addr)
        except OSError as e:
            log.warning("sd_notify to %r failed: %s", self._addr, e)
            return False
        self.sent.append(msg)
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.send("READY=1", *([f"STATUS={one_line(status)}"] if status else []))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={one_line(text)}")

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.send("STOPPING=1", *([f"STATUS={one_line(status)}"] if status else []))

    def reloading(self) -> bool:
        # Type=notify-reload wants MONOTONIC_USEC with RELOADING=1
        return self.send("RELOADING=1", f"MONOTONIC_USEC={time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
