"""`mocapd replay REC.mcap --poses TOPIC`: a recording's poses (the refined ones of a
`mocapd refine` job's <stem>.refined.mcap) sent to the outputs as recorded, at the
recording's timing, through the replay's sinks and their safety rules."""

from __future__ import annotations

import dataclasses
import re
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from mocapd.daemon import cli
from mocapd.daemon.config import load_config
from mocapd.daemon.errors import MocapError
from tests.outputs_common import OdriveNodeLog, odrive_elbow_output

N = 6
DT_NS = 50_000_000  # 20 fps


def _pose(body, k: int, bend: float):
    from mocapd.fitting.types import BodyPose

    aa = np.zeros((24, 3))
    aa[18, 2] = bend  # the left elbow
    tr = np.array([0.01 * k, 0.9, 0.0])
    return BodyPose(1_000_000_000 + k * DT_NS, aa, np.zeros(10), tr, 1.0,
                    body.joints(aa.reshape(72), None, tr[None])[0], body.keypoints(aa.reshape(72), None, tr[None])[0],
                    seq=k + 1)


@pytest.fixture(scope="module")
def take(tmp_path_factory) -> Path:
    """A refined take as `mocapd refine` writes it: realtime poses on /pose, other
    (refined) poses on /pose_refined, one of the realtime ones a failed fit (NaN)."""
    from mocapd.drivers.recording import McapRecorder
    from mocapd.fitting.toy_body import make_toy_body

    body = make_toy_body()
    path = tmp_path_factory.mktemp("take") / "take.refined.mcap"
    with McapRecorder(path) as rec:
        for k in range(N):
            p = _pose(body, k, 0.1)
            if k == 2:
                p = dataclasses.replace(p, pose_aa=np.full((24, 3), np.nan))
            rec.write_pose(p)
            rec.write_pose(_pose(body, k, 0.5 + 0.1 * k), topic="/pose_refined")
    return path


def _config(folder: Path, extra: str = "") -> Path:
    p = folder / "avatar.toml"
    p.write_text(f'[[outputs]]\nkind = "bvh"\npath = "refined.bvh"\n{extra}')
    return p


def test_replay_poses_sends_the_refined_poses_to_the_outputs_and_the_pose_file(tmp_path, take, capsys):
    cfg = _config(tmp_path)
    out = tmp_path / "played.npz"
    assert cli.main(["replay", str(take), "--poses", "/pose_refined", "-c", str(cfg), "--out-poses", str(out)]) == 0
    z = np.load(out)
    assert z["poses"].shape == (N, 72)
    np.testing.assert_allclose(z["poses"][:, 18 * 3 + 2], 0.5 + 0.1 * np.arange(N))  # the refined, not /pose's 0.1
    np.testing.assert_array_equal(z["timestamps_ns"], 1_000_000_000 + np.arange(N) * DT_NS)
    np.testing.assert_allclose(z["trans"][:, 0], 0.01 * np.arange(N))
    assert float(z["mocap_framerate"]) == 20.0
    bvh = (tmp_path / "refined.bvh").read_text()
    assert int(re.search(r"Frames:\s*(\d+)", bvh).group(1)) == N
    printed = capsys.readouterr().out
    assert re.search(rf"poses played\s+{N}\n", printed) and "/pose_refined" in printed, printed


def test_replay_poses_leaves_out_a_failed_fit_and_says_so(tmp_path, take, caplog):
    out = tmp_path / "played.npz"
    assert cli.main(["replay", str(take), "--poses", "pose", "-c", str(_config(tmp_path)),
                     "--out-poses", str(out)]) == 0
    assert np.load(out)["poses"].shape == (N - 1, 72)
    assert "1 pose(s) on /pose are not finite" in caplog.text


def test_replay_poses_without_poses_on_the_topic_names_the_topics_it_has(tmp_path, take, capsys):
    rc = cli.main(["replay", str(take), "--poses", "/pose_refind", "-c", str(_config(tmp_path)),
                   "--out-poses", str(tmp_path / "p.npz")])
    err = capsys.readouterr().err
    assert rc == 2 and "no pose on /pose_refind" in err and "/pose_refined" in err, err
    assert not (tmp_path / "p.npz").exists()


