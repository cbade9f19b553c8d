"""``mocapd status``: a running daemon's metrics (its Prometheus endpoint) as a short table,
plus the background refinement worker's state when its queue folder has one."""

from __future__ import annotations

import sys


def add_arguments(p) -> None:
    p.add_argument("--config", "-c", metavar="FILE", default=None,
                   help="read the metrics endpoint and the refine queue folder from this config")
    p.add_argument("--url", default=None, help="metrics URL (default http://127.0.0.1:9478/metrics)")


def main(args) -> int:
    from mocapd.daemon.config import load_config
    from mocapd.daemon.errors import MocapError
    from mocapd.daemon.metrics import format_status, scrape

    cfg = load_config(args.config) if args.config else None
    url = args.url
    if url is None:
        host, port = (cfg.metrics.host, cfg.metrics.port) if cfg else ("127.0.0.1", 9478)
        url = f"http://{host}:{port}/metrics"
    rc = 0
    try:
        print(format_status(scrape(url)))
    except MocapError as e:
        # without -c and --url only the default port was tried: a daemon whose config sets
        # another [metrics] port is reached with that config
        hint = ("" if cfg is not None or args.url is not None else
                " (the default metrics port; a daemon with another config: mocapd status -c CONFIG, "
                "or --url URL)")  # fmt: skip
        print(f"mocapd status: {e}{hint}", file=sys.stderr)
        rc = 2
    if cfg is not None:
        try:
            from mocapd.daemon.refine_queue import status_lines

            for line in status_lines(cfg.resolve_path(cfg.refine.queue_dir)):
                print(line)
        except ImportError:
            pass
    return rc
