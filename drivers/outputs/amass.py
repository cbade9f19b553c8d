"""AMASS-style npz of a pose sequence.

Keys: ``poses`` (T, 72) local axis-angle (SMPL order, radians), ``trans``
(T, 3) metres, ``betas`` (10,) (the median over the sequence: a streaming fit
settles its shape over the first frames), ``mocap_framerate``
(float, from ``fps`` or the median timestamp step), ``gender`` (str). Extra
keys readers can ignore: ``betas_per_frame`` (T, 10), ``timestamps_ns`` (T,), ``scale`` (T,) (mocapd's
global scale: posed point = scale * model point + trans; 1.0 for plain
SMPL), ``tracking`` (T,) str. Non-finite poses are skipped.

An npz can only be written whole, so the take goes to a journal as it comes,
``<take>.npz.partial`` beside it (fixed-size binary records after a one-line JSON
header, flushed every ``FLUSH_FRAMES`` frames and at least every ``FLUSH_S`` seconds,
fsync'd): memory stays flat however long the take, and a crash (SIGKILL, power loss)
loses at most the last flush interval. At close the npz is written from the journal
(atomically: a temporary file, then rename) and the journal removed. A journal left
by a crash is turned into its npz by the next AMASS sink that starts on the same
path (:func:`recover_leftovers`) or by ``mocapd recover FILE.npz.partial``; a live
journal is held under an exclusive ``flock``, so recovery never touches a take that
is still being written (a SIGHUP reload builds the new sink while the old one closes).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import time
from pathlib import Path

import numpy as np

from mocapd.daemon.errors import RecordingError
from mocapd.daemon.sinks import EventSink
from mocapd.drivers.outputs.skeleton import to_yup
from mocapd.drivers.outputs.takes import take_path

log = logging.getLogger(__name__)

JOURNAL_SUFFIX = ".partial"
_MAGIC = "mocapd-amass-journal"
_VERSION = 1
FLUSH_FRAMES = 30
FLUSH_S = 1.0
_TRACKING_BYTES = 16


def journal_of(path: Path) -> Path:
    """The journal beside the npz ``path``: ``take.npz`` -> ``take.npz.partial``."""
    return path.with_name(path.name + JOURNAL_SUFFIX)


def _record_dtype(n_betas: int) -> np.dtype:
    return np.dtype([("t", "<i8"), ("poses", "<f8", (72,)), ("trans", "<f8", (3,)), ("scale", "<f8"),
                     ("betas", "<f8", (n_betas,)), ("tracking", f"S{_TRACKING_BYTES}")])  # fmt: skip


def _framerate(fps: float | None, t_ns: np.ndarray) -> float:
    if fps:
        return float(fps)
    d = np.diff(t_ns.astype(np.float64)) * 1e-9
    d = d[d > 0]
    return float(1.0 / np.median(d)) if len(d) else 30.0


def _write_npz(path: Path, rec: np.ndarray, fps: float | None, gender: str, n_betas: int) -> None:
    """The npz of records ``rec`` (the journal's dtype), atomically."""
    T = len(rec)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    betas = rec["betas"].reshape(T, n_betas)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, poses=rec["poses"].reshape(T, 72), trans=rec["trans"].reshape(T, 3),
                     betas=np.median(betas, axis=0) if T else np.zeros(n_betas),
                     betas_per_frame=betas, mocap_framerate=np.float64(_framerate(fps, rec["t"])),
                     gender=np.array(gender), timestamps_ns=rec["t"].astype(np.int64),
                     scale=rec["scale"].astype(np.float64),
                     tracking=np.array([s.decode("ascii", "replace") for s in rec["tracking"]], dtype=str))  # fmt: skip
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise RecordingError(f"{path}: cannot write npz: {e}") from e


def read_journal(journal: Path) -> tuple[dict, np.ndarray]:
    """-> (header, records) of a journal; a torn last record (a crash mid-write) is dropped.
    RecordingError names the file when it is not a journal."""
    try:
        with open(journal, "rb") as f:
            line = f.readline(4096)
            body = f.read()
    except OSError as e:
        raise RecordingError(f"{journal}: cannot read: {e}") from e
    try:
        head = json.loads(line)
        if head.get("magic") != _MAGIC or head.get("version") != _VERSION:
            raise ValueError("not a version 1 journal")
        nb = int(head["n_betas"])
    except (ValueError, KeyError, TypeError) as e:
        raise RecordingError(f"{journal}: not an mocapd AMASS journal ({e})") from e
    dt = _record_dtype(nb)
    n = len(body) // dt.itemsize
    return head, np.frombuffer(body[: n * dt.itemsize], dtype=dt)


def _try_lock(f) -> bool:
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


def recover(journal: Path) -> Path | None:
    """The npz of a journal a crashed take left, written beside it (its own name when that
    is free, else the next take number); the journal is removed once the npz is on disk.
    -> the npz path, or None when the journal is live (locked by a running sink) or held
    no frame (then it is removed)."""
    journal = Path(journal)
    if not journal.name.endswith(JOURNAL_SUFFIX):
        raise RecordingError(f"{journal}: not a journal (the name must end in {JOURNAL_SUFFIX})")
    try:
        f = open(journal, "rb")  # noqa: SIM115 - held for the lock
    except OSError as e:
        raise RecordingError(f"{journal}: cannot open: {e}") from e
    with f:
        if not _try_lock(f):
            return None
        head, rec = read_journal(journal)
        if not len(rec):
            journal.unlink(missing_ok=True)
            return None
        dest = take_path(journal.with_name(journal.name[: -len(JOURNAL_SUFFIX)]), reserve=JOURNAL_SUFFIX,
                         self_reserved=journal)  # fmt: skip
        _write_npz(dest, rec, head.get("fps"), str(head.get("gender", "neutral")), int(head["n_betas"]))
        journal.unlink(missing_ok=True)
    log.warning("recovered %d frames of an interrupted AMASS take from %s into %s", len(rec),
                journal.name, dest.name)  # fmt: skip
    return dest


