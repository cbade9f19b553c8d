"""A-NeRF on the real Pose2Sim demo: the held-out-view protocol and the training
mechanics on real frames (a few frames, tiny images; the measured drop is
bench/anerf.py's job, not a test's)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="PyTorch (the refine extra) is not installed (make setup REFINE=0)")

from tests.scripts import load_script  # noqa: E402

pytestmark = [pytest.mark.torch, pytest.mark.realdata, pytest.mark.slow]

FRAMES = 4


@pytest.fixture(scope="module")
def demo_recs(tmp_path_factory):
    from mocapd.daemon.errors import DatasetUnavailable

    try:
        from mocapd.daemon.datasets import pose2sim_demo

        pose2sim_demo()
    except DatasetUnavailable as e:
        pytest.skip(f"Pose2Sim demo not available: {e}")
    bench = load_script("bench/anerf.py", "bench_anerf_real")
    out = tmp_path_factory.mktemp("anerf_demo")
    rt, ho = bench.demo_recordings(out, FRAMES)
    return bench, rt, ho


def test_heldout_view_never_enters_the_realtime_path(demo_recs):
    from mocapd.drivers.recording import read_recording

    bench, rt, ho = demo_recs
    rec = read_recording(rt)
    assert rec.cameras == ["cam01", "cam02", "cam03"]
    assert "cam04" not in rec.keypoints and "cam04" not in rec.frames
    poses = rec.poses["/pose"]
    assert len(poses) >= FRAMES and poses[0].frame == "world"
    held = read_recording(ho)
    assert held.cameras == ["cam04"] and len(held.keypoints["cam04"]) >= FRAMES


def test_heldout_reprojection_of_the_realtime_poses(demo_recs):
    """The realtime poses from three views land near cam04's own detections (a
    wrong camera, a 1080/1088 px rescale or a timing mismatch would not), and
    a pose moved by 10 cm scores worse."""
    from mocapd.daemon.config import RefineConfig
    from mocapd.fitting import load_body_model
    from mocapd.fitting.anerf.job import scene_from_recording

    bench, rt, ho = demo_recs
    view = bench.HeldOutView(ho)
    assert view.cam.size_wh == (1088, 1920)
    body = load_body_model("open")
    scene = scene_from_recording(rt, RefineConfig(preset="cpu", device="cpu"), 96, body=body, max_frames=FRAMES)
    e = view.errors(body, scene.timestamps_ns, scene.pose_aa, scene.betas, scene.trans, scene.scale)
    assert e.shape == (FRAMES, 26)
    s = bench._stats(e)
    assert s["n"] > FRAMES * 15 and s["median"] < 45.0
    sideways = 0.1 * view.cam.R[0]  # 10 cm along cam04's image x axis
    moved = view.errors(body, scene.timestamps_ns, scene.pose_aa, scene.betas, scene.trans + sideways, scene.scale)
    assert bench._stats(moved)["median"] > s["median"] + 10
    # the scene's cameras (crop-adapted, then resized) put the realtime joints inside the person masks
    from mocapd.fitting.anerf.scene import dilate

    J = body.joints(scene.pose_aa[0].reshape(72), scene.betas[0], scene.trans[0][None], scene.scale[0])[0]
    for c, cam in enumerate(scene.cameras):
        uv = np.round(cam.project(J)).astype(int)
        W, H = cam.size_wh
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        assert ok.mean() > 0.9
        assert dilate(scene.masks[0, c], 2)[uv[ok, 1], uv[ok, 0]].mean() > 0.8, scene.meta["cameras"][c]


def test_training_on_real_frames_learns_the_person_and_moves_the_poses(demo_recs, tmp_path):
    from mocapd.daemon.config import RefineConfig
    from mocapd.fitting import load_body_model
    from mocapd.fitting.anerf.job import scene_from_recording
    from mocapd.fitting.anerf.trainer import ANeRFTrainer, settings_from_config

    torch.set_num_threads(1)
    bench, rt, ho = demo_recs
    body = load_body_model("open")
    cfg = RefineConfig(preset="cpu", device="cpu")
    s, side = settings_from_config(cfg, iters=160, pose_start=120, pose_gate_psnr=-1e9, render_every=0,
                                   n_rays=128, n_coarse=16, n_fine=0, max_side=96)
    scene = scene_from_recording(rt, cfg, side, body=body, max_frames=FRAMES)
    assert scene.masks.any(axis=(2, 3)).all()  # the recorded person masks, every frame and view
    tr = ANeRFTrainer(scene, s, tmp_path, device="cpu")
    first = [tr.train_step()["photo"] for _ in range(20)]
    while tr.step < s.iters:
        tr.train_step()
        if tr.step == s.pose_start + 1:
            assert tr.rot6d.grad is not None and float(tr.rot6d.grad.abs().sum()) > 0
    last = [h[2] for h in tr.history[-20:]]
    assert np.mean(last) < 0.7 * np.mean(first)
    assert tr.ema_psnr > tr.bg_psnr + 2.0  # the NeRF explains the person better than the background does
    r = tr.refined()
    assert np.abs(r["joints"] - r["joints_init"]).max() > 1e-4
