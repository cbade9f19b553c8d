"""The AMASS sink's journal: a crash loses at most the last flush, never the take."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mocapd.daemon.cli import main as cli_main
from mocapd.daemon.config import OutputConfig
from mocapd.daemon.errors import RecordingError
from mocapd.daemon.sinks import build_sinks
from mocapd.drivers.outputs import amass
from mocapd.drivers.outputs.amass import AmassWriter, journal_of, read_journal, recover

sys.path.insert(0, str(Path(__file__).parent))
from outputs_common import make_pose, random_pose_aa  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _poses(n, seed=3, t0=0):
    rng = np.random.default_rng(seed)
    return [make_pose(random_pose_aa(rng), trans=(0.0, 0.9, 0.01 * k), t_ns=t0 + k * 10_000_000,
                      tracking="lost" if k % 7 == 3 else "tracking") for k in range(n)]  # fmt: skip


def feed(sink, poses):
    """Submit as a camera would: never a burst deeper than the sink's queue."""
    for p in poses:
        while sink.stats()["queue"] >= 32:
            time.sleep(0.002)
        sink.submit(p)


def _crashed_take(tmp_path: Path, n: int) -> Path:
    """A process that records n frames to tmp_path/take.npz and is SIGKILLed mid-take."""
    code = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(ROOT / 'tests')!r})
        from outputs_common import make_pose, random_pose_aa
        from test_amass_journal import _poses, feed
        from mocapd.daemon.config import OutputConfig
        from mocapd.daemon.sinks import build_sinks
        (s,) = build_sinks([OutputConfig(kind="amass", path="take.npz")], config_dir={str(tmp_path)!r})
        s.start()
        feed(s, _poses({n}))
        t_end = time.monotonic() + 20
        while s.stats()["frames"] < {n} and time.monotonic() < t_end:
            time.sleep(0.01)
        s.writer.flush()
        print("ready", flush=True)
        time.sleep(60)
    """)
    env = {**os.environ, "PYTHONPATH": str(ROOT.parent) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env,
                            cwd=ROOT / "tests")  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "ready"  # (the child's errors: on stderr)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        assert proc.returncode == -signal.SIGKILL
    finally:
        proc.kill()
    return tmp_path / "take.npz"


def test_a_killed_take_is_recovered_by_the_next_sink(tmp_path):
    path = _crashed_take(tmp_path, 75)
    assert not path.exists() and journal_of(path).exists()  # the npz is written at close only
    (s,) = build_sinks([OutputConfig(kind="amass", path="take.npz")], config_dir=tmp_path)
    s.start()
    feed(s, _poses(10, seed=4))
    s.stop(2.0)
    z = np.load(path)  # the killed take under its own name, every frame of it
    want = _poses(75)
    assert z["poses"].shape == (75, 72)
    np.testing.assert_allclose(z["poses"].reshape(75, 24, 3), [p.pose_aa for p in want])
    np.testing.assert_allclose(z["trans"], [p.trans_m for p in want])
    assert list(z["tracking"][:5]) == ["tracking", "tracking", "tracking", "lost", "tracking"]
    assert float(z["mocap_framerate"]) == pytest.approx(100.0)
    assert not journal_of(path).exists()
    assert Path(s.stats()["path"]).name == "take-2.npz"  # the new take beside it
    assert np.load(tmp_path / "take-2.npz")["poses"].shape == (10, 72)
    assert not list(tmp_path.glob("*.partial"))


def test_recover_verb(tmp_path, capsys):
    path = _crashed_take(tmp_path, 40)
    j = journal_of(path)
    assert cli_main(["recover", str(j)]) == 0
    assert "take.npz" in capsys.readouterr().out
    assert np.load(path)["poses"].shape == (40, 72) and not j.exists()
    # not a journal: named
    bad = tmp_path / "x.npz.partial"
    bad.write_text("hello\n")
    assert cli_main(["recover", str(bad)]) == 2
    assert "x.npz.partial" in capsys.readouterr().err and bad.exists()


def test_torn_last_record_is_dropped(tmp_path):
    w = AmassWriter(tmp_path / "t.npz", fps=50)
    for p in _poses(12):
        w.write(p)
    w.flush()
    w._f.close()  # the process dies: its descriptor (and lock) go
    j = journal_of(tmp_path / "t.npz")
    with open(j, "r+b") as f:  # killed in the middle of the 12th record
        f.truncate(os.path.getsize(j) - 100)
    assert len(read_journal(j)[1]) == 11
    out = recover(j)
    z = np.load(out)
    assert z["poses"].shape == (11, 72) and float(z["mocap_framerate"]) == 50.0


def test_a_live_take_is_not_touched(tmp_path):
    """A second sink on the same path (a SIGHUP reload builds the new pipeline while the
    old one still writes) leaves the live journal alone and takes the next name."""
    a = AmassWriter(tmp_path / "take.npz")
    for p in _poses(5):
        a.write(p)
    a.flush()
    assert recover(a.journal) is None  # locked
    (s,) = build_sinks([OutputConfig(kind="amass", path="take.npz")], config_dir=tmp_path)
    s.start()
    for p in _poses(3):
        s.submit(p)
    s.stop(2.0)
    assert Path(s.stats()["path"]).name == "take-2.npz"
    for p in _poses(4, t0=10**9):
        a.write(p)
    a.close()
    assert np.load(tmp_path / "take.npz")["poses"].shape == (9, 72)
    assert not list(tmp_path.glob("*.partial"))


def test_memory_stays_flat_and_the_journal_keeps_up(tmp_path, monkeypatch):
    monkeypatch.setattr(amass, "FLUSH_S", 1e9)  # only the frame count flushes here
    w = AmassWriter(tmp_path / "m.npz", fps=30)
    for k, p in enumerate(_poses(200)):
        w.write(p)
        assert len(w._buf) < amass.FLUSH_FRAMES
        if k == 100:
            on_disk = len(read_journal(w.journal)[1])
            assert 101 - amass.FLUSH_FRAMES < on_disk <= 101
    w.close()
    assert np.load(tmp_path / "m.npz")["poses"].shape == (200, 72)


def test_a_failed_npz_write_keeps_the_journal(tmp_path):
    dest = tmp_path / "d.npz"
    w = AmassWriter(dest)
    for p in _poses(6):
        w.write(p)
    dest.mkdir()  # something in the way: the npz cannot be written
    with pytest.raises(RecordingError, match=r"d\.npz\.partial"):
        w.close()
    assert len(read_journal(journal_of(dest))[1]) == 6
    dest.rmdir()
    assert np.load(recover(journal_of(dest)))["poses"].shape == (6, 72)


def test_time_flush(tmp_path, monkeypatch):
    """A slow take (a few poses a second) reaches the disk within FLUSH_S too."""
    monkeypatch.setattr(amass, "FLUSH_S", 0.05)
    w = AmassWriter(tmp_path / "s.npz")
    w.write(_poses(1)[0])
    time.sleep(0.06)
    w.write(_poses(2)[1])
    assert len(read_journal(w.journal)[1]) == 2
    w.close()


@pytest.mark.parametrize("kind,name", [("amass", "burst.npz"), ("bvh", "burst.bvh")])
def test_lossless_file_sinks_keep_a_burst(tmp_path, kind, name):
    """replay --fast (lossless) hands poses over faster than a file sink's queue drains:
    the file still gets every one (live, the oldest are dropped and counted)."""
    (s,) = build_sinks([OutputConfig(kind=kind, path=name)], config_dir=tmp_path)
    s.lossless = True
    s._queue_len = 4
    s.start()
    assert wait_connected(s)
    for p in _poses(300):
        s.submit(p)
    s.stop(5.0)
    st = s.stats()
    assert st["drops"] == 0 and st["frames"] == 300
    if kind == "amass":
        assert np.load(tmp_path / name)["poses"].shape == (300, 72)


def wait_connected(s, timeout=5.0):
    end = time.monotonic() + timeout
    while not s.connected and time.monotonic() < end:
        time.sleep(0.005)
    return s.connected
