"""A small procedural body model in SMPL layout, for tests and synthetic benchmarks.

``make_toy_body()`` builds, in a few milliseconds, a ~1.7 m "tube" figure in
SMPL's rest T-pose (y up, facing +z, left arm along +x): a ring of vertices
around every bone, a sphere for the head with nose/eyes/ears/top vertices,
feet with toe and heel vertices. Joints are ring centroids (so they move with
shape), skin weights blend parent and child near each joint, betas 0/1 are
height and girth, the others small smooth random deformations. It is a real
body model as far as the code is concerned (LBS, keypoint regressor, shape
space), only coarse — use the shipped open body for anything anatomical.
"""

from __future__ import annotations

import numpy as np

from mocapd.fitting.body_model import BodyModel
from mocapd.fitting.types import HALPE_INDEX, N_JOINTS, N_KP, SMPL_PARENTS

# Rest joints (m), SMPL-like proportions, T-pose, y up, +z front, +x = body's left.
TOY_REST_JOINTS = np.array(
    [
        [0.00, 0.95, 0.00], [0.09, 0.86, 0.00], [-0.09, 0.86, 0.00], [0.00, 1.06, -0.01],
        [0.10, 0.49, 0.00], [-0.10, 0.49, 0.00], [0.00, 1.19, 0.00], [0.10, 0.09, -0.03],
        [-0.10, 0.09, -0.03], [0.00, 1.25, 0.01], [0.11, 0.03, 0.10], [-0.11, 0.03, 0.10],
        [0.00, 1.47, -0.01], [0.07, 1.38, 0.00], [-0.07, 1.38, 0.00], [0.00, 1.56, 0.02],
        [0.17, 1.40, -0.01], [-0.17, 1.40, -0.01], [0.43, 1.40, -0.02], [-0.43, 1.40, -0.02],
        [0.68, 1.40, -0.01], [-0.68, 1.40, -0.01], [0.76, 1.40, -0.01], [-0.76, 1.40, -0.01],
    ]
)  # fmt: skip
_RADIUS = {1: 0.08, 2: 0.08, 3: 0.12, 4: 0.06, 5: 0.06, 6: 0.13, 7: 0.045, 8: 0.045, 9: 0.14,
           10: 0.035, 11: 0.035, 12: 0.05, 13: 0.05, 14: 0.05, 15: 0.055, 16: 0.05, 17: 0.05,
           18: 0.04, 19: 0.04, 20: 0.03, 21: 0.03, 22: 0.025, 23: 0.025}  # fmt: skip
_RING = 8
_FRACS = (0.25, 0.5, 0.75, 1.0)


def _ring(center, direction, radius, n=_RING):
    d = direction / np.linalg.norm(direction)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    w = np.cross(d, u)
    a = np.arange(n) * 2 * np.pi / n
    return center + radius * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * w)


