"""The files a refine job writes: the ones it reports, replaced by a rerun or a resume of
the same job, and the refined MCAP a byte-for-byte copy of the recording plus
``/pose_refined``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

sys.path.insert(0, str(Path(__file__).parent))
from refine_helpers import refine_cfg, toy_scene_file  # noqa: E402

pytestmark = [pytest.mark.torch, pytest.mark.usefixtures("torch_one_thread")]

TINY = {"iters": 4, "n_rays": 32, "n_coarse": 8, "n_fine": 4, "ckpt_every": 2, "render_every": 0,
        "pose_start": 1, "pose_gate_psnr": -1e9, "pose_step_every": 1, "eval_images": 1}


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    return toy_scene_file(tmp_path_factory.mktemp("scene"), n_frames=3, n_cameras=2, size_wh=(16, 16))


def _refined_files(out: Path) -> list[str]:
    return sorted(p.name for p in out.rglob("*") if "refined" in p.name)


def test_a_rerun_in_the_same_folder_replaces_the_jobs_outputs(tmp_path, scene_file):
    """The AMASS writer never writes over a file: a rerun in the job's folder (other
    settings) reported the first run's npz while it wrote `toy.refined-2.npz`."""
    from mocapd.fitting.anerf.job import run_job

    cfg = refine_cfg(tmp_path)
    out = tmp_path / "job"
    first = run_job(scene_file, out, cfg, overrides=TINY, show_progress=False)
    first_poses = np.load(first["files"]["amass"])["poses"]
    other = dict(TINY, seed=1)  # other settings: the checkpoint is ignored, other poses
    ref = run_job(scene_file, tmp_path / "ref", cfg, overrides=other, show_progress=False)
    res = run_job(scene_file, out, cfg, overrides=other, show_progress=False)
    assert res["files"]["amass"] == str(out / "toy.refined.npz")
    assert json.loads((out / "result.json").read_text())["files"] == res["files"]
    z, zr = np.load(res["files"]["amass"]), np.load(ref["files"]["amass"])
    assert not np.array_equal(zr["poses"], first_poses)  # (the test means something)
    assert np.array_equal(z["poses"], zr["poses"]) and np.array_equal(z["trans"], zr["trans"])
    assert _refined_files(out) == ["toy.refined.bvh", "toy.refined.npz"]


@pytest.mark.parametrize("left", ["journal", "scratch"])
def test_a_job_killed_while_writing_its_outputs_writes_them_on_resume(tmp_path, scene_file, left):
    """Killed after the AMASS journal was created: the resumed job was marked done naming
    `toy.refined.npz`, which did not exist (it wrote `toy.refined-2.npz`), and left the
    empty journal."""
    from mocapd.fitting.anerf.job import run_job

    cfg = refine_cfg(tmp_path)
    out = tmp_path / "job"
    ref = run_job(scene_file, tmp_path / "ref", cfg, overrides=TINY, show_progress=False)
    assert run_job(scene_file, out, cfg, overrides=TINY, show_progress=False, stop_at=TINY["iters"] - 1)[
        "finished"] is False
    # what the kill left: an empty journal (where the writer put it before, or in its scratch folder)
    where = out if left == "journal" else out / ".toy.refined.npz.work"
    where.mkdir(exist_ok=True)
    (where / "toy.refined.npz.partial").write_bytes(b"")
    (out / "toy.refined.bvh.tmp").write_text("half a BVH")
    res = run_job(scene_file, out, cfg, overrides=TINY, show_progress=False)
    for f in res["files"].values():
        assert Path(f).is_file(), f
    assert res["files"]["amass"] == str(out / "toy.refined.npz")
    assert _refined_files(out) == ["toy.refined.bvh", "toy.refined.npz"]
    assert not list(out.rglob("*.partial")) and not list(out.rglob("*.tmp"))
    z, zr = np.load(res["files"]["amass"]), np.load(ref["files"]["amass"])  # resumed = uninterrupted
    assert np.array_equal(z["poses"], zr["poses"]) and np.array_equal(z["trans"], zr["trans"])
    assert (out / "toy.refined.bvh").read_text() == Path(ref["files"]["bvh"]).read_text()
