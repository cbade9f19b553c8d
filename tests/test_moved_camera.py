"""A calibrated camera whose picture cuts while the other calibrated views are continuous
(knocked, re-aimed, or someone right in front of it) is held out of the fusion and the fit
until its picture is the one before the cut again and its keypoints agree with the other
views (``Pipeline._check_held``); its stale calibration must not pull the body meanwhile.

Synthetic projections of a fixed body through a known rig: each view's detector projects
the body through where its camera really is, which for a moved camera is not where its
calibration says."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from daemon_fakes import FakeFitter, FakeRig, FakeSink, config, make_components  # noqa: E402
from test_cuts import scene  # noqa: E402

from mocapd.calibration.camera import CameraModel  # noqa: E402
from mocapd.calibration.consistency import view_disagreement_px  # noqa: E402
from mocapd.calibration.triangulate import one_view, triangulate  # noqa: E402
from mocapd.daemon.pipeline import HELD_AGREE_FRACTION, HELD_AGREE_SETS, Pipeline  # noqa: E402
from mocapd.fitting.types import Keypoints2p5D  # noqa: E402

SIZE = (320, 240)
BODY = np.random.default_rng(7).uniform([-0.25, 0.1, -0.15], [0.25, 1.8, 0.15], (26, 3))


def rig_calibration(n: int) -> dict:
    """n cameras 3 m from the body, 1 m up, 70 degrees apart."""
    cams = {}
    for i in range(n):
        a = np.radians(70.0 * (i - (n - 1) / 2))
        base = CameraModel.from_fov(f"cam{i}", SIZE, 60.0)
        cams[f"cam{i}"] = base.look_at([3 * np.sin(a), 1.0, 3 * np.cos(a)], [0.0, 0.9, 0.0])
    return cams


def moved(cam: CameraModel, yaw_deg: float) -> CameraModel:
    """The camera turned by ``yaw_deg`` about its own vertical (knocked): same centre."""
    t = np.radians(yaw_deg)
    Rd = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    return cam.with_pose(Rd @ cam.R, Rd @ cam.t)


class Projector:
    """A detector that sees BODY through ``truth(camera, seq)`` (a camera model, or None:
    nobody in view)."""

    def __init__(self, truth):
        self.truth = truth

    def __call__(self, cfg=None, with_mask=False):
        return self

    def process(self, frame):
        cm = self.truth(frame.camera, frame.seq)
        if cm is None:
            return None
        return Keypoints2p5D(frame.camera, frame.timestamp_ns, cm.project(BODY), np.zeros(26), np.full(26, 0.9),
                             seq=frame.seq)

    def reset(self):
        pass


def run(n_cams: int, truth, picture, n_frames: int = 40, fps: float = 200.0):
    """The rig's results in order (seq, kp3d), and the pipeline's stats and status line."""
    calib = rig_calibration(n_cams)
    rig = FakeRig(fps=fps, n_frames=n_frames, file_time=True, size_fn=lambda cam, seq: SIZE,
                  image_fn=lambda cam, seq, wh: picture(cam, seq))
    comp = make_components(rig, [FakeSink(queue_len=100)], FakeFitter(), calib)
    comp.make_detector = Projector(lambda cam, seq: truth(calib, cam, seq))
    comp.triangulate = triangulate
    comp.one_view = one_view
    pipe = Pipeline(config(n_cams, calibrated=True, filter={"enabled": False}), comp, lossless=True)
    results = {}
    pipe.on_result = lambda r: results.__setitem__(r.seq, r.kp3d)
    pipe.start()
    try:
        assert pipe.wait_done(30)
        st, line = pipe.stats(), pipe.status_line()
    finally:
        pipe.stop(3)
    return [results[k] for k in sorted(results)], st, line


A, B = scene(1, *SIZE), scene(2, *SIZE)


def error_mm(kp3d) -> float:
    m = kp3d.conf > 0
    return float(np.linalg.norm(kp3d.xyz_m[m] - BODY[m], axis=1).mean() * 1e3)


@pytest.mark.parametrize("n_cams", [3, 2])
def test_a_camera_knocked_at_a_cut_is_held_out_and_stays_out(n_cams, caplog):
    """The last camera turned by 3 degrees at frame 15 (its picture another from then on): from
    that set on it is in no triangulation, the fused body stays on the true one (with two
    views: the other view alone, on its rays), the stats and the status name it held out, the
    warning says so and that it rejoins on its own only if it agrees again."""
    knocked = f"cam{n_cams - 1}"

    def truth(calib, cam, seq):
        return moved(calib[cam], 3.0) if cam == knocked and seq >= 15 else calib[cam]

    with caplog.at_level("WARNING", logger="mocapd.daemon.pipeline"):
        res, st, line = run(n_cams, truth, lambda cam, seq: B if cam == knocked and seq >= 15 else A)
    assert len(res) == 40 and all(k is not None for k in res)
    before, after = res[:15], res[15:]
    assert all(knocked in k.cameras for k in before)
    assert all(knocked not in k.cameras for k in after), [k.cameras for k in after]
    assert max(error_mm(k) for k in before) < 1.0
    assert max(error_mm(k) for k in after) < 1.0, [round(error_mm(k), 1) for k in after]
    held = st["held_out"]
    assert list(held) == [knocked] and held[knocked]["sets"] == 25 and st["held_rejoins"] == 0
    assert held[knocked]["picture_similarity"] < 0.8 and held[knocked]["held_s"] == pytest.approx(0.12, abs=0.01)
    assert f"camera {knocked} held out" in line
    assert f"camera {knocked} is held out of the fusion and the fit" in caplog.text
    assert "rejoins on its own" in caplog.text and "stays out until it is calibrated again" in caplog.text


def test_the_knocked_view_would_have_pulled_the_body():
    """What the hold-out keeps away: the same knocked view's keypoints triangulated with the
    stale calibration put the body centimetres off (two views: no outlier test can tell which)."""
    calib = rig_calibration(2)
    cams = [calib["cam0"], calib["cam1"]]
    uv = np.stack([cams[0].project(BODY), moved(cams[1], 3.0).project(BODY)])
    xyz, c3, _ = triangulate(cams, uv, np.full((2, 26), 0.9))
    m = c3 > 0
    assert m.sum() > 20 and np.linalg.norm(xyz[m] - BODY[m], axis=1).mean() > 0.05


def _cam2_blocked_15_to_19():
    """Someone right in front of cam2 at frames 15-19: its picture another one, its keypoints
    somebody else's (a stranger's body seen from elsewhere). -> (truth, who) for :func:`run`."""
    rng = np.random.default_rng(3)
    other = CameraModel.from_fov("x", SIZE, 60.0).look_at([0.3, 1.2, 1.0], [0.0, 0.9, 0.0])
    stranger = BODY + rng.normal(0, 0.2, BODY.shape)

    class Blocked:
        def project(self, pts):
            return other.project(stranger)

    def truth(calib, cam, seq):
        return Blocked() if cam == "cam2" and 15 <= seq < 20 else calib[cam]

    return truth, lambda cam, seq: B if cam == "cam2" and 15 <= seq < 20 else A


def test_a_view_someone_stood_in_front_of_rejoins_when_it_agrees_again(caplog):
    """cam2's picture cuts at frame 15 (someone right in front of it: another picture, its
    keypoints somebody else's) and comes back at frame 20: it is held out from 15 and rejoins
    after HELD_AGREE_SETS sets of its old picture with keypoints that agree, on its own."""
    truth, who = _cam2_blocked_15_to_19()

    with caplog.at_level("WARNING", logger="mocapd.daemon.pipeline"):
        res, st, line = run(3, truth, who)
    back = 20 + HELD_AGREE_SETS - 1  # the set of its HELD_AGREE_SETS-th agreement
    used = ["cam2" in k.cameras for k in res]
    assert used == [True] * 15 + [False] * (back - 15) + [True] * (40 - back), used
    assert st["held_out"] == {} and st["held_rejoins"] == 1 and "held out" not in line
    assert max(error_mm(k) for k in res) < 1.0
    assert "camera cam2 rejoins the fusion" in caplog.text


def test_a_fault_in_the_held_view_check_keeps_the_view_out_and_it_rejoins_after(monkeypatch, caplog):
    """As above (cam2 blocked at frames 15-19), the held-view check failing in the three sets
    where its picture is back (20-22): the fault is logged, those sets still reach the fit
    with cam2 left out, and it rejoins after HELD_AGREE_SETS agreeing sets from set 23."""
    from mocapd.calibration import consistency
    from mocapd.daemon import pipeline as pipeline_mod

    truth, who = _cam2_blocked_15_to_19()

    calls, real = [], consistency.view_disagreement_px

    def disagreement(*a, **kw):
        calls.append(1)
        if len(calls) <= 3:
            raise RuntimeError("disagreement broke")
        return real(*a, **kw)

    monkeypatch.setattr(consistency, "view_disagreement_px", disagreement)
    monkeypatch.setattr(pipeline_mod, "_errors", {})
    with caplog.at_level("WARNING", logger="mocapd.daemon.pipeline"):
        res, st, _ = run(3, truth, who)
    faults = [r for r in caplog.records if r.getMessage().startswith("held-out views failed")]
    assert len(faults) == 3 and all("disagreement broke" in r.getMessage() for r in faults)
    back = 23 + HELD_AGREE_SETS - 1
    used = ["cam2" in k.cameras for k in res]
    assert len(res) == 40 and used == [True] * 15 + [False] * (back - 15) + [True] * (40 - back), used
    assert st["held_out"] == {} and st["held_rejoins"] == 1
    assert max(error_mm(k) for k in res) < 1.0


def test_sets_without_the_held_view_are_not_counted_for_it(monkeypatch, caplog):
    """As above (cam2 blocked at frames 15-19), cam2's frames 22 and 23 lost: those sets go on
    without it, count neither for nor against its rejoining, and it rejoins after
    HELD_AGREE_SETS agreeing sets of its own, two sets later."""
    import daemon_fakes

    truth, who = _cam2_blocked_15_to_19()

    read = daemon_fakes.FakeCamera.read

    def lossy(cam, timeout):
        if cam.name == "cam2" and cam.seq == 22:
            cam.seq = 24
        return read(cam, timeout)

    monkeypatch.setattr(daemon_fakes.FakeCamera, "read", lossy)
    with caplog.at_level("WARNING", logger="mocapd.daemon.pipeline"):
        res, st, _ = run(3, truth, who, fps=20.0)
    assert "held-out views" not in caplog.text
    back = 20 + HELD_AGREE_SETS - 1 + 2
    used = ["cam2" in k.cameras for k in res]
    assert len(res) == 40 and used == [True] * 15 + [False] * (back - 15) + [True] * (40 - back), used
    assert st["held_out"] == {} and st["held_rejoins"] == 1


def test_a_moved_view_whose_picture_looks_back_but_disagrees_stays_out():
    """cam2 cut at 15, its picture from 20 on like the one before again but its camera turned
    by 4 degrees (knocked and put back roughly): its keypoints disagree with the others', so it
    stays held out."""

    def truth(calib, cam, seq):
        return moved(calib[cam], 4.0) if cam == "cam2" and seq >= 15 else calib[cam]

    res, st, _ = run(3, truth, lambda cam, seq: B if cam == "cam2" and 15 <= seq < 20 else A)
    assert all("cam2" not in k.cameras for k in res[15:])
    assert list(st["held_out"]) == ["cam2"] and st["held_out"]["cam2"]["picture_similarity"] > 0.99
    held = st["held_out"]["cam2"]
    assert held["judged_sets"] == HELD_AGREE_SETS and held["disagreement_px"] > HELD_AGREE_FRACTION * SIZE[0] * 1.5
    assert st["held_rejoins"] == 0


def test_disagreement_is_small_for_agreeing_views_and_large_for_a_moved_one():
    calib = rig_calibration(3)
    cams = list(calib.values())
    uv = np.stack([c.project(BODY) for c in cams])
    conf = np.full((3, 26), 0.9)
    assert view_disagreement_px(cams[2], uv[2], conf[2], cams[:2], uv[:2], conf[:2]) < 1e-6
    assert view_disagreement_px(cams[2], uv[2], conf[2], cams[:1], uv[:1], conf[:1]) < 1e-6
    bad = moved(cams[2], 3.0).project(BODY)
    assert view_disagreement_px(cams[2], bad, conf[2], cams[:2], uv[:2], conf[:2]) > 5.0
    # a left/right swap of the view's labels is no disagreement
    from mocapd.fitting.types import LR_GROUPS

    swapped = uv[2].copy()
    for g in LR_GROUPS:
        for a, b in g:
            swapped[[a, b]] = swapped[[b, a]]
    assert view_disagreement_px(cams[2], swapped, conf[2], cams[:2], uv[:2], conf[:2]) < 1e-6
    low = conf[2].copy()
    low[:21] = 0.1  # too few keypoints seen to judge
    assert view_disagreement_px(cams[2], uv[2], low, cams[:2], uv[:2], conf[:2]) is None
    with pytest.raises(ValueError, match="others_uv"):
        view_disagreement_px(cams[2], uv[2], conf[2], cams[:2], uv[:1], conf[:1])


@pytest.mark.parametrize("seen", [
    ("nose", "l_eye", "r_eye", "l_ear", "r_ear", "head", "neck"),  # a close-up: the head alone
    ("hip", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle", "l_big_toe", "r_big_toe",
     "l_small_toe", "r_small_toe", "l_heel", "r_heel"),  # the upper body behind a desk
], ids=["face", "legs"])  # fmt: skip
def test_a_view_whose_detector_swapped_one_group_alone_is_no_disagreement(seen):
    """A view whose detector labelled only the eyes and ears (or only the legs) the other way
    round is no moved camera, each group scored on its own the better way round. Where that
    group is most of what the view sees (the head alone in a close-up, the legs alone below a
    desk), leaving it out of the left/right mirror made the swap read as tens of pixels of
    disagreement: a camera held out of the fusion, or kept out, for a detector's labels.
    (The swap is built from the keypoints' names, not from the groups the mirror is.)"""
    from mocapd.fitting.types import HALPE_INDEX

    calib = rig_calibration(3)
    cams = list(calib.values())
    uv = np.stack([c.project(BODY) for c in cams])
    conf = np.full((3, 26), 0.9)
    only = np.full(26, 0.1)
    only[[HALPE_INDEX[n] for n in seen]] = 0.9
    others = (cams[:2], uv[:2], conf[:2])
    swapped = uv[2].copy()
    for n in seen:  # every left keypoint the view sees labelled right, and the other way round
        if n.startswith("l_"):
            a, b = HALPE_INDEX[n], HALPE_INDEX["r_" + n[2:]]
            swapped[[a, b]] = swapped[[b, a]]
    # (taken as labelled, the swapped keypoints are most of the view and far from the body's)
    assert np.median(np.linalg.norm(swapped - uv[2], axis=1)[only > 0.5]) > 5.0
    assert view_disagreement_px(cams[2], uv[2], only, *others) < 1e-6
    assert view_disagreement_px(cams[2], swapped, only, *others) < 1e-6


def test_held_out_cameras_are_a_metric_and_a_line_of_mocapd_status():
    from prometheus_client import generate_latest

    from mocapd.daemon.metrics import PipelineMetrics, format_status, parse_exposition

    m = PipelineMetrics(lambda: {"cameras": {"cam0": {"up": True}, "cam1": {"up": True}},
                                 "held_out": {"cam1": {"held_s": 12.5, "sets": 750}}})
    parsed = parse_exposition(generate_latest(m.registry).decode())
    assert [(lb["camera"], v) for lb, v in parsed["mocapd_camera_held_out_seconds"]] == [("cam1", 12.5)]
    lines = [ln for ln in format_status(parsed).splitlines() if "held out" in ln]
    assert len(lines) == 1 and "cam1 for 12.5 s" in lines[0] and "calibrate it again" in lines[0]


def test_the_rejoin_threshold_is_the_triangulations_outlier_fraction():
    """The held view's agreement threshold is the triangulation's own outlier fraction (written
    apart: the pipeline module loads no camera code)."""
    from mocapd.calibration.triangulate import DEFAULT_ERROR_FRAC
    from mocapd.daemon.pipeline import HELD_AGREE_FRACTION

    assert HELD_AGREE_FRACTION == DEFAULT_ERROR_FRAC
