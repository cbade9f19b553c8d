"""Config-driven retargeting: SMPL local joint rotations → per-channel commands.

Each :class:`~mocapd.daemon.config.ChannelConfig` names an SMPL joint, the
angle of that joint's *local* rotation (relative to its parent, as in
``BodyPose.pose_aa``) that drives it, and the affine map to the command::

    angle   = one of  euler_{x,y,z}  (intrinsic Euler in ``euler_order``)
                      twist          (swing-twist: twist angle about ``axis``)
                      swing_{x,y,z}  (component of the swing's rotation vector)
                      axis           (rotation vector projected on ``axis``)
    command = offset + gain * sign * angle          (command units: us/deg/rad/turns)

The result is *raw*: it may lie outside the limits or be NaN when the pose is.
``euler_*`` and ``twist`` angles wrap at ±π; ``period`` (command units per turn) lets the
safety layer unwrap them against the previous command, so a turn past ±180° stays
continuous. ``swing_*`` and ``axis`` are components of a rotation vector, not angles with a
period: they are left as they are (period 0). The safety layer (:mod:`mocapd.drivers.outputs.safety`) clamps and slews it.
No rig needs code: a new robot is a new config.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mocapd.fitting import rotations as rot
from mocapd.fitting.types import SMPL_JOINTS

# command units per radian when a channel gives no gain
NATURAL_GAIN = {
    "deg": 180.0 / math.pi,
    "rad": 1.0,
    "turns": 1.0 / (2.0 * math.pi),
    "us": 2000.0 / math.pi,  # 180-degree hobby servo: 500..2500 us over pi rad
}
_XYZ = {"x": 0, "y": 1, "z": 2}


def channel_gain(ch) -> float:
    """The channel's gain in command units per radian (its own, or the unit's natural one)."""
    return float(ch.gain) if ch.gain is not None else NATURAL_GAIN[ch.unit]


class Retargeter:
    """Maps a (24, 3) local axis-angle pose to (C,) commands for C channels.

    Vectorised per angle kind, so a 24-channel rig costs a few numpy calls.
    Attributes ``neutral``, ``lo``, ``hi``, ``max_speed``, ``period`` are (C,) arrays that
    the safety layer takes.
    """

    def __init__(self, channels: Sequence) -> None:
        if not channels:
            raise ValueError("a retargeter needs at least one channel")
        self.channels = list(channels)
        self.names = [c.name for c in self.channels]
        self.joint_idx = np.array([SMPL_JOINTS.index(c.joint) for c in self.channels])
        self.scale = np.array([c.sign * channel_gain(c) for c in self.channels])
        self.offset = np.array([c.offset for c in self.channels], dtype=np.float64)
        self.neutral = np.array([c.neutral for c in self.channels], dtype=np.float64)
        self.lo = np.array([c.min for c in self.channels], dtype=np.float64)
        self.hi = np.array([c.max for c in self.channels], dtype=np.float64)
        self.max_speed = np.array([c.max_speed for c in self.channels], dtype=np.float64)
        # command units per turn of an angle that wraps at +-pi (euler, twist); 0: not an angle
        self.period = np.array([abs(s) * 2.0 * math.pi if c.angle.startswith("euler_") or c.angle == "twist"
                                else 0.0 for s, c in zip(self.scale, self.channels, strict=True)])
        axes = np.array([c.axis for c in self.channels], dtype=np.float64)
        self.axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        # group channels by how their angle is computed
        self._euler: dict[str, list[tuple[int, int]]] = {}  # order -> [(channel, component)]
        self._twist: list[int] = []
        self._swing: list[tuple[int, int]] = []
        self._axis: list[int] = []
        for i, c in enumerate(self.channels):
            if c.angle.startswith("euler_"):
                comp = c.euler_order.index(c.angle[-1]) if c.angle[-1] in c.euler_order else None
                if comp is None or len(set(c.euler_order)) != 3:
                    raise ValueError(f"channel {c.name!r}: euler_order {c.euler_order!r} must name x, y, z once each")
                self._euler.setdefault(c.euler_order, []).append((i, comp))
            elif c.angle == "twist":
                self._twist.append(i)
            elif c.angle.startswith("swing_"):
                self._swing.append((i, _XYZ[c.angle[-1]]))
            else:
                self._axis.append(i)

    def __len__(self) -> int:
        return len(self.channels)

    def angles(self, pose_aa: np.ndarray) -> np.ndarray:
        """(24, 3) local axis-angle → (C,) channel angles in radians (NaN in → NaN out)."""
        aa = np.asarray(pose_aa, dtype=np.float64).reshape(24, 3)
        out = np.full(len(self.channels), np.nan)
        aa_c = aa[self.joint_idx]  # (C, 3)
        with np.errstate(invalid="ignore", over="ignore"):
            if self._euler:
                R = rot.rotvec_to_rotmat(aa_c)  # (C, 3, 3)
            for order, items in self._euler.items():
                idx = np.array([i for i, _ in items])
                comp = np.array([k for _, k in items])
                e = rot.rotmat_to_euler(R[idx], order)
                out[idx] = e[np.arange(len(idx)), comp]
            if self._twist or self._swing:
                idx = np.array(self._twist + [i for i, _ in self._swing])
                twist, swing_aa = _swing_twist_rotvec(aa_c[idx], self.axes[idx])
                nt = len(self._twist)
                out[idx[:nt]] = twist[:nt]
                if self._swing:
                    comp = np.array([k for _, k in self._swing])
                    out[idx[nt:]] = swing_aa[nt:][np.arange(len(comp)), comp]
            if self._axis:
                idx = np.array(self._axis)
                out[idx] = np.sum(aa_c[idx] * self.axes[idx], axis=1)
        # a NaN anywhere in a joint's input must not turn into a finite number
        bad = ~np.isfinite(aa_c).all(axis=1)
        out[bad] = np.nan
        return out

    def commands(self, pose_aa: np.ndarray) -> np.ndarray:
        """(24, 3) local axis-angle → (C,) raw commands (unclamped; NaN when the pose is)."""
        with np.errstate(invalid="ignore", over="ignore"):
            return self.offset + self.scale * self.angles(pose_aa)


def _swing_twist_rotvec(aa: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Swing-twist of axis-angle rotations (N, 3) about unit axes (N, 3), in quaternion space.

    Same split as :func:`mocapd.fitting.rotations.swing_twist` (R = swing @ twist,
    twist angle in (-pi, pi]) without the matrix round trip (5x faster, which
    matters at 100 Hz per rig). Returns (twist angle (N,), swing rotation vector (N, 3)).
    """
    q = rot.rotvec_to_quat(aa)
    q = np.where(q[:, 3:4] < 0, -q, q)  # same rotation with w >= 0 (angles beyond pi give w < 0)
    p = np.sum(q[:, :3] * axis, axis=1)
    w = q[:, 3]
    n = np.hypot(p, w)
    degenerate = n < 1e-12  # the rotation turns the axis by pi: twist undefined, reported as 0
    nn = np.where(degenerate, 1.0, n)
    tw = np.concatenate([axis * (p / nn)[:, None], (w / nn)[:, None]], axis=1)
    tw[degenerate] = (0.0, 0.0, 0.0, 1.0)
    angle = np.where(degenerate, 0.0, 2.0 * np.arctan2(p, w))
    angle = np.where(angle <= -np.pi, angle + 2 * np.pi, angle)
    swing = rot.quat_multiply(q, rot.quat_conjugate(tw))
    return angle, rot.quat_to_rotvec(swing)
