"""``mocapd fit IN.npz --out OUT.npz [--body open|PATH] [--iters N]``: SMPL poses from 3D keypoints.

IN (npz): ``kp3d (T, 26, 3)`` metres in camera space (Halpe-26 order); optional
``conf (T, 26)``, ``kp2d (T, 26, 2)`` pixels and ``K (3, 3)`` (then L2D is used;
the 2D points are taken as undistorted). OUT (npz): ``poses (T, 72)``,
``betas (10,)`` (the sequence's one shape: its posterior over all frames, the shape
prior counted once),
``trans (T, 3)``, ``scale (T,)``, ``kp3d_fit (T, 26, 3)``, ``tracking (T,)``.

Frames are fitted in order with the streaming fitter (KAMA on the first frame,
then warm-started refinement). NaN or inf anywhere in the input is refused,
naming the array and the first bad frame; a frame with a missing keypoint must
say so with ``conf = 0`` (and any finite position).
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import numpy as np

from mocapd.daemon.errors import MocapError
from mocapd.fitting.streaming import MIN_KEYPOINTS

log = logging.getLogger(__name__)


def add_arguments(p) -> None:
    p.add_argument("input", metavar="IN.npz", help="kp3d (T,26,3) m; optional conf, kp2d, K")
    p.add_argument("--out", required=True, metavar="OUT.npz", help="output npz")
    p.add_argument("--body", default="open", help='"open" (shipped) or a body-model / SMPL file')
    p.add_argument("--iters", type=int, default=None, help="refinement iterations per frame")
    p.add_argument("--solver", choices=("lm", "adam"), default=None, help="refinement solver")
    p.add_argument("--no-shape", action="store_true", help="keep betas at zero")
    p.add_argument("--config", default=None, help="daemon config TOML whose [fitting] to use")


def load_input(path) -> dict:
    """Read and check IN.npz; raises MocapError naming the bad array and frame."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise MocapError(f"{path}: cannot read npz ({e})") from e
    if "kp3d" not in d:
        raise MocapError(f"{path}: no 'kp3d' array (need kp3d (T,26,3) in metres)")
    kp = np.asarray(d["kp3d"], dtype=np.float64)
    if kp.ndim == 2:
        kp = kp[None]
    if kp.ndim != 3 or kp.shape[1:] != (26, 3):
        raise MocapError(f"{path}: kp3d must be (T,26,3), got {kp.shape}")
    T = kp.shape[0]
    out = {"kp3d": kp}
    shapes = {"conf": (T, 26), "kp2d": (T, 26, 2), "K": (3, 3)}
    for name, shape in shapes.items():
        if name in d:
            a = np.asarray(d[name], dtype=np.float64)
            if name != "K" and a.shape == shape[1:]:
                a = a[None]
            if a.shape != shape:
                raise MocapError(f"{path}: {name} must be {shape}, got {a.shape}")
            out[name] = a
    if ("kp2d" in out) != ("K" in out):
        raise MocapError(f"{path}: kp2d and K go together (L2D needs both)")
    for name, a in out.items():
        bad = ~np.isfinite(a)
        if bad.any():
            if name == "K":
                raise MocapError(f"{path}: K holds NaN or inf")
            frame = int(np.argwhere(bad)[0][0])
            raise MocapError(
                f"{path}: {name} holds NaN or inf (first at frame {frame}, {int(bad.sum())} values); "
                "mark missing keypoints with conf = 0 and a finite position"
            )
    if "conf" in out and ((out["conf"] < 0) | (out["conf"] > 1)).any():
        raise MocapError(f"{path}: conf must be in [0, 1]")
    return out


def fit_sequence(data: dict, body, cfg) -> dict:
    """Fit every frame of ``data`` (as :func:`load_input` returns) -> OUT arrays.

    With ``cfg.fit_shape`` the sequence is fitted twice: first with the shape free, the
    whole sequence one shape window (StreamingFitter's shape posterior: every frame's data
    accumulate, the shape prior counts once), then with that shape fixed, so every frame of
    OUT shares the one ``betas``."""
    betas = None
    if cfg.fit_shape:
        betas = _run(data, body, cfg, None)["betas"]
        cfg = cfg.model_copy(update={"fit_shape": False})
    out = _run(data, body, cfg, betas)
    out.pop("shapes")
    out["betas"] = np.zeros(10) if betas is None else np.asarray(betas, dtype=np.float64)
    return out


