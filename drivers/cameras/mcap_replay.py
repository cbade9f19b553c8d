"""MCAP replay as an ordinary camera (``kind = "mcap"``).

Reads the recorder's ``/<name>/image`` topic (or ``topic``) of ``path`` in file
order, with the depth frames of ``/<name>/depth`` when they are there, and the
camera's calibration from ``/calibration`` unless the rig gives one (else its intrinsics
from ``/<name>/calibration``, the ``foxglove.CameraCalibration`` the recorder writes with the
frames: a camera recorded without a rig calibration replays with the model it had). Frame
times keep the recording's spacing: ``pts`` = recorded time − the recording's
start, on the shared file timeline (see ``files._TimelineSource``), so the
cameras of one recording stay in step. The start is the ``mocapd`` metadata's
``start_monotonic_ns``; one that lies more than ``START_SLACK_NS`` (1 s) after this
camera's first frame is not on the messages' clock (recordings that ``mocapd replay``
wrote before the recorder took its start from the first message: a wall-clock start
with file-time frames), so the first frame's time is the start instead. A truncated
recording plays up to its last whole chunk, logs what was lost once and says so in
``incomplete``. A message that does not decode (an image that is not one, a payload that
is not JSON, a time that is no int64 nanosecond count) is skipped with a warning naming the
file, camera, seq and time, and counted in ``skipped``: the rest of the take plays. A depth
image that does not decode (a colour PNG too: no depth per pixel), of another size than its
frame, or whose time does not read, is named the same way and counted in ``skipped_depth``;
its frame plays without depth. A depth message without a time pairs with its frame by its
log time, as :func:`read_recording` pairs it.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from mocapd.daemon.errors import DeviceNotAvailable, RecordingError
from mocapd.drivers.cameras.base import EndOfStream
from mocapd.drivers.cameras.files import _TimelineSource
from mocapd.drivers.recording import (
    TOPIC_CALIBRATION,
    UNDECODABLE,
    camera_info_topic,
    decode_calibration,
    decode_camera_info,
    decode_depth,
    decode_image,
    depth_topic,
    image_topic,
    iter_recording,
    payload_ns,
    recording_topics,
    start_on_message_clock,
)

log = logging.getLogger("mocapd.cameras")

#: what a message that does not decode raises (as read_recording skips it)
_UNDECODABLE = UNDECODABLE
_UNREAD = object()


class McapCamera(_TimelineSource):
    """One camera of a recording."""

    kind = "mcap"
    retry_open = False

    def __init__(self, cfg, camera_model=None):
        super().__init__(cfg, camera_model)
        self.topic = cfg.topic or image_topic(cfg.name)
        self._rec_name = self.topic.strip("/").split("/")[0]
        self._depth_topic = depth_topic(self._rec_name)
        self._info_topic = camera_info_topic(self._rec_name)
        self._from_rig_file = False  # the model came from /calibration (it has the extrinsics)
        #: frames skipped because their message does not decode (see the module docstring)
        self.skipped = 0
        #: depth images skipped so (their frames play without depth)
        self.skipped_depth = 0
        self._scan = None
        self._it = None
        self._peek = None
        self._start_ns: int | None = None
        self._period_ns = int(round(1e9 / cfg.fps))
        self._last_rec_ns: int | None = None
        self._pending_depth: np.ndarray | None = None
        self._span = _UNREAD  # span_ns() from the summary, read once

    def _open_internal(self) -> None:
        if self._it is not None:
            return
        p = Path(self.cfg.path)
        if not p.is_file():
            raise DeviceNotAvailable(f"camera {self.name}: recording {p} does not exist")
        if self.loops == 0 and self._start_ns is None:  # the first open: a name or topic it lacks
            self._check_topic(p)
        self._scan = iter_recording(
            p, topics={self.topic, self._depth_topic, self._info_topic, TOPIC_CALIBRATION}
        )
        try:
            self._it = iter(self._scan)
            self._peek = next(self._it, None)
        except RecordingError as e:
            raise DeviceNotAvailable(f"camera {self.name}: {e}") from e
        meta = self._scan.report.metadata.get("mocapd", {})
        if "start_monotonic_ns" in meta and self._start_ns is None:  # a rewind keeps the start it found
            self._start_ns = int(meta["start_monotonic_ns"])
        if self.loops == 0 and self._span is _UNREAD:
            # (once; sets the recording's frame period, which a realtime play skips late frames
            # by: the config's fps, 30 by default, took a 60 fps take's frames for 33 ms ones)
            self._span = self._summary_span()

    def _check_topic(self, p: Path) -> None:
        """DeviceNotAvailable naming the recording's cameras when it has no ``self.topic``
        (a misspelt camera name or topic replayed nothing, as an empty camera)."""
        try:
            topics = recording_topics(p)
        except RecordingError as e:
            raise DeviceNotAvailable(f"camera {self.name}: {e}") from e
        except Exception as e:  # noqa: BLE001 - not an MCAP at all: iter_recording says so below
            log.debug("camera %s: topics of %s not read (%s)", self.name, p, e)
            return
        if self.topic not in topics:
            images = sorted(t for t in topics if t.endswith("/image")) or ["none"]
            raise DeviceNotAvailable(f"camera {self.name}: recording {p} has no topic {self.topic} "
                                     f"(its image topics: {', '.join(images)})")

    def _next_msg(self):
        m, self._peek = self._peek, (next(self._it, None) if self._it is not None else None)
        return m

    def _next_image(self):
        while True:
            m = self._next_msg()
            if m is None:
                rep = self._scan.report if self._scan is not None else None
                if rep is not None and not rep.complete and self.loops == 0:
                    how = (f"has {len(rep.damaged)} damaged chunk(s), skipped" if rep.damaged
                           else "ends early")  # fmt: skip
                    self.incomplete = (f"recording {self.cfg.path} {how} ({rep.error}); "
                                       f"lost {rep.lost_bytes} bytes")  # fmt: skip
                    log.warning("camera %s: %s", self.name, self.incomplete)
                raise EndOfStream()
            try:
                if m.topic == TOPIC_CALIBRATION:
                    cams = decode_calibration(m.payload)
                    if self._given_model is None and self._rec_name in cams:
                        self._device_model = cams[self._rec_name]
                        self._from_rig_file = True
                    continue
                if m.topic == self._info_topic:
                    if self._given_model is None and not self._from_rig_file:
                        self._device_model = decode_camera_info(self.name, m.payload)
                    continue
                if m.topic == self._depth_topic:  # one no frame took: named when its time does not read
                    payload_ns(m.payload, m.log_time_ns)
                    continue
                if m.topic != self.topic:
                    continue
                t_rec = payload_ns(m.payload, m.log_time_ns)
                # past its time in realtime play: skipped undecoded, with its depth
                late = self._last_rec_ns is not None and self._late(t_rec - self._start_ns)
                img = None if late else decode_image(m.payload)
            except _UNDECODABLE as e:
                self._skip(m, e)
                continue
            # this frame's depth: the recorder writes it right after its image, at its time
            nxt = self._peek
            paired = nxt is not None and nxt.topic == self._depth_topic and _ns_or_none(nxt) == t_rec
            if paired:
                self._next_msg()
            if late:
                self._last_rec_ns = t_rec
                self._pending_depth = None
                return None, t_rec - self._start_ns, {"recorded_ts_ns": t_rec}
            depth = None
            if paired:
                try:  # a colour PNG (no depth per pixel) does not decode, as for read_recording
                    d = decode_depth(nxt.payload)
                except _UNDECODABLE as e:
                    self._skip(nxt, e)
                    d = None
                if d is not None and d.shape != img.shape[:2]:  # no depth per pixel of this frame
                    self._skip(nxt, RecordingError(f"a {d.shape[1]}x{d.shape[0]} depth image for a "
                                                   f"{img.shape[1]}x{img.shape[0]} frame"))
                    d = None
                depth = d
            if self._last_rec_ns is None:  # this camera's first frame
                start = start_on_message_clock(self._start_ns, t_rec)
                if self._start_ns is not None and start != self._start_ns:
                    log.warning("camera %s: recording %s stores a start %.3f s after its first frame "
                                "(not on the frames' clock): playing from the first frame",
                                self.name, self.cfg.path, (self._start_ns - t_rec) * 1e-9)
                self._start_ns = start
            self._last_rec_ns = t_rec
            self._pending_depth = depth
            return img, t_rec - self._start_ns, {"recorded_ts_ns": t_rec, "recorded_seq": m.payload.get("seq")}

    def _skip(self, m, e: Exception) -> None:
        """A message that does not decode: counted, named, left out (only on the first pass)."""
        if self.loops:
            return
        if m.topic == self.topic:
            self.skipped += 1
        elif m.topic == self._depth_topic:
            self.skipped_depth += 1
        seq = m.payload.get("seq") if isinstance(m.payload, dict) else None
        log.warning("camera %s: recording %s: %s message at %.3f s (seq %s) does not decode (%s: %s); "
                    "skipped", self.name, self.cfg.path, m.topic, m.log_time_ns * 1e-9, seq,
                    type(e).__name__, e)  # fmt: skip

    def _read_internal(self, timeout: float):
        raw = super()._read_internal(timeout)
        depth = getattr(self, "_pending_depth", None)
        if raw is not None and depth is not None:
            raw = raw._replace(depth_m=depth)
            self._pending_depth = None
        return raw

    def _frame_period_ns(self) -> int:
        return self._period_ns

    def span_ns(self) -> int | None:
        """The recording's length from its summary (last message − start + one frame
        period, the period from this camera's message count), None without a summary. The
        period also becomes the wrap's when looping alone (it was ``fps``'s: a 60 fps take
        looped with a 33 ms hole at ``fps = 30``) and the one realtime play skips late frames
        by. The summary is read once per camera, at the first open."""
        if self._span is _UNREAD:
            self._span = self._summary_span()
        return self._span

    def _summary_span(self) -> int | None:
        try:
            from mcap.reader import make_reader

            with open(self.cfg.path, "rb") as fh:
                summ = make_reader(fh).get_summary()
        except Exception as e:  # a damaged or summary-less file: its own length at its end
            log.debug("camera %s: no summary in %s (%s)", self.name, self.cfg.path, e)
            return None
        st = summ.statistics if summ is not None else None
        if st is None:
            return None
        ids = [c.id for c in summ.channels.values() if c.topic == self.topic]
        n = sum(st.channel_message_counts.get(i, 0) for i in ids)
        if n < 2 or st.message_end_time <= st.message_start_time:
            return None
        self._period_ns = int(round((st.message_end_time - st.message_start_time) / (n - 1)))
        start = start_on_message_clock(self._start_ns, st.message_start_time)
        return int(st.message_end_time - start + self._period_ns)

    def _rewind(self) -> None:
        self._it = None
        self._open_internal()

    def _close_internal(self) -> None:
        self._it = None
        self._peek = None


def _ns_or_none(m) -> int | None:
    """A message's capture time (its payload's, else its log time, as read_recording takes
    it), None where the payload's does not read."""
    try:
        return payload_ns(m.payload, m.log_time_ns)
    except _UNDECODABLE:
        return None
