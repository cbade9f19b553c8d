"""A file output that loses data at its close (a BVH whose last frames the full disk
refused at stop) is told to the one who ran it: ``mocapd replay`` says so and exits 1,
and the daemon's last log line and exit status say so too (it was in the log only)."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from daemon_fakes import FakeRig, make_components  # noqa: E402

from mocapd.daemon import replay as replay_mod  # noqa: E402
from mocapd.daemon.sinks import build_sinks  # noqa: E402
from mocapd.drivers.outputs import bvh  # noqa: E402


def _full_disk(monkeypatch):
    def write(fd, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(bvh.os, "write", write)


def _components(**rig):
    comp = make_components(FakeRig(**{"fps": 60, "n_frames": 30, "file_time": True, **rig}))
    comp.build_sinks = build_sinks  # the real file sinks
    return comp


def _videos(tmp_path, n=1):
    out = []
    for i in range(n):
        (p := tmp_path / f"cam{i}.mp4").write_bytes(b"")
        out.append(p)
    return out


def test_replay_exits_1_naming_an_output_that_lost_frames_at_its_close(tmp_path, monkeypatch, capsys):
    from mocapd.daemon import cli

    (tmp_path / "c.toml").write_text('[[cameras]]\nname = "x"\nkind = "fake"\n'
                                     '[[outputs]]\nkind = "bvh"\npath = "take.bvh"\n')
    monkeypatch.setattr(replay_mod, "default_components", _components)
    args = ["replay", str(_videos(tmp_path)[0]), "-c", str(tmp_path / "c.toml"),
            "--out-poses", str(tmp_path / "p.npz")]
    assert cli.main(args) == 0  # (room on the disk: the take is whole)
    assert (tmp_path / "take.bvh").exists()
    capsys.readouterr()
    _full_disk(monkeypatch)
    rc = cli.main(args)
    out = capsys.readouterr()
    text = out.out + out.err
    assert rc == 1, text
    assert "bvh" in text and "lost" in text and "frames could not be written" in text, text
    assert (tmp_path / "p.npz").exists()  # the replay's own poses are still written


def test_the_daemon_says_in_its_last_line_that_an_output_lost_data_and_exits_1(tmp_path, monkeypatch, caplog):
    from mocapd.daemon.notify import Notifier
    from mocapd.daemon.service import Service

    monkeypatch.setenv("MOCAPD_RUNTIME_DIR", str(tmp_path / "run"))
    cfg = tmp_path / "m.toml"
    cfg.write_text('[daemon]\nshutdown_timeout_s = 2.0\n[[cameras]]\nname = "cam0"\nkind = "fake"\n'
                   '[metrics]\nenabled = false\n[preview]\nenabled = false\n'
                   f'[[outputs]]\nkind = "bvh"\npath = "{tmp_path / "take.bvh"}"\n')
    _full_disk(monkeypatch)
    with caplog.at_level(logging.INFO, logger="mocapd"):
        # (paced as a camera: the live pipeline would skip a burst of frames)
        assert Service(cfg, _components(timeline={"cam0": 0.0}), Notifier(env={})).run() == 1
    last = [r for r in caplog.records if r.getMessage().startswith("stopped in")][-1]
    assert last.levelno >= logging.WARNING and "lost" in last.getMessage(), last.getMessage()
    assert "bvh" in last.getMessage() and "frames could not be written" in last.getMessage(), last.getMessage()


def test_a_bvh_take_the_disk_refused_from_its_start_says_how_many_frames_were_lost(tmp_path, monkeypatch):
    """The file created, its first write refused: the poses held for the skeleton were
    emitted until the first refusal and the rest dropped uncounted, so the close said "1
    frames could not be written" of a 40-pose take (or, closed before a frame went out,
    "0 frames kept in memory, retried" of frames that were lost)."""
    import pytest
    from outputs_common import make_pose

    from mocapd.daemon.errors import RecordingError

    for n in (30, 40):  # the file created at the close (n = settle), or by the poses
        _full_disk(monkeypatch)
        w = bvh.BvhWriter(tmp_path / f"t{n}.bvh", fps=60, settle=30)
        for k in range(n):
            with __import__("contextlib").suppress(RecordingError):
                w.write(make_pose(t_ns=round(k * 1e9 / 60)))
        with pytest.raises(RecordingError) as e:
            w.close()
        assert f": {n} frames could not be written" in str(e.value), str(e.value)
        assert w.lost == 0


def test_poses_still_queued_at_stop_are_all_kept_when_the_disk_refuses_one(tmp_path, monkeypatch):
    """At stop the sink hands its queue to the file; the first write the disk refused ended
    that (a "break"), and every pose queued after it was dropped without a count: the close
    then named fewer frames than were lost."""
    from outputs_common import make_pose

    from mocapd.daemon.config import OutputConfig

    _full_disk(monkeypatch)
    monkeypatch.setattr(bvh, "RETRY_S", 0.0)  # each write tried again at once (refused each time)
    (s,) = build_sinks([OutputConfig(kind="bvh", path="take.bvh", fps=60.0)], config_dir=tmp_path)
    s._open()
    s.connected = True
    for k in range(40):  # queued, not handled yet: the stop's drain hands them on
        s.submit(make_pose(t_ns=round(k * 1e9 / 60)))
    s._stop.set()
    s._run()  # (in this thread: the stop's drain and the close)
    assert not s._queue
    assert "40 frames could not be written" in (s.close_loss or ""), s.close_loss
