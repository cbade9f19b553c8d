"""The AMASS sink's take rotation (``max_take_s``): a take that spans it is closed and the
poses go on in the next take name; none lost or duplicated, and a crash at the boundary
loses nothing already flushed."""

import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mocapd.daemon.config import OutputConfig
from mocapd.daemon.errors import ConfigError, RecordingError
from mocapd.daemon.sinks import build_sinks
from mocapd.drivers.outputs import amass
from mocapd.drivers.outputs.amass import journal_of

sys.path.insert(0, str(Path(__file__).parent))
from outputs_common import disk_full_switch, make_pose, random_pose_aa, sigkill_when_ready  # noqa: E402
from test_amass_journal import _poses  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KEYS = {"poses", "trans", "betas", "mocap_framerate", "gender", "betas_per_frame", "timestamps_ns", "scale",
        "tracking", "filled"}  # fmt: skip


def _at(ts_ns, seed=5):
    rng = np.random.default_rng(seed)
    return [make_pose(random_pose_aa(rng), trans=(0.0, 0.9, 0.001 * k), t_ns=int(t)) for k, t in enumerate(ts_ns)]


@pytest.fixture
def sink():
    """-> make(folder, **keys): a started amass sink on folder/take.npz, stopped at teardown
    whatever happened (its thread is not a daemon: one left running would hang the run)."""
    made = []

    def make(folder, **kw):
        (s,) = build_sinks([OutputConfig(kind="amass", path="take.npz", **kw)], config_dir=folder)
        made.append(s)
        s.start()
        return s

    yield make
    for s in made:
        s.stop(5.0)


def feed(s, poses):
    """Submit as a camera would (never deeper than the queue), failing rather than waiting
    for ever on a sink that is gone."""
    t_end = time.monotonic() + 30
    for p in poses:
        while s.stats()["queue"] >= 32:
            assert s.stats()["running"] and time.monotonic() < t_end, s.stats()
            time.sleep(0.002)
        s.submit(p)


def _wait(cond, timeout=60.0):
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        time.sleep(0.01)
    return cond()


def _where(s) -> str:
    """The sink's stats and where its thread is (for a wait that ran out)."""
    import traceback

    frame = sys._current_frames().get(getattr(s._thread, "ident", None))
    return f"{s.stats()}\n" + ("".join(traceback.format_stack(frame)) if frame is not None else "(no thread)")


def _takes(tmp_path, names):
    """name -> the npz, loaded whole (each must be a valid npz with every key)."""
    out = {}
    for n in names:
        with np.load(tmp_path / n) as z:
            assert set(z.files) == KEYS, n
            out[n] = {k: z[k] for k in z.files}
    return out


def _pose_times(z):
    return z["timestamps_ns"][~z["filled"]]


def test_poses_across_the_boundary_land_in_the_next_take(sink, tmp_path):
    """1 s takes of poses 10 ms apart: 100 poses a take, the one at 1.000 s the next take's
    first; every pose once, each take on its own grid from its first pose."""
    ts = [k * 10_000_000 for k in range(100)] + [1_003_700_000 + k * 10_000_000 for k in range(250)]
    poses = _at(ts)
    s = sink(tmp_path, max_take_s=1)
    feed(s, poses)
    s.stop(5.0)
    names = ["take.npz", "take-2.npz", "take-3.npz", "take-4.npz"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)  # no journal, no temporary file left
    z = _takes(tmp_path, names)
    got = np.concatenate([_pose_times(z[n]) for n in names])
    np.testing.assert_array_equal(got, ts)  # none lost, none twice, in order
    assert [len(_pose_times(z[n])) for n in names] == [100, 100, 100, 50]
    for n in names:  # a grid from the take's first pose, its rate from its own poses
        assert not z[n]["filled"].any()
        assert float(z[n]["mocap_framerate"]) == pytest.approx(100.0)
    assert z["take-2.npz"]["timestamps_ns"][0] == 1_003_700_000  # not a slot of the take before
    k = 0
    for n in names:  # each pose as it came, in its take
        m = len(z[n]["poses"])
        np.testing.assert_allclose(z[n]["trans"], [p.trans_m for p in poses[k:k + m]])
        k += m
    st = s.stats()
    assert st["rotations"] == 3 and Path(st["path"]).name == "take-4.npz" and st["errors"] == 0


