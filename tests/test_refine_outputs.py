"""The files a refine job writes: the ones it reports, replaced by a rerun or a resume of
the same job, and the refined MCAP a byte-for-byte copy of the recording plus
``/pose_refined``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch", reason="PyTorch (the refine extra) is not installed (make setup REFINE=0)")

sys.path.insert(0, str(Path(__file__).parent))
from refine_helpers import refine_cfg, same_motion, scene_file_fixture  # noqa: E402

pytestmark = [pytest.mark.torch, pytest.mark.usefixtures("torch_one_thread")]

TINY = {"iters": 4, "n_rays": 32, "n_coarse": 8, "n_fine": 4, "ckpt_every": 2, "render_every": 0,
        "pose_start": 1, "pose_gate_psnr": -1e9, "pose_step_every": 1, "eval_images": 1}

scene_file = scene_file_fixture(n_frames=3, n_cameras=2, size_wh=(16, 16))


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
    assert same_motion(res["files"]["amass"], ref["files"]["amass"])  # resumed = uninterrupted
    assert (out / "toy.refined.bvh").read_text() == Path(ref["files"]["bvh"]).read_text()


@pytest.fixture(scope="module")
def toy_body():
    from mocapd.fitting.toy_body import make_toy_body

    return make_toy_body()


def _with_foreign_channels(src: Path, dst: Path) -> Path:
    """src plus what another tool may have added: a channel of its own schema (JSON with
    its own spacing), a binary channel without a schema, channel metadata, publish times
    and sequence numbers of its own, an attachment and a metadata record."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start(profile="x-test", library="other")
        for m in r.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        w.add_metadata("site", {"room": "lab 2"})
        note = w.register_channel("/notes", "json", w.register_schema("user.Note", "jsonschema", b'{"type": "object"}'),
                                  {"origin": "notes app"})
        blob = w.register_channel("/blob", "application/octet-stream", 0)
        sm, cm = {}, {}
        for i, (s, c, m) in enumerate(r.iter_messages(log_time_order=False)):
            if s.id not in sm:
                sm[s.id] = w.register_schema(s.name, s.encoding, s.data)
            if c.id not in cm:
                cm[c.id] = w.register_channel(c.topic, c.message_encoding, sm[s.id], c.metadata)
            w.add_message(cm[c.id], m.log_time, m.data, m.publish_time + 7, i)
            if i == 0:
                w.add_message(note, m.log_time, b'{"text": "start of take", "v": 1.50}', m.log_time + 1, 3)
                w.add_message(blob, m.log_time, b"\x00\xffnot json", m.log_time, 4)
        w.add_attachment(1, 2, "notes.txt", "text/plain", b"hello")
        w.finish()
    return dst


