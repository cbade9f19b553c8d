"""What the refine tests share: a queue config in a test's folder and a saved toy scene
(and a module's fixture of one)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mocapd.daemon.config import RefineConfig

#: the smallest job that still checkpoints, refines poses and evaluates (a few seconds on a CPU)
TINY = {"iters": 6, "n_rays": 48, "n_coarse": 8, "n_fine": 4, "ckpt_every": 2, "render_every": 0,
        "pose_start": 2, "pose_gate_psnr": -1e9, "eval_images": 1}


def refine_cfg(tmp_path: Path, **kw) -> RefineConfig:
    """A CPU refine config whose queue lies in the test's folder (no nice, no GPU)."""
    return RefineConfig(queue_dir=str(tmp_path / "q"), preset="cpu", device="cpu", nice=0, **kw)


def toy_scene_file(folder: Path, **scene_kw) -> Path:
    """``make_toy_scene(**scene_kw)`` saved as ``folder/toy.npz`` (a job's input)."""
    from mocapd.fitting.anerf.toy import make_toy_scene

    scene, _, _ = make_toy_scene(**scene_kw)
    p = folder / "toy.npz"
    scene.save(p)
    return p


def same_motion(amass_a, amass_b) -> bool:
    """The two AMASS npz files hold the same poses and trans, bit for bit (a resumed or
    re-run job against its reference)."""
    a, b = np.load(amass_a), np.load(amass_b)
    return np.array_equal(a["poses"], b["poses"]) and np.array_equal(a["trans"], b["trans"])


def scene_file_fixture(**scene_kw):
    """A module-scoped ``scene_file`` fixture: ``toy_scene_file(**scene_kw)`` saved once for
    the module (``scene_file = scene_file_fixture(...)`` at a test module's top)."""

    @pytest.fixture(scope="module", name="scene_file")
    def _scene_file(tmp_path_factory):
        return toy_scene_file(tmp_path_factory.mktemp("scene"), **scene_kw)

    return _scene_file
