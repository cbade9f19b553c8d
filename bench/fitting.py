"""Fitting benchmark: KAMA, KAMA + refinement, streaming, and a SMPLify-style baseline.

Synthetic ground truth from the body model (``--body``, default the shipped open
body, else the procedural toy body): random poses within the joint limits of
``mocapd.fitting.prior`` (twist included), random facing, random shape; and a
few smooth motions (for the streaming fitter). Keypoints get isotropic
Gaussian noise of 0, 10, 20 and 40 mm RMS (3D), plus a 20 mm case with 20 % of
the keypoints dropped (confidence 0).

Metrics (mm / degrees, mean over frames):
- MPJPE-24: all 24 SMPL joints (includes what 26 keypoints cannot determine:
  spine split, collar, wrist/hand rotations, twists);
- MPJPE-det: the 16 joints whose positions the keypoints determine (pelvis,
  hips, knees, ankles, feet, head, shoulders, elbows, wrists);
- KP: the 26 model keypoints against the (noise-free) ground-truth keypoints;
- PA: MPJPE-24 after a similarity Procrustes alignment;
- MPVE: all vertices; ANG: geodesic error of the determined joints' global rotations.
Times are per frame, CPU time of this thread (``time.thread_time``), p50 / p99 ms. The
SMPLify-style baseline (rest-pose start, 100 Adam iterations, the same losses) runs in the
same process on the same compiled kernels as ours (the fused gradient-only evaluation:
reverse-mode shape gradient, no J^T J), so the speed ratio compares algorithms, not
implementations; it is also run to equal error (more iterations, three learning rates; the
cheapest setting that matches KAMA + LM's MPJPE-24 at 20 mm noise is the one compared), since
100 iterations leave it at about twice our error. The motions are "one person, random shape": a sequence keeps one shape
(the streaming fitter's shape posterior and ``mocapd fit``'s one ``betas`` are measured on
them). The last lines say which of the issue's targets are met.

Run: ``python bench/fitting.py [--frames 60] [--body open|toy|PATH]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from mocapd.daemon.config import FittingConfig  # noqa: E402
from mocapd.fitting.kama import Kama, kabsch, procrustes_scale_trans  # noqa: E402
from mocapd.fitting.prior import sample_limited_poses  # noqa: E402
from mocapd.fitting.refine import FitState, FrameData, Refiner  # noqa: E402
from mocapd.fitting.rotations import rotvec_to_rotmat  # noqa: E402
from mocapd.fitting.streaming import StreamingFitter  # noqa: E402
from mocapd.fitting.types import HALPE_INDEX, SMPL_JOINTS, Keypoints3D  # noqa: E402

_J = {n: i for i, n in enumerate(SMPL_JOINTS)}
DETERMINED = [_J[n] for n in ("pelvis", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle",
                              "l_foot", "r_foot", "head", "l_shoulder", "r_shoulder", "l_elbow",
                              "r_elbow", "l_wrist", "r_wrist")]  # fmt: skip
ANGLE_JOINTS = [_J[n] for n in ("pelvis", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle",
                                "r_ankle", "head", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow")]  # fmt: skip
TORSO = [HALPE_INDEX[n] for n in ("l_hip", "r_hip", "l_shoulder", "r_shoulder", "neck", "hip")]


def load_body(name: str):
    from mocapd.daemon.errors import ModelError
    from mocapd.fitting import load_body_model
    from mocapd.fitting.toy_body import make_toy_body

    if name == "toy":
        return make_toy_body()
    try:
        return load_body_model(name)
    except ModelError as e:
        if name != "open":
            raise
        print(f"# open body not available ({e}); using the procedural toy body", file=sys.stderr)
        return make_toy_body()


def ground_truth(body, n: int, rng):
    """Random limited poses: facing anywhere, upright within ~20 degrees, 2.5-4 m away."""
    th = sample_limited_poses(n, rng, frac=0.8, twist=True)
    yaw = rng.uniform(-np.pi, np.pi, n)
    tilt = rng.normal(scale=0.15, size=(n, 2))
    for i in range(n):
        R = rotvec_to_rotmat(np.array([np.pi, 0, 0])) @ rotvec_to_rotmat(
            np.array([tilt[i, 0], yaw[i], tilt[i, 1]])
        )
        from mocapd.fitting.rotations import rotmat_to_rotvec

        th[i, 0] = rotmat_to_rotvec(R)  # camera frame: y down
    betas = rng.normal(scale=0.7, size=(n, 10))
    trans = np.stack(
        [rng.uniform(-0.5, 0.5, n), rng.uniform(-0.2, 0.4, n), rng.uniform(2.5, 4.0, n)], -1
    )
    return th, betas, trans


def motions(body, n_seq: int, T: int, rng):
    """Smooth motions: cosine blends through 4 limited key poses, a slow turn."""
    from mocapd.fitting.rotations import rotmat_to_rotvec

    seqs = []
    for _ in range(n_seq):
        keys = sample_limited_poses(4, rng, frac=0.6, twist=True)
        tt = np.linspace(0, 3, T)
        i0 = np.minimum(tt.astype(int), 2)
        w = 0.5 - 0.5 * np.cos(np.pi * (tt - i0))
        th = keys[i0] * (1 - w[:, None, None]) + keys[i0 + 1] * w[:, None, None]
        yaw = np.linspace(0, rng.uniform(-1.5, 1.5), T) + rng.uniform(-np.pi, np.pi)
        for i in range(T):
            th[i, 0] = rotmat_to_rotvec(
                rotvec_to_rotmat(np.array([np.pi, 0, 0]))
                @ rotvec_to_rotmat(np.array([0, yaw[i], 0]))
            )
        betas = np.broadcast_to(rng.normal(scale=0.7, size=10), (T, 10)).copy()
        trans = np.stack([np.linspace(-0.4, 0.4, T), np.full(T, 0.1), np.full(T, 3.2)], -1)
        seqs.append((th, betas, trans))
    return seqs


def add_noise(kp, noise_mm, drop, rng):
    kp = kp + rng.normal(scale=noise_mm / 1000.0 / np.sqrt(3.0), size=kp.shape)
    conf = np.ones(kp.shape[:-1])
    if drop > 0:
        conf[rng.uniform(size=conf.shape) < drop] = 0.0
        kp = np.where(conf[..., None] > 0, kp, 0.0)
    return kp, conf


def similarity_align(a, b):
    """a aligned to b with rotation, scale, translation (Umeyama)."""
    R, _ = kabsch(a, b, np.ones(len(a)))
    ar = (a - a.mean(0)) @ R.T
    s = np.sum(ar * (b - b.mean(0))) / np.sum(ar * ar)
    return s * ar + b.mean(0)


def metrics(body, gt, fit, with_vertices: bool):
    th, be, tr = gt
    out = {}
    Jg = body.joints(th, be, tr)[0]
    Jf = body.joints(fit.theta, fit.betas, fit.trans, fit.scale)[0]
    e = np.linalg.norm(Jg - Jf, axis=1)
    out["mpjpe"] = e.mean()
    out["det"] = e[DETERMINED].mean()
    kg = body.keypoints(th, be, tr)[0]
    kf = body.keypoints(fit.theta, fit.betas, fit.trans, fit.scale)[0]
    out["kp"] = np.linalg.norm(kg - kf, axis=1).mean()
    out["pa"] = np.linalg.norm(similarity_align(Jf, Jg) - Jg, axis=1).mean()
    if with_vertices:
        out["mpve"] = np.linalg.norm(
            body.vertices(th, be, tr)[0]
            - body.vertices(fit.theta, fit.betas, fit.trans, fit.scale)[0],
            axis=1,
        ).mean()
    Gg = body.global_transforms(th, be)[0, :, :3, :3]
    Gf = body.global_transforms(fit.theta, fit.betas)[0, :, :3, :3]
    c = (np.einsum("jab,jab->j", Gg[ANGLE_JOINTS], Gf[ANGLE_JOINTS]) - 1) / 2
    out["ang"] = np.rad2deg(np.arccos(np.clip(c, -1, 1))).mean()
    return out


def smplify_init(kama: Kama, x, conf):
    """SMPLify-style start: mean (rest) pose, zero shape, global orientation by Kabsch on
    the torso keypoints, then scale/translation by Procrustes."""
    rest = kama.kin.rest_keypoints()
    w = conf[TORSO]
    R, _ = kabsch(rest[TORSO], x[TORSO], w)
    from mocapd.fitting.kama import log_rotmat

    th = np.zeros((24, 3))
    th[0] = log_rotmat(R[None])[0]
    kp = kama.kin.forward(th).kp
    s, t = procrustes_scale_trans(kp, x, conf)
    return FitState(th, np.zeros(kama.kin.n_betas), s, t)


def timed(fn, *args, **kw):
    t0 = time.thread_time()
    r = fn(*args, **kw)
    return r, (time.thread_time() - t0) * 1e3


# The baseline run to equal error: its iteration counts and Adam learning rates (the
# cheapest setting that reaches our error is the one compared; lr 0.02 is the fixed row's).
SWEEP_ITERS = (100, 200, 300, 500, 700, 1000, 1500, 2000, 3000)
SWEEP_LRS = (0.02, 0.05, 0.1, 0.2)


def baseline_to_equal_error(body, kama, ref, kp, conf, gt, goal_mm: float):
    """The SMPLify-style baseline (rest start, Adam, same losses) with more iterations: for
    each learning rate, the fewest of SWEEP_ITERS whose mean MPJPE-24 is <= goal_mm.
    -> list of (lr, iters, MPJPE-24 mm, p50 ms, reached); one row per lr (the last tried
    when none reached the goal)."""
    out = []
    for lr in SWEEP_LRS:
        for n in SWEEP_ITERS:
            errs, tms = [], []
            for i in range(len(kp)):
                fd = FrameData(kp[i], conf[i])
                (s, _), t = timed(lambda x, c, f, n=n, lr=lr: ref.solve_adam(smplify_init(kama, x, c), f, n,
                                                                         lr=lr), kp[i], conf[i], fd)  # fmt: skip
                errs.append(metrics(body, gt[i], s, with_vertices=False)["mpjpe"] * 1000)
                tms.append(t)
            row = (lr, n, float(np.mean(errs)), float(np.percentile(tms, 50)), np.mean(errs) <= goal_mm)
            if row[4] or n == SWEEP_ITERS[-1]:
                out.append(row)
                break
    return out


def run(body, frames: int, seed: int, iters: int):
    rng = np.random.default_rng(seed)
    kama = Kama(body)
    cfg = FittingConfig()
    ref = Refiner(body, kin=kama.kin, w_2d=cfg.w_2d, w_3d=cfg.w_3d, w_pose=cfg.w_pose,
                  w_shape=cfg.w_shape, fit_shape=True)  # fmt: skip
    th, be_rand, tr = ground_truth(body, frames, rng)
    rows = []
    # (label, noise mm, dropped fraction, shapes): "mean shape" = betas 0 in the ground truth
    conds = [("0 mm, mean shape", 0, 0.0, False), ("0 mm", 0, 0.0, True), ("10 mm", 10, 0.0, True),
             ("20 mm", 20, 0.0, True), ("40 mm", 40, 0.0, True), ("20 mm, 20% dropped", 20, 0.2, True)]  # fmt: skip
    for label, noise, drop, shaped in conds:
        be = be_rand if shaped else np.zeros_like(be_rand)
        kp_gt = np.stack([body.keypoints(th[i], be[i], tr[i])[0] for i in range(frames)])
        kp, conf = add_noise(kp_gt, noise, drop, rng)
        names = ["KAMA", "KAMA+LM1", f"KAMA+LM{iters}", "KAMA+LM20", "KAMA+Adam100",
                 "SMPLify-Adam100"]  # fmt: skip
        res = {k: [] for k in dict.fromkeys(names)}
        tms = {k: [] for k in res}
        for i in range(frames):
            fd = FrameData(kp[i], conf[i])
            r, tk = timed(kama, kp[i], conf[i])
            init = FitState(r.pose_aa, np.zeros(kama.kin.n_betas), r.scale, r.trans)
            res["KAMA"].append(init)
            tms["KAMA"].append(tk)
            for name, fn, kw in (
                ("KAMA+LM1", ref.solve_lm, {"iters": 1}),
                (f"KAMA+LM{iters}", ref.solve_lm, {"iters": iters}),
                ("KAMA+LM20", ref.solve_lm, {"iters": 20}),
                ("KAMA+Adam100", ref.solve_adam, {"iters": 100, "lr": 0.01}),
            ):
                (s, _), t = timed(fn, init, fd, **kw)
                res[name].append(s)
                tms[name].append(t + tk)
            (s, _), t = timed(lambda x, c, f: ref.solve_adam(smplify_init(kama, x, c), f, 100, lr=0.02),
                              kp[i], conf[i], fd)  # fmt: skip
            res["SMPLify-Adam100"].append(s)
            tms["SMPLify-Adam100"].append(t)
        for name in res:
            ms = [
                metrics(body, (th[i], be[i], tr[i]), res[name][i], with_vertices=(i < 20))
                for i in range(frames)
            ]
            m = {
                k: np.mean([x[k] for x in ms if k in x]) * (1 if k == "ang" else 1000)
                for k in ms[0]
            }
            rows.append(
                (label, name, m, np.percentile(tms[name], 50), np.percentile(tms[name], 99))
            )
        if label == "20 mm":  # the baseline given as many iterations as it needs to match us
            goal = next(r[2]["mpjpe"] for r in rows if r[:2] == (label, f"KAMA+LM{iters}"))
            gt = [(th[i], be[i], tr[i]) for i in range(frames)]
            sweep = baseline_to_equal_error(body, kama, ref, kp, conf, gt, goal)
    return rows, sweep


def run_streaming(body, n_seq: int, T: int, seed: int, iters: int):
    rng = np.random.default_rng(seed + 1)
    kama = Kama(body)
    rows = []
    seqs = motions(body, n_seq, T, rng)
    for noise in (0, 20):
        for name, cfg in (
            (f"stream LM{iters}", FittingConfig(iters=iters, solver="lm")),
            (
                f"stream LM{iters} no-temporal",
                FittingConfig(iters=iters, solver="lm", w_temporal=0.0),
            ),
            ("stream KAMA only", FittingConfig(iters=0)),
        ):
            ms, tms = [], []
            for th, be, tr in seqs:
                f = StreamingFitter(body, cfg)
                f.kama = kama
                kp_gt = body.keypoints(th.reshape(T, 72), be, tr)
                kp, conf = add_noise(kp_gt, noise, 0.0, rng)
                for i in range(T):
                    k3 = Keypoints3D(timestamp_ns=i, xyz_m=kp[i], conf=conf[i], frame="camera:c")
                    p, t = timed(f.fit, k3)
                    st = FitState(p.pose_aa, p.betas, p.scale, p.trans_m)
                    if i >= 5:  # after the start
                        ms.append(metrics(body, (th[i], be[i], tr[i]), st, with_vertices=False))
                        tms.append(t)
            m = {k: np.mean([x[k] for x in ms]) * (1 if k == "ang" else 1000) for k in ms[0]}
            rows.append(
                (f"motion, {noise} mm", name, m, np.percentile(tms, 50), np.percentile(tms, 99))
            )
        # offline `mocapd fit`: one shape for the whole sequence, then the two-sided smoother
        # (forward, backward, sweep) or, --no-smooth, the causal pass; the same noisy frames
        from mocapd.fitting.cli_fit import fit_sequence

        noisy = [add_noise(body.keypoints(th.reshape(T, 72), be, tr), noise, 0.0, rng) for th, be, tr in seqs]
        for name, smooth in (("mocapd fit", True), ("mocapd fit --no-smooth", False)):
            ms, tms = [], []
            for (th, be, tr), (kp, conf) in zip(seqs, noisy, strict=True):
                out, t = timed(fit_sequence, {"kp3d": kp, "conf": conf}, body,
                               FittingConfig(iters=iters), smooth=smooth)  # fmt: skip
                tms.append(t / T)
                for i in range(5, T):
                    st = FitState(out["poses"][i].reshape(24, 3), out["betas"], out["scale"][i],
                                  out["trans"][i])  # fmt: skip
                    ms.append(metrics(body, (th[i], be[i], tr[i]), st, with_vertices=False))
            m = {k: np.mean([x[k] for x in ms]) * (1 if k == "ang" else 1000) for k in ms[0]}
            rows.append((f"motion, {noise} mm", name, m, np.percentile(tms, 50), np.percentile(tms, 99)))
    # gross 3D outliers (a triangulation that mixed up the legs across views): 3 % of the
    # keypoints moved 0.5-1.0 m, on top of 20 mm noise; the outlier gate on and off
    import mocapd.fitting.streaming as sm

    for name, gate in ((f"stream LM{iters}", sm.OUTLIER_M), (f"stream LM{iters}, no gate", np.inf)):
        ms, tms = [], []
        orng = np.random.default_rng(seed + 2)
        for th, be, tr in seqs:
            f = StreamingFitter(body, FittingConfig(iters=iters, solver="lm"))
            f.kama = kama
            kp, conf = add_noise(body.keypoints(th.reshape(T, 72), be, tr), 20, 0.0, orng)
            hit = orng.uniform(size=kp.shape[:2]) < 0.03
            d = orng.normal(size=kp.shape)
            d *= (orng.uniform(0.5, 1.0, size=kp.shape[:2]) / np.linalg.norm(d, axis=-1))[..., None]
            kp = np.where(hit[..., None], kp + d, kp)
            old, sm.OUTLIER_M = sm.OUTLIER_M, gate
            try:
                for i in range(T):
                    k3 = Keypoints3D(timestamp_ns=i, xyz_m=kp[i], conf=conf[i], frame="camera:c")
                    p, t = timed(f.fit, k3)
                    if i >= 5:
                        ms.append(metrics(body, (th[i], be[i], tr[i]), FitState(p.pose_aa, p.betas, p.scale, p.trans_m),
                                          with_vertices=False))  # fmt: skip
                        tms.append(t)
            finally:
                sm.OUTLIER_M = old
        m = {k: np.mean([x[k] for x in ms]) * (1 if k == "ang" else 1000) for k in ms[0]}
        rows.append(("motion, 3% outliers", name, m, np.percentile(tms, 50), np.percentile(tms, 99)))
    # steady state: the streaming fitter after its shape window (betas fixed), 120-frame
    # motions, frames from SHAPE_FRAMES + 5 on
    from mocapd.fitting.streaming import SHAPE_FRAMES

    ms, tms = [], []
    for th, be, tr in motions(body, n_seq, 120, rng):
        f = StreamingFitter(body, FittingConfig(iters=iters, solver="lm"))
        f.kama = kama
        kp, conf = add_noise(body.keypoints(th.reshape(120, 72), be, tr), 20, 0.0, rng)
        for i in range(120):
            k3 = Keypoints3D(timestamp_ns=i, xyz_m=kp[i], conf=conf[i], frame="camera:c")
            p, t = timed(f.fit, k3)
            if i >= SHAPE_FRAMES + 5:
                st = FitState(p.pose_aa, p.betas, p.scale, p.trans_m)
                ms.append(metrics(body, (th[i], be[i], tr[i]), st, with_vertices=False))
                tms.append(t)
    m = {k: np.mean([x[k] for x in ms]) * (1 if k == "ang" else 1000) for k in ms[0]}
    rows.append(("motion 120 fr, 20 mm", f"stream LM{iters}, shape fixed", m,
                 np.percentile(tms, 50), np.percentile(tms, 99)))  # fmt: skip
    return rows


def demo_keypoints(n_frames: int):
    """Pose2Sim demo: shipped perception in the 4 views, triangulated. Returns
    (cams, names, uv (4, T, 26, 2), w (4, T, 26) view weights (0 = not used), X (T, 26, 3), C (T, 26))."""
    import cv2

    from mocapd.calibration.formats import import_qca
    from mocapd.calibration.triangulate import triangulate
    from mocapd.daemon.config import ModelConfig
    from mocapd.daemon.datasets import pose2sim_demo
    from mocapd.drivers.frame import Frame
    from mocapd.fitting.perception import PersonKeypointDetector

    demo = pose2sim_demo()
    cams = import_qca(demo / "calibration" / "Calib.qca.txt")
    names = list(cams)
    det = PersonKeypointDetector(ModelConfig(warmup_runs=0), with_mask=False)
    uv = np.zeros((4, n_frames, 26, 2))
    conf = np.zeros((4, n_frames, 26))
    for c, name in enumerate(names):
        det.reset()
        cap = cv2.VideoCapture(str(demo / "videos" / f"{name}.mp4"))
        for i in range(n_frames):
            ok, img = cap.read()
            if not ok:
                raise RuntimeError(f"{name}.mp4 ended at frame {i}")
            if i == 0:
                cams[name] = cams[name].for_image_size((img.shape[1], img.shape[0]))
            k = det.process(Frame(name, img, i * 16_666_667, i))
            if k is not None:
                uv[c, i], conf[c, i] = k.uv_px, k.conf
        cap.release()
    w = np.where(conf > 0.3, conf, 0.0)
    from mocapd.calibration.triangulate import correct_swaps
    from mocapd.daemon.pipeline import SWAP_GROUPS

    cl = [cams[n] for n in names]
    for i in range(n_frames):  # as the pipeline's fusion does: a view's left/right mix-ups undone
        uv[:, i], w[:, i], _ = correct_swaps(cl, uv[:, i], w[:, i], SWAP_GROUPS)
    xyz, c3, used = triangulate(cl, uv.reshape(4, -1, 2), w.reshape(4, -1))
    X = xyz.reshape(n_frames, 26, 3)
    C = np.where(np.isfinite(X).all(-1), c3.reshape(n_frames, 26), 0.0)
    X = np.nan_to_num(X)
    w = w * used.reshape(4, n_frames, 26)  # views the triangulation rejected do not vote in L2D
    return cams, names, uv, w, X, C


def fit_demo(body, cams, names, uv, w, X, C, w_2d: float):
    """Stream-fit the demo keypoints (world frame, L2D on the 4 views when w_2d > 0).
    -> (3D residuals m, reprojection residuals px, CPU ms per frame, last BodyPose)."""
    f = StreamingFitter(body, FittingConfig(w_2d=w_2d))
    e3, e2, tt = [], [], []
    p = None
    for i in range(X.shape[0]):
        kp = Keypoints3D(timestamp_ns=i, xyz_m=X[i], conf=C[i], frame="world", cameras=tuple(names),
                         uv_px=uv[:, i], uv_conf=w[:, i])  # fmt: skip
        p, t = timed(f.fit, kp, cams)
        tt.append(t)
        ok = C[i] > 0
        e3.append(np.linalg.norm(p.keypoints_m[ok] - X[i][ok], axis=1))
        for c, n in enumerate(names):
            okc = w[c, i] > 0
            e2.append(np.linalg.norm(cams[n].project(p.keypoints_m[okc]) - uv[c, i][okc], axis=1))
    return np.concatenate(e3), np.concatenate(e2), np.array(tt), p


def proportions(body, betas, scale) -> tuple[float, float]:
    """(stature, T-pose arm span) in metres of the fitted body (rest pose, scaled)."""
    V = body.vertices(np.zeros((1, 72)), betas)[0] * scale
    return float(np.ptp(V[:, 1])), float(np.ptp(V[:, 0]))


def run_real(body, n_frames: int) -> None:
    cams, names, uv, w, X, C = demo_keypoints(n_frames)
    e_tri = []
    for i in range(n_frames):
        for c, n in enumerate(names):
            ok = (w[c, i] > 0) & (C[i] > 0)
            e_tri.append(np.linalg.norm(cams[n].project(X[i][ok]) - uv[c, i][ok], axis=1))
    print(f"\nreal input: Pose2Sim demo, {n_frames} frames, shipped perception, 4 views triangulated "
          f"(their own reprojection median {np.median(np.concatenate(e_tri)):.1f} px)")  # fmt: skip
    for w2 in (0.0, 1.0):
        e3, e2, tt, p = fit_demo(body, cams, names, uv, w, X, C, w2)
        print(f"  stream LM (w_2d={w2:g}): 3D residual median {1e3 * np.median(e3):.1f} mm, "
              f"reprojection median {np.median(e2):.1f} px, p50 {np.median(tt):.2f} ms, "
              f"scale {p.scale:.3f}, |beta| max {np.abs(p.betas).max():.1f}, stature %.2f m, arm span "
              f"%.2f m" % proportions(body, p.betas, p.scale))  # fmt: skip


def print_table(rows):
    hdr = f"| {'keypoints':<22} | {'method':<26} | MPJPE-24 | MPJPE-det |   KP |   PA |  MPVE |  ANG° | p50 ms | p99 ms |"
    print(hdr)
    print("|" + "|".join("-" * (len(c)) for c in hdr.split("|")[1:-1]) + "|")
    for label, name, m, p50, p99 in rows:
        mpve = f"{m['mpve']:5.1f}" if "mpve" in m else "    -"
        print(f"| {label:<22} | {name:<26} | {m['mpjpe']:8.1f} | {m['det']:9.1f} | {m['kp']:4.1f} | "
              f"{m['pa']:4.1f} | {mpve} | {m['ang']:5.1f} | {p50:6.2f} | {p99:6.2f} |")  # fmt: skip


def _yes(ok: bool) -> str:
    return "MET" if ok else "NOT MET"


def report_targets(by: dict, iters: int, stream: bool, sweep=None) -> None:
    """The issue's targets against this run's table."""
    lm = f"KAMA+LM{iters}"
    base = by[("20 mm", "SMPLify-Adam100")]
    k20 = by[("20 mm", "KAMA")]
    print()
    print("targets (20 mm noise unless noted; baseline = SMPLify-Adam100, same run, same kernels):")
    kp = [
        ("cold, mean shape", by[("0 mm, mean shape", lm)]),
        ("cold, random shape", by[("0 mm", lm)]),
    ]
    if stream:
        kp += [("one person motion, stream", by[("motion, 0 mm", f"stream LM{iters}")]),
               ("one person motion, mocapd fit", by[("motion, 0 mm", "mocapd fit")])]  # fmt: skip
    for label, r in kp:
        print(f"  exact keypoints <= 2 mm (KP), {label} {r[1]}: {r[2]['kp']:.2f} mm -> "
              f"{_yes(r[2]['kp'] <= 2.0)}")  # fmt: skip
    for name in ("KAMA+LM1", lm):
        r = by[("20 mm", name)]
        gain = 1 - r[2]["mpjpe"] / k20[2]["mpjpe"]
        print(f"  refinement >= 15% better than KAMA alone (MPJPE-24), {name}: {100 * gain:+.0f}% -> "
              f"{_yes(gain >= 0.15)}")  # fmt: skip
    cand = [("cold " + n, by[("20 mm", n)], base) for n in ("KAMA", "KAMA+LM1", lm)]
    if stream:
        cand.append(("streaming (shape window)", by[("motion, 20 mm", f"stream LM{iters}")], base))
        cand.append(("streaming (shape fixed)",
                     by[("motion 120 fr, 20 mm", f"stream LM{iters}, shape fixed")], base))  # fmt: skip
    for label, r, b in cand:
        ratio = b[3] / r[3]
        ok_err = r[2]["mpjpe"] <= b[2]["mpjpe"]
        print(f"  {label}: p50 {r[3]:.3f} ms (<= 1 ms: {_yes(r[3] <= 1.0)}); baseline p50 {b[3]:.3f} ms "
              f"-> {ratio:.1f}x (>= 30x: {_yes(ratio >= 30)}) at MPJPE-24 {r[2]['mpjpe']:.1f} vs "
              f"{b[2]['mpjpe']:.1f} mm (equal or better: {_yes(ok_err)})")  # fmt: skip
    if sweep:
        r = by[("20 mm", lm)]
        print(f"  at equal error (the baseline run until its MPJPE-24 <= {lm}'s {r[2]['mpjpe']:.1f} mm):")
        for lr, n, err, p50, ok in sweep:
            what = f"reached at {n} iterations" if ok else f"not reached in {n} iterations"
            ratio = p50 / r[3]
            print(f"    lr {lr:g}: {what}, MPJPE-24 {err:.1f} mm, p50 {p50:.2f} ms -> {lm} is "
                  f"{'' if ok else '> '}{ratio:.0f}x faster")  # fmt: skip
        best = min((x for x in sweep if x[4]), key=lambda x: x[3], default=None)
        if best is None:
            low = max(x[3] for x in sweep) / r[3]
            print(f"  >= 30x at equal error: the baseline never reached it; > {low:.0f}x -> "
                  f"{_yes(low >= 30)}")  # fmt: skip
        else:
            ratio = best[3] / r[3]
            print(f"  >= 30x at equal error ({lm} vs the cheapest baseline setting, lr {best[0]:g}, "
                  f"{best[1]} iterations): {ratio:.0f}x -> {_yes(ratio >= 30)}")  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=60, help="random-pose frames per noise level")
    ap.add_argument("--body", default="open", help="open | toy | path")
    ap.add_argument("--iters", type=int, default=None, help="LM iterations (default: config's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-stream", action="store_true")
    ap.add_argument("--real", type=int, default=0, metavar="N",
                    help="also fit N frames of the Pose2Sim demo (perception + triangulation)")  # fmt: skip
    a = ap.parse_args(argv)
    body = load_body(a.body)
    iters = a.iters if a.iters is not None else FittingConfig().iters
    R = np.eye(3)
    t0 = time.thread_time()
    for _ in range(20000):
        R @ R
    ref_us = (time.thread_time() - t0) / 20000 * 1e6
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# body {body.name!r} (V={body.n_vertices}); {a.frames} frames per condition; "
          f"LM iters {iters}; 1 thread; CPU time per frame; machine: {os.cpu_count()} cpus, "
          f"load {load:.1f}, a 3x3 numpy matmul takes {ref_us:.2f} us here")  # fmt: skip
    rows, sweep = run(body, a.frames, a.seed, iters)
    if not a.no_stream:
        rows += run_streaming(body, 3, 40, a.seed, iters)
    print_table(rows)
    by = {(r[0], r[1]): r for r in rows}
    report_targets(by, iters, not a.no_stream, sweep)
    if a.real:
        run_real(body, a.real)
    return 0


if __name__ == "__main__":
    sys.exit(main())