def recover_leftovers(path: Path) -> list[Path]:
    """Recover every journal an interrupted take on ``path`` left (``<stem>*<suffix>.partial``
    beside it) that no running sink holds. -> the npz files written."""
    out = []
    if not path.parent.is_dir():
        return out
    for j in sorted(path.parent.glob(f"{path.stem}*{path.suffix}{JOURNAL_SUFFIX}")):
        try:
            p = recover(j)
        except RecordingError as e:
            log.warning("cannot recover %s: %s", j, e)
            continue
        if p is not None:
            out.append(p)
    return out


class AmassWriter:
    """One take: ``write(pose)`` as they come (to the journal), ``flush()``, ``close()``
    (the npz, then the journal removed). Nothing is created before the first frame."""

    def __init__(self, path: str | Path, fps: float | None = None, gender: str = "neutral") -> None:
        self.path = Path(path)  # the npz (may be moved before close); the journal stays
        self.journal = journal_of(self.path)
        self.fps, self.gender = fps, gender
        self.frames = 0
        self.skipped = 0
        self._f = None
        self._dtype: np.dtype | None = None
        self._n_betas = 10
        self._buf: list[tuple] = []
        self._flushed_at = 0.0

    def _start(self, n_betas: int) -> None:
        self._n_betas = n_betas
        self._dtype = _record_dtype(n_betas)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._f = open(self.journal, "xb")  # noqa: SIM115 - kept open for the take
        except OSError as e:
            raise RecordingError(f"{self.journal}: cannot write the take's journal: {e}") from e
        _try_lock(self._f)
        head = {"magic": _MAGIC, "version": _VERSION, "n_betas": n_betas, "fps": self.fps,
                "gender": self.gender, "npz": self.path.name}  # fmt: skip
        self._f.write((json.dumps(head) + "\n").encode())
        self._flushed_at = time.monotonic()

    def write(self, pose) -> bool:
        if not pose.is_finite():
            self.skipped += 1
            return False
        aa, _, tr = to_yup(pose)
        betas = np.asarray(pose.betas, dtype=np.float64).ravel()
        if self._f is None:
            self._start(betas.size)
        if betas.size != self._n_betas:
            raise RecordingError(f"{self.path}: {betas.size} betas in a take of {self._n_betas}")
        self._buf.append((int(pose.timestamp_ns), aa.reshape(72), tr, float(pose.scale), betas,
                          str(pose.tracking).encode("ascii", "replace")[:_TRACKING_BYTES]))  # fmt: skip
        self.frames += 1
        if len(self._buf) >= FLUSH_FRAMES or time.monotonic() - self._flushed_at >= FLUSH_S:
            self.flush()
        return True

    def flush(self) -> None:
        """The buffered frames onto the disk (journal appended, fsync'd)."""
        if self._f is None:
            return
        if self._buf:
            self._f.write(np.array(self._buf, dtype=self._dtype).tobytes())
            self._buf.clear()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._flushed_at = time.monotonic()

    def close(self) -> None:
        """Write the npz (from the journal) and remove the journal. A take with no frame
        writes an empty npz. On a write error the journal stays (nothing is lost) and
        RecordingError names both files."""
        if self._f is None:
            _write_npz(self.path, np.zeros(0, dtype=_record_dtype(self._n_betas)), self.fps, self.gender,
                       self._n_betas)  # fmt: skip
            return
        try:
            self.flush()
            _head, rec = read_journal(self.journal)
            _write_npz(self.path, rec, self.fps, self.gender, self._n_betas)
        except (OSError, RecordingError) as e:
            self._f.close()
            self._f = None
            raise RecordingError(f"{e}; the take is kept in {self.journal} (mocapd recover)") from e
        self.journal.unlink(missing_ok=True)
        self._f.close()  # (the lock goes with it)
        self._f = None


class AmassSink(EventSink):
    kind = "amass"
    keeps_every_pose = True

    def __init__(self, cfg, path: Path) -> None:
        super().__init__(cfg.sink_name, max(cfg.queue, 64))
        self.base = path
        self.path = path
        self.fps, self.gender = cfg.fps, cfg.gender
        self.writer: AmassWriter | None = None
        self._last = (0, 0)  # (frames, skipped) of the last closed take

    def _open(self) -> None:
        recover_leftovers(self.base)
        # never over an earlier take, nor a journal that is still being written
        self.path = take_path(self.base, reserve=JOURNAL_SUFFIX)
        self.writer = AmassWriter(self.path, self.fps, self.gender)

    def _handle(self, pose) -> None:
        self.writer.write(pose)

    def _close(self) -> None:
        if self.writer is None:
            return
        w, self.writer = self.writer, None
        self._last = (w.frames, w.skipped)
        if self.path.exists():  # taken while this take ran (another program): beside it
            self.path = w.path = take_path(self.path, reserve=JOURNAL_SUFFIX, self_reserved=w.journal)
        w.close()
        log.info("AMASS npz %s: %d frames", self.path, w.frames)

    def stats(self) -> dict:
        w = self.writer
        frames, skipped = (w.frames, w.skipped) if w else self._last
        return {**super().stats(), "frames": frames, "skipped_nonfinite": skipped, "path": str(self.path)}