def test_a_take_rotates_at_max_take_s_of_pose_time_across_a_clock_that_went_back(sink, tmp_path):
    """A take's length was its pose time since its first pose: after the poses' clock went back
    (here from 100 s to 2 s: a camera's clock reset) that was negative, and the take never
    rotated until the new clock passed the old one (98 s later here; a clock reset by hours,
    hours of take held at once at close). It counts the pose time the take covered: 1 s takes
    of 10 ms poses rotate every 100 poses across the step too."""
    ts = [100 * 10**9 + k * 10_000_000 for k in range(50)] + [2 * 10**9 + k * 10_000_000 for k in range(150)]
    s = sink(tmp_path, max_take_s=1, fps=100)
    feed(s, _at(ts))
    s.stop(5.0)
    z = _takes(tmp_path, ["take.npz", "take-2.npz"])
    assert [len(_pose_times(v)) for v in z.values()] == [101, 99], [len(_pose_times(v)) for v in z.values()]
    np.testing.assert_array_equal(np.concatenate([_pose_times(v) for v in z.values()]), ts)
    assert s.stats()["rotations"] == 1


def test_the_next_takes_follow_the_free_name_rule(sink, tmp_path):
    """Yesterday's take.npz and take-3.npz stay as they were; the takes go to the first free
    names: take-2, take-4, take-5."""
    (tmp_path / "take.npz").write_bytes(b"yesterday")
    (tmp_path / "take-3.npz").write_bytes(b"yesterday 3")
    s = sink(tmp_path, max_take_s=1, fps=100)
    feed(s, _poses(250))
    s.stop(5.0)
    assert (tmp_path / "take.npz").read_bytes() == b"yesterday"
    assert (tmp_path / "take-3.npz").read_bytes() == b"yesterday 3"
    z = _takes(tmp_path, ["take-2.npz", "take-4.npz", "take-5.npz"])
    assert [len(v["poses"]) for v in z.values()] == [100, 100, 50]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take-2.npz", "take-3.npz", "take-4.npz",
                                                          "take-5.npz", "take.npz"]  # fmt: skip


def test_the_default_rotates_at_900_s_and_0_never(sink, tmp_path):
    ts = [k * 1_000_000_000 for k in range(1000)]  # a pose a second for 1000 s
    poses = _at(ts, seed=6)
    s = sink(tmp_path / "default")
    feed(s, poses)
    s.stop(5.0)
    z = _takes(tmp_path / "default", ["take.npz", "take-2.npz"])
    assert [len(_pose_times(v)) for v in z.values()] == [900, 100]
    assert z["take-2.npz"]["timestamps_ns"][0] == 900_000_000_000
    s = sink(tmp_path / "never", max_take_s=0)
    feed(s, poses)
    s.stop(5.0)
    assert [p.name for p in (tmp_path / "never").iterdir()] == ["take.npz"]
    np.testing.assert_array_equal(_pose_times(_takes(tmp_path / "never", ["take.npz"])["take.npz"]), ts)


def test_a_slow_npz_write_does_not_stall_the_sink(sink, tmp_path, monkeypatch):
    """The take before's npz is written beside the sink: the next take's poses are handled
    (and flushed) while it is still being written."""
    real = amass._write_npz
    entered, release = threading.Event(), threading.Event()

    def slow(path, *a, **kw):
        if path.name == "take.npz":
            entered.set()
            assert release.wait(10)
        return real(path, *a, **kw)

    monkeypatch.setattr(amass, "_write_npz", slow)
    s = sink(tmp_path, max_take_s=1, fps=100)
    try:
        feed(s, _poses(160))
        assert entered.wait(5)  # the first take's npz is being written ...
        t_end = time.monotonic() + 5
        while s.stats()["processed"] < 160 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert s.stats()["processed"] == 160  # ... and the sink went on meanwhile
        assert not (tmp_path / "take.npz").exists() and journal_of(tmp_path / "take.npz").exists()
    finally:
        release.set()
    s.stop(5.0)
    z = _takes(tmp_path, ["take.npz", "take-2.npz"])
    assert [len(v["poses"]) for v in z.values()] == [100, 60]
    assert not list(tmp_path.glob("*.partial"))


