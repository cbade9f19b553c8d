"""VMC protocol sender (OSC over UDP) for VSeeFace, Warudo, VirtualMotionCapture, EVMC4U...

One OSC bundle per pose, in this order (as SlimeVR and other senders do):

- ``/VMC/Ext/T ,f`` time in seconds: the pose's capture time since the first pose sent to
  that target (host, port) by this process, a reload's new sink going on where the last one
  was (:class:`VmcClock`) (a float32 of the monotonic clock, seconds since boot, would step by 15.6 or 23.4 ms
  at 60 fps after a day's uptime, and by 0 or 62.5 ms after 12 days); monotonic: where
  the poses' clock steps back (a camera restarted) it goes on one pose interval (at most
  ``MAX_T_STEP_NS``) after the last one sent;
- ``/VMC/Ext/OK ,iiii`` loaded=1, calibration state=3 (done), calibration
  mode=0 (normal), tracking (1 = tracking, 0 = lost) — the v2.7 form; older
  receivers read the first int only;
- ``/VMC/Ext/Root/Pos ,sfffffff "root" 0 0 0 0 0 0 1`` (the avatar root stays put);
- ``/VMC/Ext/Bone/Pos ,sfffffff <HumanBodyBones name> px py pz qx qy qz qw`` for
  each of the 22 SMPL joints that have a Unity bone (all but the two hand ends),
  local to the parent bone.

Basis change SMPL → Unity: SMPL is right-handed (y up, facing +z, the
person's left at +x); a Unity humanoid is left-handed (y up, facing +z, x to
its right, so its left at -x). The change is the mirror M = diag(-1, 1, 1):
positions ``(x, y, z) → (-x, y, z)`` and rotations ``R → M R M``, i.e.
quaternions ``(x, y, z, w) → (x, -y, -z, w)``. It is its own inverse and
keeps the parent/child composition, so local rotations convert one by one.
Both rest poses are the T-pose facing +z, so SMPL local rotations are the
humanoid's local rotations from its T-pose. Bone positions are the rest
offsets from the parent (scaled); Hips carries the pelvis position and the
global orientation. Poses in a camera frame are first turned to y up.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

import numpy as np

from mocapd.daemon.errors import DeviceNotAvailable, MocapError
from mocapd.daemon.sinks import EventSink
from mocapd.drivers.outputs.skeleton import rest_offsets, to_yup
from mocapd.fitting import rotations as rot

log = logging.getLogger(__name__)
DEFAULT_PORT = 39539
RESOLVE_EVERY_S = 30.0  # a host name is looked up again this often (its address may change)
#: the most /VMC/Ext/T moves on across a step back of the poses' clock (one pose interval, at most this)
MAX_T_STEP_NS = 100_000_000

# SMPL joint index -> Unity HumanBodyBones name
SMPL_TO_UNITY = {
    0: "Hips", 1: "LeftUpperLeg", 2: "RightUpperLeg", 3: "Spine", 4: "LeftLowerLeg", 5: "RightLowerLeg",
    6: "Chest", 7: "LeftFoot", 8: "RightFoot", 9: "UpperChest", 10: "LeftToes", 11: "RightToes",
    12: "Neck", 13: "LeftShoulder", 14: "RightShoulder", 15: "Head", 16: "LeftUpperArm",
    17: "RightUpperArm", 18: "LeftLowerArm", 19: "RightLowerArm", 20: "LeftHand", 21: "RightHand",
}
MIRROR = np.array([-1.0, 1.0, 1.0])


def smpl_quat_to_unity(q: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw in SMPL axes → Unity axes (mirror x): (x, -y, -z, w)."""
    return q * np.array([1.0, -1.0, -1.0, 1.0])


unity_quat_to_smpl = smpl_quat_to_unity  # the mirror is an involution


