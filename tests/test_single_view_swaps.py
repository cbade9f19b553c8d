"""A lone view's left/right label swaps, undone against its own previous frame
(calibration.triangulate.swaps_against_previous; Pipeline._swaps_against_previous)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from daemon_fakes import FakeFitter, FakeRig, FakeSink, config, make_components, run_to_end  # noqa: E402

from mocapd.calibration.camera import CameraModel  # noqa: E402
from mocapd.calibration.triangulate import swaps_against_previous  # noqa: E402
from mocapd.fitting.types import HALPE_INDEX, LR_GROUPS, Keypoints2p5D  # noqa: E402

SIZE = (640, 480)
FPS = 30.0


def _camera() -> CameraModel:
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])  # facing the body: its left and right apart
    return CameraModel("cam0", K, np.zeros(5), SIZE).look_at([0.0, 1.0, 4.0], [0, 1.0, 0])


def _body(t: float = 0.0, cross: float = 0.0, stance: float = 1.0) -> np.ndarray:
    """A toy standing body (Halpe 26, metres, y up, facing +z, its left at +x) walking along x
    at 0.3 m/s; ``cross`` 0..1 takes the left ankle and foot and the left wrist over to where the
    right ones are (and beyond): legs and arms really crossed; ``stance`` widens the feet's
    and knees' spread (a stride seen from the side looks alike)."""
    P = {"nose": (0, 1.63, 0.1), "head": (0, 1.75, 0), "neck": (0, 1.5, 0), "hip": (0, 1.0, 0)}
    side = {"eye": (0.03, 1.66, 0.08), "ear": (0.07, 1.63, 0), "shoulder": (0.2, 1.45, 0),
            "elbow": (0.25, 1.2, 0), "wrist": (0.28, 0.98, 0.05), "hip": (0.1, 1.0, 0),
            "knee": (0.11, 0.55, 0.02), "ankle": (0.12, 0.1, 0), "big_toe": (0.13, 0.02, 0.16),
            "small_toe": (0.16, 0.02, 0.13), "heel": (0.12, 0.02, -0.05)}
    X = np.zeros((26, 3))
    for n, i in HALPE_INDEX.items():
        if n in P:
            X[i] = P[n]
    for n, (x, y, z) in side.items():
        X[HALPE_INDEX["l_" + n]] = (x, y, z)
        X[HALPE_INDEX["r_" + n]] = (-x, y, z)
    for n in ("knee", "ankle", "big_toe", "small_toe", "heel"):
        for lr in "lr":
            X[HALPE_INDEX[f"{lr}_{n}"], 0] *= stance
    for n in ("ankle", "big_toe", "small_toe", "heel", "wrist"):
        i = HALPE_INDEX["l_" + n]
        X[i, 0] -= cross * 2.2 * X[i, 0]  # to the other side of the body, in front of the right one
        X[i, 2] += 0.1 * cross
    return X + [0.3 * t, 0.0, 0.0]


def _exchange(uv: np.ndarray, group: int) -> np.ndarray:
    uv = uv.copy()
    for left, right in LR_GROUPS[group]:
        uv[[left, right]] = uv[[right, left]]
    return uv


def _half(uv: np.ndarray) -> np.ndarray:
    """The ankles and heels exchanged, the hips, knees and toes not."""
    uv = uv.copy()
    for n in ("ankle", "heel"):
        left, right = HALPE_INDEX["l_" + n], HALPE_INDEX["r_" + n]
        uv[[left, right]] = uv[[right, left]]
    return uv


def _scale(uv: np.ndarray) -> float:
    return float(np.linalg.norm(uv[HALPE_INDEX["neck"]] - uv[HALPE_INDEX["hip"]]))


