"""One calibrated camera (intrinsics and a pose): its lifted poses in the calibration's world
frame, as a rig's are, so the y-up outputs see the body on the calibration's floor and not
tilted by the camera's look. A camera of intrinsics only (at the world origin, identity pose:
``calibrate intrinsics``, a field-of-view model) keeps its own frame."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from daemon_fakes import (  # noqa: E402
    FakeFitter,
    FakeRig,
    FakeSink,
    H,
    W,
    config,
    make_components,
    wait_until,
)

from mocapd.calibration.camera import CameraModel  # noqa: E402
from mocapd.daemon.pipeline import Pipeline  # noqa: E402
from mocapd.drivers.outputs.skeleton import to_yup  # noqa: E402


class CamerasFitter(FakeFitter):
    """FakeFitter that also keeps the cameras each fit was given (the L2D term's)."""

    def __init__(self):
        super().__init__()
        self.cameras = []

    def fit(self, kp, cameras=None):
        self.cameras.append(cameras)
        return super().fit(kp, cameras)


def looking_down(name="cam0", height_m=1.5, pitch_deg=22.0) -> CameraModel:
    """A camera ``height_m`` above a y-up world's floor, looking along +z and ``pitch_deg`` down."""
    a = np.radians(pitch_deg)
    # camera axes in world coordinates: z forward (down by the pitch), x the image's right
    # (world -x: y up and z forward leave +x on the left), y down
    z = np.array([0.0, -np.sin(a), np.cos(a)])
    x = np.array([-1.0, 0.0, 0.0])
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # world -> camera
    C = np.array([0.0, height_m, 0.0])
    return CameraModel.from_fov(name, (W, H), 60.0).with_pose(R, -R @ C)


def _run_one(cm):
    rig = FakeRig(fps=100)
    fitter = CamerasFitter()
    sink = FakeSink(queue_len=1000)
    pipe = Pipeline(config(1, calibrated=True, filter={"enabled": False}), make_components(rig, [sink], fitter, {"cam0": cm}))
    assert not pipe.multiview
    pipe.start()
    try:
        assert wait_until(lambda: len(sink.received) > 5)
    finally:
        assert pipe.stop(3)
    return pipe, fitter, sink


def test_one_calibrated_camera_poses_are_in_its_world_frame():
    cm = looking_down()
    pipe, fitter, sink = _run_one(cm)
    assert {f for f, _ in fitter.fits} == {"world"} and fitter.fits[-1] == ("world", ("cam0",))
    # the fit's 2D term projects through the calibration's own pose (the keypoints are in its world)
    (used,) = fitter.cameras[-1].values()
    np.testing.assert_allclose(used.R, cm.R)
    np.testing.assert_allclose(used.t, cm.t)
    p = sink.received[-1]
    assert p.frame == "world"
    # the fake lift puts every keypoint 3 m ahead of the camera, on its pixel's ray: in the
    # world, that is the camera's own points moved by its pose (not turned 180 degrees about x)
    from daemon_fakes import BASE_UV

    xc = cm.world_to_cam(p.keypoints_m)
    np.testing.assert_allclose(xc[:, 2], 3.0, atol=1e-9)
    shift = cm.project_cam(xc) - BASE_UV  # (the fake detector moves the pattern by 0.01 px a frame)
    np.testing.assert_allclose(shift, np.broadcast_to(shift[0], shift.shape), atol=1e-6)
    assert abs(shift[0, 0] - shift[0, 1]) < 1e-6
    # and the y-up outputs take it as it is: the camera is 1.5 m up and looks down, so the
    # points are below it
    _, J, tr = to_yup(p)
    np.testing.assert_allclose(tr, p.trans_m)
    assert np.cross(x := cm.R[0], cm.R[1]) @ cm.R[2] > 0.999 and cm.R[1, 1] < 0 and x[0] < 0  # (y down)
    assert (J[:, 1] < 1.5).all() and (p.keypoints_m[:, 1] < 1.5).all()


def test_intrinsics_only_camera_keeps_its_own_frame():
    """No pose (at the world origin, identity rotation): the world would be the camera's own
    frame, y down; the pose stays in ``camera:NAME`` and the outputs turn it y up."""
    cm = CameraModel.from_fov("cam0", (W, H), 60.0)
    pipe, fitter, sink = _run_one(cm)
    assert fitter.fits[-1] == ("camera:cam0", ("cam0",))
    assert sink.received[-1].frame == "camera:cam0"


def test_the_replay_summary_says_which_frame_the_poses_are_in():
    """`mocapd replay` / `mocapd demo`: a single view's poses are in the calibration's world or
    in the camera's own frame; the summary says which (a user reading "single view" could not
    tell whether the calibration's pose was used)."""
    import types

    from mocapd.daemon.pipeline import FrameResult
    from mocapd.daemon.replay import ReplayRun, summary_rows

    def run(*frames):
        res = [FrameResult(i, i * 10**7, {}, None, types.SimpleNamespace(frame=f), "tracking", {}, None)
               for i, f in enumerate(frames)]
        return dict(summary_rows(ReplayRun(res, ["cam01"], 1.0, {}, {}, extra={"multiview": False})))

    assert run("world", "world")["poses in"] == "the calibration's world frame (y up)"
    got = run("camera:cam01")["poses in"]
    assert got.startswith("camera cam01's own frame") and "no pose" in got
    assert run("world", "camera:cam02", "world")["poses in"].startswith("the calibration's world frame (y up) 2, ")
    assert "poses in" not in run()


class _UpFitter(FakeFitter):
    """FakeFitter whose body's pelvis -> neck points along ``up`` (in the keypoints' frame)."""

    def __init__(self, up):
        super().__init__()
        self.up = np.asarray(up, float)

    def fit(self, kp, cameras=None):
        p = super().fit(kp, cameras)
        J = np.array(p.joints_m)
        J[12] = J[0] + 0.5 * self.up
        return type(p)(p.timestamp_ns, p.pose_aa, p.betas, p.trans_m, p.scale, J, p.keypoints_m, frame=p.frame)


def _warnings_with(up, cm, caplog, n=70):
    import logging

    rig = FakeRig(fps=200)
    sink = FakeSink(queue_len=1000)
    pipe = Pipeline(config(1, calibrated=True, filter={"enabled": False}),
                    make_components(rig, [sink], _UpFitter(up), {"cam0": cm}))
    with caplog.at_level(logging.WARNING, logger="mocapd.daemon.pipeline"):
        pipe.start()
        try:
            assert wait_until(lambda: len(sink.received) > n, timeout=10)
        finally:
            assert pipe.stop(3)
    return [r.getMessage() for r in caplog.records if "world_up" in r.getMessage()]


def test_a_world_whose_up_is_not_y_is_said_once(caplog):
    """A webcam calibrated against a board on the floor, its file without `world_up` (the
    board's z, into it, is down): the world is taken as y up and the body lies along its -z.
    Said once, naming the axis and the key to add; silent for a body standing up."""
    got = _warnings_with((0.0, 0.0, -1.0), looking_down(), caplog)
    assert len(got) == 1 and 'world_up = "-z"' in got[0]
    caplog.clear()
    assert _warnings_with((0.3, 1.0, 0.1), looking_down(), caplog) == []
    # a camera frame (intrinsics only) is turned y up by the outputs: nothing to say
    caplog.clear()
    assert _warnings_with((0.0, 0.0, -1.0), CameraModel.from_fov("cam0", (W, H), 60.0), caplog) == []


def test_a_posed_camera_is_the_lifted_view_before_an_uncalibrated_one():
    """Two cameras, only cam0 calibrated (with a pose): no triangulation, and the view lifted
    is cam0's, in its world, though cam1 sees the person as well (a tie its name won before,
    lifting in cam1's own frame)."""
    rig = FakeRig(fps=100)
    fitter = CamerasFitter()
    sink = FakeSink(queue_len=1000)
    pipe = Pipeline(config(2, calibrated=True, filter={"enabled": False}),
                    make_components(rig, [sink], fitter, {"cam0": looking_down("cam0")}))
    assert not pipe.multiview and pipe.lifts_to_world("cam0") and not pipe.lifts_to_world("cam1")
    pipe.start()
    try:
        assert wait_until(lambda: len(fitter.fits) > 10)
    finally:
        assert pipe.stop(3)
    assert set(fitter.fits[2:]) == {("world", ("cam0",))}
