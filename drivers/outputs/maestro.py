"""Pololu Maestro serial commands (compact and Pololu protocols, Set Multiple Targets).

Targets are in quarter-microseconds; 0 means "stop sending pulses" (the servo
goes limp). Command bytes have the MSB set, data bytes carry 7 bits each.
Source: Pololu Maestro user's guide, "Serial Servo Commands".
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

SET_TARGET = 0x84
SET_SPEED = 0x87
SET_MULTIPLE_TARGETS = 0x9F  # Mini Maestro 12/18/24 only
GET_POSITION = 0x90  # reply: position low 8 bits, high 8 bits (quarter-us; 0 = no pulses)
GET_ERRORS = 0xA1  # reply: the error register, low 8 bits then high 8 bits; reading it clears it
POLOLU_START = 0xAA
# the error register's bits (user's guide, "Errors")
ERROR_BITS = {0: "serial signal error", 1: "serial overrun error", 2: "serial RX buffer full",
              3: "serial CRC error", 4: "serial protocol error", 5: "serial timeout error",
              6: "script stack error", 7: "script call stack error", 8: "script program counter error"}
MAX_QUARTER_US = 0x3FFF  # 14 bits
MIN_QUARTER_US = 256  # 64 us: the smallest pulse a channel's Min setting takes; a position target is never 0


def _lohi(v: int) -> tuple[int, int]:
    v = int(v)
    if not 0 <= v <= MAX_QUARTER_US:
        raise ValueError(f"value {v} out of the 14-bit range")
    return v & 0x7F, (v >> 7) & 0x7F


def _chan(ch: int) -> int:
    if not 0 <= ch < 128:
        raise ValueError(f"channel {ch} out of range")
    return int(ch)


def us_to_quarter(us) -> np.ndarray:
    """Microseconds → quarter-microsecond integers (rounded)."""
    return np.rint(np.asarray(us, dtype=np.float64) * 4.0).astype(np.int64)


def set_target_compact(channel: int, quarter_us: int) -> bytes:
    lo, hi = _lohi(quarter_us)
    return bytes([SET_TARGET, _chan(channel), lo, hi])


def set_target_pololu(device: int, channel: int, quarter_us: int) -> bytes:
    lo, hi = _lohi(quarter_us)
    return bytes([POLOLU_START, device & 0x7F, SET_TARGET & 0x7F, _chan(channel), lo, hi])


def set_speed(channel: int, speed: int) -> bytes:
    lo, hi = _lohi(speed)
    return bytes([SET_SPEED, _chan(channel), lo, hi])


def get_position(channel: int, protocol: str = "compact", device: int = 12) -> bytes:
    """Get Position of one channel (compact ``90 ch``; Pololu ``AA dev 10 ch``; mini_multi is a
    compact-protocol form)."""
    if protocol == "pololu":
        return bytes([POLOLU_START, device & 0x7F, GET_POSITION & 0x7F, _chan(channel)])
    return bytes([GET_POSITION, _chan(channel)])


def get_errors(protocol: str = "compact", device: int = 12) -> bytes:
    """Get Errors (compact ``A1``; Pololu ``AA dev 21``; mini_multi is a compact-protocol form)."""
    if protocol == "pololu":
        return bytes([POLOLU_START, device & 0x7F, GET_ERRORS & 0x7F])
    return bytes([GET_ERRORS])


def describe_errors(bits: int) -> str:
    """The names of the error register's set bits (an unknown one by its number)."""
    return ", ".join(ERROR_BITS.get(b, f"error bit {b}") for b in range(16) if bits >> b & 1)


def set_multiple_targets(first_channel: int, quarter_us: Sequence[int]) -> bytes:
    out = bytearray([SET_MULTIPLE_TARGETS, len(quarter_us), _chan(first_channel)])
    for q in quarter_us:
        out += bytes(_lohi(q))
    return bytes(out)


def encode_targets(protocol: str, channels: Sequence[int], quarter_us: Sequence[int], device: int = 12) -> bytes:
    """One frame setting every channel. ``mini_multi`` groups runs of consecutive channels."""
    pairs = sorted(zip((int(c) for c in channels), (int(q) for q in quarter_us), strict=True))
    if protocol == "compact":
        return b"".join(set_target_compact(c, q) for c, q in pairs)
    if protocol == "pololu":
        return b"".join(set_target_pololu(device, c, q) for c, q in pairs)
    if protocol == "mini_multi":
        out = bytearray()
        i = 0
        while i < len(pairs):
            j = i
            while j + 1 < len(pairs) and pairs[j + 1][0] == pairs[j][0] + 1:
                j += 1
            out += set_multiple_targets(pairs[i][0], [q for _, q in pairs[i:j + 1]])
            i = j + 1
        return bytes(out)
    raise ValueError(f"unknown maestro protocol {protocol!r}")
