"""Several people in view, on real footage: Pose2Sim's Demo_MultiPerson (4 calibrated 60 fps
views, 1088x1920: a man walking on the platform, a woman beside him, a bystander at the back
of views 1 and 2), replayed through the whole pipeline with the shipped model.

Each camera on its own follows the most confident, larger person: views 1 and 2 take the
woman (in their foreground), views 3 and 4 the man, and the triangulation mixed the two
(view 4 ~340 px from the fused body). The rig must follow one person in every view.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("cv2")

pytestmark = pytest.mark.slow
VIEWS = ("cam01", "cam02", "cam03", "cam04")
N = 30


@pytest.fixture(scope="module")
def multi_run(pose2sim_multiperson):
    from mocapd.calibration.formats import import_qca
    from mocapd.daemon.config import load_config, validate_dict
    from mocapd.daemon.pipeline import default_components
    from mocapd.daemon.replay import replay_config, run_replay

    cams = import_qca(pose2sim_multiperson / "calibration" / "Calib.qca.txt")
    comp = default_components()
    own: dict[str, list] = {v: [] for v in VIEWS}  # what each camera's perception followed
    make = comp.make_detector

    def make_detector(mcfg, with_mask=False):
        det = make(mcfg, with_mask=with_mask)
        process = det.process

        def recorded(frame):
            kp = process(frame)
            own[frame.camera].append(kp)
            return kp

        det.process = recorded
        return det

    comp = dataclasses.replace(comp, make_detector=make_detector)
    base = load_config(None).model_dump(exclude={"source"})
    base["model"] = {**base["model"], "warmup_runs": 0}
    cfg = replay_config([pose2sim_multiperson / "videos" / f"{v}.mp4" for v in VIEWS],
                        validate_dict(base, "<test>", check_files=False), outputs=False)
    run = run_replay(cfg, fast=True, calibration=cams, max_frames=N, components=comp)
    return run, own, cams


def test_every_view_follows_the_person_the_rig_follows(multi_run):
    run, own, cams = multi_run
    assert len(run.results) == N and run.stats["set_views"] == {4: N}
    err = {v: [] for v in VIEWS}
    for t, r in enumerate(run.results[3:], start=3):  # the start's choice reaches the views by set 2
        assert r.kp3d is not None and r.kp3d.frame == "world"
        for v in VIEWS:
            kp = own[v][t]
            assert kp is not None, f"{v} lost the person at frame {t}"
            ok = (kp.conf > 0) & (r.kp3d.conf > 0)
            err[v].append(np.median(np.linalg.norm(cams[v].project(r.kp3d.xyz_m[ok]) - kp.uv_px[ok], axis=-1)))
    med = {v: float(np.median(e)) for v, e in err.items()}
    print("fused body against each view's own keypoints, median px:", med)
    # one person in all four views (~10-20 px); two people mixed: 100s of px
    assert max(med.values()) < 40, med
    # every view triangulated (none left out as another person's) once the views agree
    assert all(r.keypoints[v] is not None for r in run.results[3:] for v in VIEWS)
    assert all(r.tracking == "tracking" for r in run.results[3:])


def test_the_rig_follows_the_person_in_the_middle_of_the_capture_volume(multi_run):
    """Two views on each person at start: the tie goes to the man on the platform, the one
    nearest where the cameras look (the woman stands ~1.2 m to the side)."""
    from mocapd.calibration.association import aim_point

    run, _, cams = multi_run
    aim = aim_point([cams[v] for v in VIEWS])
    pelvis = np.array([r.kp3d.xyz_m[19] for r in run.results[3:]])
    assert np.linalg.norm(pelvis - aim, axis=-1).max() < 0.8
    # views 1 and 2 had started on the woman: pointed at the man, they were left out only then
    other = run.stats["other_person"]
    assert set(other) <= {"cam01", "cam02"} and sum(other.values()) <= 4, other