def _crash_after_a_rotation(tmp_path: Path, n: int) -> None:
    """A process whose sink rotated at 1 s (100 poses) and flushed the next take, SIGKILLed
    while the first take's npz is still being written (it never finishes here)."""
    code = textwrap.dedent(f"""
        import os, sys, threading, time, traceback
        threading.Timer(30, os._exit, (3,)).start()  # never left behind (the sink's thread is not a daemon)
        sys.path.insert(0, {str(ROOT / 'tests')!r})
        from test_amass_journal import _poses, feed
        from mocapd.daemon.config import OutputConfig
        from mocapd.daemon.sinks import build_sinks
        from mocapd.drivers.outputs import amass
        amass._write_npz = lambda *a, **kw: threading.Event().wait()
        (s,) = build_sinks([OutputConfig(kind="amass", path="take.npz", max_take_s=1)],
                           config_dir={str(tmp_path)!r})
        s.start()
        try:
            feed(s, _poses({n}))
            t_end = time.monotonic() + 20
            while s.stats()["processed"] < {n} and time.monotonic() < t_end:
                time.sleep(0.01)
            assert s.stats()["rotations"] == 1 and s._closing.is_alive(), s.stats()
            s.writer.flush()
        except BaseException:
            traceback.print_exc()
            os._exit(1)
        print("ready", flush=True)
        time.sleep(60)
    """)
    sigkill_when_ready(code)


def test_a_crash_right_after_a_rotation_loses_nothing_flushed(sink, tmp_path):
    _crash_after_a_rotation(tmp_path, 150)
    # both journals whole on disk, no npz yet
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take-2.npz.partial", "take.npz.partial"]
    s = sink(tmp_path, max_take_s=1)  # the next sink on the path recovers both
    feed(s, _poses(10, t0=10**10))
    s.stop(5.0)
    assert Path(s.stats()["path"]).name == "take-3.npz"
    z = _takes(tmp_path, ["take.npz", "take-2.npz", "take-3.npz"])
    got = np.concatenate([_pose_times(z[n]) for n in ("take.npz", "take-2.npz")])
    np.testing.assert_array_equal(got, [p.timestamp_ns for p in _poses(150)])
    assert [len(v["poses"]) for v in z.values()] == [100, 50, 10]
    assert not list(tmp_path.glob("*.partial")) and not list(tmp_path.glob("*.tmp"))


def test_no_rotation_while_the_disk_refuses_the_journal(sink, tmp_path, monkeypatch):
    """The take reaches max_take_s while its frames wait in memory (a full disk): it goes
    on until they are on disk, then the next pose opens the next take; nothing lost."""
    state = disk_full_switch(monkeypatch, amass)
    monkeypatch.setattr(amass, "FLUSH_S", 0.0)
    s = sink(tmp_path, max_take_s=1, fps=100)
    parts = [_poses(40, t0=k * 500_000_000) for k in range(4)]  # 0, 0.5, 1.0, 1.5 s
    # (each step waits for what it needs, a loaded machine holding the sink's thread up)
    feed(s, parts[0])
    assert _wait(lambda: s.stats()["processed"] == 40 and not s.writer._buf)  # on disk
    state["full"] = True
    feed(s, parts[1])
    feed(s, parts[2])  # due for a rotation: the take's frames are in memory, not yet on disk
    assert _wait(lambda: s.stats()["queue"] == 0 and s.stats()["errors"] > 0 and len(s.writer._buf) >= 80), _where(s)
    assert s.stats()["rotations"] == 0 and s.writer._buf
    state["full"] = False
    assert _wait(lambda: not s.writer._buf), _where(s)  # the idle flush writes them
    assert s.stats()["rotations"] == 0
    feed(s, parts[3])
    s.stop(5.0)
    z = _takes(tmp_path, ["take.npz", "take-2.npz"])
    want = [p.timestamp_ns for part in parts for p in part]
    np.testing.assert_array_equal(np.concatenate([_pose_times(v) for v in z.values()]), want)
    assert len(_pose_times(z["take.npz"])) == 120  # longer than 1 s: held until the disk took it
    assert s.stats()["rotations"] == 1


