import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapd.daemon.config import ChannelConfig
from mocapd.drivers.outputs.retarget import NATURAL_GAIN, Retargeter
from mocapd.fitting.types import SMPL_JOINTS


def ch(**kw):
    base = dict(name="c", index=0, joint="l_elbow", unit="deg", neutral=0.0, min=-180.0, max=180.0, max_speed=90.0)
    base.update(kw)
    return ChannelConfig(**base)


def pose_with(joint, aa):
    p = np.zeros((24, 3))
    p[SMPL_JOINTS.index(joint)] = aa
    return p


@pytest.mark.parametrize("order", ["xyz", "zyx", "yxz", "xzy"])
def test_euler_matches_scipy(order):
    rng = np.random.default_rng(1)
    chans = [ch(name=a, angle=f"euler_{a}", euler_order=order, unit="rad") for a in "xyz"]
    rt = Retargeter(chans)
    for _ in range(20):
        aa = rng.normal(scale=0.6, size=3)
        want = Rotation.from_rotvec(aa).as_euler(order.upper())  # intrinsic
        got = rt.angles(pose_with("l_elbow", aa))
        np.testing.assert_allclose(got, [want[order.index(a)] for a in "xyz"], atol=1e-9)


def test_units_gain_sign_offset():
    aa = pose_with("r_knee", [0.5, 0, 0])
    chans = [
        ch(joint="r_knee", angle="euler_x", unit="deg"),
        ch(joint="r_knee", angle="euler_x", unit="rad", min=-3, max=3),
        ch(joint="r_knee", angle="euler_x", unit="turns", min=-1, max=1),
        ch(joint="r_knee", angle="euler_x", unit="us", offset=1500, neutral=1500, min=500, max=2500),
        ch(joint="r_knee", angle="euler_x", unit="deg", sign=-1, gain=2.0, offset=10.0),
    ]
    got = Retargeter(chans).commands(aa)
    np.testing.assert_allclose(got, [math.degrees(0.5), 0.5, 0.5 / (2 * math.pi),
                                     1500 + 0.5 * 2000 / math.pi, 10.0 - 2 * 0.5], atol=1e-9)
    assert NATURAL_GAIN["us"] * math.pi == pytest.approx(2000)


def test_swing_twist_and_axis():
    # R = swing(about z, 0.4) @ twist(about x, 0.7): twist_x = 0.7, swing_z = 0.4, swing_x = 0
    R = Rotation.from_rotvec([0, 0, 0.4]) * Rotation.from_rotvec([0.7, 0, 0])
    p = pose_with("l_shoulder", R.as_rotvec())
    chans = [ch(joint="l_shoulder", angle="twist", axis=(1, 0, 0), unit="rad", min=-4, max=4),
             ch(joint="l_shoulder", angle="swing_z", axis=(1, 0, 0), unit="rad", min=-4, max=4),
             ch(joint="l_shoulder", angle="swing_x", axis=(1, 0, 0), unit="rad", min=-4, max=4),
             ch(joint="l_shoulder", angle="axis", axis=(0, 0, 2), unit="rad", min=-4, max=4)]
    got = Retargeter(chans).angles(p)
    np.testing.assert_allclose(got[:3], [0.7, 0.4, 0.0], atol=1e-9)
    assert got[3] == pytest.approx(R.as_rotvec()[2])


def test_nonfinite_pose_gives_nan_commands_only_for_that_joint():
    chans = [ch(joint="l_elbow", angle="euler_y"), ch(joint="r_elbow", angle="twist"), ch(joint="head", angle="axis")]
    p = np.zeros((24, 3))
    p[SMPL_JOINTS.index("l_elbow")] = [np.nan, 0, 0]
    p[SMPL_JOINTS.index("r_elbow")] = [np.inf, 0, 0]
    c = Retargeter(chans).commands(p)
    assert np.isnan(c[0]) and np.isnan(c[1]) and c[2] == 0.0


def test_config_rejects_bad_channels():
    with pytest.raises(ValueError, match="neutral"):
        ch(neutral=500.0)
    with pytest.raises(ValueError, match="min"):
        ch(min=10.0, max=0.0, neutral=5.0)
    with pytest.raises(ValueError, match="SMPL joint"):
        ch(joint="l_elbw")
    with pytest.raises(ValueError):
        ch(max_speed=0.0)
    with pytest.raises(ValueError, match="finite"):
        ch(max=float("inf"))


def test_quaternion_swing_twist_equals_the_library_split():
    from mocapd.drivers.outputs.retarget import _swing_twist_rotvec
    from mocapd.fitting import rotations as rot

    rng = np.random.default_rng(7)
    aa = rng.normal(scale=1.2, size=(200, 3))
    axes = rng.normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    ang, swing = _swing_twist_rotvec(aa, axes)
    sR, ang2 = rot.swing_twist(rot.rotvec_to_rotmat(aa), axes)
    np.testing.assert_allclose(ang, ang2, atol=1e-9)
    np.testing.assert_allclose(rot.rotvec_to_rotmat(swing), sR, atol=1e-9)
    assert np.abs(np.sum(swing * axes, axis=1)).max() < 1e-9  # the swing is perpendicular to the axis


@pytest.mark.parametrize("frame", ["world", "camera:cam0"])
def test_a_pelvis_channel_reads_the_body_s_yaw_in_a_camera_frame_too(frame):
    """A channel on the pelvis (a turntable following the body's yaw) reads the global
    orientation, which in a camera frame (one uncalibrated view: OpenCV, y down) has the camera's
    180 degrees about x in it: the yaw of a person turned 30 degrees read ~150 (euler_y in yxz),
    and the turntable went to its limit. The hardware sink turns a camera-frame pose to y up
    first, as the VMC/BVH/AMASS outputs do; the local joints' channels are unchanged."""
    import sys
    from pathlib import Path

    from mocapd.daemon.config import OutputConfig
    from mocapd.daemon.sinks import HardwareSink
    from mocapd.drivers.outputs.hardware import make_driver

    sys.path.insert(0, str(Path(__file__).parent))
    from outputs_common import make_pose

    chans = [ChannelConfig(name="turntable", index=1, joint="pelvis", angle="euler_y", euler_order="yxz", unit="deg",
                           offset=180.0, neutral=180.0, min=90.0, max=270.0, max_speed=1e4),
             ChannelConfig(name="elbow", index=2, joint="l_elbow", angle="euler_y", unit="deg", offset=180.0,
                           neutral=180.0, min=90.0, max=270.0, max_speed=1e4)]
    cfg = OutputConfig(kind="dynamixel", port="loop://", channels=chans, status_period_s=0, ramp_s=0.1)
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(chans))
    aa = np.zeros((24, 3))
    yup = Rotation.from_euler("y", 30, degrees=True)
    cam = Rotation.from_matrix(np.diag([1.0, -1.0, -1.0])) * yup if frame != "world" else yup
    aa[0] = cam.as_rotvec()
    aa[SMPL_JOINTS.index("l_elbow")] = [0.0, -0.5, 0.0]
    t = 0.0
    for _ in range(40):
        s.submit(make_pose(aa, frame=frame))
        s._tick(t)
        t += 0.01
    assert s.last_command == pytest.approx([210.0, 180.0 - math.degrees(0.5)], abs=1e-6)
    s.driver.close()