def _mcap_content(path: Path):
    """(messages, metadata, attachments, schemas) as the mcap library reads them."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f)
        msgs = [(c.topic, c.message_encoding, dict(c.metadata), (s.name, s.encoding, bytes(s.data)) if s else None,
                 m.log_time, m.publish_time, m.sequence, bytes(m.data))
                for s, c, m in r.iter_messages(log_time_order=False)]
        meta = [(m.name, dict(m.metadata)) for m in r.iter_metadata()]
        att = [(a.name, a.media_type, a.create_time, a.log_time, bytes(a.data)) for a in r.iter_attachments()]
        header = r.get_header()
    return msgs, meta, att, header


REFINE_METADATA = "mocapd.refine"  # the job's record in the refined MCAP


def test_the_refined_mcap_is_a_full_copy_of_the_recording(tmp_path, toy_body):
    """Messages were parsed and dumped again through mocapd's own schemas: a channel of
    another schema raised KeyError at the very end of the job, JSON changed its spacing and a
    binary payload could not be written; the recording's metadata was overwritten."""
    from test_refine_qa_inputs import make_recording

    from mocapd.fitting.anerf.job import REFINED_TOPIC, run_job

    rec = _with_foreign_channels(make_recording(tmp_path / "plain.mcap", toy_body), tmp_path / "take.mcap")
    res = run_job(rec, tmp_path / "out", refine_cfg(tmp_path), overrides=TINY, body=toy_body,
                  show_progress=False)
    assert res["files"]["mcap"] == str(tmp_path / "out" / "take.refined.mcap")
    assert not list((tmp_path / "out").glob("*.tmp"))
    o_msgs, o_meta, o_att, o_head = _mcap_content(rec)
    n_msgs, n_meta, n_att, n_head = _mcap_content(Path(res["files"]["mcap"]))
    assert [m for m in n_msgs if not m[0].startswith(REFINED_TOPIC)] == o_msgs  # every byte, time, sequence
    refined = [m for m in n_msgs if m[0] == REFINED_TOPIC]
    assert len(refined) == res["frames"] == 3
    assert len([m for m in n_msgs if m[0] == REFINED_TOPIC + "/skeleton"]) == 3
    assert n_att == o_att and n_head.profile == o_head.profile
    assert n_meta[:-1] == o_meta and n_meta[-1][0] == REFINE_METADATA  # the recording's own, then the job's
    info = n_meta[-1][1]
    assert info["source"] == str(rec.resolve()) and info["refined_topic"] == REFINED_TOPIC
    assert int(info["refined_unix_ns"]) > 0 and json.loads(info["settings"])["iters"] == TINY["iters"]

    # a refined recording refined again: its /pose_refined and refinement record are replaced
    again = run_job(res["files"]["mcap"], tmp_path / "again", refine_cfg(tmp_path), overrides=TINY, body=toy_body,
                    show_progress=False)
    a_msgs, a_meta, _, _ = _mcap_content(Path(again["files"]["mcap"]))
    assert [m for m in a_msgs if not m[0].startswith(REFINED_TOPIC)] == o_msgs
    assert len([m for m in a_msgs if m[0] == REFINED_TOPIC]) == 3
    assert [n for n, _ in a_meta] == [n for n, _ in o_meta] + [REFINE_METADATA]
    assert a_meta[-1][1]["source"] == res["files"]["mcap"]


def test_an_mcap_recording_of_any_name_gets_its_refined_mcap(tmp_path, toy_body, scene_file):
    """`submit` takes an MCAP by its first bytes, whatever its name: the job wrote no refined
    MCAP for one not named *.mcap."""
    from test_refine_qa_inputs import make_recording

    from mocapd.fitting.anerf.job import run_job

    rec = make_recording(tmp_path / "take.mcap", toy_body)
    renamed = rec.rename(tmp_path / "take.bin")
    res = run_job(renamed, tmp_path / "out", refine_cfg(tmp_path), overrides=TINY, body=toy_body,
                  show_progress=False)
    assert res["files"]["mcap"] == str(tmp_path / "out" / "take.refined.mcap")
    assert len([m for m in _mcap_content(Path(res["files"]["mcap"]))[0] if m[0] == "/pose_refined"]) == 3
    scene = tmp_path / "scene.dat"  # a saved scene, also by its content
    scene.write_bytes(scene_file.read_bytes())
    res = run_job(scene, tmp_path / "out2", refine_cfg(tmp_path), overrides=TINY, show_progress=False)
    assert res["finished"] and "mcap" not in res["files"] and Path(res["files"]["amass"]).is_file()


def test_render_every_0_still_gives_the_final_render(tmp_path, scene_file):
    """config: render_every "0 = only the final one" — it gave none."""
    from mocapd.fitting.anerf.job import run_job

    out = tmp_path / "job"
    run_job(scene_file, out, refine_cfg(tmp_path), overrides=dict(TINY, render_every=0), show_progress=False)
    assert [p.name for p in (out / "renders").iterdir()] == ["final.png"]


