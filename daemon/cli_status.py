"""``mocapd status``: a running daemon's metrics (its Prometheus endpoint) as a short table."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--config", "-c", metavar="FILE", default=None,
                   help="read host and port of the metrics endpoint from this config")
    p.add_argument("--url", default=None, help="metrics URL (default http://127.0.0.1:9478/metrics)")


def main(args) -> int:
    from mocapd.daemon.config import load_config
    from mocapd.daemon.metrics import format_status, scrape

    url = args.url
    if url is None:
        m = load_config(args.config).metrics if args.config else None
        host, port = (m.host, m.port) if m else ("127.0.0.1", 9478)
        url = f"http://{host}:{port}/metrics"
    print(format_status(scrape(url)))
    return 0
