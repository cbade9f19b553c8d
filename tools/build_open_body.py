"""Build mocapd's open body model (models/open_body.npz) from the anny==0.6.2 wheel.

The anny package (Apache-2.0 code, CC0 MakeHuman/MPFB2 assets) is used here,
at build time only; the runtime reads the npz with numpy. anny needs PyTorch
and a few small packages, installed into a THROWAWAY target, never into the
project's environment::

    pip install --target /tmp/annydeps --no-deps /tmp/wheels/anny-0.6.2-py3-none-any.whl \\
        roma trimesh pyyaml safetensors pillow requests
    PYTHONPATH=/tmp/annydeps .venv/bin/python tools/build_open_body.py \\
        --wheel /tmp/wheels/anny-0.6.2-py3-none-any.whl --out models/open_body.npz

(``--wheel`` defaults to ``mocapd.daemon.datasets.fetch_wheel("anny", "0.6.2")``.)

What it does (see models/OPEN_BODY.md and docs/architecture.md, Decisions):

1. anny model: rig ``game_engine`` (UE-style bones: pelvis, spine_01..03,
   neck_01, head, clavicle/upperarm/lowerarm/hand, thigh/calf/foot/ball,
   fingers), topology ``anny-noeyes-notongue`` (the 13,348-vertex skin of
   base.obj without helper, eye or tongue geometry, triangulated), the
   phenotype blend shapes (gender, age, muscle, weight, height, proportions)
   and the bone heads as functions of them (anny places them at the
   centroids of the rig's ``joint-*`` helper groups).
2. Axes: Blender's z up / facing -y -> SMPL's y up / facing +z
   (x' = x, y' = z, z' = -y); left stays +x.
3. Bones -> SMPL's 24 joints: each SMPL joint sits at the head of its bone;
   skin weights of a bone go to its joint, finger bones to l_hand/r_hand,
   any other bone to its nearest mapped ancestor.
4. Re-pose to SMPL's rest pose by LBS with the mapped weights: the A-pose
   arm chains (shoulder, elbow, wrist) are swung onto +-x (horizontal),
   the legs swung so that hip->ankle is vertical; pelvis moved to the origin.
5. Shape space: phenotypes sampled over the adult range (SAMPLING below:
   age ~21-66 y in anny's MakeHuman age scale, both sexes, muscle, weight,
   proportions, height calibrated to a ~1.70 m mean), each re-posed as in 4; PCA of the
   vertices, 10 components scaled to unit variance (betas ~ N(0, 1), like
   SMPL); beta = 0 is the sample mean.
6. Joints as a linear function of betas (least squares over the samples'
   re-posed joints), then J_regressor: per joint, weights over its 300
   nearest skin vertices (sum = 1) with J_regressor @ v = that function for
   the mean and each shape direction — exact on the shape space; the weights
   are not a smooth local average (do not apply them to other meshes).
7. kp_regressor (Halpe-26): anny's shipped COCO+feet regressor
   (anny/data/keypoints/coco.pth, renormalised over the kept vertices) for
   the 23 COCO/foot points, head top = the topmost head vertices, neck =
   mid-shoulders, hip = mid-hips.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

# SMPL joint <- game_engine bone (the joint is the bone's head; the bone's skin goes to it)
SMPL_FROM_BONE = {
    "pelvis": "pelvis", "l_hip": "thigh_l", "r_hip": "thigh_r", "spine1": "spine_01",
    "l_knee": "calf_l", "r_knee": "calf_r", "spine2": "spine_02", "l_ankle": "foot_l",
    "r_ankle": "foot_r", "spine3": "spine_03", "l_foot": "ball_l", "r_foot": "ball_r",
    "neck": "neck_01", "l_collar": "clavicle_l", "r_collar": "clavicle_r", "head": "head",
    "l_shoulder": "upperarm_l", "r_shoulder": "upperarm_r", "l_elbow": "lowerarm_l",
    "r_elbow": "lowerarm_r", "l_wrist": "hand_l", "r_wrist": "hand_r",
    "l_hand": "middle_01_l", "r_hand": "middle_01_r",
}  # fmt: skip
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
COCO_TO_HALPE = {
    "nose": "nose", "left_eye": "l_eye", "right_eye": "r_eye", "left_ear": "l_ear",
    "right_ear": "r_ear", "left_shoulder": "l_shoulder", "right_shoulder": "r_shoulder",
    "left_elbow": "l_elbow", "right_elbow": "r_elbow", "left_wrist": "l_wrist",
    "right_wrist": "r_wrist", "left_hip": "l_hip", "right_hip": "r_hip",
    "left_knee": "l_knee", "right_knee": "r_knee", "left_ankle": "l_ankle",
    "right_ankle": "r_ankle", "left_big_toe": "l_big_toe", "right_big_toe": "r_big_toe",
    "left_small_toe": "l_small_toe", "right_small_toe": "r_small_toe",
    "left_heel": "l_heel", "right_heel": "r_heel",
}  # fmt: skip
# anny age parameter: anchors -1/3, 0, 1/3, 2/3, 1 = newborn, 1 y, 11 y, 25 y, 90 y
BLENDER_TO_SMPL = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])


def sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


# Phenotype sampling (anny parameters in [0, 1]; 0.5 = MakeHuman's average).
# anny's height parameter spans ~1.07 m of stature over [0, 1]; it is drawn from
# N(0.42, 0.10) so that the mixed-sex adult mean is ~1.70 m with a ~0.1 m spread.
SAMPLING = {
    "gender": ("uniform", 0.0, 1.0),
    "age": ("uniform", 0.6, 0.9),  # ~21 .. 66 years
    "muscle": ("uniform", 0.1, 0.9),
    "weight": ("uniform", 0.1, 0.9),
    "height": ("normal", 0.42, 0.10),
    "proportions": ("uniform", 0.0, 1.0),
}


def sample_phenotypes(rng, n: int) -> dict:
    out = {}
    for k, (kind, a, b) in SAMPLING.items():
        x = rng.uniform(a, b, n) if kind == "uniform" else rng.normal(a, b, n)
        out[k] = np.clip(x, 0.0, 1.0)
    return out


# ----------------------------------------------------------------- anny part
def extract_anny(n_samples: int, seed: int, cache: Path | None) -> dict:
    """Arrays from anny (torch), cached as npz: template, blend shapes, bones, samples."""
    if cache is not None and cache.exists():
        with np.load(cache, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        if (
            int(d["n_samples"]) == n_samples
            and int(d["seed"]) == seed
            and str(d.get("sampling", "")) == json.dumps(SAMPLING)
        ):
            print(f"using cached anny arrays {cache}")
            return d
    try:
        import torch

        warnings.filterwarnings("ignore")
        from anny.models.phenotype import Anny
        from anny.paths import get_anny_root_dir
    except ImportError as e:
        sys.exit(f"anny is not importable ({e}); see this script's docstring")
    t0 = time.time()
    m = Anny(rig="game_engine", topology="anny-noeyes-notongue", phenotype_blendshapes="original")
    data = m.to_model_data()
    print(f"anny model built in {time.time() - t0:.0f} s")
    rng = np.random.default_rng(seed)
    ph = sample_phenotypes(rng, n_samples)
    with torch.no_grad():
        coeffs = m.get_phenotype_blendshape_coefficients(
            **{k: torch.as_tensor(v, dtype=torch.float64) for k, v in ph.items()}
        )
    coeffs = coeffs.numpy()
    bs = data.blendshapes.numpy()
    if coeffs.shape[1] != bs.shape[0]:
        raise SystemExit(f"coefficients {coeffs.shape} do not match blend shapes {bs.shape}")
    tv = data.template_vertices.numpy()
    verts = (tv[None] + np.einsum("nk,kvc->nvc", coeffs, bs)).astype(np.float32)
    heads = data.template_bone_heads.numpy()[None] + np.einsum(
        "nk,kbc->nbc", coeffs, data.bone_heads_blendshapes.numpy()
    )
    kp = torch.load(
        get_anny_root_dir() / "data" / "keypoints" / "coco.pth", weights_only=True
    )  # {label: (19158,) weights over the base mesh}
    base_idx = data.base_mesh_vertex_indices.numpy()
    d = {
        "n_samples": np.array(n_samples),
        "seed": np.array(seed),
        "sampling": np.array(json.dumps(SAMPLING)),
        "faces": data.faces.numpy(),
        "vertex_bone_weights": data.vertex_bone_weights.numpy(),
        "vertex_bone_indices": data.vertex_bone_indices.numpy(),
        "bone_labels": np.array(data.metadata.bone_labels),
        "bone_parents": np.array(data.metadata.bone_parents),
        "sample_vertices": verts,
        "sample_heads": heads,
        "coco_labels": np.array(list(kp.keys())),
        "coco_weights": np.stack([kp[k].numpy()[base_idx] for k in kp]),
        **{f"phen_{k}": v for k, v in ph.items()},
    }
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, **d)
    return d


# --------------------------------------------------------------- numpy part
def map_weights(d: dict, smpl_joints, smpl_parents) -> tuple[np.ndarray, list[int]]:
    """(V, 24) SMPL skin weights and, per SMPL joint, the bone whose head it is."""
    labels = [str(x) for x in d["bone_labels"]]
    parents = d["bone_parents"]
    bone_to_joint: dict[int, int] = {}
    joint_bone = [labels.index(SMPL_FROM_BONE[name]) for name in smpl_joints]
    for j, b in enumerate(joint_bone):
        if not SMPL_FROM_BONE[smpl_joints[j]].startswith("middle_01"):
            bone_to_joint[b] = j
    hand = {"l": smpl_joints.index("l_hand"), "r": smpl_joints.index("r_hand")}
    for b, lab in enumerate(labels):
        if lab.split("_")[0] in FINGERS:
            bone_to_joint[b] = hand[lab[-1]]
    for b in range(len(labels)):  # the rest: nearest mapped ancestor (Root -> pelvis)
        a = b
        while a not in bone_to_joint and parents[a] >= 0:
            a = parents[a]
        bone_to_joint.setdefault(b, bone_to_joint.get(a, 0))
    V = d["vertex_bone_weights"].shape[0]
    W = np.zeros((V, len(smpl_joints)))
    for k in range(d["vertex_bone_weights"].shape[1]):
        jj = np.array([bone_to_joint[int(b)] for b in d["vertex_bone_indices"][:, k]])
        np.add.at(W, (np.arange(V), jj), d["vertex_bone_weights"][:, k])
    W /= W.sum(1, keepdims=True)
    return W, joint_bone


def repose(verts, joints, W, parents, idx):
    """Swing arms horizontal and legs vertical by LBS; pelvis to the origin.

    verts (N, V, 3), joints (N, 24, 3) in SMPL axes (A-pose) -> same, T-pose.
    """
    from mocapd.fitting.rotations import rotmat_between

    N = verts.shape[0]
    G = np.broadcast_to(np.eye(3), (N, 24, 3, 3)).copy()  # global rotations
    x = np.array([1.0, 0.0, 0.0])
    down = np.array([0.0, -1.0, 0.0])
    chains = [
        (("l_shoulder", "l_elbow", x), ("l_elbow", "l_wrist", x), ("l_wrist", "l_hand", x)),
        (("r_shoulder", "r_elbow", -x), ("r_elbow", "r_wrist", -x), ("r_wrist", "r_hand", -x)),
        (("l_hip", "l_ankle", down),),
        (("r_hip", "r_ankle", down),),
    ]
    for chain in chains:
        for a, b, target in chain:
            ja, jb = idx[a], idx[b]
            pa = parents[ja]
            # the bone a->b as currently posed by its parents' rotations
            Gp = G[:, pa]
            cur = np.einsum("nab,nb->na", Gp, joints[:, jb] - joints[:, ja])
            G[:, ja] = rotmat_between(cur, target) @ Gp
            # joints below a (in this chain) follow a's rotation
            for c in range(24):
                anc = c
                while anc > ja and anc != -1:
                    anc = parents[anc]
                if anc == ja and c != ja:
                    G[:, c] = G[:, ja]
    # posed joints by forward kinematics with these global rotations
    P = np.empty_like(joints)
    P[:, 0] = joints[:, 0]
    for j in range(1, 24):
        p = parents[j]
        P[:, j] = P[:, p] + np.einsum("nab,nb->na", G[:, p], joints[:, j] - joints[:, p])
    out = np.empty_like(verts)
    for n in range(N):  # per sample to bound memory
        A_R = G[n]  # (24, 3, 3)
        A_t = P[n] - np.einsum("jab,jb->ja", A_R, joints[n])
        Rv = np.einsum("vj,jab->vab", W, A_R)
        tv = W @ A_t
        out[n] = np.einsum("vab,vb->va", Rv, verts[n]) + tv
    root = P[:, :1]
    return out - root, P - root


def fit_regressor(target_mean, target_dirs, v_mean, v_dirs, cand, lam=1e-8):
    """Weights w over ``cand`` vertices with sum(w) = 1 and w @ v = target for the mean
    and for each shape direction (ridge least squares in the null space of the sum
    constraint). target_dirs (B, 3), v_dirs (B, V, 3). Exact on the shape space."""
    k = len(cand)
    A = np.concatenate([v_mean[cand].T] + [v_dirs[b][cand].T for b in range(len(v_dirs))])
    y = np.concatenate([target_mean] + list(target_dirs))
    w0 = np.full(k, 1.0 / k)
    Z = np.linalg.svd(np.ones((1, k)))[2][1:].T  # (k, k-1) basis of sum(w) = 0
    M = A @ Z
    sc = np.trace(M.T @ M) / k
    z = np.linalg.solve(M.T @ M + lam * sc * np.eye(k - 1), M.T @ (y - A @ w0))
    return w0 + Z @ z


def build(d: dict, n_betas: int = 10) -> tuple[dict, dict]:
    from mocapd.fitting.types import HALPE_INDEX, N_KP, SMPL_JOINTS, SMPL_PARENTS

    idx = {n: i for i, n in enumerate(SMPL_JOINTS)}
    W, joint_bone = map_weights(d, SMPL_JOINTS, SMPL_PARENTS)
    R = BLENDER_TO_SMPL
    verts = d["sample_vertices"].astype(np.float64) @ R.T
    joints = d["sample_heads"][:, joint_bone] @ R.T
    t0 = time.time()
    verts_t, joints_t = repose(verts, joints, W, SMPL_PARENTS, idx)
    print(f"re-posed {len(verts)} samples in {time.time() - t0:.0f} s")
    N, V, _ = verts_t.shape
    X = verts_t.reshape(N, -1)
    mu = X.mean(0)
    U, S, Vt = np.linalg.svd(X - mu, full_matrices=False)
    std = S / np.sqrt(N - 1)
    explained = (S**2) / np.sum(S**2)
    comps = Vt[:n_betas] * std[:n_betas, None]  # unit-variance betas
    # fix each direction's sign: +beta = taller (or larger extent) for readability
    Y = joints_t.reshape(N, -1)
    coef = (X - mu) @ Vt[:n_betas].T / std[:n_betas]  # (N, B) betas of the samples
    v_mean = mu.reshape(V, 3)
    v_dirs = comps.reshape(n_betas, V, 3)
    height = X.reshape(N, V, 3)[:, :, 1].max(1) - X.reshape(N, V, 3)[:, :, 1].min(1)
    for b in range(n_betas):
        if np.corrcoef(coef[:, b], height)[0, 1] < 0:
            v_dirs[b] *= -1
            coef[:, b] *= -1
    # joints as linear function of betas (least squares over samples)
    Jm = Y.mean(0)
    Jd, *_ = np.linalg.lstsq(coef, Y - Jm, rcond=None)  # (B, 72)
    J_mean = Jm.reshape(24, 3)
    J_dirs = Jd.reshape(n_betas, 24, 3)
    # J_regressor: local ridge fit over nearest vertices
    Jreg = np.zeros((24, V))
    for j in range(24):
        dist = np.linalg.norm(v_mean - J_mean[j], axis=1)
        cand = np.argsort(dist)[:300]
        Jreg[j, cand] = fit_regressor(J_mean[j], J_dirs[:, j], v_mean, v_dirs, cand)
    # keypoints
    K = np.zeros((N_KP, V))
    cl = [str(x) for x in d["coco_labels"]]
    for c, h in COCO_TO_HALPE.items():
        w = d["coco_weights"][cl.index(c)].astype(np.float64)
        K[HALPE_INDEX[h]] = w / w.sum()
    head_verts = np.nonzero(W[:, idx["head"]] > 0.99)[0]
    # the 6 highest head vertices; heights rounded to 0.1 mm so mirror ties sort by index
    order = np.lexsort((head_verts, -np.round(v_mean[head_verts, 1], 4)))
    top = np.sort(head_verts[order[:6]])
    K[HALPE_INDEX["head"], top] = 1.0 / len(top)
    K[HALPE_INDEX["neck"]] = 0.5 * (K[HALPE_INDEX["l_shoulder"]] + K[HALPE_INDEX["r_shoulder"]])
    K[HALPE_INDEX["hip"]] = 0.5 * (K[HALPE_INDEX["l_hip"]] + K[HALPE_INDEX["r_hip"]])
    # quality numbers
    # joints: linear-in-betas model vs anny's re-posed joints, and regressor vs model
    J_lin = J_mean + np.einsum("nb,bjc->njc", coef, J_dirs)
    J_err = np.linalg.norm(J_lin - joints_t, axis=-1)
    rb = np.random.default_rng(1).normal(size=(200, n_betas))
    vb = v_mean + np.einsum("nb,bvc->nvc", rb, v_dirs)
    Jreg_err = np.linalg.norm(
        np.einsum("jv,nvc->njc", Jreg, vb) - (J_mean + np.einsum("nb,bjc->njc", rb, J_dirs)),
        axis=-1,
    )
    recon = (X - mu) @ Vt[:n_betas].T @ Vt[:n_betas] + mu
    v_err = np.linalg.norm((recon - X).reshape(N, V, 3), axis=-1)
    arrays = {
        "v_template": v_mean,
        "shapedirs": np.moveaxis(v_dirs, 0, -1),  # (V, 3, B)
        "J_regressor": Jreg,
        "weights": W,
        "faces": d["faces"],
        "kp_regressor": K,
    }
    report = {
        "n_samples": int(N),
        "pca_explained_10": float(explained[:n_betas].sum()),
        "pca_explained_each": [round(float(e), 4) for e in explained[:n_betas]],
        "vertex_recon_err_mean_mm": float(v_err.mean() * 1000),
        "vertex_recon_err_max_mm": float(v_err.max() * 1000),
        "joint_shape_model_err_mean_mm": float(J_err.mean() * 1000),
        "joint_shape_model_err_max_mm": float(J_err.max() * 1000),
        "joint_regressor_err_max_mm_betas_N01": float(Jreg_err.max() * 1000),
        "sample_height_range_m": [float(height.min()), float(height.max())],
        "sample_height_mean_sd_m": [float(height.mean()), float(height.std())],
        "sampling": SAMPLING,
        "head_top_vertices": [int(t) for t in top],
    }
    return arrays, report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--wheel", type=Path, default=None, help="anny-0.6.2 wheel (for provenance)")
    ap.add_argument("--out", type=Path, default=ROOT / "models" / "open_body.npz")
    ap.add_argument("--samples", type=int, default=600, help="phenotype samples for the PCA")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=ROOT / "out" / "anny_game_engine_cache.npz")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from mocapd.fitting.body_model import BodyModel, save_body_model
    from mocapd.fitting.types import SMPL_PARENTS

    wheel = args.wheel
    if wheel is None:
        from mocapd.daemon.datasets import fetch_wheel

        wheel = fetch_wheel("anny", "0.6.2")
    d = extract_anny(args.samples, args.seed, args.cache)
    arrays, report = build(d)
    provenance = {
        "source": "anny==0.6.2 (PyPI wheel)",
        "wheel": wheel.name,
        "wheel_sha256": sha256(wheel),
        "rig": "game_engine",
        "topology": "anny-noeyes-notongue",
        "build": "tools/build_open_body.py " + " ".join(argv or sys.argv[1:]),
        **report,
    }
    model = BodyModel(
        parents=SMPL_PARENTS,
        name="open",
        meta={
            "licence": "mesh/rig/weights/targets: CC0-1.0 (MakeHuman via MPFB2, in anny); "
            "keypoint weights from anny (Apache-2.0); build code Apache-2.0",
            "provenance": provenance,
        },
        **arrays,
    )
    save_body_model(model, args.out, dtype=np.float32)
    provenance["npz_sha256"] = sha256(args.out)
    print(json.dumps(provenance, indent=2))
    print(f"stature at betas=0: {model.stature_m():.3f} m; wrote {args.out} "
          f"({args.out.stat().st_size / 1e6:.2f} MB)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
