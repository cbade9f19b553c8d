"""What the refine tests share: a queue config in a test's folder and a saved toy scene."""

from __future__ import annotations

from pathlib import Path

from mocapd.daemon.config import RefineConfig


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
