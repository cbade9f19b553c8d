"""`mocapd demo`: says plainly what it cannot do; on the real clip writes every promised file."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import cv2
import numpy as np
import pytest

from mocapd.daemon import demo


def test_missing_parts_are_named_not_faked(monkeypatch, capsys):
    monkeypatch.setattr(demo, "NEEDS", demo.NEEDS + [("teleporter", "mocapd.no_such_module", "X")])
    missing = demo.missing_parts(False)
    assert any(m.startswith("teleporter (mocapd.no_such_module") for m in missing)

    class A:
        multiview = False
        config = None

    assert demo.main(A()) == 3
    err = capsys.readouterr().err
    assert "cannot run the full pipeline yet" in err and "teleporter" in err


def test_overlay_draws_keypoints_and_mesh(tmp_path):
    from mocapd.calibration.camera import CameraModel
    from mocapd.daemon.pipeline import FrameResult
    from mocapd.daemon.replay import ReplayRun
    from mocapd.fitting.toy_body import make_toy_body
    from mocapd.fitting.types import BodyPose, Keypoints2p5D

    body = make_toy_body()
    vid = tmp_path / "v.mp4"
    w = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*"mp4v"), 30, (320, 480))
    for _ in range(6):
        w.write(np.full((480, 320, 3), 30, np.uint8))
    w.release()
    cam = CameraModel.from_fov("c", (320, 480), 60)
    trans = np.array([0.0, -0.9, 3.0])
    aa = np.zeros((24, 3))
    aa[0] = [np.pi, 0, 0]  # y up body into the y-down camera
    joints = body.joints(aa.reshape(1, 72), None, trans[None])[0]
    kps = body.keypoints(aa.reshape(1, 72), None, trans[None])[0]
    pose = BodyPose(0, aa, np.zeros(10), trans, 1.0, joints, kps, frame="camera:c")
    uv = cam.project_cam(kps)
    kp = Keypoints2p5D("c", 0, uv, np.zeros(26), np.ones(26))
    results = [FrameResult(i, int(i * 1e9 / 30), {"c": kp}, None, pose, "tracking", {}, 1.0) for i in range(6)]
    run = ReplayRun(results, ["c"], 1.0, {}, {})
    info = demo.render_overlay(vid, run, "c", cam, body, tmp_path / "o.mp4", tmp_path / "s.png", scale=1.0)
    assert info == {"frames": 6, "with_keypoints": 6, "with_mesh": 6}
    cap = cv2.VideoCapture(str(tmp_path / "o.mp4"))
    ok, img = cap.read()
    assert ok
    changed = np.abs(img.astype(int) - 30).sum(axis=2) > 40
    u, v = np.round(cam.project_cam(joints[0:1])[0]).astype(int)
    assert changed[v - 5:v + 5, u - 5:u + 5].any()  # something drawn at the pelvis
    assert changed.mean() > 0.02 and cv2.imread(str(tmp_path / "s.png")) is not None
    # a pose lifted in another camera's own frame is not drawn on this view (it was, as if in this
    # camera's frame: a body in the wrong place); its keypoints still are
    other = dataclasses.replace(pose, frame="camera:d")
    run = ReplayRun([dataclasses.replace(r, pose=other) for r in results], ["c", "d"], 1.0, {}, {})
    info = demo.render_overlay(vid, run, "c", cam, body, tmp_path / "o2.mp4", None, scale=1.0)
    assert info == {"frames": 6, "with_keypoints": 6, "with_mesh": 0}


@pytest.mark.slow
@pytest.mark.realdata
def test_demo_on_the_real_clip_writes_everything(tmp_path, pose2sim_demo):
    args = []
    from mocapd.daemon.errors import MocapError
    from mocapd.fitting.body_model import load_body_model

    try:
        load_body_model("open")
    except MocapError:
        from mocapd.fitting.body_model import save_body_model
        from mocapd.fitting.toy_body import make_toy_body

        save_body_model(make_toy_body(), tmp_path / "toy.npz")
        (tmp_path / "c.toml").write_text(f'[fitting]\nbody = "{tmp_path / "toy.npz"}"\n')
        args = ["--config", str(tmp_path / "c.toml")]
    missing = demo.missing_parts(False, str(tmp_path / "toy.npz") if args else "open")
    if missing:
        pytest.skip(f"demo parts missing: {missing}")
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "mocapd.daemon.cli", "demo", *args, "--out", str(out),
                        "--max-frames", "6", "--no-preview"], capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    for f in ("demo.mcap", "poses.npz", "overlay.mp4", "contact_sheet.png", "calibration.toml"):
        assert (out / f).stat().st_size > 0, f
    for word in ("frames", "tracking", "perception latency", "e2e latency", "sink vmc", "sink websocket"):
        assert word in r.stdout
    d = np.load(out / "poses.npz")
    assert d["poses"].shape == (6, 72)
