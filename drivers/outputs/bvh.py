"""BVH of the SMPL skeleton (opens in Blender, MotionBuilder, ...).

Hierarchy: the 24 SMPL joints under their SMPL names, ROOT ``pelvis``; the
five leaves (feet, head, hands) end in an ``End Site`` 5 cm on along their
bone. Offsets are the median rest offsets of the first 30 poses (scaled,
metres; y up as SMPL), see :class:`BvhWriter`. Channels: the root has ``Xposition Yposition Zposition
Zrotation Xrotation Yrotation``, every other joint ``Zrotation Xrotation
Yrotation``; a joint's local rotation is R = Rz(a) @ Rx(b) @ Ry(c) (intrinsic
ZXY, angles in degrees, as BVH readers apply them), each joint's angles the set
nearest the frame before (the first frame: nearest the rest pose), so the channels
are continuous curves: no 360° wrap, and a knee bent past 90° (X, the middle angle)
reads (0, 120, 0), not (180, 60, 180). The root position is the
posed pelvis position, the root OFFSET is 0.

Frames are evenly spaced: each pose goes to the slot of a fixed time grid nearest its
timestamp, the slots of a gap interpolated (:class:`BvhWriter`). Written as it goes (after
the first 30 frames): the header's ``Frames:`` field is fixed-width and patched on every
flush, so a crash leaves a readable file. A write the disk refuses (full) keeps the take: the
file is cut back to its last whole frame, the frames wait in memory (up to ``MAX_BUFFERED``;
beyond, the oldest are counted as ``lost``) and the write is tried again every ``RETRY_S``
(the refusal and the recovery logged once each), as the AMASS sink does.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from pathlib import Path

import numpy as np

from mocapd.daemon.errors import RecordingError
from mocapd.daemon.sinks import EventSink
from mocapd.drivers.outputs.skeleton import LEAVES, rest_offsets, to_yup
from mocapd.drivers.outputs.takes import drop_oldest, take_path
from mocapd.drivers.outputs.timegrid import GridResampler, grid_spacing, interpolate_rotvecs
from mocapd.fitting import rotations as rot
from mocapd.fitting.types import SMPL_JOINTS, SMPL_PARENTS

log = logging.getLogger(__name__)
ORDER = "zxy"
_FRAMES_W = 10
END_SITE_M = 0.05
RETRY_S = 1.0  # a write the disk refused (full) is tried again this often
MAX_BUFFERED = 36_000  # frames held in memory while the disk refuses them (10 min at 60 fps, ~27 MB)


def hierarchy(offsets_m: np.ndarray) -> str:
    """The HIERARCHY section for (24, 3) rest offsets (row 0 ignored: root OFFSET 0)."""
    children = {i: [j for j in range(24) if SMPL_PARENTS[j] == i] for i in range(24)}
    lines = ["HIERARCHY"]

    def f(v):
        return " ".join(f"{x:.6f}" for x in v)

    def emit(i: int, depth: int) -> None:
        ind = "\t" * depth
        if i == 0:
            lines.append(f"ROOT {SMPL_JOINTS[i]}")
        else:
            lines.append(f"{ind}JOINT {SMPL_JOINTS[i]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}\tOFFSET {f(np.zeros(3) if i == 0 else offsets_m[i])}")
        if i == 0:
            lines.append(f"{ind}\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{ind}\tCHANNELS 3 Zrotation Xrotation Yrotation")
        for c in children[i]:
            emit(c, depth + 1)
        if i in LEAVES:
            d = offsets_m[i]
            n = np.linalg.norm(d)
            end = d / n * END_SITE_M if n > 1e-9 else np.array([0.0, END_SITE_M, 0.0])
            lines.append(f"{ind}\tEnd Site")
            lines.append(f"{ind}\t{{")
            lines.append(f"{ind}\t\tOFFSET {f(end)}")
            lines.append(f"{ind}\t}}")
        lines.append(f"{ind}}}")

    emit(0, 0)
    return "\n".join(lines) + "\n"


def hierarchy_order() -> list[int]:
    """Joint indices in the order their channels appear in a MOTION line (depth first)."""
    out: list[int] = []

    def walk(i):
        out.append(i)
        for j in range(24):
            if SMPL_PARENTS[j] == i:
                walk(j)

    walk(0)
    return out


def motion_angles(pose_aa: np.ndarray, prev_deg: np.ndarray | None = None) -> np.ndarray:
    """(24, 3) ZXY angles in degrees of each joint's local rotation, the set nearest
    ``prev_deg`` (the frame before; None: nearest the rest pose), so each channel follows
    on from frame to frame (no 360° wrap, no flip through the middle angle's ±90°)."""
    e = rot.rotmat_to_euler(rot.rotvec_to_rotmat(pose_aa), ORDER)  # (24, 3): z, x, y
    ref = np.zeros_like(e) if prev_deg is None else np.radians(prev_deg)
    return np.degrees(rot.euler_nearest(e, ref, ORDER))


def motion_line(pose_aa: np.ndarray, root_pos_m: np.ndarray, angles_deg: np.ndarray | None = None) -> str:
    """One MOTION line; ``angles_deg`` (24, 3): the ZXY angles to write (default
    :func:`motion_angles` of ``pose_aa``)."""
    e = motion_angles(pose_aa) if angles_deg is None else angles_deg
    vals = list(root_pos_m)
    for i in hierarchy_order():
        vals += list(e[i])
    return " ".join(f"{v:.6f}" for v in vals) + "\n"


class BvhWriter:
    """Streaming BVH writer; ``write(pose)``, ``flush()``, ``close()``.

    BVH has one skeleton per file, so bone lengths must be fixed. A streaming
    fit settles its shape over the first frames, so the first ``settle``
    frames are held back and the skeleton is their median rest offsets
    (scale included); then they and every later frame are written as they
    come. Rotations and the root trajectory are exact in every frame; if the
    fit's scale or shape keeps changing after that, joint positions differ
    from the fit by exactly that change.

    BVH frames are evenly spaced (``Frame Time``), poses are not: a live
    pipeline drops frames it cannot fit in time. So every pose goes to the
    slot of a fixed time grid nearest its timestamp (:mod:`timegrid`: spacing
    ``1 / fps``, or from the first poses); slots a gap skipped are filled by
    interpolating between the poses around it (``filled``); a pose that falls
    in an already written slot is left out (``merged``: a pose rate above
    ``fps``); after a long silence the grid restarts at the next pose.

    The file is written unbuffered, a frame line as it comes. A write the disk refuses (full)
    cuts the file back to its last whole frame and keeps the frames in memory (``buffered``;
    beyond ``MAX_BUFFERED`` the oldest are ``lost``), tried again every ``RETRY_S``: the
    ``Frames:`` field always counts the whole frames in the file.
    """

    def __init__(self, path: str | Path, fps: float | None = None, settle: int = 30, frame_period=None) -> None:
        self.path = Path(path)
        self.fps = fps
        self._frame_period = frame_period  # () -> the cameras' frame period (s) or None: the grid without fps
        self.settle = max(1, int(settle))
        self.frames = 0  # frames of the take (in the file, or in memory while the disk refuses them)
        self.skipped = 0  # non-finite poses
        self.filled = 0  # slots of a gap, interpolated
        self.lost = 0  # frames dropped from memory while the disk refused them (beyond MAX_BUFFERED)
        self._f: int | None = None  # the file's descriptor (unbuffered: what is written is on disk or refused)
        self._head: bytes | None = None  # the header, until it is on disk
        self._buf: list[bytes] = []  # frame lines not on disk yet
        self._good = 0  # bytes of the file known whole
        self._on_disk = 0  # frames in the file
        self._failing = False  # the last write was refused: tried again at _retry_at
        self._retry_at = 0.0
        self._pending: list[tuple[int, np.ndarray, np.ndarray]] = []  # (t_ns, pose_aa, joints) until the skeleton is set
        self._offsets: list[np.ndarray] = []
        self._frames_at = 0
        self._grid: GridResampler | None = None  # fixed when the file starts
        self._angles: np.ndarray | None = None  # the last frame's ZXY angles (degrees)

    def _start(self) -> None:
        off = np.median(np.array(self._offsets[: self.settle]), axis=0)
        period = self._frame_period() if self.fps is None and self._frame_period is not None else None
        grid = GridResampler(grid_spacing([t for t, _, _ in self._pending], self.fps, period))
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            while True:  # never over a file that appeared while the skeleton settled: the next name
                try:
                    self._f = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
                    break
                except FileExistsError:
                    self.path = take_path(self.path)
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot write BVH: {e}") from e
        self._grid = grid
        head = hierarchy(off) + "MOTION\n" + "Frames: "
        self._frames_at = len(head)
        head += f"{0:0{_FRAMES_W}d}\n" + f"Frame Time: {self._grid.dt:12.8f}\n"
        self._head = head.encode("ascii")
        pending, self._pending = self._pending, []
        refused = None
        for t, aa, J in pending:  # every one into memory, whatever the disk says of the first
            try:
                self._emit(t, aa, J[0])
            except RecordingError as e:  # (the frames wait in memory: the drain below says so)
                refused = refused or e
        self._drain(force=refused is not None)

    def _append(self, data: bytes) -> None:
        """Append all of ``data``; on an error the file is cut back to its last whole part."""
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._f, view):]
        except OSError:
            try:
                os.ftruncate(self._f, self._good)
                os.lseek(self._f, self._good, os.SEEK_SET)
            except OSError:
                pass
            raise
        self._good += len(data)

    def _drain(self, force: bool = False) -> None:
        """What is not on disk yet (the header, frame lines) onto it; while the disk refuses,
        tried again every RETRY_S (``force``: now). A refusal keeps it all in memory
        (RecordingError; the first one and the recovery are logged)."""
        if self._f is None or (self._head is None and not self._buf):
            return
        if self._failing and not force and time.monotonic() < self._retry_at:
            return
        try:
            if self._head is not None:
                self._append(self._head)
                self._head = None
            while self._buf:
                part = self._buf[:60]
                self._append(b"".join(part))
                del self._buf[: len(part)]
                self._on_disk += len(part)
        except OSError as e:
            self._retry_at = time.monotonic() + RETRY_S
            msg = f"{self.path}: cannot write ({e}); {len(self._buf)} frames kept in memory, retried"
            if not self._failing:
                log.warning("%s; the take goes on in memory (up to %d frames)", msg, MAX_BUFFERED)
            self._failing = True
            raise RecordingError(msg) from e
        if self._failing:
            log.warning("%s: writable again, the take's buffered frames are on disk", self.path)
            self._failing = False

    @property
    def buffered(self) -> int:
        """Frames waiting in memory for the disk (poses, while the file cannot be created)."""
        return len(self._buf) + (len(self._pending) if self._failing and self._f is None else 0)

    @property
    def waiting(self) -> bool:
        """Something waits for the disk (frames, the header, a file not created yet)."""
        return bool(self._buf) or self._head is not None or (self._f is None and len(self._pending) >= self.settle)

    def _emit(self, t_ns: int, aa: np.ndarray, root: np.ndarray) -> None:
        """Hand the pose to the grid; write the frames that became final (a slot's frame is
        final once a pose for a later slot came: the grid keeps the nearest)."""
        self._write_frames(self._grid.push(t_ns, (aa, np.array(root, dtype=np.float64))))

    def _write_frames(self, frames) -> None:
        for (aa0, r0), (aa1, r1), w, filled, _t in frames:
            if filled:
                aa, root = interpolate_rotvecs(aa0, aa1, w), (1 - w) * r0 + w * r1
                self.filled += 1
            else:
                aa, root = aa1, r1
            self._angles = motion_angles(aa, self._angles)  # on from the frame before
            self._buf.append(motion_line(aa, root, self._angles).encode("ascii"))
            self.frames += 1
        try:
            self._drain()  # written as it goes (while the disk refuses: every RETRY_S)
        finally:  # (the cap after the disk's turn: a disk with room again takes them all, none lost)
            drop = drop_oldest(self._buf, MAX_BUFFERED)
            self.lost += drop
            self.frames -= drop

    def write(self, pose) -> bool:
        if not pose.is_finite() or not np.isfinite(pose.joints_m).all():
            self.skipped += 1
            return False
        aa, J, _ = to_yup(pose)
        t = int(pose.timestamp_ns)
        if self._f is None:
            if len(self._offsets) < self.settle:
                self._offsets.append(rest_offsets(aa, J, pose.scale) * pose.scale)
            self._pending.append((t, aa, J))
            try:
                if len(self._pending) >= self.settle:
                    self._create()
            finally:  # (the file cannot be created: a read-only folder; not counted in frames yet)
                self.lost += drop_oldest(self._pending, MAX_BUFFERED)
        else:
            self._emit(t, aa, J[0])
        return True

    @property
    def merged(self) -> int:
        """Poses left out: a slot already had a nearer one (the grid counts them)."""
        return self._grid.merged if self._grid is not None else 0

    @property
    def holds_a_frame(self) -> bool:
        """The latest pose's frame is held (the grid waits for a pose for a later slot)."""
        return self._grid is not None and self._grid.holds_a_frame

    def flush(self, last: bool = True) -> None:
        """What came on disk (``last``: the latest pose's frame too, which the grid otherwise
        holds until a pose for a later slot comes; the periodic flush leaves it)."""
        if self._f is None:
            if len(self._pending) >= self.settle:  # settled, but the file could not be created
                self._create()
            return  # still settling: nothing on disk yet (close() writes what there is)
        try:
            if last:
                self._write_frames(self._grid.finish())
            self._drain()
        finally:
            self._patch()

    def _create(self, force: bool = False) -> None:
        """The file started with the poses held for it; one that cannot be created (a read-only
        or removed folder) is tried again every RETRY_S (``force``: now), the poses waiting in
        memory, the first refusal logged."""
        if not force and time.monotonic() < self._retry_at:
            return
        try:
            self._start()
        except RecordingError as e:
            if self._f is None:  # (created, its writes refused: _drain reported it)
                self._retry_at = time.monotonic() + RETRY_S
                if not self._failing:
                    log.warning("%s; the take waits in memory (up to %d frames)", e, MAX_BUFFERED)
                self._failing = True
            raise

    def _patch(self) -> None:
        """The ``Frames:`` field set to the whole frames in the file (in place: no room needed)."""
        if self._head is not None:  # the header itself is not on disk yet
            return
        try:
            os.pwrite(self._f, f"{self._on_disk:0{_FRAMES_W}d}".encode("ascii"), self._frames_at)
            os.fsync(self._f)
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot write ({e})") from e

    def close(self) -> None:
        """The rest onto disk and the file closed. Frames the disk still refuses are lost:
        RecordingError says how many (the file holds the whole frames before them)."""
        if self._f is None and self._pending:
            try:
                self._create(force=True)
            except RecordingError as e:
                if self._f is None:  # the file could not be created
                    raise RecordingError(f"{e}: {len(self._pending)} frames could not be written; "
                                         "no file was written") from e
                # (created, its writes refused: the frames are in memory, tried once more below)
        if self._f is None:
            return
        try:
            if self._grid is not None:
                with contextlib.suppress(RecordingError):  # (in memory: the drain below says)
                    self._write_frames(self._grid.finish())
            self._drain(force=True)
        except RecordingError as e:
            unsaved = len(self._buf)
            self._patch_and_close()
            raise RecordingError(f"{e}: {unsaved} frames could not be written; the file has the "
                                 f"{self._on_disk} before them") from e  # fmt: skip
        self._patch_and_close()

    def _patch_and_close(self) -> None:
        try:
            self._patch()
        finally:
            os.close(self._f)
            self._f = None


