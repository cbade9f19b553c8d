"""A set with one calibrated view of the person (a slower camera's set, the others occluded):
its keypoints on their rays at the last triangulated set's depth (calibration.triangulate
on_rays, swaps_against_prior, one_view; Pipeline._one_view)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from daemon_fakes import FakeFitter, FakeRig, FakeSink, config, make_components, run_to_end  # noqa: E402

from mocapd.calibration.camera import CameraModel  # noqa: E402
from mocapd.calibration.triangulate import on_rays, one_view, swaps_against_prior, triangulate  # noqa: E402
from mocapd.fitting.types import LR_GROUPS, Keypoints2p5D  # noqa: E402

SIZE = (640, 480)
NAMES = ["cam0", "cam1", "cam2"]


def _rig() -> dict[str, CameraModel]:
    cams = {}
    for i, a in enumerate((0.2, 2.3, 4.4)):
        K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
        cams[NAMES[i]] = CameraModel(NAMES[i], K, np.zeros(5), SIZE).look_at(
            [4.0 * np.cos(a), 1.4, 4.0 * np.sin(a)], [0, 1.0, 0])
    return cams


def _body(t: float = 0.0) -> np.ndarray:
    """26 points of a ~1.7 m body around (0, 1, 0), its left side at +x, walking along +x at 1 m/s."""
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(0.05, 0.3, 26), rng.uniform(-0.85, 0.8, 26), rng.uniform(-0.15, 0.15, 26)])
    for group in LR_GROUPS:
        for left, right in group:
            p[right] = p[left] * [-1, 1, 1]
    return p + [t * 1.0, 1.0, 0.0]


def test_each_keypoint_lands_on_its_ray_nearest_the_prior():
    cam = _rig()["cam0"]
    X = _body()
    uv = cam.project(X)
    conf = np.full(26, 0.9)
    xyz, c = on_rays(cam, uv, conf, X)  # the prior where the body is: the body
    np.testing.assert_allclose(xyz, X, atol=1e-9)
    assert (c == 0.9).all()
    moved = _body(0.05)  # the body a moment later; the prior is where it was
    xyz, c = on_rays(cam, cam.project(moved), conf, X)
    np.testing.assert_allclose(cam.project(xyz), cam.project(moved), atol=1e-6)  # on the rays
    centre = -cam.R.T @ cam.t
    ray = (xyz - centre) / np.linalg.norm(xyz - centre, axis=1, keepdims=True)
    np.testing.assert_allclose(np.sum((X - xyz) * ray, axis=1), 0.0, atol=1e-9)  # nearest the prior
    assert np.linalg.norm(xyz - moved, axis=1).max() < 0.05


def test_a_keypoint_unseen_unknown_or_behind_the_camera_is_not_placed():
    cam = _rig()["cam0"]
    X = _body()
    uv, conf = cam.project(X), np.full(26, 0.9)
    conf[3] = 0.0
    prior = X.copy()
    prior[5] = np.nan
    centre = -cam.R.T @ cam.t
    prior[7] = centre - 2.0 * (X[7] - centre)  # behind the camera along the ray
    xyz, c = on_rays(cam, uv, conf, prior)
    assert c[3] == 0 and c[5] == 0 and c[7] == 0 and (xyz[[3, 5, 7]] == 0).all()
    assert (c[[0, 1, 2, 4, 6]] == 0.9).all()


def test_a_views_exchanged_legs_are_exchanged_back_against_the_prior():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])  # (facing the body: its left and right apart)
    cam = CameraModel("front", K, np.zeros(5), SIZE).look_at([0.0, 1.4, 4.0], [0, 1.0, 0])
    X = _body()
    uv, conf = cam.project(X), np.full(26, 0.9)
    bad = uv.copy()
    for left, right in LR_GROUPS[0]:
        bad[[left, right]] = bad[[right, left]]
    fixed, fconf, sw = swaps_against_prior(cam, bad, conf, LR_GROUPS, X)
    assert sw.tolist() == [True, False, False]
    np.testing.assert_allclose(fixed, uv)
    same, _, sw = swaps_against_prior(cam, uv + 3.0, conf, LR_GROUPS, X)  # (a few px off: as it is)
    assert not sw.any() and np.allclose(same, uv + 3.0)
    xyz, c3, uv2, conf2, sw = one_view(cam, bad, conf, X, LR_GROUPS)
    assert sw[0] and np.allclose(xyz, X, atol=1e-9) and np.allclose(uv2, uv)


# ------------------------------------------------------------------ in the pipeline
class _Seen:
    """Each camera sees the walking body at its frame's time; cam1 and cam2 see nobody on
    odd frames (a camera at half the rate, or the person occluded there)."""

    def __init__(self, cams, fps):
        self.cams, self.fps = cams, fps

    def __call__(self, cfg=None, with_mask=False):
        return self

    def process(self, frame):
        if frame.camera != "cam0" and frame.seq % 2:
            return None
        uv = self.cams[frame.camera].project(_body(frame.seq / self.fps))
        return Keypoints2p5D(frame.camera, frame.timestamp_ns, uv, np.zeros(26), np.full(26, 0.9), seq=frame.seq)

    def reset(self):
        pass


def _frame(r) -> int:
    """The frame index of a result (the fake files' frames are 20 ms apart from 0)."""
    return int(round(r.timestamp_ns / 20e6))


def _replay(one_view_component: bool, n: int = 30):
    from mocapd.daemon.pipeline import Pipeline

    cams = _rig()
    frig = FakeRig(fps=50, n_frames=n, file_time=True, size_fn=lambda cam, seq: SIZE)
    comp = make_components(frig, [FakeSink(queue_len=1000)], FakeFitter(), cams)
    comp.make_detector, comp.triangulate = _Seen(cams, 50.0), triangulate
    comp.one_view = one_view if one_view_component else None
    results = []
    pipe = Pipeline(config(3, calibrated=True, filter={"enabled": False}), comp, lossless=True,
                    on_result=results.append)
    st = run_to_end(pipe)
    assert len(results) == n
    return results, st, cams


def test_a_set_with_one_calibrated_view_is_placed_on_its_rays_by_the_last_triangulated_set():
    """Every odd set (15 of 30) holds cam0 alone: its keypoints go on cam0's rays at the previous set's
    triangulated depth (within the 2 cm the body walked in a frame), counted per camera, and
    handed to the fit for its 3D term alone; lifted instead (the fakes' lifting puts them 3 m deep
    on the rays) they are 0.4 m to 1 m off."""
    results, st, cams = _replay(True)
    odd = [r for r in results[1:] if _frame(r) % 2]
    assert len(odd) == 15 and all(r.kp3d.cameras == ("cam0",) and r.kp3d.frame == "world" for r in odd)
    for r in odd:
        truth = _body(_frame(r) / 50.0)
        err = np.linalg.norm(r.kp3d.xyz_m - truth, axis=1)
        assert err.max() < 0.025, (r.seq, err.max())
        np.testing.assert_allclose(cams["cam0"].project(r.kp3d.xyz_m), r.kp3d.uv_px[0], atol=1e-6)
        assert (r.kp3d.uv_conf == 0).all()  # (no 2D term for the fit: the points carry the view's rays)
    assert st["one_view"] == {"cam0": 15}
    even = [r for r in results if not _frame(r) % 2]
    assert all(len(r.kp3d.cameras) == 3 for r in even)
    lifted, st_l, _ = _replay(False)
    far = [np.linalg.norm(r.kp3d.xyz_m - _body(_frame(r) / 50.0), axis=1).mean() for r in lifted[1:] if _frame(r) % 2]
    assert min(far) > 0.3 and st_l["one_view"] == {}


def test_one_view_is_lifted_once_the_last_triangulated_set_is_too_old(monkeypatch):
    from mocapd.daemon import pipeline as pipeline_mod

    monkeypatch.setattr(pipeline_mod, "SINGLE_VIEW_MAX_NS", 10_000_000)  # (a set is 20 ms)
    results, st, _ = _replay(True, n=10)
    assert st["one_view"] == {} and all(r.kp3d.frame == "world" for r in results)
