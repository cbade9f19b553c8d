"""Lynxmotion SSC-32 / SSC-32U ASCII group moves.

``#<ch>P<pulse_us>[S<speed>]...[T<time_ms>]\\r``: one T at the end of a line
makes all servos of the line arrive together. Source: SSC-32U user guide.
"""

from __future__ import annotations

from collections.abc import Sequence

MIN_PULSE_US, MAX_PULSE_US = 500, 2500  # the servo pulse range; P0 is pulses off


def group_move(channels: Sequence[int], pulses_us: Sequence[int], time_ms: int | None = None) -> bytes:
    parts = []
    for ch, p in sorted(zip(channels, pulses_us, strict=True)):
        if not 0 <= int(ch) <= 31:
            raise ValueError(f"SSC-32 channel {ch} out of 0..31")
        parts.append(f"#{int(ch)}P{int(p)}")
    line = "".join(parts) + (f"T{int(time_ms)}" if time_ms else "") + "\r"
    return line.encode("ascii")


def servos_off(channels: Sequence[int]) -> bytes:
    """Stop the pulses of the given channels: ``#<ch>P0`` cancels the move and releases the servo
    (RobotShop support for the SSC-32U; also works on the SSC-32)."""
    return ("".join(f"#{int(ch)}P0" for ch in sorted(channels)) + "\r").encode("ascii")


# ESC: the SSC-32 cancels the command it is reading (SSC-32 / SSC-32U manuals); sent before a
# safe-off that follows a command cut short, which it would otherwise read as the rest of it
CANCEL = b"\x1b"