def test_a_group_exchanged_against_the_previous_frame_is_found():
    cam = _camera()
    prev, now = cam.project(_body(0.0)), cam.project(_body(1 / FPS))
    conf = np.full(26, 0.9)
    sw, unsure = swaps_against_previous(_exchange(now, 0), conf, prev, conf, LR_GROUPS, _scale(now))
    assert sw.tolist() == [True, False, False] and not unsure.any()
    sw, unsure = swaps_against_previous(now, conf, prev, conf, LR_GROUPS, _scale(now))  # (as it is)
    assert not sw.any() and not unsure.any()
    # in a stride only the ankles and heels exchanged: nearer neither way, unsure
    prev, now = cam.project(_body(0.0, stance=3.0)), cam.project(_body(1 / FPS, stance=3.0))
    sw, unsure = swaps_against_previous(_half(now), conf, prev, conf, LR_GROUPS, _scale(now))
    assert not sw.any() and unsure.tolist() == [True, False, False]
    low = conf.copy()
    low[[p[1] for p in LR_GROUPS[0]]] = 0.1  # (the right leg not seen: nothing to compare)
    sw, _ = swaps_against_previous(_exchange(now, 0), low, prev, conf, LR_GROUPS, _scale(now))
    assert not sw.any()


class _Seen:
    """One camera sees the toy body at each frame's time, some frames with a group's labels
    exchanged (``bad``: frame -> group), the legs and arms crossed by ``cross(t)``."""

    def __init__(self, cam, bad=None, cross=lambda t: 0.0, stance=1.0, half=()):
        self.cam, self.bad, self.cross, self.stance, self.half = cam, bad or {}, cross, stance, half

    def __call__(self, cfg=None, with_mask=False):
        return self

    def process(self, frame):
        t = frame.seq / FPS
        uv = self.cam.project(_body(t, self.cross(t), self.stance))
        if frame.seq in self.half:
            uv = _half(uv)
        if frame.seq in self.bad:
            uv = _exchange(uv, self.bad[frame.seq])
        return Keypoints2p5D(frame.camera, frame.timestamp_ns, uv, np.zeros(26), np.full(26, 0.9), seq=frame.seq)

    def reset(self):
        pass


def _replay(seen: _Seen, n: int, n_cams: int = 1, calibration=None, spy=None, image_fn=None, **filt):
    from mocapd.daemon.pipeline import Pipeline

    frig = FakeRig(fps=FPS, n_frames=n, file_time=True, size_fn=lambda cam, seq: SIZE, image_fn=image_fn)
    comp = make_components(frig, [FakeSink(queue_len=1000)], FakeFitter(), calibration)
    comp.make_detector = seen
    comp.swaps_previous = spy or swaps_against_previous
    results = []
    pipe = Pipeline(config(n_cams, calibrated=calibration is not None, filter={"enabled": False, **filt}), comp,
                    lossless=True, on_result=results.append)
    st = run_to_end(pipe)
    assert len(results) == n
    return sorted(results, key=lambda r: r.timestamp_ns), st


def test_a_lone_webcams_exchanged_legs_are_exchanged_back_and_counted():
    cam = _camera()
    results, st = _replay(_Seen(cam, bad={10: 0, 20: 1}), 30)
    assert st["swaps"] == {"cam0:legs": 1, "cam0:arms": 1}
    for k, r in enumerate(results):
        np.testing.assert_allclose(r.kp3d.uv_px[0], cam.project(_body(k / FPS)), atol=1e-9)


def test_a_partly_exchanged_frame_does_not_become_the_reference():
    """Frame 10 has only its ankles and heels exchanged (undecided, left as seen), 11-13 the
    whole legs: they are compared with frame 9, the last that decided, and exchanged back."""
    cam = _camera()
    results, st = _replay(_Seen(cam, bad={11: 0, 12: 0, 13: 0}, stance=3.0, half=(10,)), 20)
    assert st["swaps"] == {"cam0:legs": 3}
    for k, r in enumerate(results):
        truth = cam.project(_body(k / FPS, stance=3.0))
        np.testing.assert_allclose(r.kp3d.uv_px[0], _half(truth) if k == 10 else truth, atol=1e-9)