def test_out_in_a_folder_of_other_files_is_refused_and_loses_nothing(tmp_path, scene_file):
    """`mocapd refine take.mcap --out D` where D holds the user's files (not a job's folder):
    the job replaced D/report.json and D/renders/final.png and deleted a D/result.json.tmp."""
    from mocapd.daemon.errors import RecordingError
    from mocapd.fitting.anerf.job import run_job

    out = tmp_path / "mine"
    (out / "renders").mkdir(parents=True)
    theirs = {out / "report.json": "mine", out / "renders" / "final.png": "mine", out / "result.json.tmp": "mine",
              out / "toy.refined.bvh.tmp": "mine", out / "notes.txt": "mine"}
    for p, t in theirs.items():
        p.write_text(t)
    with pytest.raises(RecordingError) as e:
        run_job(scene_file, out, refine_cfg(tmp_path), overrides=TINY, show_progress=False)
    assert str(out) in str(e.value) and "other files" in str(e.value)
    assert {p: p.read_text() for p in theirs} == theirs
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "renders", "report.json", "result.json.tmp",
                                                     "toy.refined.bvh.tmp"]
    # an empty folder, and a job's own folder (a rerun), are the job's
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run_job(scene_file, empty, refine_cfg(tmp_path), overrides=TINY, show_progress=False)["finished"]
    assert run_job(scene_file, empty, refine_cfg(tmp_path), overrides=TINY, show_progress=False)["finished"]


def test_out_naming_a_file_says_so(tmp_path, scene_file):
    """`--out take.mcap` (the recording itself): "cannot write the job's output folder: File exists"."""
    from mocapd.daemon.errors import RecordingError
    from mocapd.fitting.anerf.job import run_job

    f = tmp_path / "take.mcap"
    f.write_bytes(b"precious")
    with pytest.raises(RecordingError) as e:
        run_job(scene_file, f, refine_cfg(tmp_path), overrides=TINY, show_progress=False)
    assert str(f) in str(e.value) and "not a folder" in str(e.value)
    assert f.read_bytes() == b"precious"


def test_a_rerun_afresh_leaves_no_renders_of_the_earlier_run(tmp_path, scene_file):
    """A rerun in the job's folder with other settings (fewer iterations) starts afresh, but
    renders/ still held the earlier run's step_000003.png and step_000004.png beside its own."""
    from mocapd.fitting.anerf.job import run_job

    cfg = refine_cfg(tmp_path)
    out = tmp_path / "job"
    run_job(scene_file, out, cfg, overrides=dict(TINY, render_every=1), show_progress=False)
    assert (out / "renders" / "step_000004.png").is_file()
    run_job(scene_file, out, cfg, overrides=dict(TINY, render_every=1, iters=2), show_progress=False)
    assert sorted(p.name for p in (out / "renders").iterdir()) == ["final.png", "step_000001.png",
                                                                   "step_000002.png"]
    # a resume keeps the renders of the steps before its checkpoint
    run_job(scene_file, out, cfg, overrides=dict(TINY, render_every=1), show_progress=False, stop_at=2)
    run_job(scene_file, out, cfg, overrides=dict(TINY, render_every=1), show_progress=False)
    assert sorted(p.name for p in (out / "renders").iterdir()) == ["final.png", *(f"step_00000{i}.png"
                                                                                 for i in range(1, 5))]


def test_a_job_whose_poses_never_move_says_so(tmp_path, scene_file, caplog):
    """`mocapd refine take.mcap --iters 30` with the CPU preset (poses fixed for 300 steps):
    the "refined" files held the realtime poses unchanged, and nothing said why."""
    import logging

    from mocapd.fitting.anerf.job import run_job

    with caplog.at_level(logging.WARNING):
        res = run_job(scene_file, tmp_path / "job", refine_cfg(tmp_path), overrides=dict(TINY, pose_start=10),
                      show_progress=False)
    assert res["finished"] and res["report"]["pose_active_from"] is None
    msgs = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert any("pose_start" in m and "realtime" in m for m in msgs), msgs
    caplog.clear()
    with caplog.at_level(logging.WARNING):  # released: no such warning
        run_job(scene_file, tmp_path / "job2", refine_cfg(tmp_path), overrides=TINY, show_progress=False)
    assert not [r for r in caplog.records if "pose_start" in r.getMessage()]


