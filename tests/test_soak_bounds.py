"""What a long run (days, SIGHUP reloads, clients coming and going) must not accumulate.

Found by ``bench/soak.py``: each test here failed before its fix.
"""

from __future__ import annotations

import socket
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from outputs_common import make_pose  # noqa: E402

from mocapd.daemon.config import OutputConfig  # noqa: E402
from mocapd.daemon.sinks import build_sinks  # noqa: E402


def _wait_for(cond, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def _stalled_client(port: int) -> socket.socket:
    """A WebSocket client that completes the opening handshake and then never reads again
    (answers no ping, no closing handshake)."""
    c = socket.create_connection(("127.0.0.1", port))
    c.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
    c.settimeout(2.0)
    buf = b""
    while b"\r\n\r\n" not in buf:
        buf += c.recv(1)  # (byte by byte: nothing after the response is taken off the socket)
    assert buf.startswith(b"HTTP/1.1 101")
    return c


def test_websocket_sink_with_a_stalled_client_stops_within_its_budget():
    """A reload stops the old WebSocket sink. A client that had stopped reading held the
    server's close for websockets' 10 s close timeout, past the sink's stop budget: the old
    server thread and its event loop (an epoll fd, a socket pair) were left behind on every
    reload, and the loop was never closed."""
    (s,) = build_sinks([OutputConfig(kind="websocket", tcp_port=0)])
    s.start()
    clients = []
    try:
        assert s.wait_ready()
        clients = [_stalled_client(s.port) for _ in range(2)]
        assert _wait_for(lambda: s.stats()["clients"] == 2)
        for i in range(40):  # more than IN_FLIGHT: each handler waits for pongs that never come
            s.submit(make_pose(np.zeros((24, 3)), seq=i))
            time.sleep(0.005)
        assert _wait_for(lambda: all(c["sent"] >= 8 for c in s.stats()["per_client"]))
        ws_thread, loop = s._ws_thread, s._loop
        t0 = time.monotonic()
        s.stop(1.0)
        took = time.monotonic() - t0
        assert not ws_thread.is_alive(), "the server thread outlived the sink's stop"
        assert _wait_for(loop.is_closed, 1.0), "the server's event loop was left open"
        assert took < 2.5
    finally:
        for c in clients:
            c.close()
        s.stop(1.0)