def test_a_swap_on_the_first_frame_is_not_changed_and_not_kept_past_the_run_limit():
    """A track whose first frame has the legs the wrong way round: that frame stays as seen
    (nothing to compare with), the right frames after it are exchanged to match it, but for
    no longer than SWAP_PREVIOUS_RUN_MAX_NS (0.5 s: frames 1-15 at 30 fps); then the view's
    own labels are taken again."""
    cam = _camera()
    results, st = _replay(_Seen(cam, bad={0: 0}), 25)
    assert st["swaps"] == {"cam0:legs": 15}
    for k, r in enumerate(results):
        truth = cam.project(_body(k / FPS))
        np.testing.assert_allclose(r.kp3d.uv_px[0], _exchange(truth, 0) if k <= 15 else truth, atol=1e-9)


def test_nothing_is_compared_across_a_cut():
    """The picture cuts at frame 10 (an edited video) and from there the view gives the legs
    the other way round: the tracking restarts there and the new labels stand. Without the
    cut the same frames are exchanged back against frame 9."""
    from test_cuts import scene

    a, b = scene(1, *SIZE), scene(2, *SIZE)
    cam = _camera()
    bad = dict.fromkeys(range(10, 15), 0)
    results, st = _replay(_Seen(cam, bad=bad), 15, image_fn=lambda c, seq, wh: a if seq < 10 else b,
                          cut_min_similarity=0.8)
    assert st["cut_restarts"] == 1 and st["swaps"] == {}
    for k in range(10, 15):
        np.testing.assert_allclose(results[k].kp3d.uv_px[0], _exchange(cam.project(_body(k / FPS)), 0), atol=1e-9)
    _, st = _replay(_Seen(cam, bad=bad), 15, image_fn=lambda c, seq, wh: a, cut_min_similarity=0.8)
    assert st["cut_restarts"] == 0 and st["swaps"] == {"cam0:legs": 5}


def test_legs_and_arms_really_crossed_are_left_as_seen():
    """The left foot and hand step across to the right of the right ones (a wide stance, over
    0.3 s and over 1 s): no frame is exchanged, the crossing is kept."""
    cam = _camera()
    for over_s in (0.3, 1.0):
        def cross(t, over_s=over_s):
            return min(t / over_s, 1.0)

        results, st = _replay(_Seen(cam, cross=cross, stance=3.0), 40)
        assert st["swaps"] == {}
        la, ra = HALPE_INDEX["l_ankle"], HALPE_INDEX["r_ankle"]
        first, end = results[0].kp3d.uv_px[0], results[-1].kp3d.uv_px[0]
        assert (end[la, 0] - end[ra, 0]) * (first[la, 0] - first[ra, 0]) < 0  # (crossed)
        for k, r in enumerate(results):
            np.testing.assert_allclose(r.kp3d.uv_px[0], cam.project(_body(k / FPS, cross(k / FPS), 3.0)), atol=1e-9)


def test_a_calibrated_rig_is_not_checked_against_the_previous_frame():
    calls = []

    def spy(*a, **k):
        calls.append(1)
        return swaps_against_previous(*a, **k)

    cams = {}
    for i, x in enumerate((-1.0, 1.0)):
        K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
        cams[f"cam{i}"] = CameraModel(f"cam{i}", K, np.zeros(5), SIZE).look_at([x, 1.0, 4.0], [0, 1.0, 0])
    _, st = _replay(_Seen(cams["cam0"], bad={10: 0}), 15, n_cams=2, calibration=cams, spy=spy)
    assert calls == [] and st["swaps"] == {}


def test_a_calibrated_lone_views_doubtful_frames_leave_the_2d_term_out():
    """One calibrated camera (lifted into its world): frame 10 has the legs exchanged (undone
    against frame 9), frame 14 only the ankles and heels (undecided). Their 2D keypoints are
    not given to the fit (uv_conf 0); every other frame's are, at the detector's confidence."""
    cam = _camera()
    results, st = _replay(_Seen(cam, bad={10: 0}, stance=3.0, half=(14,)), 20, calibration={"cam0": cam})
    assert st["swaps"] == {"cam0:legs": 1}
    for k, r in enumerate(results):
        assert r.kp3d.frame == "world" and r.kp3d.cameras == ("cam0",)
        np.testing.assert_array_equal(r.kp3d.uv_conf[0], np.zeros(26) if k in (10, 14) else np.full(26, 0.9), err_msg=f"frame {k}")