def test_replay_poses_refuses_what_it_does_not_do(tmp_path, take, capsys):
    video = tmp_path / "cam01.mp4"
    video.write_bytes(b"\x00" * 16)
    for extra, says in ((["--out-recording", str(tmp_path / "r.mcap")], "--out-recording: not with --poses"),
                        ([], "is not an MCAP recording")):
        src = str(video) if not extra else str(take)
        rc = cli.main(["replay", src, "--poses", "/pose_refined", "--no-outputs", "--out-poses",
                       str(tmp_path / "p.npz"), *extra])
        err = capsys.readouterr().err
        assert rc == 2 and says in err, err
    assert cli.main(["replay", str(take), "--poses", "/pose_refined", "--no-outputs", "--out-poses",
                     str(tmp_path / "p.npz")]) == 0
    assert "no output is enabled: the poses went to --out-poses only" in capsys.readouterr().out


class _ListSink:
    def __init__(self, name, clock=time.perf_counter):
        self.name, self.got, self.lossless, self.clock = name, [], False, clock

    def start(self):
        pass

    def submit(self, pose):
        self.got.append((self.clock(), pose))

    def stop(self, timeout=2.0):
        pass

    def stats(self):
        return {"sent": len(self.got)}


class _SimClock(threading.Event):
    """The playback's clock, simulated: ``replay_poses.time.perf_counter`` reads ``t``, and the
    pacing's waits (``stop.wait``) advance it by what they wait, at once; the stop is set once
    the clock reaches ``stop_at``. The timing is then the playback's own, exactly, however late
    this machine runs its threads."""

    def __init__(self, stop_at=float("inf")):
        super().__init__()
        self.t, self.stop_at, self.waits = 0.0, stop_at, 0

    def __call__(self):
        return self.t

    def wait(self, timeout=None):
        self.waits += 1
        self.t += timeout
        if self.t >= self.stop_at:
            self.set()
        return self.is_set()


@pytest.fixture
def sim_clock(monkeypatch):
    from mocapd.daemon import replay_poses

    def make(stop_at=float("inf")):
        clock = _SimClock(stop_at)
        monkeypatch.setattr(replay_poses, "time", SimpleNamespace(perf_counter=clock))
        return clock

    return make


def _components(sinks):
    from tests.daemon_fakes import FakeFanout

    return SimpleNamespace(build_sinks=lambda outs, d: sinks, make_fanout=FakeFanout)


def test_a_live_output_gets_the_poses_at_the_recorded_timing(tmp_path, take, sim_clock):
    """A VMC avatar (a live output) sees the take at its speed, not all at once (as fast as
    possible it would see only the last poses); file outputs alone are not paced. On the
    simulated clock: the wall-clock check, each gap within 20 ms, hung on the scheduling."""
    from mocapd.daemon.replay_poses import run_pose_replay

    live = load_config(_config(tmp_path, '[[outputs]]\nkind = "vmc"\n'))
    clock = sim_clock()
    sink = _ListSink("vmc", clock)
    run = run_pose_replay(live, take, "/pose_refined", components=_components([sink]), stop=clock)
    t = np.array([a for a, _ in sink.got])
    assert len(t) == N and run.extra["paced"]
    np.testing.assert_allclose(np.diff(t), DT_NS * 1e-9, rtol=0, atol=1e-9)
    files_only = load_config(_config(tmp_path))
    clock = sim_clock()
    sink = _ListSink("bvh", clock)
    run = run_pose_replay(files_only, take, "/pose_refined", components=_components([sink]), stop=clock)
    assert not run.extra["paced"] and sink.lossless and len(sink.got) == N
    assert clock.waits == 0 and all(a == 0.0 for a, _ in sink.got)  # not one wait: as fast as it goes


def test_the_outputs_are_told_the_poses_carry_the_files_own_time(tmp_path, take, sim_clock):
    """The poses played carry the recording's own times, as in a replay that fits: a WebSocket
    output's hello says so (``file_time``). It said "monotonic clock at capture", which the
    pipeline corrects for a replay of frames but `--poses` never did."""
    from mocapd.daemon.replay_poses import run_pose_replay

    cfg = load_config(_config(tmp_path, '[[outputs]]\nkind = "websocket"\ntcp_port = 0\n'))
    sink = _ListSink("websocket", sim_clock())
    sink.file_time = False
    run_pose_replay(cfg, take, "/pose_refined", components=_components([sink]), stop=sim_clock())
    assert sink.file_time is True and len(sink.got) == N


