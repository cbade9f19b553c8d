"""The shipped rig examples: they build, tick on fake links, and their signs mean what they say."""

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from mocapd.configs import CONFIG_DIR
from mocapd.daemon.config import load_config
from mocapd.daemon.sinks import build_sinks
from mocapd.fitting.types import SMPL_JOINTS

sys.path.insert(0, str(Path(__file__).parent))
from outputs_common import make_pose  # noqa: E402

EX = CONFIG_DIR / "examples"


def fake_links(outputs, tag):
    out = []
    for o in outputs:
        if o.kind in ("maestro", "dynamixel", "ssc32"):
            o = o.model_copy(update={"port": "loop://"})
        elif o.kind in ("odrive", "cubemars", "dbc"):
            o = o.model_copy(update={"port": f"{tag}-{o.sink_name}", "interface": "virtual"})
        out.append(o)
    return out


def cmd(sink, pose_aa, name):
    c = np.clip(sink.retarget.commands(pose_aa), sink.retarget.lo, sink.retarget.hi)
    return c[sink.retarget.names.index(name)]


def aa_with(**joints):
    aa = np.zeros((24, 3))
    for j, v in joints.items():
        aa[SMPL_JOINTS.index(j)] = v
    return aa


def test_maestro_humanoid_signs():
    cfg = load_config(EX / "maestro_humanoid.toml")
    (s,) = build_sinks(fake_links(cfg.outputs, "m"))
    tpose = np.zeros((24, 3))
    arms_down = aa_with(l_shoulder=[0, 0, -np.pi / 2], r_shoulder=[0, 0, np.pi / 2])
    assert cmd(s, tpose, "l_shoulder_abduct") == pytest.approx(2000)
    assert cmd(s, tpose, "r_shoulder_abduct") == pytest.approx(2000)
    assert cmd(s, arms_down, "l_shoulder_abduct") == pytest.approx(1000)
    assert cmd(s, arms_down, "r_shoulder_abduct") == pytest.approx(1000)
    # elbows bent 90 degrees forward (forearm to +z): both go from 1000 to 2000 us
    bent = aa_with(l_elbow=[0, -np.pi / 2, 0], r_elbow=[0, np.pi / 2, 0])
    assert cmd(s, bent, "l_elbow") == pytest.approx(2000) and cmd(s, bent, "r_elbow") == pytest.approx(2000)
    # at rest the servos sit at their neutral: arms down, elbows straight
    assert cmd(s, arms_down, "l_elbow") == s.retarget.neutral[s.retarget.names.index("l_elbow")]


@pytest.mark.parametrize("name", ["maestro_humanoid", "dynamixel_arm", "odrive_joint"])
def test_hardware_examples_tick_on_fake_links(name):
    import can

    cfg = load_config(EX / f"{name}.toml")
    sinks = build_sinks(fake_links(cfg.outputs, name), cfg.resolve_path("."))
    buses = [can.Bus(s.cfg.port, interface="virtual") for s in sinks if s.kind in ("odrive", "cubemars")]
    try:
        for s in sinks:
            t = 0.0
            for _ in range(20):
                s.submit(make_pose(aa_with(l_elbow=[0, -1, 0], r_elbow=[0, 1, 0], r_knee=[1, 0, 0],
                                           l_knee=[1, 0, 0])))
                s._tick(t)
                t += 0.02
            st = s.stats()
            assert st["connected"] and st["commands_sent"] == 20 and st["errors"] == 0, st
            assert s.budget.fits, s.budget.line()
            s._shutdown(0.1)
        for b in buses:
            assert b.recv(0.1) is not None
    finally:
        for b in buses:
            b.shutdown()


def test_can_dbc_head_example_sends_its_angles_in_the_shipped_dbc():
    """The DBC example, end to end on python-can's virtual bus: the head turned 30 degrees to the
    person's left and nodded 20 degrees down comes out of HeadCmd, decoded with the shipped DBC
    file, as Pan +30 and Tilt +20 degrees (its comments' signs), Enable 1 from static_signals."""
    import can
    import cantools

    cfg = load_config(EX / "can_dbc_head.toml")
    (s,) = build_sinks(fake_links(cfg.outputs, "dbchead"), cfg.resolve_path("."))
    db = cantools.database.load_file(str(EX / "pan_tilt_head.dbc"))
    msg = db.get_message_by_name("HeadCmd")
    bus = can.Bus(s.cfg.port, interface="virtual")
    try:
        # head: yaw 30 deg (about +y, to the person's left) after a 20 deg nod (about +x, chin down)
        from mocapd.fitting.rotations import rotmat_to_rotvec, rotvec_to_rotmat

        R = rotvec_to_rotmat(np.array([0.0, np.radians(30), 0.0])) @ rotvec_to_rotmat(
            np.array([np.radians(20), 0.0, 0.0]))
        pose = aa_with(head=rotmat_to_rotvec(R))
        assert cmd(s, pose, "pan") == pytest.approx(30, abs=1e-6)
        assert cmd(s, pose, "tilt") == pytest.approx(20, abs=1e-6)
        t = 0.0
        for _ in range(100):  # past ramp_s and the slew limits
            s.submit(make_pose(pose))
            s._tick(t)
            t += 0.02
        st = s.stats()
        assert st["connected"] and st["errors"] == 0, st
        frames = []
        while (m := bus.recv(0.05)) is not None:
            frames.append(m)
        assert frames and all(m.arbitration_id == msg.frame_id for m in frames)
        last = msg.decode(frames[-1].data)
        assert last["Pan"] == pytest.approx(30, abs=0.01) and last["Tilt"] == pytest.approx(20, abs=0.01)
        assert last["Enable"] == 1
        s._shutdown(0.1)
    finally:
        bus.shutdown()


def test_check_config_notes_a_rig_that_does_not_fit_its_link(tmp_path, capsys):
    """An SSC-32 at its factory 9600 baud commanded at the default 100 Hz: every frame takes
    longer on the wire than a tick (the sink warns when it opens, and ticks are skipped), yet
    check-config said "ok" and nothing more. It says so as a note (still valid: exit 0), with
    the budget line and what to change; the shipped rigs fit theirs."""
    from mocapd.daemon import cli_check_config

    chans = "".join(f'[[outputs.channels]]\nname = "c{i}"\nindex = {i}\njoint = "l_elbow"\nunit = "us"\n'
                    "neutral = 1500.0\nmin = 1000.0\nmax = 2000.0\nmax_speed = 800.0\n" for i in range(3))
    p = tmp_path / "ssc.toml"
    p.write_text('[[cameras]]\nname = "cam0"\nkind = "fake"\n[[outputs]]\nkind = "ssc32"\nport = "/dev/ttyUSB0"\n'
                 + chans)
    assert cli_check_config.main(SimpleNamespace(file=[str(p)], replay=False)) == 0
    err = capsys.readouterr().err
    assert "note: output ssc32 does not fit its link: ssc32: 3 ch at 100 Hz" in err and "9600 bit/s" in err
    assert "rate_hz" in err and "baudrate" in err
    files = [str(EX / f"{n}.toml") for n in ("maestro_humanoid", "dynamixel_arm")]
    assert cli_check_config.main(SimpleNamespace(file=files, replay=False)) == 0
    assert "does not fit" not in capsys.readouterr().err
