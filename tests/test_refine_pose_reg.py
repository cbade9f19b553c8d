"""refine.pose_reg_per: the pose regulariser's tolerance per joint (the default) or once
per frame for the whole pose (the paper's Eq. 2), from the config to the training step."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch", reason="PyTorch (the refine extra) is not installed (make setup REFINE=0)")

sys.path.insert(0, str(Path(__file__).parent))
from refine_helpers import TINY, refine_cfg, scene_file_fixture  # noqa: E402

from mocapd.daemon.errors import ConfigError  # noqa: E402

pytestmark = [pytest.mark.torch, pytest.mark.usefixtures("torch_one_thread")]

scene_file = scene_file_fixture(n_frames=3, n_cameras=2, size_wh=(16, 16))


def test_the_config_chooses_the_form_and_a_bad_one_is_named(tmp_path):
    from mocapd.daemon.config import RefineConfig
    from mocapd.fitting.anerf.trainer import settings_from_config

    assert settings_from_config(refine_cfg(tmp_path))[0].pose_reg_per == "joint"
    assert settings_from_config(refine_cfg(tmp_path, pose_reg_per="frame"))[0].pose_reg_per == "frame"
    with pytest.raises(ConfigError, match="pose_reg_per = 'pose'"):  # (a job file's overrides)
        settings_from_config(refine_cfg(tmp_path), pose_reg_per="pose")
    with pytest.raises(ValueError, match="pose_reg_per"):
        RefineConfig(pose_reg_per="pose")


@pytest.mark.parametrize("per", ["joint", "frame"])
def test_the_training_step_uses_the_configured_form(tmp_path, scene_file, per):
    from mocapd.fitting.anerf.losses import pose_regulariser
    from mocapd.fitting.anerf.scene import RefineScene
    from mocapd.fitting.anerf.trainer import ANeRFTrainer, settings_from_config

    s, _ = settings_from_config(refine_cfg(tmp_path, pose_reg_per=per), **TINY)
    tr = ANeRFTrainer(RefineScene.load(scene_file), s, tmp_path / "t")
    with torch.no_grad():  # two joints of frame 0 by 0.08 each: 0.0064 apiece, 0.0128 together
        tr.rot6d[0, 5, 0] += 0.08
        tr.rot6d[0, 7, 3] += 0.08
    want = float(pose_regulariser(tr.rot6d.detach(), tr.rot6d_init, 0.01, per))
    tr.pose_active_from = 0
    rec = tr.train_step()
    assert rec["reg"] == pytest.approx(want, rel=1e-5)
    # per joint each change is inside ε: free; per frame 0.0128 − 0.01 over the 3 frames
    assert want == (0.0 if per == "joint" else pytest.approx(0.0028 / 3, rel=1e-4))


def test_a_checkpoint_made_before_the_setting_existed_resumes(tmp_path, scene_file):
    from mocapd.fitting.anerf.scene import RefineScene
    from mocapd.fitting.anerf.trainer import ANeRFTrainer, settings_from_config

    s, _ = settings_from_config(refine_cfg(tmp_path), **TINY)
    out = tmp_path / "job"
    tr = ANeRFTrainer(RefineScene.load(scene_file), s, out)
    tr.train(show_progress=False, stop_at=2)
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    del ck["settings"]["pose_reg_per"]  # as a worker before the upgrade saved it
    torch.save(ck, out / "checkpoint.pt")
    assert ANeRFTrainer(RefineScene.load(scene_file), s, out).load_checkpoint()
    s2, _ = settings_from_config(refine_cfg(tmp_path, pose_reg_per="frame"), **TINY)
    assert not ANeRFTrainer(RefineScene.load(scene_file), s2, out).load_checkpoint()  # (its form was "joint")
