"""Held-out-view accuracy of the live path by camera subset, on the Pose2Sim demo.

    python bench/views.py                          # every pair and triple of the demo's 4 views
    python bench/views.py --sets cam01,cam02 cam02,cam04 --frames 100

For each subset, ``mocapd demo --views SUBSET`` (every frame, the shipped config and model)
gives the poses; every view left out of the subset scores them against its own 2D keypoints
(perception over that view alone, ``mocapd demo --views camXX``; confidence > 0.5, same
timestamps): mean and median pixel distance of the fitted body's keypoints, each frame's body
of its own shape (the poses file's ``betas_per_frame``; a file without it: the last pose's). The swaps the
fusion undid (per camera and left/right group) come from the demo's summary. Recordings are
cached in ``out/bench_views/`` (delete it after changing the pipeline). A pair that includes
cam02, the view that labels the legs and arms the other way round on frames 33-70, is where
the two-view swap check matters (docs/architecture.md, "Two-view swaps").
"""

from __future__ import annotations

import argparse
import itertools
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from anerf import DEMO_VIEWS, HeldOutView, _stats  # noqa: E402


def run_subset(views: list[str], folder: Path, frames: int, sync: bool = False) -> tuple[Path, str]:
    """(the folder of ``mocapd demo --views VIEWS``: poses.npz, demo.mcap; its "swaps undone"
    summary row), cached."""
    poses, log = folder / "poses.npz", folder / "summary.txt"
    if not (poses.exists() and log.exists() and (folder / "demo.mcap").exists()):
        r = subprocess.run([sys.executable, "-m", "mocapd.daemon.cli", "demo", "--views", ",".join(views), "--out",
                            str(folder), "--no-preview", "--no-video", "--max-frames", str(frames)]
                           + (["--sync" if sync else "--no-sync"] if len(views) > 1 else []),
                           check=True, capture_output=True, text=True)  # fmt: skip
        log.write_text(r.stdout)
    m = re.search(r"^\s*swaps undone\s+(.*)$", log.read_text(), re.M)
    return folder, m.group(1).strip() if m else "-"


def score(body, poses: Path, held: HeldOutView) -> dict:
    d = np.load(poses)
    ok = np.isfinite(d["poses"]).all(1)
    T = int(ok.sum())
    betas = np.broadcast_to(d["betas"], (T, d["betas"].size))
    if "betas_per_frame" in d.files:  # each frame's own shape (a streaming fit settles it): the
        rows = d["betas_per_frame"][ok]  # last pose's `betas` for a row without one
        betas = np.where(np.isfinite(rows).all(1, keepdims=True), rows, betas)
    e = held.errors(body, d["timestamps_ns"][ok], d["poses"][ok], betas, d["trans"][ok], d["scale"][ok])
    return _stats(e)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="*", help="camera subsets, each comma-separated (default: every pair and triple)")
    ap.add_argument("--frames", type=int, default=100, help="frame sets per run (the demo has 100)")
    ap.add_argument("--out", type=Path, default=Path("out/bench_views"))
    ap.add_argument("--sync", action="store_true",
                    help="also with the views' time offsets found from the person (mocapd demo --sync)")
    args = ap.parse_args(argv)
    from mocapd.fitting import load_body_model

    sets = [s.split(",") for s in args.sets] if args.sets else [
        list(c) for k in (2, 3) for c in itertools.combinations(DEMO_VIEWS, k)]
    for s in sets:
        if len(s) < 2 or set(s) - set(DEMO_VIEWS) or len(set(s)) != len(s):
            ap.error(f"--sets: {','.join(s)}: two or more distinct views of {', '.join(DEMO_VIEWS)}")
    body = load_body_model("open")
    held = {}
    print(f"Pose2Sim demo, {args.frames} frames, every frame; held-out views scored on their own 2D keypoints "
          f"(conf > 0.5), px\n")  # fmt: skip
    off = {}
    if args.sync:  # every view's offset against cam01, from the four views (mocapd demo --sync's rows)
        folder, _ = run_subset(list(DEMO_VIEWS), args.out / "all_sync", args.frames, sync=True)
        text = (folder / "summary.txt").read_text()
        off = {v: 0.0 if v == DEMO_VIEWS[0] else float(re.search(rf"^\s*{v} time offset\s+([-+][0-9.]+) ms",
                                                                  text, re.M).group(1)) for v in DEMO_VIEWS}
        print("views' time offsets against cam01 (4 views): " + ", ".join(f"{v} {o:+.1f} ms" for v, o in off.items()))
        print("(with them, a held-out view is scored at the poses' instant: its keypoints shifted by its offset "
              "against the subset's first view, between its frames)\n")
    print(f"| {'views':<23} | {'held out':<8} | {'mean':>6} | {'median':>6} | {'n':>5} | swaps undone")
    print(f"|{'-' * 25}|{'-' * 10}|{'-' * 8}|{'-' * 8}|{'-' * 7}|{'-' * 14}")
    for s in sets:
        for sync in (False, True) if args.sync else (False,):
            folder, swaps = run_subset(s, args.out / ("_".join(s) + ("_sync" if sync else "")), args.frames, sync)
            label = "+".join(s) + (" sync" if sync else "")
            for v in (v for v in DEMO_VIEWS if v not in s):
                key = (v, off.get(v, 0.0) - off.get(s[0], 0.0))
                if key not in held:
                    rec = run_subset([v], args.out / f"alone_{v}", args.frames)[0] / "demo.mcap"
                    held[key] = HeldOutView(rec, v, offset_ms=key[1])
                r = score(body, folder / "poses.npz", held[key])
                print(f"| {label:<23} | {v:<8} | {r['mean']:6.1f} | {r['median']:6.1f} | {r['n']:5d} | {swaps}")
                swaps = ""
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