def test_a_next_take_that_cannot_open_keeps_the_take(sink, tmp_path, monkeypatch):
    real = amass.open_journal
    calls = []

    def open_journal(path, **kw):
        calls.append(path)
        if len(calls) == 2:  # the first rotation's
            raise RecordingError(f"{path}: no free take name for the journal")
        return real(path, **kw)

    monkeypatch.setattr(amass, "open_journal", open_journal)
    s = sink(tmp_path, max_take_s=1, fps=100)
    feed(s, _poses(150))
    s.stop(5.0)
    z = _takes(tmp_path, ["take.npz", "take-2.npz"])
    assert [len(v["poses"]) for v in z.values()] == [101, 49]  # retried at the next pose
    np.testing.assert_array_equal(np.concatenate([v["timestamps_ns"] for v in z.values()]),
                                  [p.timestamp_ns for p in _poses(150)])  # fmt: skip
    assert s.stats()["errors"] == 1 and s.stats()["rotations"] == 1


def _load(tmp_path, text):
    from mocapd.daemon.config import load_config

    p = tmp_path / "c.toml"
    p.write_text('[[cameras]]\nname = "cam0"\nkind = "fake"\n' + textwrap.dedent(text))
    return load_config(p, check_files=True)


@pytest.mark.parametrize("value,why", [("-1", "greater than or equal to 0"), ("0.5", "a take is at least 1 s long"),
                                       ("inf", "finite number"), ("nan", "finite number"), ('"1h"', "valid number")])
def test_max_take_s_is_refused_when_invalid(tmp_path, value, why):
    with pytest.raises(ConfigError) as e:
        _load(tmp_path, f'[[outputs]]\nkind = "amass"\npath = "a.npz"\nmax_take_s = {value}\n')
    ((_f, line, key, msg),) = e.value.problems
    assert (line, key) == (7, "outputs[0].max_take_s") and why in msg, msg


def test_max_take_s_is_an_amass_key(tmp_path):
    cfg = _load(tmp_path, '[[outputs]]\nkind = "amass"\npath = "a.npz"\nmax_take_s = 0\n'
                '[[outputs]]\nkind = "amass"\npath = "b.npz"\nmax_take_s = 3600\n'
                '[[outputs]]\nkind = "amass"\npath = "c.npz"\n')  # fmt: skip
    assert [o.max_take_s for o in cfg.outputs] == [0, 3600, 900]
    for kind in ("bvh", "vmc"):
        path = 'path = "a.bvh"\n' if kind == "bvh" else ""
        with pytest.raises(ConfigError) as e:
            _load(tmp_path, f'[[outputs]]\nkind = "{kind}"\n{path}max_take_s = 60\n')
        ((_f, _line, key, msg),) = e.value.problems
        assert key == "outputs[0].max_take_s"
        assert msg == f"a {kind} output does not use max_take_s (a key of amass outputs)"