def vmc_bones(pose) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """[(bone name, position (3,) Unity metres, quaternion (4,) xyzw Unity)] for one BodyPose."""
    aa, J, _ = to_yup(pose)
    q = smpl_quat_to_unity(rot.rotvec_to_quat(aa))
    off = rest_offsets(aa, J, pose.scale) * pose.scale
    out = []
    for i, name in SMPL_TO_UNITY.items():
        pos = J[0] if i == 0 else off[i]
        out.append((name, pos * MIRROR, q[i]))
    return out


def build_bundle(pose, t_s: float, bones=None) -> bytes:
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder

    def msg(addr, *args):
        m = OscMessageBuilder(address=addr)
        for typ, v in args:
            m.add_arg(v, typ)
        return m.build()

    b = OscBundleBuilder(IMMEDIATELY)
    b.add_content(msg("/VMC/Ext/T", ("f", float(t_s))))
    tracking = 0 if pose.tracking == "lost" else 1
    b.add_content(msg("/VMC/Ext/OK", ("i", 1), ("i", 3), ("i", 0), ("i", tracking)))
    b.add_content(msg("/VMC/Ext/Root/Pos", ("s", "root"), *(("f", 0.0),) * 6, ("f", 1.0)))
    for name, p, q in (vmc_bones(pose) if bones is None else bones):
        b.add_content(msg("/VMC/Ext/Bone/Pos", ("s", name), *(("f", float(v)) for v in (*p, *q))))
    return b.build().dgram


def _udp_socket(family: int) -> socket.socket:
    """A UDP socket that may also send to a broadcast address (a LAN's x.y.z.255, for every
    receiver on it): without SO_BROADCAST the kernel refuses those with EACCES."""
    sock = socket.socket(family, socket.SOCK_DGRAM)
    if family == socket.AF_INET:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    return sock


class VmcClock:
    """/VMC/Ext/T of one target: seconds since the first pose sent there, monotonic. One per
    (host, port) for the process (:meth:`for_target`): a reload (SIGHUP) builds a new sink,
    whose T began at 0 again, and VMC receivers take it for a monotonic clock; the new sink for
    the same target goes on from this one. Where the poses' clock steps back (a camera
    restarted) T goes on one pose interval (at most ``MAX_T_STEP_NS``) after the last one."""

    _by_target: dict[tuple, VmcClock] = {}
    _registry_lock = threading.Lock()

    def __init__(self, addr: tuple) -> None:
        self.addr = addr
        self._lock = threading.Lock()  # (an old sink still sending while its successor starts)
        self._t0_ns: int | None = None  # T counts from the first pose sent
        self._last_ns = 0  # the latest pose time sent
        self._step_ns = 0  # the latest interval between poses sent (where T goes on after a step back)

    @classmethod
    def for_target(cls, addr: tuple) -> VmcClock:
        with cls._registry_lock:
            return cls._by_target.setdefault(tuple(addr), cls(tuple(addr)))

    def t_s(self, ts: int) -> float:
        """T for a pose captured at ``ts`` (ns)."""
        with self._lock:
            if self._t0_ns is None:
                self._t0_ns = ts
            elif ts < self._last_ns:
                # the poses' clock went back (a camera restarted, a clock reset): receivers take
                # /VMC/Ext/T for a monotonic clock, so it goes on one pose interval after the last
                step = min(self._step_ns or MAX_T_STEP_NS, MAX_T_STEP_NS)
                log.info("vmc %s:%d: pose times went back %.3f s (a camera's clock); /VMC/Ext/T goes on "
                         "from %.3f s", *self.addr, (self._last_ns - ts) * 1e-9,
                         (self._last_ns - self._t0_ns + step) * 1e-9)
                self._t0_ns += ts - self._last_ns - step
            elif ts > self._last_ns:
                self._step_ns = ts - self._last_ns
            self._last_ns = ts
            return (ts - self._t0_ns) * 1e-9