def test_a_stop_ends_the_playback_with_what_was_played(tmp_path, take, sim_clock):
    """The stop comes 2.5 frames in (on the simulated clock: a timer thread late by 75 ms on a
    loaded machine let more frames be played): the frames at 0, 1 and 2 periods are
    played, the one at 3 is not."""
    from mocapd.daemon.replay_poses import run_pose_replay

    cfg = load_config(_config(tmp_path, '[[outputs]]\nkind = "vmc"\n'))
    stop = sim_clock(stop_at=DT_NS * 2.5e-9)
    sink = _ListSink("vmc", stop)
    run = run_pose_replay(cfg, take, "/pose_refined", components=_components([sink]), stop=stop)
    assert run.frames == 3 and len(sink.got) == run.frames


def test_recorded_poses_of_a_file_that_is_no_recording(tmp_path):
    from mocapd.daemon.replay_poses import recorded_poses

    f = tmp_path / "x.mcap"
    f.write_bytes(b"nope")
    with pytest.raises(MocapError, match="not an MCAP file"):
        recorded_poses(f, "/pose")


def test_replaying_a_refined_take_without_poses_says_its_refined_poses_are_not_played(tmp_path, take, caplog):
    """`mocapd replay take.refined.mcap` fits its frames again: the refined poses it holds
    go nowhere, which the replay says (naming --poses) before it starts."""
    from mocapd.daemon.replay import refined_poses_note

    note = refined_poses_note(take)
    assert "/pose_refined" in note and "--poses /pose_refined" in note
    plain = tmp_path / "plain.mcap"
    from mocapd.drivers.recording import McapRecorder

    with McapRecorder(plain):
        pass
    assert refined_poses_note(plain) is None
    # the replay itself logs it (it fails later: this take has no camera frames)
    rc = cli.main(["replay", str(take), "--no-outputs", "--out-poses", str(tmp_path / "p.npz")])
    assert rc == 2 and "--poses /pose_refined" in caplog.text


def test_mocapd_estop_reaches_a_replay_of_poses_driving_hardware(tmp_path, monkeypatch, capsys):
    """`replay --poses` to a robot: the fitting replay serves its control socket
    (replay-<pid>.sock) so that `mocapd estop` stops its hardware; the poses replay built its
    own sinks and served none ("no running mocapd", the ODrive went on). An ODrive node on
    python-can's virtual bus says what it was told: closed loop at the connect, idle at the
    e-stop, closed loop again after `mocapd estop --clear`."""
    from mocapd.daemon.replay_poses import run_pose_replay
    from mocapd.drivers.recording import McapRecorder
    from mocapd.fitting.toy_body import make_toy_body

    body = make_toy_body()
    rec_path = tmp_path / "robot.refined.mcap"
    with McapRecorder(rec_path) as rec:
        for k in range(60):  # 3 s at 20 fps
            rec.write_pose(_pose(body, k, 0.3), topic="/pose_refined")
    chan = f"rpe-{tmp_path.name}"
    cfg_path = tmp_path / "robot.toml"
    cfg_path.write_text(odrive_elbow_output(chan))
    rdir = tmp_path / "run"
    monkeypatch.setenv("MOCAPD_RUNTIME_DIR", str(rdir))
    node = OdriveNodeLog(chan)
    states = node.states
    out: dict = {}
    t = threading.Thread(target=lambda: out.setdefault("run", run_pose_replay(
        load_config(cfg_path), rec_path, "/pose_refined")), daemon=True)
    try:
        t.start()
        node.driven_by_a_replay(rdir)
        assert list(rdir.glob("replay-*.sock")) and states == [8], states
        assert cli.main(["estop"]) == 0
        assert "e-stop LATCHED (mocapd estop)" in capsys.readouterr().out
        node.reaches(1)
        assert states[-1] == 1, states  # idle: the e-stop's safe-off
        assert cli.main(["estop", "--clear"]) == 0
        node.reaches(8)
        assert states[-1] == 8, states  # closed loop again after the clear
        t.join(15)
        assert not t.is_alive() and out["run"].frames == 60
        assert not list(rdir.glob("replay-*.sock"))  # removed at the end
    finally:
        node.close()
        t.join(5)