def test_a_disk_full_at_the_rotations_flush_loses_no_pose(sink, tmp_path, monkeypatch):
    """The take's frames still in memory when the pose that reaches max_take_s comes, and the
    disk full at that moment: the rotation's flush is refused (reported), the take goes on with
    that pose in it, and the rotation comes at a later pose once the disk has room; none lost."""
    state = disk_full_switch(monkeypatch, amass)
    monkeypatch.setattr(amass, "FLUSH_S", 1e9)  # (nothing flushed before the rotation's own flush)
    monkeypatch.setattr(amass, "FLUSH_FRAMES", 10**6)
    s = sink(tmp_path, max_take_s=1, fps=100)
    first = _poses(20)
    feed(s, first)
    assert _wait(lambda: s.stats()["processed"] == 20 and len(s.writer._buf) == 20), _where(s)
    state["full"] = True
    at_1s = _poses(1, t0=1_000_000_000)
    feed(s, at_1s)
    assert _wait(lambda: s.stats()["processed"] == 21), _where(s)
    assert s.stats()["errors"] == 1 and "No space left on device" in s.stats()["last_error"]
    assert s.stats()["rotations"] == 0 and len(s.writer._buf) == 21  # (the pose is in the take)
    state["full"] = False
    monkeypatch.setattr(amass, "FLUSH_S", 0.0)
    assert _wait(lambda: not s.writer._buf), _where(s)  # the idle flush: on disk now
    later = _poses(5, t0=1_010_000_000)
    feed(s, later)
    s.stop(5.0)
    z = _takes(tmp_path, ["take.npz", "take-2.npz"])
    np.testing.assert_array_equal(np.concatenate([_pose_times(v) for v in z.values()]),
                                  [p.timestamp_ns for p in first + at_1s + later])
    assert len(_pose_times(z["take.npz"])) == 21 and s.stats()["rotations"] == 1


def test_a_file_put_on_the_takes_name_before_its_rotation_is_kept(sink, tmp_path):
    """Another program wrote the take's name while the take ran; at the rotation that file is
    left as it is and the take closed goes under a free name beside it, the next one too."""
    s = sink(tmp_path, max_take_s=1, fps=100)
    poses = _poses(150)
    feed(s, poses[:50])
    assert _wait(lambda: s.stats()["processed"] == 50), _where(s)
    (tmp_path / "take.npz").write_bytes(b"someone else's")
    feed(s, poses[50:])
    s.stop(5.0)
    assert (tmp_path / "take.npz").read_bytes() == b"someone else's"
    names = sorted(p.name for p in tmp_path.iterdir() if p.name != "take.npz")
    assert len(names) == 2 and all(n.endswith(".npz") for n in names), names  # no journal left
    z = _takes(tmp_path, names)
    got = sorted(np.concatenate([_pose_times(v) for v in z.values()]).tolist())
    assert got == [p.timestamp_ns for p in poses] and s.stats()["rotations"] == 1


def test_a_rotated_take_whose_npz_cannot_be_written_keeps_its_journal(sink, tmp_path, monkeypatch, caplog):
    """The npz of the take before, written in the rotation's thread, is refused (a disk full):
    that is reported naming the journal it stays in, the live take goes on, and the journal is
    recovered whole later (mocapd recover, the next sink)."""
    real = amass._write_npz
    calls = []

    def write_npz(path, *a, **kw):
        calls.append(path.name)
        if len(calls) == 1:
            raise RecordingError(f"{path}: cannot write npz: [Errno 28] No space left on device")
        return real(path, *a, **kw)

    monkeypatch.setattr(amass, "_write_npz", write_npz)
    s = sink(tmp_path, max_take_s=1, fps=100)
    poses = _poses(150)
    with caplog.at_level("ERROR", logger="mocapd"):
        feed(s, poses)
        s.stop(5.0)
    assert s.stats()["errors"] == 1 and "take is kept in" in s.stats()["last_error"], s.stats()["last_error"]
    assert any("close of take" in r.getMessage() and "No space left" in r.getMessage() for r in caplog.records)
    journal = journal_of(tmp_path / "take.npz")
    assert journal.exists() and not (tmp_path / "take.npz").exists()
    assert len(_pose_times(_takes(tmp_path, ["take-2.npz"])["take-2.npz"])) == 50
    dest, _ = amass.recover(journal)
    assert dest == tmp_path / "take.npz" and not journal.exists()
    np.testing.assert_array_equal(_pose_times(_takes(tmp_path, ["take.npz"])["take.npz"]),
                                  [p.timestamp_ns for p in poses[:100]])
