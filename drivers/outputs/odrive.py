"""ODrive "CAN Simple" frames (11-bit id = node_id << 5 | cmd_id, little endian).

Source: ODrive docs/can-protocol.rst and tools/odrive-cansimple.dbc.
"""

from __future__ import annotations

import struct

SET_AXIS_STATE = 0x007
HEARTBEAT = 0x001
SET_INPUT_POS = 0x00C
AXIS_STATE_IDLE = 1
AXIS_STATE_CLOSED_LOOP = 8


def arbitration_id(node_id: int, cmd_id: int) -> int:
    if not 0 <= node_id < 64:
        raise ValueError(f"ODrive node id {node_id} out of 0..63")
    return (node_id << 5) | cmd_id


def _i16(x: float, scale: float) -> int:
    v = int(round(x / scale))
    return max(-32768, min(32767, v))


def set_input_pos(pos_turns: float, vel_ff: float = 0.0, torque_ff: float = 0.0) -> bytes:
    """Data of Set_Input_Pos: float32 turns, int16 vel_ff (x0.001), int16 torque_ff (x0.001)."""
    return struct.pack("<fhh", pos_turns, _i16(vel_ff, 0.001), _i16(torque_ff, 0.001))


def set_axis_state(state: int) -> bytes:
    return struct.pack("<I", state) + b"\x00\x00\x00\x00"