class BvhSink(EventSink):
    kind = "bvh"
    keeps_every_pose = True

    def __init__(self, cfg, path: Path) -> None:
        super().__init__(cfg.sink_name, max(cfg.queue, 64))  # files want every pose: a deeper queue
        self.path = self._asked = path
        self.fps = cfg.fps
        # () -> the cameras' frame period (s) or None, set by the pipeline before start
        # (Pipeline.frame_period_s): the grid's rate without fps
        self.frame_period = None
        self.writer: BvhWriter | None = None
        self._since_flush = 0

    def _open(self) -> None:
        # never over an earlier take (a reload, a restart); the name asked for, not the last
        # take's (an open after a fault named the next take take-2-2.bvh)
        self.path = take_path(self._asked)
        self.writer = BvhWriter(self.path, self.fps, frame_period=self.frame_period)

    def _handle(self, pose) -> None:
        self.writer.write(pose)
        self._since_flush += 1
        if self._since_flush >= 60:
            self.writer.flush(last=False)
            self._since_flush = 0

    def _idle(self) -> None:
        # no pose for a while (the camera stopped, nobody in view): what came is on disk
        # (and while the disk refuses them, the frames in memory are tried again)
        if self.writer is not None and (self._since_flush or self.writer.holds_a_frame or self.writer.waiting):
            self.writer.flush()
            self._since_flush = 0

    def _close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.path = self.writer.path  # (moved on when a file took its name meanwhile)
            if self.writer.frames:
                log.info("BVH %s: %d frames", self.path, self.writer.frames)
            else:  # (an empty take leaves no file, as the AMASS sink says too)
                log.info("BVH take on %s: no frame, nothing written", self.path)

    def stats(self) -> dict:
        w = self.writer
        return {**super().stats(), "frames": w.frames if w else 0, "skipped_nonfinite": w.skipped if w else 0,
                "filled": w.filled if w else 0, "merged": w.merged if w else 0, "path": str(w.path if w else self.path),
                "buffered": w.buffered if w else 0, "lost": w.lost if w else 0}
