"""Mutation audit of the pose filter, the lifting, `mocapd keypoints`, replay and the
mailboxes: each test here fails on a mutation of that code that the rest of the suite let
through (a behaviour a user would notice), and passes on the code as it is."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from daemon_fakes import FakeFitter, FakeRig, FakeSink, GapRig, config, make_components, run_to_end  # noqa: E402

from mocapd.daemon.mailbox import Closed, KeyedMailbox  # noqa: E402
from mocapd.daemon.pipeline import Pipeline  # noqa: E402
from mocapd.fitting.filters import OneEuroFilter  # noqa: E402
from mocapd.fitting.types import HALPE_INDEX, N_KP, Keypoints2p5D  # noqa: E402

MS = 1_000_000


# ------------------------------------------------------------------ mailbox
@pytest.mark.parametrize("lossless", [False, True])
def test_a_put_on_a_closed_keyed_mailbox_raises_closed_and_adds_nothing(lossless):
    """A camera stage stops on Closed: a keyed mailbox closed by the pipeline's stop must not
    keep taking (and counting) frames nobody will read."""
    kb = KeyedMailbox("views", lossless=lossless)
    kb.put("a", 1)
    kb.close()
    with pytest.raises(Closed):
        kb.put("b", 2)
    assert kb.puts == 1 and kb.get_all(0) == {"a": 1} and kb.drained


# ------------------------------------------------------------------ filters
def test_a_one_euro_filter_fed_another_shape_starts_afresh_at_that_value():
    f = OneEuroFilter(min_cutoff_hz=0.5)
    f(np.zeros(3), 0)
    f(np.ones(3), 10 * MS)
    x = np.arange(4.0)
    assert np.array_equal(f(x, 20 * MS), x)
    assert np.all(f(x + 1, 30 * MS) < x + 1)  # and smooths from there


def _run_lossless(comp, cfg):
    out = []
    pipe = Pipeline(cfg, comp, lossless=True, on_result=out.append)
    return out, run_to_end(pipe, 10)


def _poses(filter_cfg):
    from mocapd.fitting.toy_body import make_toy_body

    fitter = FakeFitter()
    fitter.body = make_toy_body()
    comp = make_components(GapRig(fps=50, n_frames=70, file_time=True), [FakeSink(queue_len=100)], fitter)
    return _run_lossless(comp, config(1, filter=filter_cfg))[0]


def test_the_pose_filter_starts_afresh_on_reacquisition():
    """filter.target "pose": after a silence longer than lost_after_s the first pose back is
    "reacquired" and passes the pose filter as it came (not pulled back towards the pose from
    before the silence); the next ones are filtered again."""
    on = _poses({"enabled": True, "target": "pose", "min_cutoff_hz": 0.3, "lost_after_s": 0.5})
    off = _poses({"enabled": False, "target": "pose", "lost_after_s": 0.5})
    i = [r.timestamp_ns for r in on].index(50 * 20 * MS)
    assert [r.tracking for r in on[i - 1:i + 2]] == ["tracking", "reacquired", "tracking"]
    assert on[i].pose.pose_aa[0, 0] == pytest.approx(off[i].pose.pose_aa[0, 0], abs=1e-9)
    assert on[i + 2].pose.pose_aa[0, 0] < off[i + 2].pose.pose_aa[0, 0] - 1e-4


class _DegenerateScaleFitter(FakeFitter):
    """A fitter whose first pose has scale 0 (a degenerate fit), finite otherwise."""

    def fit(self, kp, cameras=None):
        pose = super().fit(kp, cameras)
        return dataclasses.replace(pose, scale=0.0) if len(self.fits) == 1 else pose


@pytest.mark.parametrize("target", ["pose", "keypoints"])
def test_a_pose_of_scale_0_is_dropped_and_the_fit_stage_goes_on(target):
    """The body model refuses scale <= 0 (a ValueError): the pose filter (filter.target "pose")
    computes the filtered pose's joints with it outside the fitting's try, so a fitter's pose
    of scale 0 ended the fit thread (no pose after it, the replay never done). Such a pose is
    dropped like a non-finite one and the stage goes on; none of scale <= 0 reaches a sink."""
    from mocapd.fitting.toy_body import make_toy_body

    fitter = _DegenerateScaleFitter()
    fitter.body = make_toy_body()
    comp = make_components(FakeRig(fps=50, n_frames=10, file_time=True), [FakeSink(queue_len=100)], fitter)
    out, _ = _run_lossless(comp, config(1, filter={"enabled": True, "target": target}))
    assert len(out) == 10 and out[0].pose is None and all(r.pose is not None for r in out[1:])
    assert all(r.pose.scale > 0 for r in out[1:])


def test_the_jump_gate_starts_afresh_when_the_lifted_view_changes():
    """Two uncalibrated cameras, cam0 sees the person until set 10, then only cam1 (whose
    camera frame puts the person 1 m to the side): the keypoints now come in another frame,
    so the gate has no reference there; nothing is held out as a jump."""
    from daemon_fakes import fake_lift

    def lift(kp, camera, **kw):
        out = fake_lift(kp, camera)
        if kp.camera == "cam1":
            out = type(out)(out.timestamp_ns, out.xyz_m + (1.0, 0.0, 0.0), out.conf, frame=out.frame)
        return out

    def meta(cam, seq):
        return {"none": True} if (cam == "cam1") == (seq < 10) else {}

    comp = make_components(FakeRig(fps=50, n_frames=20, file_time=True, meta_fn=meta), [FakeSink(queue_len=100)])
    comp.lift = lift
    res, stats = _run_lossless(comp, config(2, filter={"enabled": False, "max_jump_m": 0.3}))
    frames = [r.kp3d.frame for r in res if r.kp3d is not None]
    assert "camera:cam0" in frames and frames[-1] == "camera:cam1"
    assert stats["jumps"] == 0
    assert all((r.kp3d.conf > 0).all() for r in res if r.kp3d is not None)


def test_the_keypoint_filter_never_turns_a_keypoint_it_has_not_seen_into_nan():
    """A keypoint of confidence 0 from the first set on has no filter state: the 3D keypoints
    keep its lifted position (the pelvis', finite), as with the filter off, never NaN."""
    import dataclasses

    from daemon_fakes import FakeDetector

    class NoLeftEar(FakeDetector):
        def process(self, frame):
            kp = super().process(frame)
            conf = kp.conf.copy()
            conf[HALPE_INDEX["l_ear"]] = 0.0
            return dataclasses.replace(kp, conf=conf)

    def run(enabled):
        comp = make_components(FakeRig(fps=50, n_frames=8, file_time=True), [FakeSink(queue_len=100)])
        comp.make_detector = NoLeftEar
        return _run_lossless(comp, config(1, filter={"enabled": enabled, "target": "keypoints"}))[0]

    on, off = run(True), run(False)
    k = HALPE_INDEX["l_ear"]
    assert len(on) == 8 and all(np.isfinite(r.kp3d.xyz_m).all() for r in on)
    assert all(np.array_equal(a.kp3d.xyz_m[k], b.kp3d.xyz_m[k]) for a, b in zip(on, off, strict=True))


def test_a_keypoint_held_out_and_then_accepted_gets_the_full_hold_on_its_next_jump():
    """The hold count is of frames held out *in a row*: an accepted frame clears it."""
    from mocapd.fitting.filters import JumpGate

    g = JumpGate(max_jump_m=0.3, max_speed_mps=0.0, hold_frames=1)
    conf = np.ones(1)
    at = np.zeros((1, 3))
    away = np.array([[1.0, 0.0, 0.0]])
    assert not g(at, conf, 0)[0]
    assert g(away, conf, 10 * MS)[0]  # held out
    assert not g(at, conf, 20 * MS)[0]  # back: accepted
    assert g(away, conf, 30 * MS)[0]  # a new jump: held out again


def test_a_get_that_timed_out_is_not_counted_as_a_get():
    from mocapd.daemon.mailbox import Mailbox

    mb = Mailbox("x")
    assert mb.get(0) is None and mb.get(0.001) is None
    mb.put(1)
    assert mb.get(0) == 1 and mb.stats() == {"puts": 1, "gets": 1, "drops": 0}


# ------------------------------------------------------------------ lifting
def test_the_depth_image_bounds_are_width_for_columns_and_height_for_rows():
    """A landscape depth image (H 100, W 200): hips at column 150, row 50 lie inside it and
    give the depth there (+ the surface-to-root offset); at row 150 they lie below it."""
    from mocapd.fitting.lifting import SURFACE_TO_ROOT_M, root_depth_from_image

    depth = np.full((100, 200), 2.5, np.float32)
    uv = np.full((N_KP, 2), np.nan)
    conf = np.zeros(N_KP)
    for k in ("hip", "l_hip", "r_hip"):
        uv[HALPE_INDEX[k]] = (150.0, 50.0)
        conf[HALPE_INDEX[k]] = 0.9
    assert root_depth_from_image(depth, uv, conf) == pytest.approx(2.5 + SURFACE_TO_ROOT_M)
    uv[:, 1] = 150.0  # below the image (its columns go to 200, its rows only to 100)
    assert root_depth_from_image(depth, uv, conf) is None


def test_the_depth_window_reaches_radius_pixels_on_every_side_of_the_hips():
    from mocapd.fitting.lifting import SURFACE_TO_ROOT_M, root_depth_from_image

    uv = np.zeros((N_KP, 2))
    conf = np.zeros(N_KP)
    uv[HALPE_INDEX["hip"]] = (50.0, 50.0)
    conf[HALPE_INDEX["hip"]] = 0.9
    for col in (44, 56):  # the window's first and last column (radius 6)
        depth = np.full((100, 100), np.nan, np.float32)
        depth[49:52, col] = 2.0
        assert root_depth_from_image(depth, uv, conf, radius=6) == pytest.approx(2.0 + SURFACE_TO_ROOT_M), col


def test_a_bone_whose_ends_coincide_in_the_image_does_not_set_the_root_depth():
    """Iqbal's quadratic is degenerate for a bone seen end-on (both keypoints at one image
    point, as a model gives for two occluded keypoints): that bone is skipped, even when it
    is the most confident one, and the others give the root depth."""
    from mocapd.fitting.lifting import REF_BONES, iqbal_root_depth, reference_bone_lengths

    rng = np.random.default_rng(3)
    Z = 3.0
    X = rng.normal(0, 0.3, (N_KP, 3)) + (0, 0, Z)
    X[HALPE_INDEX["hip"]] = (0.0, 0.0, Z)
    X[11] = X[5]  # shoulder and hip of one side on one ray, at one depth
    n = X[:, :2] / X[:, 2:]
    dz = X[:, 2] - Z
    bones = np.linalg.norm(X[np.asarray(REF_BONES)[:, 1]] - X[np.asarray(REF_BONES)[:, 0]], axis=-1)
    bones[0] = reference_bone_lengths()[0]  # its real length: the image says nothing of it
    w = np.zeros(len(REF_BONES))
    w[[0, 1, 3]] = (0.9, 0.2, 0.2)  # (5, 11) degenerate; (6, 12) and (12, 14) fine
    assert iqbal_root_depth(n, dz, bones, w) == pytest.approx(Z)


def test_auto_lifts_with_the_relative_depth_also_when_the_model_gives_world_landmarks():
    """BlazePose gives both: "auto" is the relative depth (measured the better of the two,
    the module doc), not the world landmarks."""
    from mocapd.calibration.camera import CameraModel
    from mocapd.fitting.lifting import lift

    rng = np.random.default_rng(5)
    cam = CameraModel.from_fov("c", (640, 480), 60.0)
    X = rng.normal(0, 0.3, (N_KP, 3)) + (0.2, -0.1, 3.5)
    hip = HALPE_INDEX["hip"]
    uv = (X[:, :2] / X[:, 2:]) @ cam.K[:2, :2].T + cam.K[:2, 2]
    f = cam.K[0, 0]
    W = (X - X[hip]) * (1.0, 1.0, -1.0)  # landmarks that disagree with the relative depth
    kp = Keypoints2p5D("c", 0, uv, f * (X[:, 2] / X[hip, 2] - 1.0), np.full(N_KP, 0.9), world_m=W)
    auto = lift(kp, cam, method="auto").xyz_m
    assert np.allclose(auto, lift(kp, cam, method="rel_depth").xyz_m)
    assert not np.allclose(auto, lift(kp, cam, method="world").xyz_m, atol=1e-3)


# ------------------------------------------------------------------ mocapd keypoints
class _NobodyDetector:
    """Stands in for PersonKeypointDetector: never finds anyone."""

    def __init__(self, cfg, with_mask=True):
        self.depth_unit = "pixels"
        self.detections = 0

    def process(self, frame):
        return None


def _images(tmp_path, n):
    from tests.camera_fakes import write_blank_images

    return write_blank_images(tmp_path / "imgs", n, (48, 64))


def test_keypoints_max_frames_stops_after_exactly_that_many_and_images_get_fps_timestamps(tmp_path, monkeypatch):
    """--max-frames 3 of 5 images: 3 rows; an image folder at --fps 25 is stamped 0, 40, 80 ms
    (in ns, as `mocapd fit` reads timestamps_ns)."""
    from mocapd.daemon.cli import main
    from mocapd.fitting import perception

    monkeypatch.setattr(perception, "PersonKeypointDetector", _NobodyDetector)
    out = tmp_path / "k.npz"
    args = ["keypoints", str(_images(tmp_path, 5)), "--out", str(out), "--max-frames", "3", "--fps", "25"]
    assert main(args) == 0
    z = np.load(out)
    assert z["timestamps_ns"].tolist() == [0, 40 * MS, 80 * MS]
    assert z["kp2d"].shape == (3, N_KP, 2) and not z["found"].any()


class _SeenDetector(_NobodyDetector):
    """Finds nobody, and keeps the grey level of each frame it is given."""

    seen: list = []

    def process(self, frame):
        type(self).seen.append(int(frame.image_bgr.mean()))
        return None


def test_keypoints_of_a_damaged_video_keep_one_row_per_frame_and_mark_the_undecodable_missing(
        tmp_path, monkeypatch, capsys):
    """Frames 11, 12 and 20 of a 30-frame video do not decode: the rows are still the video's
    30 frames at their times, those three missing (found false, NaN), the frames after them
    perceived, and the summary says so (the first one was taken for the end: 11 rows, exit 0,
    without a word of the 19 frames lost)."""
    from mocapd.daemon.cli import main
    from mocapd.fitting import perception
    from tests.camera_fakes import video_with_damaged_frames

    monkeypatch.setattr(perception, "PersonKeypointDetector", _SeenDetector)
    _SeenDetector.seen = []
    video = video_with_damaged_frames(tmp_path / "v.avi", 30, (11, 12, 20))
    out = tmp_path / "k.npz"
    assert main(["keypoints", str(video), "--out", str(out), "--overlay", str(tmp_path / "o.avi")]) == 0
    z = np.load(out)
    assert np.abs(z["timestamps_ns"] - np.round(np.arange(30) * 1e9 / 30)).max() <= 1  # (interpolated: 1 ns)
    assert z["kp2d"].shape == (30, N_KP, 2) and np.isnan(z["kp2d"]).all() and not z["found"].any()
    assert len(_SeenDetector.seen) == 27 and abs(_SeenDetector.seen[-1] - 6 * 29) <= 3
    assert "3 did not decode (frames 11-12, 20: missing)" in capsys.readouterr().out
    import cv2  # the overlay keeps frame k = row k: the undecodable frames black

    cap = cv2.VideoCapture(str(tmp_path / "o.avi"))
    means = []
    while (r := cap.read())[0]:
        means.append(int(r[1].mean()))
    cap.release()
    assert len(means) == 30 and [k for k, m in enumerate(means) if m == 0] == [0, 11, 12, 20]


def test_keypoints_of_a_damaged_h264_stretch_put_the_missing_rows_where_the_frames_are_missing(
        tmp_path, monkeypatch, capsys):
    """An H.264 decoder after a damaged stretch (as OpenCV reads the Pose2Sim demo with 20 kB
    zeroed): 4 reads fail, the next gives frame 36 (the decoder's delay, not a frame lost),
    then 40, 41, 42, 43, 45, ...: frames 37-39 and 44 are lost, the last without a failed read.
    The missing rows go where the frames' times leave them (at most as many as reads failed):
    rows 37-39 and 44, each row at its frame's time (four missing rows were put between frames
    35 and 36, within one frame period, and every row after was four frames off)."""
    from mocapd.daemon.cli import main
    from mocapd.fitting import perception
    from tests.camera_fakes import FakeVideoFile

    monkeypatch.setattr(perception, "PersonKeypointDetector", _NobodyDetector)
    t = [k * 1000 / 60 for k in range(100)]
    reads = t[:36] + [None] * 4 + t[36:37] + t[40:44] + t[45:]
    video = tmp_path / "phone.mp4"
    video.write_bytes(b"\0" * 64)
    FakeVideoFile(video, reads, 60.0, frame_count=100).install(monkeypatch)
    out = tmp_path / "k.npz"
    assert main(["keypoints", str(video), "--out", str(out)]) == 0
    z = np.load(out)
    assert np.abs(z["timestamps_ns"] - np.round(np.array(t) * 1e6)).max() <= 1
    assert "4 did not decode (frames 37-39, 44: missing)" in capsys.readouterr().out


def test_keypoints_of_a_video_cut_short_say_where_decoding_stopped(tmp_path, monkeypatch, capsys, caplog):
    """A 40-frame video cut in half: the rows end where decoding stopped, and the warning and
    the summary say so (it was exit 0 with "19 frames", as if that were the whole video)."""
    from mocapd.daemon.cli import main
    from mocapd.fitting import perception
    from tests.camera_fakes import noisy_video

    monkeypatch.setattr(perception, "PersonKeypointDetector", _NobodyDetector)
    whole = noisy_video(tmp_path / "whole.avi", 40).read_bytes()
    (tmp_path / "cut.avi").write_bytes(whole[: len(whole) // 2])
    assert main(["keypoints", str(tmp_path / "cut.avi"), "--out", str(tmp_path / "k.npz")]) == 0
    n = len(np.load(tmp_path / "k.npz")["timestamps_ns"])
    assert 5 < n < 40 and f"decoding stopped at frame {n} of 40" in capsys.readouterr().out
    assert any(f"decoding stopped after {n} of the 40 frames" in r.getMessage() for r in caplog.records)


class _InterruptedDetector(_NobodyDetector):
    """Finds nobody; at its fourth frame the user presses Ctrl-C (a SIGINT to the process)."""

    def process(self, frame):
        import os
        import signal

        if frame.seq == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return None


def test_keypoints_interrupted_write_the_frames_processed(tmp_path, monkeypatch, capsys):
    """Ctrl-C (or SIGTERM) part way through a long video: the frames processed are written and
    the summary says it was stopped (it was a KeyboardInterrupt: exit 130, no npz, the run's
    work lost), as replay does."""
    from mocapd.daemon.cli import main
    from mocapd.fitting import perception

    monkeypatch.setattr(perception, "PersonKeypointDetector", _InterruptedDetector)
    out = tmp_path / "k.npz"
    assert main(["keypoints", str(_images(tmp_path, 8)), "--out", str(out)]) == 0
    assert len(np.load(out)["timestamps_ns"]) == 4
    assert "stopped (SIGINT) after frame 3" in capsys.readouterr().out


# ------------------------------------------------------------------ replay summary
def _row(seq: int, t_ms: int):
    from mocapd.daemon.pipeline import FrameResult

    return FrameResult(seq, t_ms * MS, {}, None, None, None, {}, None)


def test_an_output_path_that_is_a_folder_is_refused_before_the_replay(tmp_path):
    from mocapd.daemon.errors import ConfigError
    from mocapd.daemon.replay import check_output_path

    with pytest.raises(ConfigError, match="--out-poses .*: is a folder, not a file"):
        check_output_path(tmp_path, "--out-poses")
    assert check_output_path(tmp_path / "p.npz", "--out-poses") == tmp_path / "p.npz"


def test_the_replay_throughput_counts_the_intervals_between_the_first_and_the_last_set():
    """11 sets whose results came out over 2 s are 10 intervals: 5.0 frame sets/s."""
    from mocapd.daemon.replay import ReplayRun, summary_rows

    run = ReplayRun([_row(i + 1, 40 * i) for i in range(11)], ["cam0"], 9.0, {}, {},
                    extra={"lossless": True, "result_span_s": 2.0, "startup_s": 1.5})  # fmt: skip
    assert dict(summary_rows(run))["throughput"] == "5.0 frame sets/s (after a 1.5 s start-up)"


def test_only_a_realtime_replay_reports_its_playback_speed():
    """--fast is as fast as possible: no "playback" row (least of all "behind the recorded
    timing"); --realtime gets it."""
    from mocapd.daemon.replay import ReplayRun, summary_rows

    def rows(lossless):
        run = ReplayRun([_row(i + 1, 40 * i) for i in range(11)], ["cam0"], 9.0, {}, {},
                        extra={"lossless": lossless, "result_span_s": 2.0, "recorded_span_s": 0.4,
                               "startup_s": 1.5})  # fmt: skip
        return dict(summary_rows(run))

    assert "playback" not in rows(True)
    assert rows(False)["playback"].startswith("0.20x the recorded speed")


def test_the_replay_summary_names_the_stages_that_dropped_frames():
    from mocapd.daemon.replay import ReplayRun, summary_rows

    def rows(drops):
        return dict(summary_rows(ReplayRun([_row(i + 1, 0) for i in range(3)], ["cam0"], 3.0, {"drops": drops}, {})))

    assert rows({"perception:cam0": 0, "fit": 4, "filter": 1})["drops"] == "fit 4, filter 1"
    assert "drops" not in rows({"fit": 0})


def test_the_e2e_latency_says_no_queueing_only_for_a_lossless_replay():
    from mocapd.daemon.replay import ReplayRun, summary_rows

    lat = {"e2e": {"p50": 12.0, "p99": 30.0, "count": 3}}

    def rows(lossless):
        return dict(summary_rows(ReplayRun([_row(i + 1, 0) for i in range(3)], ["cam0"], 3.0, {}, lat,
                                           extra={"lossless": lossless})))  # fmt: skip

    assert rows(True)["e2e latency (no queueing)"] == "p50 12.0 ms  p99 30.0 ms  (n=3)"
    assert "e2e latency" in rows(False) and "e2e latency (no queueing)" not in rows(False)


def test_the_tracking_share_counts_poses_sent_while_tracking_or_reacquired_only():
    """A pose sent with "lost" (the hold-or-neutral policy's last pose) is no tracked set."""
    import dataclasses

    from mocapd.daemon.replay import ReplayRun, summary_rows

    rs = [dataclasses.replace(_row(i + 1, 40 * i), pose=object(), tracking=s)
          for i, s in enumerate(("tracking", "reacquired", "lost", "lost"))]  # fmt: skip
    run = ReplayRun(rs, ["cam0"], 3.0, {}, {})
    assert run.tracked == 2 and dict(summary_rows(run))["tracking"] == "50.0 %"


def _flaky_source(opens: list):
    """A file source that opens once (check_inputs' open) and fails every later open, as a file
    that changed or a decoder that gives up would; ``opens`` counts the opens."""
    from mocapd.daemon.errors import MocapError

    class Flaky:
        retry_open = False  # a file: the pipeline does not retry it

        def open(self):
            opens.append(1)
            if len(opens) > 1:
                raise MocapError("a.mp4: cannot be decoded")

        def close(self):
            pass

        def read(self, timeout):
            return None

    return Flaky


def test_a_file_that_stops_opening_after_the_check_fails_the_replay_naming_it():
    """check_inputs opened it; the pipeline's own open fails (the file changed, a decoder
    that gives up): run_replay raises, it does not return an empty run as if it had ended."""
    from mocapd.daemon.errors import MocapError
    from mocapd.daemon.replay import run_replay

    opens = []

    Flaky = _flaky_source(opens)
    comp = make_components(FakeRig(n_frames=3, file_time=True), [FakeSink(queue_len=100)])
    comp.open_camera = lambda cfg, model=None, **kw: Flaky()
    with pytest.raises(MocapError, match="cannot replay: a.mp4: cannot be decoded"):
        run_replay(config(1), fast=True, components=comp)
    assert len(opens) == 2


def test_replay_realtime_plays_the_files_at_their_timing_through_the_live_pipeline(tmp_path, monkeypatch):
    from mocapd.daemon import replay

    vid = tmp_path / "a.mp4"
    vid.write_bytes(b"")
    got = {}

    def fake_run(cfg, **kw):
        got.update(kw, realtime=[c.realtime for c in cfg.cameras])
        return replay.ReplayRun([_row(1, 0)], [c.name for c in cfg.cameras], 0.1, {}, {})

    monkeypatch.setattr(replay, "run_replay", fake_run)
    monkeypatch.setattr(replay, "save_npz_deterministic", lambda p, arrays: None)
    for realtime in (False, True):
        assert replay.main(_replay_args(tmp_path, [vid], realtime=realtime)) == 0
        assert got["fast"] is (not realtime) and got["realtime"] == [realtime]


def _replay_args(tmp_path, inputs, **kw):
    import argparse

    d = {"inputs": [str(i) for i in inputs], "config": None, "calib": None, "realtime": False,
         "out_poses": str(tmp_path / "poses.npz"), "out_recording": None, "names": None, "max_frames": None,
         "no_outputs": True, "preview": False}  # fmt: skip
    d.update(kw)
    return argparse.Namespace(**d)


def test_replay_of_a_recording_uses_its_calibration_and_writes_no_pose_file_for_no_frame(tmp_path, monkeypatch):
    """Without --calib an MCAP replays with the /calibration it carries (its views triangulated,
    not lifted one by one); a run that processed no frame is an error, not an empty POSES.npz."""
    from mocapd.daemon import replay
    from mocapd.daemon.errors import MocapError

    rec = tmp_path / "r.mcap"
    rec.write_bytes(b"")
    calib = {"cam0": "model0", "cam1": "model1"}
    got = {}

    def fake_run(cfg, **kw):
        got.update(kw)
        return replay.ReplayRun([], [c.name for c in cfg.cameras], 0.1, {}, {})

    monkeypatch.setattr(replay, "mcap_cameras", lambda p: ["cam0", "cam1"])
    monkeypatch.setattr(replay, "mcap_calibration", lambda p: dict(calib))
    monkeypatch.setattr(replay, "run_replay", fake_run)
    with pytest.raises(MocapError, match="no frame was processed"):
        replay.main(_replay_args(tmp_path, [rec]))
    assert got["calibration"] == calib and got["fast"] is True
    assert not (tmp_path / "poses.npz").exists()


def test_the_overlay_draws_only_bones_whose_two_ends_were_found():
    """A bone with one end missing (NaN in kp2d, conf 0) is not drawn (nor does it fail)."""
    from mocapd.fitting.cli_keypoints import draw_skeleton
    from mocapd.fitting.types import HALPE_BONES

    a, b = HALPE_BONES[0]
    uv = np.full((N_KP, 2), np.nan)
    conf = np.zeros(N_KP)
    uv[a], conf[a] = (20.0, 20.0), 0.9
    img = np.zeros((48, 64, 3), np.uint8)
    out = draw_skeleton(img, uv, conf, thickness=1)
    assert out[20, 20].any()  # the keypoint's dot
    assert not out[:, 40:].any() and not out[35:].any()  # no line out of it
    uv[b], conf[b] = (50.0, 40.0), 0.9
    assert draw_skeleton(img, uv, conf, thickness=1)[30, 35].any()  # both ends: the bone


def test_keypoints_refuses_an_input_whose_frames_change_size(tmp_path, monkeypatch, capfd):
    """One K per file: a frame of another size would be lifted with the first frame's K."""
    import cv2

    from mocapd.daemon.cli import main
    from mocapd.fitting import perception

    monkeypatch.setattr(perception, "PersonKeypointDetector", _NobodyDetector)
    d = _images(tmp_path, 2)
    cv2.imwrite(str(d / "f02.png"), np.zeros((24, 32, 3), np.uint8))
    out = tmp_path / "k.npz"
    assert main(["keypoints", str(d), "--out", str(out)]) == 2
    assert "image f02.png is 32x24, the frames before it 64x48" in capfd.readouterr().err
    assert not out.exists()


def test_keypoints_camera_option_picks_the_calibrations_camera_over_the_inputs_name(tmp_path):
    import argparse

    from mocapd.calibration.camera import CameraModel
    from mocapd.calibration.formats import save_calibration
    from mocapd.fitting.cli_keypoints import _camera_model

    cams = {"left": CameraModel.from_fov("left", (640, 480), 50.0), "right": CameraModel.from_fov("right", (640, 480), 90.0)}
    save_calibration(cams, tmp_path / "calib.toml")
    args = argparse.Namespace(camera_calib=str(tmp_path / "calib.toml"), camera="right", hfov=70.0)
    got = _camera_model(args, "left", (640, 480))  # a video named after the other camera
    np.testing.assert_allclose(got.K, cams["right"].K, atol=1e-6)


def test_a_replay_ends_as_soon_as_one_file_fails_also_while_another_still_plays():
    """cam0's file fails in the pipeline, cam1's never ends on its own: the replay stops and
    names cam0 instead of playing cam1 to its end first. (cam1 is only ended by the test
    when the replay did not stop by itself, so that a failure here does not hang.)"""
    import threading

    from mocapd.daemon.errors import MocapError
    from mocapd.daemon.replay import run_replay

    opens = []
    released = threading.Event()

    Flaky = _flaky_source(opens)
    class Endless(Flaky):
        def open(self):
            pass

        def read(self, timeout):
            released.wait(min(timeout, 0.01))
            return None

        @property
        def at_end(self):
            return released.is_set()

    comp = make_components(FakeRig(file_time=True), [FakeSink(queue_len=100)])
    comp.open_camera = lambda cfg, model=None, **kw: Flaky() if cfg.name == "cam0" else Endless()
    err = []

    def run():
        try:
            run_replay(config(2), fast=True, components=comp)
        except MocapError as e:
            err.append(e)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(10)
    stopped_by_itself = not t.is_alive()
    released.set()
    t.join(10)
    assert stopped_by_itself and len(err) == 1
    assert str(err[0]) == "cannot replay: a.mp4: cannot be decoded"


def test_atomic_writes_never_replace_a_file_beside_their_output(tmp_path):
    """POSES.npz and a calibration TOML were written through a fixed ``<name>.tmp`` beside
    them: a user's file of that name was replaced, and a failed write left it behind."""
    from mocapd.calibration.camera import CameraModel
    from mocapd.calibration.formats import load_calibration, save_calibration
    from mocapd.daemon.errors import MocapError
    from mocapd.daemon.writable import replace_atomically, save_npz_deterministic

    out = tmp_path / "poses.npz"
    (tmp_path / "poses.npz.tmp").write_text("mine")
    save_npz_deterministic(out, {"a": np.arange(3)})
    assert (tmp_path / "poses.npz.tmp").read_text() == "mine"
    np.testing.assert_array_equal(np.load(out)["a"], np.arange(3))
    toml = tmp_path / "calib.toml"
    (tmp_path / "calib.toml.tmp").write_text("mine too")
    cam = CameraModel("cam01", np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.zeros(5), (640, 480))
    save_calibration([cam], toml)
    assert (tmp_path / "calib.toml.tmp").read_text() == "mine too" and "cam01" in load_calibration(toml)

    def fails(tmp):
        tmp.write_text("half")
        raise OSError(28, "No space left on device")

    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(OSError, match="No space"):
        replace_atomically(out, fails)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing left, poses.npz kept
    np.testing.assert_array_equal(np.load(out)["a"], np.arange(3))
    with pytest.raises(ValueError, match="allow_pickle"):
        save_npz_deterministic(out, {"a": np.array([object()], dtype=object)})  # no pickles
    with pytest.raises(MocapError, match=r"cannot write .*x\.npz"):
        save_npz_deterministic(tmp_path / "poses.npz.tmp" / "x.npz", {"a": np.arange(3)})  # under a file
    assert sorted(p.name for p in tmp_path.iterdir()) == before
