"""End-to-end pipeline benchmark on the Pose2Sim demo clip (1, 2 and 4 views).

For each view count it runs the real pipeline twice:

- live: the clip looped at its recorded 60 fps through the dropping pipeline,
  as a camera would feed it: end-to-end latency (from when the frame was due on the
  clip's timeline → handed to the sinks, so a source that cannot decode the clip at its
  rate shows its lag) p50/p99, poses per second, frames dropped (the sources' late skips
  among them), the share of the due frames the sources delivered (below 100 %: they
  skipped frames past their time, undecoded, or fell behind) and of the fused sets that
  held every view;
- fast: every frame, with backpressure: throughput (frame sets per second).

The overhead beyond model inference is stated separately: per pose,
``e2e - (slowest view's ONNX inference time)``.

    .venv/bin/python bench/pipeline.py [--seconds 8] [--views 1 2 4]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `mocapd run` does (mocapd.daemon.cli)

import numpy as np  # noqa: E402

CONFIG = None  # --config: model / fitting / filter settings


def _cfg(videos, realtime: bool, loop: bool):
    from mocapd.daemon.config import load_config
    from mocapd.daemon.replay import replay_config

    cfg = replay_config(videos, load_config(CONFIG), realtime=realtime, outputs=False)
    return cfg.model_copy(update={"cameras": [c.model_copy(update={"loop": loop}) for c in cfg.cameras]})


def _calib(root, names):
    from mocapd.calibration.formats import import_qca, to_y_up

    cams = list(to_y_up(import_qca(root / "calibration" / "Calib.qca.txt")).values())
    return {n: cams[i].__class__(n, cams[i].K, cams[i].dist, cams[i].size_wh, cams[i].R, cams[i].t)
            for i, n in enumerate(names)} if len(names) > 1 else None


def _inference_ms(r) -> float:
    vals = [kp.timings_ms.get("inference", np.nan) for kp in r.keypoints.values() if kp is not None]
    return float(np.nanmax(vals)) if vals else float("nan")


def run(views: int, seconds: float) -> dict:
    from mocapd.daemon.datasets import pose2sim_demo, pose2sim_videos
    from mocapd.daemon.replay import run_replay

    root, vids = pose2sim_demo(), pose2sim_videos()[:views]
    out = {"views": views}
    # live: looped clip at 60 fps, stop after `seconds`
    cfg = _cfg(vids, realtime=True, loop=True)
    calib = _calib(root, [c.name for c in cfg.cameras])
    results = []
    from mocapd.daemon.pipeline import Pipeline

    pipe = Pipeline(cfg, lossless=False, data_time=True, calibration=calib, on_result=results.append)
    t0 = time.perf_counter()
    pipe.start()
    time.sleep(seconds)
    wall = time.perf_counter() - t0
    stats = pipe.stats()
    summ = pipe.metrics.summary()
    pipe.stop(5)
    pub = [r for r in results if r.e2e_ms is not None]
    e2e = np.array([r.e2e_ms for r in pub])
    inf = np.array([_inference_ms(r) for r in pub])
    fit = np.array([r.stages_ms.get("fitting", np.nan) for r in pub])
    perc = np.array([r.stages_ms.get("perception", np.nan) for r in pub])
    over = e2e - inf
    # what the daemon itself adds: waiting in the latest-value slots, fusion, filter, hand-overs
    rest = e2e - perc - fit
    frames_in = sum(c["frames"] for c in stats["cameras"].values())
    out.update(
        live_poses_per_s=len(e2e) / wall,
        live_e2e_p50=np.percentile(e2e, 50), live_e2e_p99=np.percentile(e2e, 99),
        live_inf_p50=np.nanpercentile(inf, 50), live_fit_p50=np.nanpercentile(fit, 50),
        live_over_p50=np.nanpercentile(over, 50), live_over_p99=np.nanpercentile(over, 99),
        live_rest_p50=np.nanpercentile(rest, 50), live_perc_p50=np.nanpercentile(perc, 50),
        live_frames_in=frames_in, live_drops=sum(stats["drops"].values()),
        # the share of the fused sets that held every view
        live_whole=stats["set_views"].get(views, 0) / max(1, sum(stats["set_views"].values())),
        live_read_frac=frames_in / (views * 60.0 * wall),
        perception_p50=summ.get("perception", {}).get("p50", np.nan),
    )
    # fast: every frame of one pass
    cfg = _cfg(vids, realtime=False, loop=False)
    run_ = run_replay(cfg, fast=True, calibration=calib)
    out.update(fast_sets=run_.frames, fast_sets_per_s=run_.frames / run_.wall_s,
               fast_e2e_p50=run_.summary["e2e"]["p50"], fast_e2e_p99=run_.summary["e2e"]["p99"])
    return out


class _NullDetector:
    """Fixed keypoints at no cost: what is left is the daemon's own work."""

    def __init__(self, cfg=None, with_mask=False):
        import numpy as np

        from mocapd.fitting.types import Keypoints2p5D

        self._kp = Keypoints2p5D
        self._uv = np.stack([np.linspace(300, 700, 26), np.linspace(300, 1600, 26)], axis=1)

    def process(self, frame):
        return self._kp(frame.camera, frame.timestamp_ns, self._uv, np.zeros(26), np.full(26, 0.9), seq=frame.seq)

    def reset(self):
        pass