class VmcSink(EventSink):
    """Sends one VMC bundle per pose to ``host:udp_port`` (default 127.0.0.1:39539)."""

    kind = "vmc"

    def __init__(self, cfg) -> None:
        super().__init__(cfg.sink_name, cfg.queue)
        self.addr = (cfg.host, cfg.udp_port or DEFAULT_PORT)
        self.sock: socket.socket | None = None
        self.skipped_nonfinite = 0
        self.bytes_sent = 0
        self.clock = VmcClock.for_target(self.addr)  # /VMC/Ext/T, carried across reloads
        self.send_errors = 0  # bundles the network refused (no route: the Wi-Fi is down, ...)
        self._failing: str | None = None  # the refusal being reported (logged once, not per pose)
        self._unsent = 0  # bundles refused since the last one that went out
        self._dest: tuple | None = None  # the resolved socket address sent to
        self._resolved_at = 0.0

    def _resolve(self) -> tuple[int, tuple]:
        """(address family, socket address) of ``host:udp_port``: looked up here, at the open
        and every RESOLVE_EVERY_S, not by every ``sendto`` (a name, e.g. an mDNS ``.local``
        one, was resolved for every pose, in the sink's thread). A name with an IPv4 address
        is sent to there (VMC receivers listen on IPv4; ``localhost`` may list ::1 first); an
        IPv6-only one, or an IPv6 literal, over IPv6."""
        host, port = self.addr
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as e:
            raise DeviceNotAvailable(f"vmc {host}:{port}: cannot resolve the host ({e})") from e
        v4 = [i for i in infos if i[0] == socket.AF_INET]
        family, _, _, _, dest = (v4 or infos)[0]
        self._resolved_at = time.monotonic()
        return family, dest

    def _open(self) -> None:
        try:
            import pythonosc  # noqa: F401
        except ImportError as e:
            raise DeviceNotAvailable("python-osc is not installed") from e
        family, self._dest = self._resolve()
        self.sock = _udp_socket(family)

    def _refresh_address(self) -> None:
        """The name looked up again (RESOLVE_EVERY_S); a new address of another family reopens
        the socket; a failed lookup keeps sending to the address it had."""
        try:
            family, dest = self._resolve()
        except DeviceNotAvailable as e:
            self._resolved_at = time.monotonic()
            log.warning("%s; still sending to %s", e, self._dest[0])
            return
        if dest != self._dest:
            log.info("vmc %s:%d: now at %s", *self.addr, dest[0])
            if family != self.sock.family:
                self.sock.close()
                self.sock = _udp_socket(family)
            self._dest = dest

    def _handle(self, pose) -> None:
        if not pose.is_finite() or not np.isfinite(pose.joints_m).all():
            self.skipped_nonfinite += 1  # receivers throw on NaN bones: send nothing for this frame
            return
        bones = vmc_bones(pose)
        with np.errstate(over="ignore", invalid="ignore"):
            f32 = np.array([np.r_[p, q] for _, p, q in bones], np.float32)
        if not np.isfinite(f32).all():  # OSC floats are 32-bit: a value beyond their range is
            self.skipped_nonfinite += 1  # no bone either (pythonosc raised OverflowError on it)
            return
        data = build_bundle(pose, self.clock.t_s(int(pose.timestamp_ns)), bones)
        if time.monotonic() - self._resolved_at >= RESOLVE_EVERY_S:
            self._refresh_address()
        try:
            self.sock.sendto(data, self._dest)
        except OSError as e:
            # no route to the receiver (its network went away), ...: UDP has no connection to
            # reopen, each pose is the retry; logged when the refusal starts or changes
            self.send_errors += 1
            self._unsent += 1
            if str(e) != self._failing:
                self._failing = str(e)
                log.warning("vmc %s:%d: cannot send (%s); each pose is tried again", *self.addr, e)
            raise MocapError(f"vmc {self.addr[0]}:{self.addr[1]}: cannot send: {e}") from e
        if self._failing is not None:
            log.info("vmc %s:%d: sending again (%d poses not sent)", *self.addr, self._unsent)
            self._failing, self._unsent = None, 0
        self.bytes_sent += len(data)

    def _close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def stats(self) -> dict:
        return {**super().stats(), "target": f"{self.addr[0]}:{self.addr[1]}", "bytes_sent": self.bytes_sent,
                "skipped_nonfinite": self.skipped_nonfinite, "send_errors": self.send_errors}
