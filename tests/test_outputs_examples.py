"""The shipped rig examples: they build, tick on fake links, and their signs mean what they say."""

import sys
from pathlib import Path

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