def _run(data: dict, body, cfg, betas) -> dict:
    from mocapd.calibration.camera import CameraModel
    from mocapd.fitting.streaming import StreamingFitter
    from mocapd.fitting.types import Keypoints3D

    kp = data["kp3d"]
    T = kp.shape[0]
    conf = data.get("conf", np.ones((T, 26)))
    cams = None
    if "K" in data:
        cams = {"cam": CameraModel("cam", K=data["K"], dist=np.zeros(5), size_wh=(1, 1))}
    # the whole sequence is one shape window: its posterior (the prior counted once) is OUT's
    fitter = StreamingFitter(body, cfg, betas=betas, shape_frames=T)
    poses = np.zeros((T, 72))
    trans = np.zeros((T, 3))
    scale = np.zeros(T)
    kpf = np.zeros((T, 26, 3))
    shapes = np.zeros((T, 10))
    tracking = []
    for t in range(T):
        extra = {}
        if cams:
            extra = dict(cameras=("cam",), uv_px=data["kp2d"][t][None], uv_conf=conf[t][None])
        k3 = Keypoints3D(
            timestamp_ns=t, xyz_m=kp[t], conf=conf[t], frame="camera:cam", seq=t, **extra
        )
        p = fitter.fit(k3, cams)
        poses[t] = p.pose_aa.ravel()
        trans[t] = p.trans_m
        scale[t] = p.scale
        kpf[t] = p.keypoints_m
        shapes[t] = p.betas
        tracking.append(p.tracking)
    return {"poses": poses, "trans": trans, "scale": scale, "kp3d_fit": kpf,
            "tracking": np.array(tracking), "shapes": shapes,
            "betas": np.pad(fitter.betas[:10], (0, max(0, 10 - fitter.betas.size)))}  # fmt: skip


def main(args) -> int:
    from mocapd.daemon.config import FittingConfig, load_config
    from mocapd.fitting import load_body_model

    cfg = load_config(args.config).fitting if args.config else FittingConfig()
    upd = {}
    if args.iters is not None:
        upd["iters"] = args.iters
    if args.solver is not None:
        upd["solver"] = args.solver
    if args.no_shape:
        upd["fit_shape"] = False
    if upd:
        cfg = FittingConfig(**{**cfg.model_dump(), **upd})
    data = load_input(args.input)
    body = load_body_model(args.body if args.body != "open" else cfg.body)
    t0 = time.perf_counter()
    out = fit_sequence(data, body, cfg)
    dt = time.perf_counter() - t0
    T = data["kp3d"].shape[0]
    c = data.get("conf", np.ones((T, 26)))
    err = np.linalg.norm(out["kp3d_fit"] - data["kp3d"], axis=-1)
    mean_err = float((err * c).sum() / max(c.sum(), 1e-12))
    np.savez(args.out, **out)
    lost = int(np.count_nonzero(out["tracking"] == "lost"))
    err_txt = f"mean keypoint error {1e3 * mean_err:.1f} mm" if lost < T else "no keypoint error (no frame fitted)"
    print(
        f"fitted {T} frames with body {body.name!r} in {dt:.2f} s ({1e3 * dt / max(T, 1):.2f} ms/frame); "
        f"{err_txt} -> {args.out}"
    )
    if lost:
        print(f"warning: {lost} of {T} frames had fewer than {MIN_KEYPOINTS} keypoints above "
              f"min_conf {cfg.min_conf:g} and hold the previous pose (tracking = 'lost')", file=sys.stderr)
    ok = out["tracking"] != "lost"
    if ok.any():
        s = float(np.median(out["scale"][ok]))
        if not 0.3 <= s <= 3.0:
            unit = " (kp3d looks like millimetres: divide by 1000)" if 300 <= s <= 3000 else ""
            print(f"warning: the fitted body scale is {s:.3g}: kp3d must be metres{unit}", file=sys.stderr)
    return 0
