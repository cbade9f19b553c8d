"""MCAP recorder and reader: round trip, Foxglove schemas, chunking, truncation, a killed writer."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapd.calibration.camera import CameraModel
from mocapd.daemon.config import CameraConfig, RecordingConfig
from mocapd.daemon.errors import RecordingError
from mocapd.drivers.cameras import open_camera
from mocapd.drivers.recording import (
    SCHEMAS,
    McapRecorder,
    iter_recording,
    read_calibration,
    read_recording,
    recording_cameras,
)
from mocapd.fitting.types import SMPL_JOINTS, SMPL_PARENTS, BodyPose, Keypoints2p5D, Keypoints3D
from tests.camera_fakes import wait_until

RNG = np.random.default_rng(7)


def kp2(cam, ts, seq):
    return Keypoints2p5D(cam, ts, RNG.uniform(0, 100, (26, 2)), RNG.normal(size=26), RNG.uniform(size=26),
                         world_m=RNG.normal(size=(26, 3)), presence=0.9, seq=seq)


def kp3(ts, seq):
    xyz = RNG.normal(size=(26, 3))
    xyz[3] = np.nan                                  # a missing keypoint survives as NaN
    return Keypoints3D(ts, xyz, RNG.uniform(size=26), frame="world", cameras=("a", "b"),
                       uv_px=RNG.uniform(0, 100, (2, 26, 2)), uv_conf=RNG.uniform(size=(2, 26)), seq=seq)


def pose(ts, seq):
    aa = RNG.normal(scale=0.3, size=(24, 3))
    R = Rotation.from_rotvec(aa).as_matrix()
    offs = RNG.normal(scale=0.1, size=(24, 3))
    J = np.zeros((24, 3))
    G = np.zeros((24, 3, 3))
    for j, p in enumerate(SMPL_PARENTS):
        G[j] = R[j] if p < 0 else G[p] @ R[j]
        J[j] = np.array([0.1, 0.9, 0.2]) if p < 0 else J[p] + G[p] @ offs[j]
    return BodyPose(ts, aa, RNG.normal(size=10), J[0], 1.02, J, RNG.normal(size=(26, 3)), seq=seq)


@pytest.fixture
def frames():
    cfg = CameraConfig(name="a", kind="synthetic", path="toy", width=96, height=72, realtime=False, depth=True)
    with open_camera(cfg) as cam:
        return [cam.read(1.0) for _ in range(5)]


def test_round_trip_every_topic(tmp_path, frames):
    path = tmp_path / "rec.mcap"
    cams = {"a": frames[0].camera_model, "b": CameraModel.from_fov("b", (96, 72), 50.0)}
    kps, k3, ps = [], [], []
    with McapRecorder(path, RecordingConfig(jpeg_quality=95)) as rec:
        rec.write_calibration(cams)
        for i, f in enumerate(frames):
            rec.write_frame(f)
            kps.append(kp2("a", f.timestamp_ns, i))
            k3.append(kp3(f.timestamp_ns, i))
            ps.append(pose(f.timestamp_ns, i))
            rec.write_keypoints(kps[-1])
            rec.write_keypoints3d(k3[-1])
            rec.write_pose(ps[-1])
            rec.write_pose(ps[-1], topic="/pose_refined")
    r = read_recording(path)
    assert r.complete and r.lost_bytes == 0 and r.lost_messages == 0
    assert recording_cameras(path) == ["a"]
    assert set(r.topics) == {"/calibration", "/a/calibration", "/b/calibration", "/a/image", "/a/depth",
                             "/a/keypoints", "/a/annotations", "/keypoints3d", "/pose", "/skeleton", "/pose_refined",
                             "/pose_refined/skeleton"}
    assert r.cameras == ["a"] and len(r.frames["a"]) == 5
    for f, g in zip(frames, r.frames["a"], strict=True):
        assert g.timestamp_ns == f.timestamp_ns and g.seq == f.seq
        err = np.abs(g.image_bgr.astype(int) - f.image_bgr.astype(int)).mean()
        assert err < 3.0                                         # JPEG q95
        assert np.allclose(g.depth_m, f.depth_m, atol=1e-3)      # 16-bit mm PNG
    quick = read_calibration(path)
    for n, c in cams.items():
        assert np.array_equal(r.calibration[n].K, c.K) and np.array_equal(r.calibration[n].R, c.R)
        assert np.array_equal(quick[n].K, c.K) and np.array_equal(quick[n].t, c.t)
    for a, b in zip(kps, r.keypoints["a"], strict=True):
        assert np.array_equal(a.uv_px, b.uv_px) and np.array_equal(a.world_m, b.world_m) and a.seq == b.seq
    for a, b in zip(k3, r.keypoints3d, strict=True):
        assert np.array_equal(a.xyz_m, b.xyz_m, equal_nan=True) and np.array_equal(a.uv_px, b.uv_px)
        assert b.cameras == ("a", "b")
    for a, b in zip(ps, r.poses["/pose"], strict=True):
        assert np.array_equal(a.pose_aa, b.pose_aa) and a.scale == b.scale and np.array_equal(a.joints_m, b.joints_m)
    assert len(r.poses["/pose_refined"]) == 5


def test_file_is_standard_mcap_with_foxglove_schemas(tmp_path, frames):
    from mcap.reader import make_reader

    path = tmp_path / "rec.mcap"
    with McapRecorder(path) as rec:
        for i, f in enumerate(frames):
            rec.write_frame(f)
            rec.write_pose(pose(f.timestamp_ns, i))
            k = kp2("a", f.timestamp_ns, i)
            rec.write_keypoints(Keypoints2p5D("a", k.timestamp_ns, k.uv_px, k.rel_depth, np.ones(26)))
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        chans = {c.topic: schemas_by_id for c in summary.channels.values()
                 for schemas_by_id in [summary.schemas[c.schema_id].name]}
        assert chans["/a/image"] == "foxglove.CompressedImage"
        assert chans["/skeleton"] == "foxglove.FrameTransforms"
        assert chans["/pose"] == "mocapd.SmplPose"
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        assert summary.statistics.message_count == sum(1 for _ in reader.iter_messages())
        for sch, ch, msg in make_reader(open(path, "rb")).iter_messages():
            payload = json.loads(msg.data)
            props = json.loads(sch.data)["properties"]
            assert set(payload) <= set(props), (ch.topic, set(payload) - set(props))
            if sch.name == "foxglove.CompressedImage":
                assert payload["format"] in ("jpeg", "png") and isinstance(payload["data"], str)
                assert set(payload["timestamp"]) == {"sec", "nsec"}
            if sch.name == "foxglove.ImageAnnotations":
                lines, points = payload["points"]
                assert lines["type"] == 4 and len(lines["points"]) % 2 == 0 and points["type"] == 1
                assert len(points["points"]) == 26                 # every keypoint confident here
            if sch.name.startswith("mocapd."):
                assert payload["kind"] == props["kind"]["const"]
    assert set(SCHEMAS) >= set(schemas)


def test_skeleton_transforms_rebuild_the_joints(tmp_path):
    p = pose(123, 0)
    with McapRecorder(tmp_path / "s.mcap") as rec:
        rec.write_pose(p)
    (msg,) = [m for m in iter_recording(tmp_path / "s.mcap") if m.topic == "/skeleton"]
    tf = {t["child_frame_id"]: t for t in msg.payload["transforms"]}
    assert len(tf) == 24
    G, J = {}, {}
    for j, name in enumerate(SMPL_JOINTS):        # compose parent→child transforms
        t = tf[name]
        R = Rotation.from_quat([t["rotation"][k] for k in "xyzw"]).as_matrix()
        x = np.array([t["translation"][k] for k in "xyz"])
        if SMPL_PARENTS[j] < 0:
            assert t["parent_frame_id"] == "world"
            G[j], J[j] = R, x
        else:
            pj = SMPL_PARENTS[j]
            assert t["parent_frame_id"] == SMPL_JOINTS[pj]
            G[j], J[j] = G[pj] @ R, J[pj] + G[pj] @ x
    assert np.allclose(np.stack([J[j] for j in range(24)]), p.joints_m, atol=1e-9)


def test_chunks_are_closed_by_time_even_when_idle(tmp_path, frames):
    path = tmp_path / "live.mcap"
    rec = McapRecorder(path, RecordingConfig(chunk_seconds=0.2))
    try:
        for f in frames[:3]:
            rec.write_frame(f)
        # no more writes: the flusher must close the chunk (within 50 chunk_seconds: a loaded
        # machine may wake its thread late; without it, only the close would)
        assert wait_until(lambda: len(read_recording(path).frames.get("a", [])) == 3, 10.0)
        r = read_recording(path)          # the file is still open for writing
        assert not r.complete and len(r.frames["a"]) == 3
        assert r.lost_bytes == 0          # ends on a whole chunk
    finally:
        rec.close()
    rec.close()                           # idempotent
    with pytest.raises(RecordingError):
        rec.write_frame(frames[0])


def test_a_full_disk_is_logged_once_by_the_flusher_not_every_tick(tmp_path, frames, caplog):
    """The flusher retried a chunk the disk refused every chunk_seconds / 4 and logged each
    refusal at error (a full disk: 8 lines a second, 20 with the writes', into the journal on
    that disk). The first refusal is logged, then every 100th with the count, and the
    flushes' return once the disk takes them again."""
    rec = McapRecorder(tmp_path / "full.mcap", RecordingConfig(chunk_seconds=0.04))  # a tick every 10 ms
    real = rec._w.flush
    calls = []

    def refused():
        calls.append(1)
        raise OSError(28, "No space left on device")

    try:
        rec.write_frame(frames[0])
        with caplog.at_level("INFO", logger="mocapd.recording"):
            rec._w.flush = refused
            deadline = time.monotonic() + 10
            while len(calls) < 30 and time.monotonic() < deadline:
                time.sleep(0.02)
            rec._w.flush = real
            deadline = time.monotonic() + 5
            while "flushes again" not in caplog.text and time.monotonic() < deadline:
                time.sleep(0.02)
    finally:
        rec._w.flush = real
        rec.close()
    failed = [r for r in caplog.records if "flush failed" in r.getMessage()]
    assert len(calls) >= 30 and len(failed) == 1 and "No space left on device" in failed[0].getMessage()
    assert "flushes again" in caplog.text


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_recording_on_a_full_disk_fails_to_start_as_a_recording_error():
    """The recorder's first write (the MCAP header) on a full disk raised a bare OSError, which
    the daemon's pipeline did not take for a recording's fault; its file was left open."""
    with pytest.raises(RecordingError, match=r"cannot create recording /dev/full: .*No space left on device"):
        McapRecorder("/dev/full")


