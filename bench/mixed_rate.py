"""Cameras at different rates, on real footage: the sets with one calibrated view lifted from
that view alone, or placed on its rays at the last triangulated set's depth (``Pipeline._one_view``,
``calibration.triangulate.one_view``).

    python bench/mixed_rate.py              # cam01 at 60 fps, cam02 and cam04 at 30 fps
    python bench/mixed_rate.py --step 4     # ... at 15 fps

From the Pose2Sim demo's views (cam03, which runs ~3 frames behind in the footage, left out)
two MCAPs are written: every frame of cam01, cam02 and cam04 (the reference), and the same with
cam02 and cam04 taking only every ``step``-th frame. Each is replayed losslessly through the
pipeline (the shipped config and model, in this process), the mixed one twice: with the one-view
placement and with it off (``Components.one_view = None``: lifted, as before it). Compared at the
same instants, by the number of views in the mixed rig's set: the fused 3D keypoints and the
published body's keypoints against the reference's, and the published keypoints' acceleration
(how much the pose shakes; the reference's for comparison). Cached in ``out/bench_mixed_rate/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

VIEWS = ("cam01", "cam02", "cam04")
SLOW = ("cam02", "cam04")


def recording(out: Path, step: int) -> Path:
    import cv2

    from mocapd.calibration.formats import import_qca, to_y_up
    from mocapd.daemon.datasets import pose2sim_demo, pose2sim_videos
    from mocapd.drivers.frame import Frame
    from mocapd.drivers.recording import McapRecorder

    path = out / f"rig_{step}.mcap"
    if path.exists():
        return path
    videos = {v.stem: v for v in pose2sim_videos()}
    qca = pose2sim_demo() / "calibration" / "Calib.qca.txt"
    calib = dict(zip(sorted(videos), to_y_up(import_qca(qca)).values(), strict=True))
    t0, period = 10_000_000_000, 1e9 / 60
    out.mkdir(parents=True, exist_ok=True)
    with McapRecorder(path) as rec:
        rec.write_calibration({n: dataclasses.replace(calib[n], name=n) for n in VIEWS}, t0)
        for name in VIEWS:
            cap, i = cv2.VideoCapture(str(videos[name])), 0
            every = step if name in SLOW else 1
            while True:
                ok, img = cap.read()
                if not ok:
                    break
                if i % every == 0:
                    rec.write_frame(Frame(name, img, t0 + int(round(i * period)), seq=i // every))
                i += 1
            cap.release()
    return path


def replay(rec: Path, one_view: bool, frames: int) -> dict:
    """{set time from the first: (fused Keypoints3D, body keypoints (26, 3) or None)}."""
    from mocapd.daemon.pipeline import default_components
    from mocapd.daemon.replay import mcap_calibration, replay_config, run_replay
    from mocapd.fitting import load_body_model

    comp = default_components()
    if not one_view:
        comp.one_view = None
    cfg = replay_config([rec], outputs=False)
    run = run_replay(cfg, fast=True, calibration=mcap_calibration(rec), components=comp, max_frames=frames)
    body = load_body_model(cfg.fitting.body)
    t0 = run.results[0].timestamp_ns
    out = {}
    for r in run.results:
        kp = None
        if r.pose is not None:
            kp = body.keypoints(r.pose.pose_aa.reshape(1, 72), r.pose.betas, r.pose.trans_m[None], r.pose.scale)[0]
        out[r.timestamp_ns - t0] = (r.kp3d, kp)
    return out, run.stats


def _stats(e) -> str:
    e = np.concatenate(e) * 1e3
    return f"{e.mean():.1f} | {np.median(e):.1f} | {np.percentile(e, 90):.1f}"


def _shake(res: dict) -> float:
    K = np.array([kp for _, (_, kp) in sorted(res.items()) if kp is not None])
    return float(np.linalg.norm(K[2:] - 2 * K[1:-1] + K[:-2], axis=2).mean() * 1e3)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--step", type=int, default=2, help="cam02 and cam04 take every step-th frame (2: 30 fps)")
    ap.add_argument("--frames", type=int, default=100, help="frame sets (the demo has 100 frames)")
    ap.add_argument("--out", type=Path, default=Path("out/bench_mixed_rate"))
    args = ap.parse_args(argv)
    ref, _ = replay(recording(args.out, 1), True, args.frames)  # (every set has three views: nothing alone)
    mixed = recording(args.out, args.step)
    print(f"cam01 at 60 fps, {', '.join(SLOW)} at {60 / args.step:g} fps; against all three at 60 fps; "
          f"reference's published keypoints' acceleration {_shake(ref):.1f} mm/frame²\n")
    print("| one-view sets | views in the set | sets | fused 3D mean mm | median | p90 | "
          "published body mean mm | median | p90 | acceleration mm/frame² |")
    print("|" + " --- |" * 10)
    for on in (False, True):
        res, st = replay(mixed, on, args.frames)
        by: dict[int, tuple[list, list]] = {}
        for t, (k, kp) in res.items():
            if t not in ref or k is None or ref[t][0] is None:
                continue
            r, rkp = ref[t]
            ok = (k.conf > 0) & (r.conf > 0)
            d3, db = by.setdefault(len(k.cameras or ()), ([], []))
            d3.append(np.linalg.norm(k.xyz_m - r.xyz_m, axis=1)[ok])
            if kp is not None and rkp is not None:
                db.append(np.linalg.norm(kp - rkp, axis=1))
        for n, (d3, db) in sorted(by.items()):
            print(f"| {'on their rays' if on else 'lifted'} | {n} | {len(d3)} | {_stats(d3)} | {_stats(db)} | "
                  f"{_shake(res):.1f} |")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    raise SystemExit(main())
