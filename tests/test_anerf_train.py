"""A-NeRF training mechanics on a tiny synthetic scene (CPU)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="PyTorch (the refine extra) is not installed (make setup REFINE=0)")

from mocapd.fitting.anerf.toy import make_toy_scene  # noqa: E402
from mocapd.fitting.anerf.trainer import PRESETS, ANeRFTrainer, TrainSettings  # noqa: E402

pytestmark = [pytest.mark.torch, pytest.mark.usefixtures("torch_one_thread")]


def _settings(**kw) -> TrainSettings:
    p = dict(PRESETS["cpu"])
    p.pop("max_side")
    p.update(render_every=0, ckpt_every=10_000)
    p.update(kw)
    return TrainSettings(**p)


def test_gradients_reach_the_poses_once_released(tmp_path):
    scene, _, _ = make_toy_scene(n_frames=3, n_cameras=2, size_wh=(20, 20))
    tr = ANeRFTrainer(scene, _settings(n_rays=64, pose_start=2, pose_gate_psnr=-1e9, pose_step_every=1), tmp_path)
    before = tr.rot6d.detach().clone(), tr.trans.detach().clone()
    tr.train_step()
    assert tr.rot6d.grad is None and not tr.pose_active()  # frozen before pose_start
    tr.train_step()
    assert tr.pose_active()
    tr.train_step()
    assert torch.equal(tr.rot6d.detach(), before[0]) is False
    assert not torch.equal(tr.trans.detach(), before[1])
    rep_pose = tr.refined()
    assert rep_pose["pose_aa"].shape == (3, 24, 3) and np.array_equal(rep_pose["betas"], scene.betas)


def test_checkpoint_resume_is_bit_for_bit(tmp_path):
    scene, _, _ = make_toy_scene(n_frames=3, n_cameras=2, size_wh=(20, 20))
    s = _settings(iters=8, n_rays=48, n_coarse=8, n_fine=4, pose_start=3, pose_gate_psnr=-1e9, pose_step_every=2,
                  ckpt_every=4)
    a = ANeRFTrainer(scene, s, tmp_path / "a")
    a.train(show_progress=False)
    b = ANeRFTrainer(scene, s, tmp_path / "b")
    assert b.train(show_progress=False, stop_at=5) == {"step": 5, "finished": False}
    c = ANeRFTrainer(scene, s, tmp_path / "b")  # a new process would do the same
    c.train(show_progress=False)
    assert c.step == 8
    for x, y in [(a.rot6d, c.rot6d), (a.trans, c.trans)] + list(zip(a.coarse.parameters(), c.coarse.parameters(), strict=False)):
        assert torch.equal(x.detach(), y.detach())
    assert a.history == c.history


@pytest.mark.slow
def test_toy_refinement_loss_falls_and_pose_error_drops(tmp_path):
    """3 views, 6 frames; two frames have the root 5 cm off. The body is learnt from
    all frames, then the poses are released: the shifted frames move back."""
    scene, pose, trans = make_toy_scene(n_frames=6, n_cameras=3, size_wh=(32, 32), rot_noise_rad=0.0,
                                        trans_noise_m=0.05, noisy_frames=[1, 4])
    s = _settings(iters=220, pose_start=120, pose_gate_psnr=0.0, w_smooth=0.0, render_every=110)
    tr = ANeRFTrainer(scene, s, tmp_path)
    J0 = tr.refined()["joints"]
    rep = tr.train(show_progress=False)
    r = tr.refined()
    h = np.asarray(tr.history)
    assert h[-30:, 2].mean() < 0.6 * h[:10, 2].mean()  # photometric loss falls
    assert rep["pose_active_from"] == 120
    bad = [1, 4]
    t_before = np.linalg.norm(scene.trans[bad] - trans[bad], axis=-1).mean()
    t_after = np.linalg.norm(r["trans"][bad] - trans[bad], axis=-1).mean()
    j_before = np.linalg.norm(J0[bad] - scene.gt_joints[bad], axis=-1).mean()
    j_after = np.linalg.norm(r["joints"][bad] - scene.gt_joints[bad], axis=-1).mean()
    assert t_after < 0.7 * t_before, (t_before, t_after)
    assert j_after < 0.8 * j_before, (j_before, j_after)
    assert (tmp_path / "report.json").exists() and (tmp_path / "renders" / "final.png").exists()
    assert np.isfinite(rep["psnr_box_db"]) and rep["pose_change"]["mean_trans_mm"] > 5


def test_settings_follow_preset_then_config_then_overrides():
    from mocapd.daemon.config import RefineConfig
    from mocapd.fitting.anerf.trainer import settings_from_config

    s, side = settings_from_config(RefineConfig(preset="gpu"))
    assert (s.arch, s.n_coarse, s.n_fine, side) == ("paper", 64, 16, PRESETS["gpu"]["max_side"])
    assert (s.cutoff_t_m, s.tau_start, s.tau_max, s.dist_freqs, s.ray_freqs, s.code_size) == (0.5, 20, 2000, 7, 4, 16)
    s, side = settings_from_config(RefineConfig(preset="gpu", arch="small", iters=10, max_side=64), n_rays=8)
    assert (s.arch, s.iters, s.n_rays, side) == ("small", 10, 8, 64)


def test_gpu_preset_network_runs_a_step_on_cpu(tmp_path):
    """The paper's 8×256 network with 64 + 16 samples (the GPU preset), a few rays."""
    from mocapd.daemon.config import RefineConfig
    from mocapd.fitting.anerf.trainer import settings_from_config

    scene, _, _ = make_toy_scene(n_frames=2, n_cameras=1, size_wh=(16, 16))
    s, _ = settings_from_config(RefineConfig(preset="gpu"), n_rays=16, render_every=0)
    tr = ANeRFTrainer(scene, s, tmp_path)
    rec = tr.train_step()
    assert np.isfinite(rec["loss"]) and len(tr.coarse.trunk) == 8
