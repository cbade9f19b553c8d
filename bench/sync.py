"""Cameras without hardware sync, on real footage: the fused 3D keypoints with and without the
views brought to their set's time (``[rig] align_views``, calibration/align.py).

    python bench/sync.py                      # 30 fps rig, half the views half a period late
    python bench/sync.py --step 3 --offset 1  # 20 fps, a third of a period late

The Pose2Sim demo's four views are at 60 fps, on one timeline (cam03 runs ~50 ms behind in the
footage itself, ``mocapd calibrate sync``: the same in every run compared). Taking every ``step``-th frame gives
a slower rig; cam02 and cam04 then take the frame ``offset`` later than cam01 and cam03, so each
set holds two views ``offset`` / 60 s after the set's time, as two free-running cameras would.
Reference: the four views' keypoints of the set's own frame, triangulated. Each set goes through
the fusion's own steps in its order (daemon/pipeline.py ``Pipeline._triangulate``:
the left/right swap correction with the previous set's fused keypoints as its prior, then the
alignment when on, then the triangulation; the real components, ``default_components()``). The
2D keypoints are each view's own detections in ``mocapd demo --multiview`` (every frame,
cached in ``out/bench_sync/``).

Prints the 3D distance to the reference (mm) over every keypoint both saw, and over the wrists
and ankles (the fastest), and, for the late views, the pixel distance of the keypoints handed to
the triangulation from that view's detection at the set's own frame.

``--replay``: the same rig end to end instead. An MCAP of the demo's frames with cam01/cam03 at
frames 0, step, 2·step, ... and cam02/cam04 ``offset`` frames later, each at its own time, goes
through ``mocapd replay`` twice (``[rig] align_views`` on and off); the reference is the
60 fps recording as it is, replayed the same way. Compared: the recorded fused 3D keypoints
of the four-view sets at the same instants. This includes what the offline comparison holds
fixed: the detector sees other frames before each one (its region follows the person), so the
same image gives other keypoints run to run, and the keypoint filter runs at the rig's rate.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

LATE = ("cam02", "cam04")
FAST = ("l_wrist", "r_wrist", "l_ankle", "r_ankle")


def detections(out: Path, frames: int):
    """{camera: [(t_ns, uv (26,2), conf (26,))] by frame}, {camera: CameraModel at the frames' size}."""
    from mocapd.drivers.recording import first_frame_sizes, read_recording

    rec_path = out / "demo.mcap"
    if not rec_path.exists():
        subprocess.run([sys.executable, "-m", "mocapd.daemon.cli", "demo", "--multiview", "--out", str(out),
                        "--no-preview", "--no-video", "--no-sync", "--max-frames", str(frames)], check=True,
                       capture_output=True)  # fmt: skip
    rec = read_recording(rec_path, images=False)  # (each camera's frame size from its first image alone)
    sizes = first_frame_sizes(rec_path, sorted(rec.keypoints))
    kps, cams = {}, {}
    for name in sorted(rec.keypoints):
        cams[name] = rec.calibration[name].for_image_size(sizes[name])
        kps[name] = sorted(((k.timestamp_ns, k.uv_px, k.conf) for k in rec.keypoints.get(name, [])),
                           key=lambda x: x[0])
    n = min(len(v) for v in kps.values())
    return {k: v[:n] for k, v in kps.items()}, cams


class Fusion:
    """The fusion's steps for one rig, with its own swap prior and aligner."""

    def __init__(self, comp, cams, align: bool, min_conf: float):
        from mocapd.calibration.align import ViewAligner
        from mocapd.daemon.config import RigConfig

        self.comp, self.cams, self.prior = comp, cams, None
        self.aligner = ViewAligner(min_conf=min_conf) if align else None
        rig = RigConfig()
        self.kw = {"full_parallax_deg": rig.full_parallax_deg, "min_parallax_deg": rig.min_parallax_deg}

    def __call__(self, names, uv, conf, times, ts):
        from mocapd.daemon.pipeline import SWAP_GROUPS

        cams = [self.cams[n] for n in names]
        uv, conf, _ = self.comp.correct_swaps(cams, uv, conf, SWAP_GROUPS, prior=self.prior)
        if self.aligner is not None:
            uv, conf, _ = self.aligner(names, uv, conf, times, ts)
        xyz, c3, _ = self.comp.triangulate(cams, uv, conf, min_views=2, **self.kw)
        xyz, c3 = np.asarray(xyz), np.asarray(c3)
        ok = np.isfinite(xyz).all(1) & (np.nan_to_num(c3) > 0)
        self.prior = np.where(ok[:, None], xyz, np.nan)
        return self.prior, uv


def run(kps, cams, step: int, offset: int, min_conf: float) -> dict:
    from mocapd.daemon.pipeline import default_components
    from mocapd.fitting.types import HALPE_INDEX

    comp = default_components()
    names = sorted(kps)
    fast = [HALPE_INDEX[k] for k in FAST]
    n = len(kps[names[0]])
    ref, plain, aligned = Fusion(comp, cams, False, min_conf), Fusion(comp, cams, False, min_conf), \
        Fusion(comp, cams, True, min_conf)  # fmt: skip
    err = {"plain": [], "aligned": []}
    err_fast = {"plain": [], "aligned": []}
    px = {"plain": [], "aligned": []}
    for k in range(0, n - offset, step):
        own = [kps[c][k] for c in names]
        late = [kps[c][k + offset] if c in LATE else kps[c][k] for c in names]
        ts = own[0][0]
        X_ref, uv_ref = ref(names, np.stack([o[1] for o in own]), np.stack([o[2] for o in own]),
                            [o[0] for o in own], ts)
        for key, fus in (("plain", plain), ("aligned", aligned)):
            X, uv = fus(names, np.stack([o[1] for o in late]), np.stack([o[2] for o in late]),
                        [o[0] for o in late], ts)
            if k < 2 * step:  # (the aligner's first set has no previous frame)
                continue
            d = np.linalg.norm(X - X_ref, axis=1) * 1e3
            err[key].append(d)
            err_fast[key].append(d[fast])
            for c, name in enumerate(names):
                if name in LATE:
                    ok = kps[name][k][2] > 0.5
                    px[key].append(np.linalg.norm(uv[c] - uv_ref[c], axis=1)[ok])
    out = {}
    for key in err:
        e, f, p = np.concatenate(err[key]), np.concatenate(err_fast[key]), np.concatenate(px[key])
        e, f, p = e[np.isfinite(e)], f[np.isfinite(f)], p[np.isfinite(p)]
        out[key] = {"mean": e.mean(), "median": np.median(e), "p90": np.percentile(e, 90), "fast_mean": f.mean(),
                    "fast_p90": np.percentile(f, 90), "px_mean": p.mean(), "px_p90": np.percentile(p, 90),
                    "n": e.size, "sets": len(err[key])}
    return out


def _replay(rec: Path, out: Path, align: bool) -> Path:
    cfg = out / f"align_{'on' if align else 'off'}.toml"
    cfg.write_text(f"[rig]\nalign_views = {'true' if align else 'false'}\n")
    got = out / f"{rec.stem}_{cfg.stem}.mcap"
    if not got.exists():
        subprocess.run([sys.executable, "-m", "mocapd.daemon.cli", "replay", "-c", str(cfg), "--no-outputs",
                        "--out-poses", str(got.with_suffix(".npz")), "--out-recording", str(got), str(rec)],
                       check=True, capture_output=True)  # fmt: skip
    return got


def offset_recording(synced: Path, out: Path, step: int, offset: int) -> Path:
    """The demo's frames as the late rig, each view at its own frame's time, with the synced
    recording's calibration."""
    import cv2

    from mocapd.daemon.datasets import pose2sim_videos
    from mocapd.drivers.frame import Frame
    from mocapd.drivers.recording import McapRecorder, read_recording

    path = out / f"late_{step}_{offset}.mcap"
    if path.exists():
        return path
    calib = read_recording(synced, images=False).calibration
    period = 1e9 / 60
    t0 = 10_000_000_000
    with McapRecorder(path) as rec:
        rec.write_calibration(calib, t0)
        for video in sorted(pose2sim_videos()):
            cap, i = cv2.VideoCapture(str(video)), 0
            late = offset if video.stem in LATE else 0
            while True:
                ok, img = cap.read()
                if not ok:
                    break
                if i % step == late:
                    rec.write_frame(Frame(video.stem, img, t0 + int(round(i * period)), seq=i // step))
                i += 1
            cap.release()
    return path


def run_replay(out: Path, step: int, offset: int) -> dict:
    from mocapd.drivers.recording import read_recording
    from mocapd.fitting.types import HALPE_INDEX

    fast = [HALPE_INDEX[k] for k in FAST]
    synced = out / "demo.mcap"

    def fused(p: Path) -> dict:
        r = read_recording(p, images=False)
        return {k.timestamp_ns - r.first_ns: k for k in r.keypoints3d}  # (each replay's clock starts at its first frame)

    ref = fused(_replay(synced, out, True))
    late = offset_recording(synced, out, step, offset)
    res = {}
    for key, align in (("plain", False), ("aligned", True)):
        d_all, d_fast, sets = [], [], 0
        for t, k in sorted(fused(_replay(late, out, align)).items()):
            near = min(ref, key=lambda x: abs(x - t))
            if len(k.cameras or ()) < 4 or abs(near - t) > 2_000_000:  # (four-view sets at a frame of the reference)
                continue
            r = ref[near]
            ok = (k.conf > 0) & (r.conf > 0)
            d = np.linalg.norm(k.xyz_m - r.xyz_m, axis=1) * 1e3
            d_all.append(d[ok])
            d_fast.append(d[fast][ok[fast]])
            sets += 1
        e, f = np.concatenate(d_all), np.concatenate(d_fast)
        res[key] = {"sets": sets, "mean": e.mean(), "median": np.median(e), "p90": np.percentile(e, 90),
                    "fast_mean": f.mean(), "fast_p90": np.percentile(f, 90)}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--step", type=int, default=2, help="take every step-th 60 fps frame (2: a 30 fps rig)")
    ap.add_argument("--offset", type=int, nargs="*", default=None,
                    help="frames cam02/cam04 come late (default: 1 .. step-1)")
    ap.add_argument("--frames", type=int, default=100, help="frames of the demo (it has 100)")
    ap.add_argument("--out", type=Path, default=Path("out/bench_sync"))
    ap.add_argument("--replay", action="store_true", help="end to end through mocapd replay (see above)")
    args = ap.parse_args(argv)
    from mocapd.daemon.config import FittingConfig

    kps, cams = detections(args.out, args.frames)
    offsets = args.offset or list(range(1, args.step))
    cols = ["sets", "mean", "median", "p90", "fast_mean", "fast_p90"] + ([] if args.replay else ["px_mean", "px_p90"])
    head = ["rig", "late views", "fusion", "four-view sets" if args.replay else "sets", "3D mean mm", "median",
            "p90", "wrists+ankles mean", "p90"] + ([] if args.replay else ["late views' 2D px mean", "p90"])
    print(f"| {' | '.join(head)} |\n|{' --- |' * len(head)}")
    for off in offsets:
        r = run_replay(args.out, args.step, off) if args.replay else run(kps, cams, args.step, off,
                                                                          FittingConfig().min_conf)
        for key in ("plain", "aligned"):
            vals = [f"{r[key][c]:.0f}" if c == "sets" else f"{r[key][c]:.1f}" for c in cols]
            print(f"| {60 / args.step:g} fps | {LATE[0]}, {LATE[1]} +{1e3 * off / 60:.1f} ms | {key} | "
                  f"{' | '.join(vals)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
