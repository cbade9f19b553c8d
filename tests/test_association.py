"""Which views of a calibrated rig see the same person (calibration.association), on a
synthetic ring rig with two people; the real footage is in test_multiperson_real.py."""

from __future__ import annotations

import numpy as np

from mocapd.calibration.association import aim_point, body_from_points, choose_views, region_in_view
from mocapd.calibration.camera import CameraModel
from mocapd.fitting.types import HALPE_INDEX

SWAPS = [(HALPE_INDEX["l_" + n], HALPE_INDEX["r_" + n]) for n in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")]


def rig(n=5, radius=4.0):
    cams = []
    for i, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False) + 0.3):
        K = np.array([[1400.0, 0, 540], [0, 1400.0, 960], [0, 0, 1]])
        c = CameraModel(f"cam{i + 1:02d}", K, np.zeros(5), (1080, 1920))
        cams.append(c.look_at([radius * np.cos(a), 1.5, radius * np.sin(a)], [0, 1.0, 0]))
    return cams


def body(at, seed):
    """26 body-like points (y up): a standing person of ~1.7 m with its pelvis at ``at``."""
    rng = np.random.default_rng(seed)
    p = np.zeros((26, 3))
    p[:, 1] = rng.uniform(-0.9, 0.8, 26)
    p[:, 0] = rng.uniform(-0.3, 0.3, 26)
    p[:, 2] = rng.uniform(-0.15, 0.15, 26)
    for a, b in SWAPS:  # left and right apart, at one height
        p[b] = p[a] * [-1, 1, 1]
    p[HALPE_INDEX["l_hip"]], p[HALPE_INDEX["r_hip"]] = [0.12, 0, 0], [-0.12, 0, 0]
    p[HALPE_INDEX["l_shoulder"]], p[HALPE_INDEX["r_shoulder"]] = [0.2, 0.5, 0], [-0.2, 0.5, 0]
    p[HALPE_INDEX["hip"]] = 0.0  # the pelvis: mid-hips
    return p + np.asarray(at, np.float64)


def views_of(cams, who):
    """uv (C, 26, 2), conf (C, 26): camera c sees body who[c] (None: nobody), 1 px of noise."""
    rng = np.random.default_rng(1)
    uv = np.full((len(cams), 26, 2), np.nan)
    conf = np.zeros((len(cams), 26))
    for c, b in enumerate(who):
        if b is not None:
            uv[c] = cams[c].project(b) + rng.normal(0, 1.0, (26, 2))
            conf[c] = 0.9
    return uv, conf


A = body([0.0, 1.0, 0.0], 0)  # in the middle of the rig
B = body([1.2, 1.0, 0.5], 1)  # beside


def test_aim_point_is_where_the_rig_looks():
    assert np.linalg.norm(aim_point(rig()) - [0, 1.0, 0]) < 1e-6


def test_views_split_between_two_people_follow_the_one_most_views_see():
    cams = rig()
    uv, conf = views_of(cams, [A, A, A, B, B])
    # at start the person most views agree on, even when the other is nearer the rig's middle
    ch = choose_views(cams, uv, conf, aim=B[HALPE_INDEX["hip"]])
    assert ch.views == (0, 1, 2)
    assert np.linalg.norm(ch.centre - A[HALPE_INDEX["hip"]]) < 0.02
    assert (ch.error_px[[3, 4]] > 100).all() and (ch.error_px[[0, 1, 2]] < 5).all()
    # the person the rig follows is kept while two views agree on it
    ch = choose_views(cams, uv, conf, prefer=B[HALPE_INDEX["hip"]] + 0.05, aim=aim_point(cams))
    assert ch.views == (3, 4)


def test_a_tie_goes_to_the_person_nearest_the_middle_of_the_rig():
    cams = rig(4)
    uv, conf = views_of(cams, [B, A, B, A])
    assert choose_views(cams, uv, conf, aim=aim_point(cams)).views == (1, 3)
    uv, conf = views_of(cams, [A, B, A, B])
    assert choose_views(cams, uv, conf, aim=aim_point(cams)).views == (0, 2)


def test_a_view_with_swapped_left_and_right_still_sees_the_same_person():
    cams = rig(4)
    uv, conf = views_of(cams, [A, A, A, A])
    for a, b in SWAPS:
        uv[1, [a, b]] = uv[1, [b, a]]
    assert choose_views(cams, uv, conf, aim=aim_point(cams)).views == (0, 1, 2, 3)


def test_the_followed_person_is_not_swapped_for_another_without_switch():
    cams = rig(4)
    uv, conf = views_of(cams, [B, B, None, A])  # the followed person (A) in one view only
    prefer = A[HALPE_INDEX["hip"]]
    assert choose_views(cams, uv, conf, prefer=prefer, switch=False) is None
    assert choose_views(cams, uv, conf, prefer=prefer, switch=True).views == (0, 1)
    uv, conf = views_of(cams, [A, B, None, None])  # two people, one view each: nobody agrees
    assert choose_views(cams, uv, conf) is None


def test_the_chosen_person_gives_each_view_its_region():
    cams = rig(4)
    uv, conf = views_of(cams, [A, A, A, B])
    ch = choose_views(cams, uv, conf, aim=aim_point(cams))
    roi = region_in_view(cams[3], body_from_points(ch.points), cams[3].size_wh)  # as the pipeline asks
    hip = cams[3].project(A[HALPE_INDEX["hip"]][None])[0]
    assert np.hypot(*(roi.center - hip)) < 0.2 * roi.size  # on A, where view 4 followed B


def test_a_switch_away_from_the_followed_person_takes_someone_else_or_nobody():
    """``avoid`` (the operator's "next"): the person followed is never chosen, whoever more
    views agree on; with nobody else seen by two views that agree, nobody."""
    cams = rig()
    hip_a, hip_b = A[HALPE_INDEX["hip"]], B[HALPE_INDEX["hip"]]
    uv, conf = views_of(cams, [A, A, A, B, B])
    ch = choose_views(cams, uv, conf, aim=aim_point(cams), avoid=hip_a + 0.05)
    assert ch.views == (3, 4) and np.linalg.norm(ch.centre - hip_b) < 0.02
    # farther from A's last place than avoid_radius_m: A again (it may be someone else)
    assert choose_views(cams, uv, conf, aim=aim_point(cams), avoid=hip_a + 0.5).views == (0, 1, 2)
    uv, conf = views_of(cams, [A, A, A, B, None])  # B in one view only
    assert choose_views(cams, uv, conf, aim=aim_point(cams), avoid=hip_a) is None
    uv, conf = views_of(cams, [A, A, A, A, A])
    assert choose_views(cams, uv, conf, aim=aim_point(cams), avoid=hip_a) is None