class _NullFitter:
    body = None

    def fit(self, kp, cameras=None):
        from mocapd.fitting.types import BodyPose

        t = kp.xyz_m[kp.conf > 0].mean(axis=0)
        return BodyPose(kp.timestamp_ns, np.zeros((24, 3)), np.zeros(10), t, 1.0, np.tile(t, (24, 1)), kp.xyz_m,
                        frame=kp.frame)

    def reset(self):
        pass


def overhead(views: int, seconds: float) -> dict:
    """The live pipeline with zero-cost perception and fitting: decode, grouping,
    hand-overs, lifting/triangulation, filter and publish only."""
    from mocapd.daemon.datasets import pose2sim_demo, pose2sim_videos
    from mocapd.daemon.pipeline import Pipeline, default_components

    root, vids = pose2sim_demo(), pose2sim_videos()[:views]
    cfg = _cfg(vids, realtime=True, loop=True)
    comp = default_components()
    comp.make_detector = _NullDetector
    comp.make_fitter = lambda c: _NullFitter()
    results = []
    pipe = Pipeline(cfg, comp, data_time=True, calibration=_calib(root, [c.name for c in cfg.cameras]),
                    on_result=results.append)
    pipe.start()
    time.sleep(seconds)
    pipe.stop(5)
    e2e = np.array([r.e2e_ms for r in results if r.e2e_ms is not None])
    return {"views": views, "poses_per_s": len(e2e) / seconds, "p50": np.percentile(e2e, 50),
            "p99": np.percentile(e2e, 99)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="live run length per view count")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--config", default=None, help="config for model, fitting and filter (default: shipped)")
    a = ap.parse_args(argv)
    global CONFIG
    CONFIG = a.config
    import logging

    logging.basicConfig(level=logging.WARNING)
    rows = [run(v, a.seconds) for v in a.views]
    over = [overhead(v, min(a.seconds, 5.0)) for v in a.views]
    print(f"pipeline benchmark: Pose2Sim demo clip (1080x1920, 60 fps), {os.cpu_count()} CPU cores, "
          f"load average {os.getloadavg()[0]:.1f}")
    hdr = ("views", "live poses/s", "e2e p50 ms", "e2e p99 ms", "inference p50", "perception p50", "fit p50",
           "beyond inference p50", "beyond inference p99", "slots+fusion+filter p50", "frames in",
           "delivered/due", "dropped", "whole sets", "fast sets/s")
    print(" | ".join(hdr))
    for r in rows:
        print(" | ".join([
            f"{r['views']}", f"{r['live_poses_per_s']:.1f}", f"{r['live_e2e_p50']:.1f}", f"{r['live_e2e_p99']:.1f}",
            f"{r['live_inf_p50']:.1f}", f"{r['live_perc_p50']:.1f}", f"{r['live_fit_p50']:.1f}",
            f"{r['live_over_p50']:.1f}", f"{r['live_over_p99']:.1f}", f"{r['live_rest_p50']:.1f}",
            f"{r['live_frames_in']}", f"{100 * r['live_read_frac']:.0f} %", f"{r['live_drops']}",
            f"{100 * r['live_whole']:.0f} %", f"{r['fast_sets_per_s']:.1f}",
        ]))
    print("beyond inference = end-to-end latency minus the slowest view's ONNX inference, per pose;")
    print("slots+fusion+filter = e2e minus perception and fitting: waits in the latest-value slots and hand-overs")
    print("\nthe daemon alone (zero-cost perception and fitting; video decode, grouping, hand-overs, fusion, publish):")
    print("views | poses/s | e2e p50 ms | e2e p99 ms")
    for r in over:
        print(f"{r['views']} | {r['poses_per_s']:.1f} | {r['p50']:.2f} | {r['p99']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
