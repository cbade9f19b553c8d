"""Real input: the Pose2Sim demo's four 60 fps videos as a camera rig, recorded and replayed."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.daemon.config import CameraConfig
from mocapd.drivers.cameras import open_camera, sync_timelines
from mocapd.drivers.cameras.grouping import FrameGrouper
from mocapd.drivers.recording import McapRecorder, read_recording

pytestmark = pytest.mark.realdata
N = 8


def grouped(cams, n):
    sync_timelines(cams)
    g = FrameGrouper([c.name for c in cams], tolerance_ms=8, max_wait_ms=40)
    sets, frames = [], {c.name: [] for c in cams}
    for _ in range(n):
        for c in cams:
            f = c.read(2.0)
            assert f is not None
            frames[c.name].append(f)
            g.push(f)
        sets += g.poll()
    return sets + g.flush(), frames


def test_pose2sim_videos_group_record_and_replay(pose2sim_demo, tmp_path):
    from mocapd.calibration.formats import import_qca

    calib = import_qca(pose2sim_demo / "calibration" / "Calib.qca.txt")
    names = sorted(calib)
    cams = [open_camera(CameraConfig(name=n, kind="video", path=str(pose2sim_demo / "videos" / f"{n}.mp4"),
                                     realtime=False), calib[n]).open() for n in names]
    try:
        assert all(c.frame_count == 100 for c in cams)
        sets, frames = grouped(cams, N)
    finally:
        for c in cams:
            c.close()
    assert len(sets) == N and all(s.complete and s.spread_ms == 0 for s in sets)
    f0 = sets[1].frames[names[0]]
    assert f0.size_wh == (1080, 1920) and f0.camera_model is calib[names[0]]
    assert np.diff([s.timestamp_ns for s in sets]).mean() == pytest.approx(1e9 / 60, abs=1)  # the file's 60 fps

    path = tmp_path / "p2s.mcap"
    with McapRecorder(path) as rec:
        rec.write_calibration(calib)
        for s in sets:
            for f in s.frames.values():
                rec.write_frame(f)
    rec_back = read_recording(path)
    assert rec_back.complete and rec_back.cameras == names
    assert all(len(v) == N for v in rec_back.frames.values())
    err = np.abs(rec_back.frames[names[2]][5].image_bgr.astype(int) - frames[names[2]][5].image_bgr).mean()
    assert err < 4.0                                           # JPEG q85 on real footage

    replay = [open_camera(CameraConfig(name=n, kind="mcap", path=str(path), realtime=False)).open() for n in names]
    try:
        sets2, _ = grouped(replay, N)
        assert all(c.camera_model is not None and np.allclose(c.camera_model.K, calib[c.name].K) for c in replay)
    finally:
        for c in replay:
            c.close()
    assert len(sets2) == N and all(s.complete for s in sets2)
    d1 = np.diff([s.timestamp_ns for s in sets])
    d2 = np.diff([s.timestamp_ns for s in sets2])
    assert np.array_equal(d1, d2)                               # the recorded timing replays exactly
