"""Perception benchmark: per-frame milliseconds of each step on the Pose2Sim demo clip.

Steps (wall time per frame, ONNX Runtime on ``--threads`` intra-op threads):
crop (one affine warp + normalisation), inference (BlazePose full, 256x256),
decode (landmarks, Halpe mapping), map back (to image pixels), mask (the person
mask warped back to 1080x1920, optional), lift (2.5D → metric camera space),
detect (the BlazePose detector; runs only on start and on loss, so its mean
over all frames is small; its per-run time is reported too).

    .venv/bin/python bench/perception.py [--views cam01 ...] [--threads 2] [--frames 100] [--no-mask]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

STEPS = ("crop", "inference", "decode", "map_back", "mask", "lift", "detect")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--views", nargs="*", default=["cam01"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=0, help="frames per view (0 = all)")
    ap.add_argument("--no-mask", action="store_true", help="skip warping the person mask back")
    args = ap.parse_args(argv)

    import cv2

    cv2.setNumThreads(args.threads)
    from mocapd.calibration.formats import import_qca
    from mocapd.daemon.config import ModelConfig
    from mocapd.daemon.datasets import pose2sim_demo
    from mocapd.daemon.errors import DatasetUnavailable
    from mocapd.drivers.cameras.cv2_capture import VideoReader
    from mocapd.drivers.frame import Frame
    from mocapd.fitting.detector import BlazePoseDetector
    from mocapd.fitting.lifting import lift, reference_bone_lengths
    from mocapd.fitting.perception import PersonKeypointDetector

    try:
        demo = pose2sim_demo()
    except DatasetUnavailable as e:
        print(f"demo footage not available: {e}", file=sys.stderr)
        return 1
    cams = import_qca(demo / "calibration" / "Calib.qca.txt")
    cfg = ModelConfig(intra_op_threads=args.threads, warmup_runs=3)
    reference_bone_lengths()  # loads the body model once, outside the timed lift of frame 0
    rows = {s: [] for s in STEPS}
    totals = []
    cpu = []
    n = found = 0
    for v in args.views:
        det = PersonKeypointDetector(cfg, with_mask=not args.no_mask)
        for i, _, img in VideoReader(demo / "videos" / f"{v}.mp4"):
            if args.frames and i >= args.frames:
                break
            t0 = time.perf_counter()
            c0 = time.process_time()
            kp = det.process(Frame(v, img, i, i))
            n += 1
            if kp is not None:
                k3 = lift(kp, cams[v], depth_unit=det.depth_unit)
                tt = (time.perf_counter() - t0) * 1e3
                cpu.append((time.process_time() - c0) * 1e3)
                found += 1
                for s in STEPS:
                    rows[s].append(k3.timings_ms.get(s, 0.0))
                totals.append(tt)
    # the detector on its own (it runs only on start / loss in the loop above)
    dcfg = det.spec.extra["detector"]
    d = BlazePoseDetector(det.spec.path.parent / dcfg["file"], dcfg, args.threads)
    with VideoReader(demo / "videos" / f"{args.views[0]}.mp4") as r:
        _, _, img = r.read()
    d.detect(img)
    dt = []
    for _ in range(20):
        t = time.perf_counter()
        d.detect(img)
        dt.append((time.perf_counter() - t) * 1e3)

    print(
        f"perception on {', '.join(args.views)}: {n} frames of 1080x1920, person in {found}; "
        f"ONNX Runtime {args.threads} intra-op threads, {os.cpu_count()} CPUs on the machine"
    )
    print()
    print("| step | mean ms | p50 ms | p95 ms |")
    print("| --- | ---: | ---: | ---: |")
    for s in STEPS:
        a = np.asarray(rows[s])
        if a.size:
            print(
                f"| {s} | {a.mean():.2f} | {np.percentile(a, 50):.2f} | {np.percentile(a, 95):.2f} |"
            )
    a = np.asarray(dt)
    print(
        f"| detect (one run) | {a.mean():.2f} | {np.percentile(a, 50):.2f} | {np.percentile(a, 95):.2f} |"
    )
    a = np.asarray(totals)
    print(
        f"| **frame total** | {a.mean():.2f} | {np.percentile(a, 50):.2f} | {np.percentile(a, 95):.2f} |"
    )
    c = np.asarray(cpu)
    print(
        f"| frame CPU time (all threads) | {c.mean():.2f} | {np.percentile(c, 50):.2f} | {np.percentile(c, 95):.2f} |"
    )
    print()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"throughput: {1000.0 / a.mean():.1f} frames/s per view on one stream (load average {load:.1f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
