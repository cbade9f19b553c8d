"""Single-slot "latest value" mailboxes that link the pipeline's stage threads.

A :class:`Mailbox` holds at most one value. ``put`` replaces an unread value
(the stale one is dropped and counted), so a slow consumer always gets the
freshest value and latency stays bounded. In ``lossless`` mode (offline
replay with ``--fast``) ``put`` waits until the slot is free instead, so every
value is processed, in order, and results do not depend on thread timing.

:class:`KeyedMailbox` is the same with one slot per key (one per camera)
behind one condition, so a consumer can wait on all producers at once.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Generic, TypeVar

T = TypeVar("T")


class Closed(Exception):
    """The mailbox was closed (``put`` after ``close``)."""


class _Closable:
    """Name, lossless flag, one condition and the closed state shared by both mailboxes."""

    def __init__(self, name: str, lossless: bool):
        self.name = name
        self.lossless = lossless
        self._cond = threading.Condition(threading.Lock())
        self._closed = False

    def close(self) -> None:
        """Wake every waiter; later ``put`` raises Closed, ``get`` drains then returns empty."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        with self._cond:
            return self._closed

    @property
    def drained(self) -> bool:
        """Closed and empty: the consumer can stop."""
        with self._cond:
            return self._closed and self._empty()

    def _empty(self) -> bool:  # called with the lock held
        raise NotImplementedError

    def _wait_for_room(self, full, timeout: float | None) -> bool:
        """A lossless ``put``'s wait (lock held) until ``full()`` is false: False when ``timeout``
        passed first; raises :class:`Closed` when the mailbox closed meanwhile."""
        room = self._cond.wait_for(lambda: not full() or self._closed, timeout)
        if self._closed:
            raise Closed(self.name)
        return room


class Mailbox(_Closable, Generic[T]):
    """One slot, latest value wins (or backpressure when ``lossless``).

    ``put(v)`` never blocks unless ``lossless``; ``get(timeout)`` returns the
    value or ``None`` on timeout or once closed and empty.
    """

    def __init__(self, name: str = "", lossless: bool = False):
        super().__init__(name, lossless)
        self._value: T | None = None
        self._full = False
        self.puts = 0
        self.gets = 0
        self.drops = 0

    def put(self, value: T, timeout: float | None = None) -> bool:
        """Hand a value over. Returns False when it replaced an unread value
        (a drop) or, in lossless mode, when the slot stayed full for ``timeout``.
        Raises :class:`Closed` after :meth:`close`."""
        with self._cond:
            if self._closed:
                raise Closed(self.name)
            if self.lossless and self._full and not self._wait_for_room(lambda: self._full, timeout):
                return False
            dropped = self._full
            if dropped:
                self.drops += 1
            self._value, self._full = value, True
            self.puts += 1
            self._cond.notify_all()
            return not dropped

    def get(self, timeout: float | None = None) -> T | None:
        """The latest value (emptying the slot), or None on timeout / closed."""
        with self._cond:
            if not self._full:
                if self._closed:
                    return None
                self._cond.wait_for(lambda: self._full or self._closed, timeout)
                if not self._full:
                    return None
            v, self._value, self._full = self._value, None, False
            self.gets += 1
            self._cond.notify_all()
            return v

    def consume(self, poll_s: float) -> Iterator[T]:
        """Each value as it comes, until the mailbox is drained (closed and empty): a stage
        thread's loop over its input (``for item in box.consume(_POLL_S)``), ``poll_s`` a wait
        (:meth:`close` ends one at once)."""
        while True:
            v = self.get(poll_s)
            if v is not None:
                yield v
            elif self.drained:
                return

    def _empty(self) -> bool:
        return not self._full

    def stats(self) -> dict:
        with self._cond:
            return {"puts": self.puts, "gets": self.gets, "drops": self.drops}


class KeyedMailbox(_Closable, Generic[T]):
    """One latest-value slot per key behind one condition.

    ``get_all(timeout)`` returns every filled slot (in key insertion order)
    and empties them; an empty dict on timeout or once closed and empty.
    """

    def __init__(self, name: str = "", lossless: bool = False):
        super().__init__(name, lossless)
        self._slots: dict[str, T] = {}
        self.drops: dict[str, int] = {}
        self.puts = 0

    def put(self, key: str, value: T, timeout: float | None = None) -> bool:
        with self._cond:
            if self._closed:
                raise Closed(self.name)
            if self.lossless and key in self._slots and not self._wait_for_room(lambda: key in self._slots, timeout):
                return False
            dropped = key in self._slots
            if dropped:
                self.drops[key] = self.drops.get(key, 0) + 1
            self._slots[key] = value
            self.puts += 1
            self._cond.notify_all()
            return not dropped

    def get_all(self, timeout: float | None = None) -> dict[str, T]:
        with self._cond:
            if not self._slots and not self._closed:
                self._cond.wait_for(lambda: bool(self._slots) or self._closed, timeout)
            out, self._slots = self._slots, {}
            if out:
                self._cond.notify_all()
            return out

    def _empty(self) -> bool:
        return not self._slots

    def total_drops(self) -> int:
        with self._cond:
            return sum(self.drops.values())
