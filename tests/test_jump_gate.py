"""The jump gate: a 3D keypoint that moved farther than a body part can is held out of its frame."""

import sys
from pathlib import Path

import numpy as np
import pytest

from mocapd.fitting.filters import JumpGate

sys.path.insert(0, str(Path(__file__).parent))
from daemon_fakes import FakeFitter, FakeRig, FakeSink, config, fake_lift, make_components  # noqa: E402

from mocapd.daemon.pipeline import Pipeline  # noqa: E402

NS = 1_000_000_000


def frames(fps, n, speed_mps=0.0, start=None):
    """n frames of 26 keypoints, keypoint 15 moving along x at speed_mps."""
    x = np.zeros((26, 3)) if start is None else start.copy()
    out = []
    for i in range(n):
        p = x.copy()
        p[15, 0] += speed_mps * i / fps
        out.append((p, int(i * NS / fps)))
    return out


def test_a_one_frame_jump_is_held_out_and_the_keypoint_returns():
    g = JumpGate()  # 0.3 m, 6 m/s, 3 frames
    conf = np.ones(26)
    held = []
    for i, (p, t) in enumerate(frames(60, 20)):
        if i == 8:
            p = p.copy()
            p[15] += [0.6, 0.0, 0.0]  # a foot put on the other foot, for one frame
        held.append(g(p, conf, t))
    held = np.array(held)
    assert held[8, 15] and held.sum() == 1


@pytest.mark.parametrize("fps", [30, 60, 120])
def test_real_motion_at_human_speed_is_never_held_out(fps):
    g = JumpGate()
    conf = np.ones(26)
    assert not any(g(p, conf, t).any() for p, t in frames(fps, 60, speed_mps=5.5))


def test_a_keypoint_that_really_moved_is_accepted_after_the_hold():
    g = JumpGate(hold_frames=3)
    conf = np.ones(26)
    seq = frames(60, 10)
    for p, t in seq[:5]:
        g(p, conf, t)
    moved = []
    for p, t in seq[5:]:
        q = p.copy()
        q[15] += [1.0, 0.0, 0.0]  # e.g. the reference was the wrong one: it stays there
        moved.append(bool(g(q, conf, t)[15]))
    assert moved == [True, True, True, False, False]


def test_no_reference_after_a_gap_or_for_an_unseen_keypoint():
    g = JumpGate(max_gap_s=0.25)
    conf = np.ones(26)
    p = np.zeros((26, 3))
    g(p, conf, 0)
    far = p.copy()
    far[:, 0] += 2.0
    assert not g(far, conf, int(0.3 * NS)).any()  # 0.3 s later: anything is possible
    conf0 = conf.copy()
    conf0[3] = 0.0
    back = np.zeros((26, 3))
    out = g(back, conf0, int(0.3 * NS) + NS // 60)
    assert out.sum() == 25 and not out[3]  # an unseen keypoint is never "held out"


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="max_jump_m"):
        JumpGate(max_jump_m=0.0)


def test_pipeline_holds_a_jumped_keypoint_out_of_the_fit_and_counts_it():
    """A one-frame 1 m jump of the left ankle reaches the fitter with confidence 0 (only on
    that frame) and is counted in stats()["jumps"]; with the gate off it reaches it as is."""

    def run(max_jump_m):
        seen = []

        class Recording(FakeFitter):
            def fit(self, kp, cameras=None):
                seen.append((kp.seq, kp.conf.copy(), kp.xyz_m.copy()))
                return super().fit(kp, cameras)

        def lift(kp, camera, **kw):
            out = fake_lift(kp, camera)
            if kp.seq == 10:
                xyz = out.xyz_m.copy()
                xyz[15, 0] += 1.0
                out = type(out)(out.timestamp_ns, xyz, out.conf, frame=out.frame)
            return out

        rig = FakeRig(fps=60, n_frames=30, file_time=True)
        comp = make_components(rig, [FakeSink(queue_len=100)], Recording())
        comp.lift = lift
        cfg = config(1, filter={"enabled": False, "max_jump_m": max_jump_m})
        pipe = Pipeline(cfg, comp, lossless=True)
        pipe.start()
        assert pipe.wait_done(5)
        pipe.stop(2)
        return seen, pipe.stats()["jumps"]

    seen, jumps = run(0.3)
    jumped = [x[15, 0] - x[13, 0] > 0.5 for _, _, x in seen]  # the frame the lift moved
    assert len(seen) == 30 and jumps == 1 and sum(jumped) == 1
    for (seq, conf, _), j in zip(seen, jumped, strict=True):
        assert (conf[15] == 0.0) == j, seq
        assert (conf[np.arange(26) != 15] > 0).all()
    seen, jumps = run(0.0)
    assert jumps == 0 and all(c[15] > 0 for _, c, _ in seen)
    assert sum(x[15, 0] - x[13, 0] > 0.5 for _, _, x in seen) == 1