def make_toy_body(posedirs: bool = False, n_betas: int = 10, seed: int = 0) -> BodyModel:
    """Build the toy body. ``posedirs=True`` adds small random pose blend shapes."""
    rng = np.random.default_rng(seed)
    J = TOY_REST_JOINTS
    verts: list[np.ndarray] = []
    wts: list[np.ndarray] = []
    rings: dict[int, list[int]] = {}  # joint -> vertex ids of the ring centred on it
    faces: list[tuple[int, int, int]] = []

    def add(points, weight_row):
        start = sum(len(v) for v in verts)
        verts.append(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        wts.append(np.repeat(weight_row[None], len(verts[-1]), 0))
        return list(range(start, start + len(verts[-1])))

    def wrow(**jw):
        r = np.zeros(N_JOINTS)
        for j, w in jw.items():
            r[int(j[1:])] = w
        return r

    # pelvis ring (root)
    rings[0] = add(_ring(J[0], np.array([0.0, 1.0, 0.0]), 0.14), wrow(j0=1.0))
    for j in range(1, N_JOINTS):
        p = SMPL_PARENTS[j]
        d = J[j] - J[p]
        prev = None
        for f in _FRACS:
            # the segment parent -> j moves with the parent; blend into j near j
            wj = 0.0 if f < 0.7 else 0.5 * (f - 0.7) / 0.3
            row = np.zeros(N_JOINTS)
            row[p] += 1.0 - wj
            row[j] += wj
            ids = add(_ring(J[p] + f * d, d, _RADIUS[j]), row)
            if prev is not None:
                for a in range(_RING):
                    b = (a + 1) % _RING
                    faces.append((prev[a], prev[b], ids[b]))
                    faces.append((prev[a], ids[b], ids[a]))
            prev = ids
        rings[j] = prev
    # head sphere and face points, skinned to the head joint
    c = J[15] + np.array([0.0, 0.06, 0.0])
    g = rng.normal(size=(40, 3))
    head = c + 0.1 * g / np.linalg.norm(g, axis=1, keepdims=True)
    add(head, wrow(j15=1.0))
    special = {
        "nose": c + [0.0, -0.01, 0.11],
        "l_eye": c + [0.035, 0.02, 0.09],
        "r_eye": c + [-0.035, 0.02, 0.09],
        "l_ear": c + [0.09, 0.0, 0.0],
        "r_ear": c + [-0.09, 0.0, 0.0],
        "head": c + [0.0, 0.11, 0.0],
    }
    sid = {k: add(v, wrow(j15=1.0))[0] for k, v in special.items()}
    for side, ank, foot in (("l", 7, 10), ("r", 8, 11)):
        sx = 1.0 if side == "l" else -1.0
        base = np.array([J[ank][0], 0.0, 0.0])
        sid[f"{side}_big_toe"] = add(base + [-sx * 0.02, 0.02, 0.20], wrow(**{f"j{foot}": 1.0}))[0]
        sid[f"{side}_small_toe"] = add(base + [sx * 0.04, 0.02, 0.17], wrow(**{f"j{foot}": 1.0}))[0]
        sid[f"{side}_heel"] = add(base + [0.0, 0.02, -0.07], wrow(**{f"j{ank}": 1.0}))[0]
        add(base + [0.0, 0.0, 0.05], wrow(**{f"j{ank}": 0.5, f"j{foot}": 0.5}))  # sole
    V = np.concatenate(verts)
    W = np.concatenate(wts)
    W /= W.sum(1, keepdims=True)
    nV = len(V)
    # joints: ring centroids
    Jreg = np.zeros((N_JOINTS, nV))
    for j, ids in rings.items():
        Jreg[j, ids] = 1.0 / len(ids)
    # keypoints
    K = np.zeros((N_KP, nV))
    for name, v in sid.items():
        K[HALPE_INDEX[name], v] = 1.0
    joint_kp = {"l_shoulder": 16, "r_shoulder": 17, "l_elbow": 18, "r_elbow": 19,
                "l_wrist": 20, "r_wrist": 21, "l_hip": 1, "r_hip": 2, "l_knee": 4,
                "r_knee": 5, "l_ankle": 7, "r_ankle": 8, "neck": 12, "hip": 0}  # fmt: skip
    for name, j in joint_kp.items():
        K[HALPE_INDEX[name]] = Jreg[j]
    # shape space: 0 = height (scale y about the floor), 1 = girth, rest smooth random
    sd = np.zeros((nV, 3, n_betas))
    sd[:, 1, 0] = 0.05 * V[:, 1]  # +5 % height per unit
    if n_betas > 1:
        # girth: push ring vertices away from their own joint axis
        rad = np.zeros_like(V)
        for j in range(1, N_JOINTS):
            p = SMPL_PARENTS[j]
            d = (J[j] - J[p]) / np.linalg.norm(J[j] - J[p])
            ids = rings[j]
            off = V[ids] - J[j]
            rad[ids] = off - (off @ d)[:, None] * d
        sd[:, :, 1] = 0.1 * rad
    for b in range(2, n_betas):
        freq = rng.normal(size=3) * 3.0
        phase = rng.uniform(0, 2 * np.pi, 3)
        sd[:, :, b] = 0.005 * np.sin(V @ freq[:, None] + phase)
    pd = None
    if posedirs:
        pd = 0.002 * rng.normal(size=(nV, 3, (N_JOINTS - 1) * 9))
    return BodyModel(
        v_template=V,
        shapedirs=sd,
        J_regressor=Jreg,
        weights=W,
        parents=SMPL_PARENTS,
        faces=np.asarray(faces, dtype=np.int64),
        kp_regressor=K,
        posedirs=pd,
        name="toy",
    )
