"""``slowuart://NAME``: a serial port in front of a UART that drains slower than it is written.

What it models is what a POSIX tty shows of a slow adapter: the kernel's output queue
(``capacity`` bytes) in front of a line that sends ``bytes_per_s`` (baud / 10 for 8N1, or
what a throttling USB adapter manages), timed by a simulated ``clock``. ``out_waiting`` is
the queue (TIOCOUTQ), ``reset_output_buffer`` discards it (tcflush TCOFLUSH: what went out
stays out), a write that does not fit raises pyserial's write timeout (a full buffer for
``write_timeout``), ``stuck`` stops the line (an adapter that stopped draining, CTS held
low). ``received`` is every byte that went out, in order: what the device read.

A pseudo-terminal cannot stand in for this: Linux keeps no output count for a pty
(TIOCOUTQ always reads 0), so a pty never shows a backlog to skip on."""

from __future__ import annotations

import threading

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, SerialTimeoutException

DEVICES: dict[str, SlowUart] = {}


class SlowUart:
    def __init__(self, name: str, clock, bytes_per_s: float, capacity: int = 4096) -> None:
        self.clock, self.rate, self.capacity = clock, float(bytes_per_s), int(capacity)
        self.queue = bytearray()
        self.received = bytearray()
        self.stuck = False
        self.discarded = 0  # bytes dropped by reset_output_buffer
        # a tty's close waits for its queue to drain (closing_wait): set, close() waits for it
        self.close_gate: threading.Event | None = None
        self.flushed_at: list[int] = []  # len(received) at each reset_output_buffer
        self.queued_at_write: list[int] = []  # the queue ahead of each write
        self._t = clock()
        self._credit = 0.0  # bytes the line could have sent since the last one went
        DEVICES[name] = self

    def drain(self) -> None:
        """Move what the line sent since the last look from the queue to ``received``."""
        now = self.clock()
        dt, self._t = max(0.0, now - self._t), max(now, self._t)
        if self.stuck or not self.queue:
            self._credit = 0.0  # an idle or stopped line saves up nothing
            return
        self._credit += dt * self.rate
        n = min(int(self._credit), len(self.queue))
        self._credit -= n
        self.received += self.queue[:n]
        del self.queue[:n]
        if not self.queue:
            self._credit = 0.0

    def run_dry(self) -> None:
        """Let everything queued go out (the device reads it all)."""
        self.received += self.queue
        self.queue.clear()


class Serial(SerialBase):
    def open(self):
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        name = str(self._port).split("://", 1)[1]
        if name not in DEVICES:
            raise SerialException(f"slowuart: no device {name!r}")
        self.dev = DEVICES[name]
        self.is_open = True

    def close(self):
        if self.is_open and self.dev.close_gate is not None:
            self.dev.close_gate.wait()
        if self.is_open:
            # a tty closed with output pending waits for it to go out (its closing_wait, 30 s on
            # most adapters), then drops what a stopped line still holds
            if not self.dev.stuck:
                self.dev.run_dry()
            self.dev.queue.clear()
        self.is_open = False

    def _reconfigure_port(self):
        pass

    def _update_rts_state(self):
        pass

    def _update_dtr_state(self):
        pass

    def _update_break_state(self):
        pass

    @property
    def in_waiting(self):
        return 0

    def read(self, size=1):
        return b""

    def write(self, data):
        if not self.is_open:
            raise PortNotOpenError()
        d = self.dev
        d.drain()
        d.queued_at_write.append(len(d.queue))
        room = d.capacity - len(d.queue)
        d.queue += bytes(data)[:room]
        if len(data) > room:
            raise SerialTimeoutException("Write timeout")
        return len(data)

    @property
    def out_waiting(self):
        if not self.is_open:
            raise PortNotOpenError()
        self.dev.drain()
        return len(self.dev.queue)

    def reset_output_buffer(self):
        if not self.is_open:
            raise PortNotOpenError()
        d = self.dev
        d.drain()
        d.flushed_at.append(len(d.received))
        d.discarded += len(d.queue)
        d.queue.clear()

    def reset_input_buffer(self):
        pass
