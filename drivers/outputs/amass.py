"""AMASS-style npz of a pose sequence.

Keys: ``poses`` (T, 72) local axis-angle (SMPL order, radians), ``trans``
(T, 3) metres, ``betas`` (10,) (the median over the sequence: a streaming fit
settles its shape over the first frames), ``mocap_framerate``
(float, from ``fps`` or the median timestamp step), ``gender`` (str). Extra
keys readers can ignore: ``betas_per_frame`` (T, 10), ``timestamps_ns`` (T,), ``scale`` (T,) (mocapd's
global scale: posed point = scale * model point + trans; 1.0 for plain
SMPL), ``tracking`` (T,) str. Non-finite poses are skipped. Written at close
(atomically: a temporary file, then rename).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from mocapd.daemon.errors import RecordingError
from mocapd.daemon.sinks import EventSink
from mocapd.drivers.outputs.skeleton import to_yup
from mocapd.drivers.outputs.takes import take_path

log = logging.getLogger(__name__)


class AmassWriter:
    def __init__(self, path: str | Path, fps: float | None = None, gender: str = "neutral") -> None:
        self.path = Path(path)
        self.fps, self.gender = fps, gender
        self._poses: list[np.ndarray] = []
        self._trans: list[np.ndarray] = []
        self._scale: list[float] = []
        self._t: list[int] = []
        self._tracking: list[str] = []
        self._betas: list[np.ndarray] = []
        self.skipped = 0

    @property
    def frames(self) -> int:
        return len(self._poses)

    def write(self, pose) -> bool:
        if not pose.is_finite():
            self.skipped += 1
            return False
        aa, _, tr = to_yup(pose)
        self._poses.append(aa.reshape(72))
        self._trans.append(tr)
        self._scale.append(pose.scale)
        self._t.append(int(pose.timestamp_ns))
        self._tracking.append(pose.tracking)
        self._betas.append(np.array(pose.betas, dtype=np.float64))
        return True

    def framerate(self) -> float:
        if self.fps:
            return float(self.fps)
        d = np.diff(np.array(self._t, dtype=np.float64)) * 1e-9
        d = d[d > 0]
        return float(1.0 / np.median(d)) if len(d) else 30.0

    def close(self) -> None:
        T = self.frames
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            with open(tmp, "wb") as f:
                np.savez(f, poses=np.array(self._poses).reshape(T, 72), trans=np.array(self._trans).reshape(T, 3),
                         betas=np.median(np.array(self._betas), axis=0) if self._betas else np.zeros(10),
                         betas_per_frame=np.array(self._betas).reshape(T, 10),
                         mocap_framerate=np.float64(self.framerate()), gender=np.array(self.gender),
                         timestamps_ns=np.array(self._t, dtype=np.int64), scale=np.array(self._scale),
                         tracking=np.array(self._tracking, dtype=str))
            os.replace(tmp, self.path)
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot write npz: {e}") from e


class AmassSink(EventSink):
    kind = "amass"

    def __init__(self, cfg, path: Path) -> None:
        super().__init__(cfg.sink_name, max(cfg.queue, 64))
        self.writer = AmassWriter(path, cfg.fps, cfg.gender)
        self.path = path

    def _handle(self, pose) -> None:
        self.writer.write(pose)

    def _close(self) -> None:
        # the file is written now, at the end of the take: never over an earlier take
        self.path = self.writer.path = take_path(self.path)
        self.writer.close()
        log.info("AMASS npz %s: %d frames", self.path, self.writer.frames)

    def stats(self) -> dict:
        return {**super().stats(), "frames": self.writer.frames, "skipped_nonfinite": self.writer.skipped,
                "path": str(self.path)}
