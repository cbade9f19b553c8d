"""``mocapd refine``: A-NeRF refinement of recordings.

    mocapd refine RECORDING [--out DIR]   one job in the foreground (resumes DIR's checkpoint)
    mocapd refine submit RECORDING        queue a recording for the background worker
    mocapd refine worker [--once]         the background worker (low priority, one job at a time)
    mocapd refine status                  the queue and the worker's progress
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ACTIONS = ("worker", "submit", "status")


def add_arguments(p) -> None:
    p.add_argument("target", metavar="RECORDING|worker|submit|status",
                   help="a recording (.mcap) or saved scene (.npz) to refine now, or an action")
    p.add_argument("recording", nargs="?", help="submit: the recording to queue")
    p.add_argument("--config", "-c", metavar="FILE", default=None, help="config file ([refine] section)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="foreground: output folder (default <recording stem>.refine/ beside it)")
    p.add_argument("--preset", choices=("cpu", "gpu"), default=None, help="override refine.preset")
    p.add_argument("--iters", type=int, default=None, help="override the iteration count")
    p.add_argument("--device", default=None, help='torch device ("cpu", "cuda"; default refine.device)')
    p.add_argument("--max-side", type=int, default=None, help="working image size (longer side, pixels)")
    p.add_argument("--once", action="store_true", help="worker: stop when the queue is empty")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _cfg(args):
    from mocapd.daemon.config import load_config

    cfg = load_config(args.config)
    r = cfg.refine
    upd = {}
    if args.preset:
        upd["preset"] = args.preset
    if args.iters:
        upd["iters"] = args.iters
    if args.device:
        upd["device"] = args.device
    if args.max_side:
        upd["max_side"] = args.max_side
    r = r.model_copy(update=upd) if upd else r
    qd = cfg.resolve_path(r.queue_dir) if args.config else Path(r.queue_dir)
    return r.model_copy(update={"queue_dir": str(qd)})


def main(args) -> int:
    from mocapd.daemon.refine_queue import RefineQueue, RefineWorker, status_lines

    cfg = _cfg(args)
    if args.target == "status":
        lines = status_lines(cfg.queue_dir)
        q = RefineQueue(cfg.queue_dir)
        if not any(x.startswith("refine: worker") for x in lines):
            lines.insert(0, f"refine: no worker has run on {cfg.queue_dir}")
        print("\n".join(lines))
        for j in q.jobs():
            print(f"  {j.state:<8} {j.id}  {j.input}")
        return 0
    if args.target == "submit":
        if not args.recording:
            print("mocapd refine submit: which recording?", file=sys.stderr)
            return 2
        job = RefineQueue(cfg.queue_dir).submit(args.recording)
        print(job.id)
        return 0
    if args.target == "worker":
        w = RefineWorker(cfg)
        import signal

        def stop(*_):
            w.stop.set()

        old = signal.signal(signal.SIGTERM, stop)
        try:
            n = w.run(once=args.once)
        finally:
            signal.signal(signal.SIGTERM, old)
        print(f"refine worker: {n} job(s)")
        return 0
    # foreground job
    from mocapd.fitting.anerf.job import run_job

    src = Path(args.target)
    if not src.exists():
        from mocapd.daemon.errors import RecordingError

        raise RecordingError(f"{src}: no such recording")
    out = Path(args.out) if args.out else src.with_name(src.name.split(".")[0] + ".refine")
    res = run_job(src, out, cfg, show_progress=not args.no_progress)
    print(json.dumps(res, indent=2))
    return 0