def test_truncated_anywhere_reads_a_prefix(tmp_path, frames):
    path = tmp_path / "full.mcap"
    with McapRecorder(path, RecordingConfig(chunk_bytes=4000)) as rec:   # several small chunks
        for _ in range(4):
            for f in frames:
                rec.write_frame(f)
    data = path.read_bytes()
    full = read_recording(path, images=False)
    n_full = full.report.messages
    counts = []
    for cut in np.linspace(20, len(data) - 1, 25).astype(int):
        p = tmp_path / "cut.mcap"
        p.write_bytes(data[:cut])
        r = read_recording(p, images=False)
        assert not r.complete and r.report.error
        assert r.lost_bytes == cut - r.report.read_bytes and r.lost_bytes >= 0
        counts.append(r.report.messages)
    assert counts == sorted(counts) and counts[-1] <= n_full and counts[-1] > 0
    assert any(c > 0 for c in counts[: len(counts) // 2])               # early chunks survive


def test_a_broken_record_frame_stops_with_earlier_chunks_kept(tmp_path, frames):
    """A chunk whose record frame is broken (its length leads nowhere) ends the readable part:
    the chunks before it are kept. (Damaged content inside a whole frame is skipped instead:
    the tests below.)"""
    path, _, chunks = _chunked_take(tmp_path, frames)
    c = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    data[c.chunk_start_offset + 1 : c.chunk_start_offset + 9] = (2**62).to_bytes(8, "little")  # its length
    path.write_bytes(bytes(data))
    r = read_recording(path, images=False)
    rep = r.report
    assert not r.complete and not rep.damaged and rep.messages > 0 and r.lost_bytes > 0
    assert rep.read_bytes == c.chunk_start_offset and "ends inside a record" in rep.error


def _chunked_take(tmp_path, frames):
    """A take in many small chunks: -> (path, its /a/image message count, chunk indexes in
    file order)."""
    from mcap.reader import make_reader

    path = tmp_path / "c.mcap"
    with McapRecorder(path, RecordingConfig(chunk_bytes=4000)) as rec:
        for _ in range(4):
            for f in frames:
                rec.write_frame(f)
    whole = read_recording(path, images=False).report.topics["/a/image"]
    with open(path, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    return path, whole, chunks


def _flip_a_byte_in(path, c) -> None:
    """One flipped byte inside chunk ``c``'s compressed records (its frame holds)."""
    data = bytearray(path.read_bytes())
    data[c.chunk_start_offset + c.chunk_length - 20] ^= 0xFF
    path.write_bytes(bytes(data))


def _replayed_frames(path) -> tuple[int, str | None]:
    """(frames an mcap camera replays from ``path``, its ``incomplete`` note)."""
    with open_camera(CameraConfig(name="a", kind="mcap", path=str(path), realtime=False)) as cam:
        n = 0
        while cam.read(1.0) is not None:
            n += 1
        return n, cam.incomplete


def test_a_damaged_first_chunk_keeps_the_channels_it_carried(tmp_path, frames):
    """The first chunk holds the Schema and Channel records of the channels it first uses:
    skipped, every later message had no topic and the whole take was lost (review). The
    summary section gives them back."""
    path, whole, chunks = _chunked_take(tmp_path, frames)
    _flip_a_byte_in(path, chunks[0])
    rep = read_recording(path, images=False).report
    assert len(rep.damaged) == 1 and "?" not in rep.topics
    assert whole - 12 < rep.topics["/a/image"] < whole
    assert _replayed_frames(path)[0] == rep.topics["/a/image"]


def test_a_damaged_chunk_is_skipped_and_the_chunks_after_it_are_read(tmp_path, frames):
    """One flipped byte inside chunk 2 of 8 lost the rest of the take (28 of 104 images),
    though the record's frame still led to the next chunk (the mcap library read 7 whole
    chunks; audit). The damaged chunk is skipped and named; the others are read."""
    path, whole, chunks = _chunked_take(tmp_path, frames)
    assert len(chunks) >= 4
    c = chunks[1]
    _flip_a_byte_in(path, c)
    r = read_recording(path, images=False)
    rep = r.report
    assert len(rep.damaged) == 1 and f"byte {c.chunk_start_offset}" in rep.damaged[0]
    assert not r.complete and rep.error == rep.damaged[0] and rep.lost_bytes == c.chunk_length
    got = rep.topics["/a/image"]
    assert whole - 12 < got < whole  # only the damaged chunk's frames are missing
    n, note = _replayed_frames(path)
    assert n == got and "1 damaged chunk(s), skipped" in note


def test_dropped_recorder_warns_and_finishes_the_file(tmp_path, frames):
    import gc
    import warnings

    rec = McapRecorder(tmp_path / "d.mcap")
    rec.write_frame(frames[0])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        del rec
        gc.collect()
    assert any("never closed" in str(x.message) for x in w)
    r = read_recording(tmp_path / "d.mcap")
    assert r.complete and len(r.frames["a"]) == 1


def test_not_mcap_is_an_error(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    with pytest.raises(RecordingError, match="not an MCAP"):
        read_recording(p)
    with pytest.raises(RecordingError):
        read_recording(tmp_path / "missing.mcap")


CHILD = textwrap.dedent("""
    import sys, time
    from mocapd.daemon.config import CameraConfig, RecordingConfig
    from mocapd.drivers.cameras import open_camera
    from mocapd.drivers.recording import McapRecorder
    cam = open_camera(CameraConfig(name="k", kind="fake", width=160, height=120, fps=30)).open()
    rec = McapRecorder(sys.argv[1], RecordingConfig(chunk_seconds=0.5))
    while True:
        f = cam.read(1.0)
        rec.write_frame(f)
        print(f.timestamp_ns, flush=True)
""")


def test_killed_writer_loses_under_a_second(tmp_path):
    """A SIGKILLed writer's file holds every frame but those of the chunk still open (at most
    chunk_seconds 0.5 s of them). The frames the child printed before the kill, also those this
    side had not read yet, are read after it: a chunk flushed past the 60th frame is a prefix
    too. A stall of the child (a loaded machine) shows as a gap in the frame times (the fake
    camera skips the frames it is late for): the bound allows the largest one."""
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    written = []
    try:
        t_end = time.monotonic() + 30
        while len(written) < 60 and time.monotonic() < t_end:   # ~2 s of 30 fps
            line = proc.stdout.readline()
            if not line:
                break
            written.append(int(line))
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        rest = proc.stdout.read()
        proc.stdout.close()
    assert len(written) >= 60, "child did not write"
    written += [int(x) for x in rest.splitlines(keepends=True) if x.endswith("\n")]  # (whole lines)
    r = read_recording(path)
    assert not r.complete
    got = [f.timestamp_ns for f in r.frames["k"]]
    # a prefix, in order, nothing invented (the kill may fall between a frame's write and its print)
    assert got[: len(written)] == written[: len(got)] and len(got) <= len(written) + 1
    assert recording_cameras(path) == ["k"]                    # no summary: found by scanning
    lost_s = (written[-1] - got[-1]) / 1e9
    stall_s = np.diff(written).max() / 1e9
    assert lost_s < 1.0 + stall_s, f"lost {lost_s:.2f} s of frames (largest gap {stall_s:.2f} s)"
    assert r.lost_bytes >= 0 and r.report.error


def test_non_finite_scalars_are_null_and_come_back_as_nan(tmp_path):
    """A failed fit (NaN scale) or a NaN presence is recorded as JSON null, never an encoder crash."""
    import dataclasses

    path = tmp_path / "nan.mcap"
    bad_pose = dataclasses.replace(pose(5, 1), scale=float("nan"), pose_aa=np.full((24, 3), np.nan))
    bad_kp = dataclasses.replace(kp2("a", 5, 1), presence=float("nan"))
    with McapRecorder(path) as rec:
        rec.write_pose(bad_pose)
        rec.write_keypoints(bad_kp)
        rec.write_pose(pose(6, 2))
        with pytest.raises(RecordingError, match="/pose.*nan.mcap|nan.mcap.*/pose"):
            rec._write("/pose", "mocapd.SmplPose", {"x": object()}, 7)
    r = read_recording(path)
    got = r.poses["/pose"]
    assert len(got) == 2 and np.isnan(got[0].scale) and np.isnan(got[0].pose_aa).all()
    assert got[1].scale == pose(6, 2).scale
    assert np.isnan(r.keypoints["a"][0].presence)
    assert sum(1 for _ in iter_recording(path, {"/skeleton"})) == 1  # only the finite pose has joint frames


# ------------------------------------------------------------- the start and the messages' clock
def _file_time_frames(frames, t0_ns=0):
    import dataclasses

    return [dataclasses.replace(f, timestamp_ns=t0_ns + i * 33_333_333) for i, f in enumerate(frames)]


def _replayed_pts(path):
    with open_camera(CameraConfig(name="a", kind="mcap", path=str(path), realtime=False)) as cam:
        got = []
        while (f := cam.read(1.0)) is not None:
            got.append(f.meta["pts_ns"])
    return got


def test_start_is_on_the_clock_of_the_messages(tmp_path, frames):
    """`mocapd replay --out-recording` stamps messages with the file's time (from 0): the
    stored start and an untimed calibration follow that clock, not the wall clock, so
    replaying the recording starts at 0 again; a live recording keeps monotonic time."""
    path = tmp_path / "replayed.mcap"
    cams = {"a": frames[0].camera_model}
    with McapRecorder(path) as rec:
        rec.write_calibration(cams)                    # no time given, before any message
        for f in _file_time_frames(frames):
            rec.write_frame(f)
        assert rec.start_monotonic_ns == 0
    r = read_recording(path)
    meta = r.metadata["mocapd"]
    assert meta["start_monotonic_ns"] == "0" and meta["clock"] == "file" and int(meta["start_unix_ns"]) > 0
    assert r.start_ns == 0
    msgs = list(iter_recording(path))
    assert msgs[0].topic == "/calibration" and msgs[0].log_time_ns == 0      # still written first
    assert read_calibration(path)["a"].size_wh == cams["a"].size_wh
    assert _replayed_pts(path) == [i * 33_333_333 for i in range(5)]

    live = tmp_path / "live.mcap"
    with McapRecorder(live) as rec:
        for f in frames:                               # the synthetic camera: monotonic time
            rec.write_frame(f)
    m = read_recording(live)
    assert m.start_ns == frames[0].timestamp_ns and m.metadata["mocapd"]["clock"] == "monotonic"
    assert _replayed_pts(live)[0] == 0


def test_a_wall_clock_start_with_file_time_messages_reads_from_the_first_message(tmp_path, frames, caplog):
    """Recordings written by replay before the fix: the start is the recorder's monotonic
    time, the frames are at file time (from 0). Reading takes the first message's time."""
    path = tmp_path / "old.mcap"
    with McapRecorder(path, start_ns=time.monotonic_ns() + 5_000_000_000) as rec:
        rec.write_calibration({"a": frames[0].camera_model})      # at the (wall-clock) start
        for f in _file_time_frames(frames):
            rec.write_frame(f)
    r = read_recording(path)
    assert int(r.metadata["mocapd"]["start_monotonic_ns"]) > 5_000_000_000
    assert r.start_ns == 0
    assert _replayed_pts(path) == [i * 33_333_333 for i in range(5)]
    assert any("not on the frames' clock" in rec.getMessage() for rec in caplog.records)
    # a camera that starts late in a consistent recording keeps its offset
    late = tmp_path / "late.mcap"
    with McapRecorder(late, start_ns=0) as rec:
        for f in _file_time_frames(frames, t0_ns=400_000_000):
            rec.write_frame(f)
    assert read_recording(late).start_ns == 0 and _replayed_pts(late)[0] == 400_000_000


# ------------------------------------------------------------- damaged messages, the recorded model
def _hand_written_mcap(path, n, bad):
    """An MCAP of n 32x32 JPEG frames on /A/image, written with the mcap library (not the
    recorder); ``bad``: {index: "jpeg" (bytes that are not an image) | "empty" (none) | "json" (not JSON)}."""
    import base64

    import cv2
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        sid = w.register_schema("foxglove.CompressedImage", "jsonschema",
                                json.dumps(SCHEMAS["foxglove.CompressedImage"]).encode())  # fmt: skip
        ch = w.register_channel("/A/image", "json", sid)
        w.add_metadata("mocapd", {"start_monotonic_ns": "0"})
        for i in range(n):
            jpg = cv2.imencode(".jpg", np.full((32, 32, 3), i * 20, np.uint8))[1].tobytes()
            t = i * 33_333_333
            p = {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "A", "format": "jpeg",
                 "seq": i, "data": base64.b64encode({"jpeg": b"garbage", "empty": b""}.get(bad.get(i), jpg)).decode()}  # fmt: skip
            data = b"{not json" if bad.get(i) == "json" else json.dumps(p).encode()
            w.add_message(ch, log_time=t, publish_time=t, data=data)
        w.finish()


def test_a_message_that_does_not_decode_is_skipped_and_named(tmp_path, caplog):
    """One undecodable frame made McapCamera.read raise; the pipeline reopened the file from
    frame 0, for ever (audit: `mocapd replay` never ended). Now the frame is skipped with a
    warning naming file, camera and seq; the frames after it play. An empty image made OpenCV
    assert (cv2.error, not a None image) and still ended the replay."""
    import logging

    path = tmp_path / "bad.mcap"
    _hand_written_mcap(path, 9, {3: "jpeg", 5: "json", 6: "empty"})
    with caplog.at_level(logging.WARNING, logger="mocapd.cameras"):
        with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False)) as cam:
            got = []
            while (f := cam.read(1.0)) is not None:
                got.append(f.meta["recorded_seq"])
            assert cam.skipped == 3
    assert got == [0, 1, 2, 4, 7, 8]
    msgs = [r.getMessage() for r in caplog.records if "does not decode" in r.getMessage()]
    assert len(msgs) == 3 and "bad.mcap" in msgs[0] and "(seq 3)" in msgs[0] and "camera A" in msgs[0]


def test_replay_keeps_the_recorded_intrinsics(tmp_path):
    """A camera recorded without a rig calibration: its model goes to /<cam>/calibration
    only, and replay used to take the default 70-degree field of view instead (audit: fx
    457.7 for a recorded 687.3). It replays with the recorded model now; a rig /calibration
    still wins over it."""
    cfg = CameraConfig(name="a", kind="synthetic", path="toy", width=96, height=72, realtime=False,
                       hfov_deg=50.0)  # fmt: skip
    with open_camera(cfg) as cam:
        frames = [cam.read(1.0) for _ in range(3)]
    K_rec = frames[0].camera_model.K
    path = tmp_path / "syn.mcap"
    with McapRecorder(path) as rec:
        for f in frames:
            rec.write_frame(f)
    with open_camera(CameraConfig(name="a", kind="mcap", path=str(path), realtime=False)) as cam:
        f = cam.read(1.0)
        assert np.allclose(f.camera_model.K, K_rec) and f.camera_model.size_wh == (96, 72)
    fov70 = CameraModel.from_fov("a", (96, 72), 70.0)
    assert not np.allclose(fov70.K, K_rec)  # the default would have been different
    rig = CameraModel("a", K_rec * [[1.1], [1.1], [1]], np.zeros(5), (96, 72), np.eye(3), np.array([0.0, 0, 2]))
    with McapRecorder(tmp_path / "rig.mcap") as rec:
        rec.write_calibration({"a": rig})
        for f in frames:
            rec.write_frame(f)
    with open_camera(CameraConfig(name="a", kind="mcap", path=str(tmp_path / "rig.mcap"), realtime=False)) as cam:
        for _ in range(3):
            f = cam.read(1.0)
        assert np.allclose(f.camera_model.K, rig.K) and np.allclose(f.camera_model.t, rig.t)


@pytest.mark.parametrize("bad", ["zero K", "NaN t"])
def test_a_recorded_calibration_that_cannot_be_used_is_refused_naming_what_is_wrong(tmp_path, bad):
    """A calibration file gets its intrinsics, R and t checked; a recording's was taken as it
    was: a zero (or null, NaN) K made every 3D keypoint NaN and a NaN t ended triangulation in
    an SVD that did not converge, on every frame of `mocapd replay`. Now such a camera does not
    decode: read_calibration names it, replay goes on without the rig's calibration, and the
    camera plays with its recorded intrinsics when they are usable, else its field of view."""
    from mocapd.daemon.replay import mcap_calibration
    from mocapd.drivers.frame import Frame

    fov = CameraModel.from_fov("A", (32, 24), 60.0)
    if bad == "zero K":
        cam = CameraModel("A", np.diag([0.0, 0.0, 1.0]), np.zeros(5), (32, 24))
    else:
        cam = CameraModel("A", fov.K * 1.5 + np.diag([0, 0, -0.5]), np.zeros(5), (32, 24), t=[np.nan, 0, 0])
    path = tmp_path / "c.mcap"
    with McapRecorder(path) as rec:
        rec.write_calibration({"A": cam}, 10**9)
        for i in range(3):
            rec.write_frame(Frame("A", np.full((24, 32, 3), 40 * i, np.uint8), 10**9 + i * 33_333_333, i))
    why = "fx must be a finite number > 0" if bad == "zero K" else "rotation and translation must be finite"
    with pytest.raises(RecordingError, match=f"camera 'A': {why}"):
        read_calibration(path)
    assert mcap_calibration(path) == {}
    with open_camera(CameraConfig(name="A", kind="mcap", path=str(path), realtime=False)) as c:
        models = [c.read(1.0).camera_model for _ in range(3)]
    for m in models:
        assert m.intrinsics_problems() == [] and np.isfinite(m.R).all() and np.isfinite(m.t).all()
    # the field of view of the camera's config (hfov_deg, 70 by default); the NaN-t take's
    # recorded intrinsics are fine
    want = CameraModel.from_fov("A", (32, 24), 70.0).K if bad == "zero K" else cam.K
    assert np.allclose(models[0].K, want)


def test_a_cut_recording_says_it_ended_early(tmp_path, frames):
    path, _, _ = _chunked_take(tmp_path, frames)
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    with open_camera(CameraConfig(name="a", kind="mcap", path=str(cut), realtime=False)) as cam:
        n = 0
        while cam.read(1.0) is not None:
            n += 1
        assert 0 < n < 20 and "cut.mcap ends early" in cam.incomplete
    with open_camera(CameraConfig(name="a", kind="mcap", path=str(path), realtime=False)) as cam:
        while cam.read(1.0) is not None:
            pass
        assert cam.incomplete is None


def test_the_summary_after_a_damaged_chunk_is_the_read_files_own(tmp_path):
    """After a damaged chunk the reader took the channel table from whatever file had the
    name by then (a rerun writing over it while a replay reads): another file's ids
    relabelled every later message (review). It reads the summary through its own handle."""
    import os

    from mcap.reader import make_reader
    from mcap.writer import Writer

    def write(path, order):
        with open(path, "wb") as fh:
            w = Writer(fh, chunk_size=200)
            w.start()
            sid = w.register_schema("s", "jsonschema", b"{}")
            ids = {t: w.register_channel(t, "json", sid) for t in order}
            for i in range(80):
                t = "/x" if i < 40 else "/y"
                if t not in ids:
                    ids[t] = w.register_channel(t, "json", sid)
                w.add_message(ids[t], i * 1000, json.dumps({"i": i}).encode(), i * 1000)
            w.finish()

    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write(a, [])  # /y's Channel record first comes in a later chunk
    with open(a, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    c = next(c for c in chunks if c.message_end_time >= 40000)  # the chunk that carries /y's record
    data = bytearray(a.read_bytes())
    data[c.chunk_start_offset + c.chunk_length - 20] ^= 0xFF
    a.write_bytes(bytes(data))
    write(b, ["/y", "/x"])  # the same topics, the ids the other way round
    scan = iter_recording(a)
    got = []
    for k, m in enumerate(scan):
        if k == 0:  # the name now leads to the other file; this reader's stays open
            os.rename(a, tmp_path / "was.mcap")
            os.replace(b, a)
        got.append((m.topic, m.payload["i"] < 40))
    assert len(scan.report.damaged) == 1
    assert all(topic == ("/x" if early else "/y") for topic, early in got) and len(got) > 60


def _take_with_a_bad_message(path, frames, topic, schema, data: bytes):
    """Calibration and five frames (with depth) of camera a, and one message of ``data``
    on ``topic`` at 0.5 s, after them."""
    with McapRecorder(path) as rec:
        rec.write_calibration({"a": frames[0].camera_model}, frames[0].timestamp_ns)
        for f in frames:
            rec.write_frame(f)
        with rec._lock:  # (raw bytes: what the recorder itself would never write)
            rec._add_locked(topic, schema, data, 500_000_000)
    return path


def _b64(b: bytes) -> str:
    import base64

    return base64.b64encode(b).decode()


def _png(a) -> bytes:
    import cv2

    return cv2.imencode(".png", a)[1].tobytes()


BAD_MESSAGES = {  # what fuzzing fed read_recording, and what each gave before
    "empty JPEG": ("/a/image", "foxglove.CompressedImage", {"timestamp_ns": 1, "data": ""}),  # cv2.error
    "not JSON": ("/a/image", "foxglove.CompressedImage", b"{not json"),  # KeyError
    "colour depth": ("/a/depth", "foxglove.CompressedImage",
                     {"timestamp_ns": 1, "data": _b64(_png(np.zeros((72, 96, 3), np.uint8)))}),  # dropped unnamed
    "garbage mask": ("/a/mask", "foxglove.CompressedImage", {"timestamp_ns": 1, "data": _b64(b"xx")}),
    "keypoints as a list": ("/a/keypoints", "mocapd.Keypoints2p5D", [1, 2]),  # TypeError
    "keypoints3d of text": ("/keypoints3d", "mocapd.Keypoints3D", {"timestamp_ns": 1, "xyz_m": "x", "conf": []}),
    "pose time infinite": ("/pose", "mocapd.SmplPose", b'{"timestamp_ns": 1e999}'),  # OverflowError
}


@pytest.mark.parametrize("bad", list(BAD_MESSAGES))
def test_read_recording_skips_and_names_a_message_that_does_not_decode(tmp_path, frames, bad, caplog):
    """read_recording promises RecordingError for a file it cannot read; a damaged payload in a
    whole file raised whatever its decoder did (KeyError, cv2.error, OverflowError: a traceback
    from `mocapd refine`), or was dropped unnamed. Now it is skipped as replay skips a bad frame:
    named (topic, log time, why) in report.bad_messages and the log; the rest is read."""
    import logging

    topic, schema, payload = BAD_MESSAGES[bad]
    data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
    path = _take_with_a_bad_message(tmp_path / "bad.mcap", frames, topic, schema, data)
    with caplog.at_level(logging.WARNING, logger="mocapd.recording"):
        rec = read_recording(path)
    assert len(rec.frames["a"]) == 5 and "a" in rec.calibration
    assert all(f.depth_m is not None and f.depth_m.ndim == 2 for f in rec.frames["a"])
    assert len(rec.report.bad_messages) == 1 and rec.report.bad_messages[0].startswith(f"{topic} at 0.500 s: ")
    assert any("bad.mcap" in r.getMessage() and f"{topic} at 0.500 s" in r.getMessage() for r in caplog.records)
    assert rec.complete  # (the file's records are whole)
    assert not rec.poses  # (a pose that does not decode leaves no empty list behind)


def _take_with_foreign_depth(path, frames, payload: dict):
    """Calibration and the five frames of camera a, frame 2's depth in a ``/a/depth`` message
    of ``payload`` (a foreign writer's) at that frame's log time."""
    import dataclasses

    with McapRecorder(path) as rec:
        rec.write_calibration({"a": frames[0].camera_model}, frames[0].timestamp_ns)
        for i, f in enumerate(frames):
            rec.write_frame(dataclasses.replace(f, depth_m=None) if i == 2 else f)
        with rec._lock:
            rec._add_locked("/a/depth", "foxglove.CompressedImage", json.dumps(payload).encode(),
                            frames[2].timestamp_ns)
    return path


def test_read_recording_names_a_depth_image_of_another_size_than_its_frame(tmp_path, frames):
    """A depth map of 48x36 recorded with a 96x72 frame has no depth per pixel of it: the frame
    is read without depth, as before, when the depth was dropped unnamed; now it is named in
    report.bad_messages (at its frame's time), as replay names it."""
    mm = np.full((36, 48), 1500, np.uint16)  # (a foreign writer: a Frame refuses it)
    path = _take_with_foreign_depth(tmp_path / "d.mcap", frames,
                                    {"timestamp_ns": frames[2].timestamp_ns, "format": "png", "data": _b64(_png(mm))})
    rec = read_recording(path)
    assert [f.depth_m is None for f in rec.frames["a"]] == [False, False, True, False, False]
    assert len(rec.report.bad_messages) == 1
    assert rec.report.bad_messages[0] == (f"/a/depth at {frames[2].timestamp_ns * 1e-9:.3f} s (its frame's time): "
                                          "a 48x36 depth image for a 96x72 frame")


@pytest.mark.parametrize(("stamp", "why"), [
    ({"timestamp_ns": "soon"}, "ValueError: invalid literal for int() with base 10: 'soon'"),
    ({"timestamp_ns": 2**70}, "ValueError: time 1180591620717411303424 ns is out of range (0 to 2^63 - 1 ns)"),
    ({"timestamp": {"sec": 0}}, "no 'nsec' field"),
], ids=["not a number", "outside int64", "no nsec"])
def test_read_recording_names_a_depth_message_whose_time_does_not_read(tmp_path, frames, stamp, why):
    """A depth message whose time does not read cannot be paired with its frame: it is named in
    report.bad_messages (topic, log time, why), as replay names it and counts it in
    skipped_depth; the frame it belonged to is read, without depth."""
    mm = np.full((72, 96), 1500, np.uint16)  # (the frame's size: only the time is wrong)
    path = _take_with_foreign_depth(tmp_path / "d.mcap", frames, {**stamp, "format": "png", "data": _b64(_png(mm))})
    rec = read_recording(path)
    assert [f.depth_m is None for f in rec.frames["a"]] == [False, False, True, False, False]
    assert rec.report.bad_messages == [f"/a/depth at {frames[2].timestamp_ns * 1e-9:.3f} s: {why}"]


@pytest.mark.parametrize("stamp", ["1180591620717411303424", "-1", "NaN", "Infinity"])
@pytest.mark.parametrize("topic", ["/a/keypoints", "/keypoints3d", "/pose"])
def test_a_recorded_time_that_is_no_int64_nanosecond_count_is_a_bad_message(tmp_path, frames, topic, stamp):
    """Keypoints, 3D keypoints and poses took their timestamp_ns as int() gave it: a time of 2^70
    ns or a negative one was read, and later overflowed the int64 arithmetic on times (numpy
    arrays of them, the jump gate). Now such a message is skipped and named, as a frame time
    outside 0 .. 2^63 - 1 ns is (NaN and infinity were refused by int() already)."""
    good = tmp_path / "good.mcap"
    with McapRecorder(good) as rec:
        rec.write_keypoints(kp2("a", 1, 0))
        rec.write_keypoints3d(kp3(1, 0))
        rec.write_pose(pose(1, 0))
    m = next(iter(iter_recording(good, topics={topic})))
    data = json.dumps({**m.payload, "timestamp_ns": 0}).replace('"timestamp_ns": 0', f'"timestamp_ns": {stamp}')
    path = _take_with_a_bad_message(tmp_path / "bad.mcap", frames, topic, m.schema, data.encode())
    rec = read_recording(path)
    assert len(rec.report.bad_messages) == 1 and rec.report.bad_messages[0].startswith(f"{topic} at 0.500 s: ")
    assert not rec.keypoints and not rec.keypoints3d and not rec.poses and len(rec.frames["a"]) == 5


@pytest.mark.parametrize("payload", [b"{not json", b'{"cameras": [{"name": "a"}]}'])
def test_a_calibration_that_does_not_decode_is_refused_naming_file_and_message(tmp_path, frames, payload):
    """A /calibration that does not decode raised a bare KeyError. Skipping it would leave every
    frame uncalibrated, and a job would then say the recording has no calibration: it is refused,
    naming the file, the message and what is wrong."""
    path = _take_with_a_bad_message(tmp_path / "cal.mcap", frames, "/calibration", "mocapd.Calibration", payload)
    why = "the payload is not JSON" if payload.startswith(b"{not") else "no 'K' field"
    with pytest.raises(RecordingError, match=rf"cal.mcap: the calibration on /calibration at 0.500 s "
                                             rf"does not decode \({why}\)"):
        read_recording(path, images=False)
    first = tmp_path / "first.mcap"
    with McapRecorder(first) as rec:
        with rec._lock:
            rec._add_locked("/calibration", "mocapd.Calibration", payload, 0)
    with pytest.raises(RecordingError, match=rf"first.mcap: the calibration .* \({why}\)"):
        read_calibration(first)


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the data section's records, from after the magic."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, op, length))
        if op == 0x02:  # the footer
            break
        pos += 9 + length
    return out


def test_a_recording_where_no_file_can_be_made_is_a_recording_error(tmp_path):
    """The recording's folder cannot be made (a file stands where a folder should): the error
    names the recording, not a bare OSError."""
    (tmp_path / "takes").write_text("a file, not a folder")
    with pytest.raises(
        RecordingError, match=r"cannot create recording .*takes/a\.mcap: \[Errno \d+\]"
    ):
        McapRecorder(tmp_path / "takes" / "a.mcap")


@contextlib.contextmanager
def _disk_full(writer, method: str):
    """``writer.<method>`` raises ENOSPC inside the block (the disk is full), as before after it."""
    real = getattr(writer, method)

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    setattr(writer, method, full)
    try:
        yield
    finally:
        setattr(writer, method, real)


def test_a_disk_that_refuses_a_message_is_a_recording_error_and_the_recording_goes_on(
    tmp_path, frames
):
    """The disk refuses a write (full): RecordingError names the recording and why; once there
    is room again the recording goes on and the file reads whole, the refused frame missing."""
    path = tmp_path / "r.mcap"
    rec = McapRecorder(path)
    rec.write_frame(frames[0])
    with _disk_full(rec._w, "add_message"), pytest.raises(RecordingError, match=rf"writing {path}: .*No space left"):
        rec.write_frame(frames[1])
    for f in frames[2:]:
        rec.write_frame(f)
    rec.close()
    r = read_recording(path)
    assert r.complete and r.report.error is None
    assert [f.timestamp_ns for f in r.frames["a"]] == [frames[k].timestamp_ns for k in (0, 2, 3, 4)]


def test_a_disk_that_refuses_the_close_is_a_recording_error_and_the_recorder_is_closed(
    tmp_path, frames
):
    """The summary and footer cannot be written (disk full at the stop): RecordingError names
    the recording; the recorder counts as closed (a second close does not try again) and its
    file is closed (it stayed open: a file handle lost at each failed stop or reload)."""
    path = tmp_path / "r.mcap"
    rec = McapRecorder(path)
    rec.write_frame(frames[0])

    def full():
        raise OSError(28, "No space left on device")

    rec._w.finish = full
    with pytest.raises(RecordingError, match=rf"closing {path}: .*No space left on device"):
        rec.close()
    assert rec.closed and rec._f.closed
    rec.close()


def test_a_damaged_record_outside_the_chunks_ends_the_read_naming_its_byte(tmp_path, frames):
    """A metadata record whose own fields are damaged (a length leading past its end) ends the
    readable part there: the report names its byte and opcode; what came before is kept."""
    path = tmp_path / "r.mcap"
    with McapRecorder(path) as rec:
        for f in frames:
            rec.write_frame(f)
    data = bytearray(path.read_bytes())
    (pos, _, _), *_ = [r for r in _records(bytes(data)) if r[1] == 0x0C]
    data[pos + 9 : pos + 13] = (2**31).to_bytes(4, "little")  # its name's length
    path.write_bytes(bytes(data))
    r = read_recording(path, images=False)
    assert not r.complete and r.report.read_bytes == pos
    assert r.report.error.startswith(f"corrupt record at byte {pos} (opcode 0xc): ")


def test_a_disk_that_refuses_the_start_record_is_a_recording_error_and_the_file_still_gets_it(tmp_path, frames):
    """The ``mocapd`` metadata (the take's start) is written before the first message: a disk
    that refuses it is a RecordingError naming the file, and the next write writes it, so the
    file keeps its start and the frames written once there is room again."""
    path = tmp_path / "r.mcap"
    rec = McapRecorder(path)
    with _disk_full(rec._w, "add_metadata"), pytest.raises(RecordingError, match=rf"writing {path}: .*No space left"):
        rec.write_frame(frames[0])
    for f in frames[1:]:
        rec.write_frame(f)
    rec.close()
    r = read_recording(path)
    assert r.complete and not r.report.truncated
    assert int(r.metadata["mocapd"]["start_monotonic_ns"]) == frames[0].timestamp_ns
    assert [f.timestamp_ns for f in r.frames["a"]] == [f.timestamp_ns for f in frames[1:]]


class _Ticks:
    """The flusher's stop event: ``n`` ticks, then stop (a flusher still ticking past ``n`` fails)."""

    def __init__(self, n):
        self.n, self.waits = n, 0

    def wait(self, _period):
        self.waits += 1
        assert self.waits <= self.n + 1, "the flusher did not stop"
        return self.waits > self.n


def test_the_flusher_logs_a_refusing_disk_every_100th_tick_with_the_count(tmp_path, frames, caplog):
    """250 refused flushes in a row (a full disk for a minute): the first is logged, then the
    count at every 100th, not 250 lines."""
    import weakref

    rec = McapRecorder(tmp_path / "r.mcap", RecordingConfig(chunk_seconds=3600))
    rec.write_frame(frames[0])
    rec._pending_since = time.monotonic() - 7200  # a chunk open past chunk_seconds
    real = rec._w.flush

    def full():
        raise OSError(28, "No space left on device")

    rec._w.flush = full
    try:
        with caplog.at_level("INFO", logger="mocapd.recording"):
            McapRecorder._flush_loop(weakref.ref(rec), _Ticks(250), 0.0)
    finally:
        rec._w.flush = real
        rec.close()
    logged = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(logged) == 3 and "flush failed" in logged[0]
    assert "100 flushes refused so far" in logged[1] and "200 flushes refused so far" in logged[2]
    assert all("No space left on device" in m for m in logged)


def test_the_flusher_ends_with_its_recorder_closed_or_gone(tmp_path):
    import gc
    import weakref

    rec = McapRecorder(tmp_path / "r.mcap")
    rec.close()
    ticks = _Ticks(50)
    McapRecorder._flush_loop(weakref.ref(rec), ticks, 0.0)
    assert ticks.waits == 1
    rec = McapRecorder(tmp_path / "s.mcap")
    ref = weakref.ref(rec)
    rec._stop.set()  # (its own flusher out of the way)
    rec._flusher.join(5.0)
    del rec
    gc.collect()
    ticks = _Ticks(50)
    McapRecorder._flush_loop(ref, ticks, 0.0)
    assert ticks.waits == 1


def test_flush_puts_what_was_written_on_disk_and_a_closed_recorder_refuses_writes(tmp_path, frames):
    path = tmp_path / "r.mcap"
    rec = McapRecorder(path, RecordingConfig(chunk_seconds=3600))
    for f in frames[:3]:
        rec.write_frame(f)
    rec.flush()
    r = read_recording(path)  # still open for writing: the chunks so far read whole
    assert len(r.frames["a"]) == 3 and r.lost_bytes == 0 and r.report.truncated
    rec.close()
    rec.flush()  # a no-op once closed
    cam = CameraModel("a", np.array([[80.0, 0, 48], [0, 80, 36], [0, 0, 1]]), np.zeros(5), (96, 72))
    with pytest.raises(RecordingError, match="is closed"):
        rec.write_calibration({"a": cam})
    with pytest.raises(RecordingError, match="is closed"):
        rec.write_calibration({"a": cam}, timestamp_ns=frames[0].timestamp_ns)
    assert len(read_recording(path).frames["a"]) == 3


def test_frames_off_records_the_rest_without_images(tmp_path, frames):
    path = tmp_path / "r.mcap"
    with McapRecorder(path, RecordingConfig(frames=False)) as rec:
        for i, f in enumerate(frames):
            rec.write_frame(f)
            rec.write_keypoints(kp2("a", f.timestamp_ns, i))
    r = read_recording(path)
    assert r.frames == {} and not any(t.endswith(("/image", "/depth")) for t in r.topics)
    assert [k.timestamp_ns for k in r.keypoints["a"]] == [f.timestamp_ns for f in frames]


def test_a_recording_written_without_chunks_reads_whole(tmp_path):
    """MCAP lets messages stand outside chunks (a writer with chunking off, as other tools
    write): they are read as those inside one."""
    import base64

    import cv2
    from mcap.writer import Writer

    path = tmp_path / "flat.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, use_chunking=False)
        w.start(profile="", library="test")
        sid = w.register_schema("foxglove.CompressedImage", "jsonschema",
                                json.dumps(SCHEMAS["foxglove.CompressedImage"]).encode())
        ch = w.register_channel("/A/image", "json", sid)
        for i in range(4):
            jpg = cv2.imencode(".jpg", np.full((16, 16, 3), 40 * i, np.uint8))[1].tobytes()
            t = 1_000_000_000 + i * 33_333_333
            p = {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "A", "format": "jpeg",
                 "seq": i, "data": base64.b64encode(jpg).decode()}
            w.add_message(ch, log_time=t, publish_time=t, data=json.dumps(p).encode())
        w.finish()
    r = read_recording(path)
    assert r.complete and [f.seq for f in r.frames["A"]] == [0, 1, 2, 3]
    assert r.start_ns is None  # no mocapd metadata: no stored start


def test_a_take_of_many_bad_messages_logs_five_and_then_the_count(tmp_path, caplog):
    path = tmp_path / "bad.mcap"
    _hand_written_mcap(path, 10, {i: "json" for i in range(1, 9)})
    with caplog.at_level("WARNING", logger="mocapd.recording"):
        r = read_recording(path)
    assert [f.seq for f in r.frames["A"]] == [0, 9] and len(r.report.bad_messages) == 8
    named = [m for m in caplog.messages if m.endswith("; skipped")]
    assert len(named) == 5 and "/A/image at 0.033 s" in named[0]
    assert any("8 messages did not decode and were skipped" in m for m in caplog.messages)