def test_the_refined_amass_take_is_of_the_refine_bodys_gender(tmp_path, toy_body):
    """A female SMPL body (refine.body) refines a take: its AMASS npz says "female", as the
    realtime path's AMASS output of the same body does (it said "neutral": an importer would
    put the take on the wrong body)."""
    import copy

    from test_refine_qa_inputs import make_recording

    from mocapd.fitting.anerf.job import run_job

    body = copy.copy(toy_body)
    body.gender = "female"
    rec = make_recording(tmp_path / "take.mcap", body)
    res = run_job(rec, tmp_path / "out", refine_cfg(tmp_path), overrides=TINY, body=body, show_progress=False)
    assert str(np.load(res["files"]["amass"])["gender"]) == "female"
    # and its body's name, as the realtime amass output's (replay --poses: whose shape space its betas are in)
    assert str(np.load(res["files"]["amass"])["body"]) == body.name


@pytest.mark.parametrize("err", ["EIO", "ENOSPC"])
def test_a_refined_mcap_copy_that_fails_leaves_no_partial_file_and_keeps_the_last_one(tmp_path, toy_body,
                                                                                    monkeypatch, err):
    """The copy of the recording fails part way (a write error; a full disk): no partial
    take.refined.mcap.tmp is left, the job's earlier take.refined.mcap is as it was, and the
    error names the file; a full disk is a storage fault (the worker leaves the job queued) that
    says the checkpoint is kept, any other error is the job's own (it fails, not retried forever)."""
    import errno
    import os

    import mcap.writer
    from test_refine_qa_inputs import make_recording

    from mocapd.daemon.errors import RecordingError
    from mocapd.fitting.anerf.job import run_job

    rec = make_recording(tmp_path / "take.mcap", toy_body)
    out = tmp_path / "out"
    cfg = refine_cfg(tmp_path)
    dst = Path(run_job(rec, out, cfg, overrides=TINY, body=toy_body, show_progress=False)["files"]["mcap"])
    before = dst.read_bytes()
    real_add = mcap.writer.Writer.add_message
    code = getattr(errno, err)
    calls = []

    def failing_add(self, *a, **k):  # only the copy's writer; the refined poses' scratch writes on
        if self._Writer__stream.name.endswith(".refined.mcap.tmp") and len(calls) >= 3:
            raise OSError(code, os.strerror(code))
        calls.append(1)
        return real_add(self, *a, **k)

    monkeypatch.setattr(mcap.writer.Writer, "add_message", failing_add)
    with pytest.raises(RecordingError) as e:  # (training finished: the rerun only writes the outputs)
        run_job(rec, out, cfg, overrides=TINY, body=toy_body, show_progress=False)
    msg = str(e.value)
    assert os.strerror(code) in msg, msg
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*.work")), sorted(p.name for p in out.iterdir())
    assert dst.read_bytes() == before and (out / "checkpoint.pt").exists()
    if err == "ENOSPC":
        assert getattr(e.value, "storage_fault", False) and "checkpoint is kept" in msg and str(out) in msg, msg
    else:
        assert not getattr(e.value, "storage_fault", False) and str(dst) in msg, msg
    monkeypatch.setattr(mcap.writer.Writer, "add_message", real_add)
    res = run_job(rec, out, cfg, overrides=TINY, body=toy_body, show_progress=False)
    assert res["finished"] and Path(res["files"]["mcap"]).read_bytes() != b""


def test_outputs_of_no_finite_pose_leave_no_stale_take_named_as_this_jobs(tmp_path):
    """Refined poses that are all NaN (a run that diverged) make no AMASS take and no BVH: an
    earlier run's take.refined.npz / .bvh in the folder are removed, not reported as this job's."""
    from mocapd.fitting.anerf.job import write_outputs
    from mocapd.fitting.types import BodyPose

    nan = np.full((24, 3), np.nan)
    poses = [BodyPose(i * 33_000_000, nan, np.zeros(10), np.full(3, np.nan), 1.0, nan, np.full((26, 3), np.nan),
                      seq=i) for i in range(3)]
    for name in ("take.refined.npz", "take.refined.bvh"):
        (tmp_path / name).write_bytes(b"an earlier run's")
    files = write_outputs(tmp_path, "take", poses, None, 30.0)
    assert files == {}
    assert not (tmp_path / "take.refined.npz").exists() and not (tmp_path / "take.refined.bvh").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # (no scratch left either)
