"""``mocapd status``: a running daemon's metrics (its Prometheus endpoint) as a short table,
plus the background refinement worker's state when its queue folder has one."""

from __future__ import annotations

import sys
from pathlib import Path

from mocapd.daemon.control import METRICS_URL_NAME


def add_arguments(p) -> None:
    p.add_argument("--config", "-c", metavar="FILE", default=None,
                   help="read the metrics endpoint and the refine queue folder from this config")
    p.add_argument("--url", default=None, help="metrics URL (default http://127.0.0.1:9478/metrics)")


def _written_endpoint(path, default: tuple[str, int]) -> tuple[str, int]:
    """``[metrics] host`` and ``port`` as the file writes them, where it can be read as TOML
    and they are a string and a port (0: any free port, which the daemon notes beside its
    control socket); else ``default``'s."""
    import tomllib

    try:
        with open(path, "rb") as f:
            m = tomllib.load(f).get("metrics", {})
    except (OSError, tomllib.TOMLDecodeError):
        return default
    if not isinstance(m, dict):
        return default
    host = m.get("host") if isinstance(m.get("host"), str) and m.get("host") else default[0]
    port = m.get("port")
    ok = isinstance(port, int) and not isinstance(port, bool) and 0 <= port < 65536
    return host, port if ok else default[1]


def _noted_url() -> str | None:
    """The metrics address a running daemon noted beside its control socket (the folders a
    client looks in, as `mocapd estop` does), or None."""
    from mocapd.daemon.control import client_socket_paths

    for sock in client_socket_paths():
        try:
            url = (sock.parent / METRICS_URL_NAME).read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError):
            continue
        if url.startswith("http://"):
            return url
    return None


def main(args) -> int:
    from mocapd.daemon.config import load_config
    from mocapd.daemon.errors import ConfigError, MocapError, format_problem
    from mocapd.daemon.metrics import format_status, scrape

    cfg, endpoint = None, ("127.0.0.1", 9478)
    if args.config:
        try:
            cfg = load_config(args.config)
            endpoint = (cfg.metrics.host, cfg.metrics.port)
        except ConfigError as e:
            # a config edited since the daemon started (whose reload it refused: it runs the old
            # one) still names where its metrics are; the rest of the file is not needed here
            if not Path(args.config).is_file():
                raise
            endpoint = _written_endpoint(args.config, endpoint)
            first = format_problem(*e.problems[0]) if e.problems else (str(e).splitlines() or [""])[0]
            where = " (any free port: the address the daemon noted)" if endpoint[1] == 0 else ""
            print(f"mocapd status: {args.config} is not valid ({first}); reading the daemon at its [metrics] "
                  f"{endpoint[0]}:{endpoint[1]} as written{where}", file=sys.stderr)
    url = args.url
    if url is None and endpoint[1] == 0:  # any free port: the daemon notes where it listens
        url = _noted_url()
        if url is None:
            print("mocapd status: the config's [metrics] port is 0 (any free port) and no running daemon here "
                  f"noted its address ({METRICS_URL_NAME} beside its control socket): give --url URL "
                  "(the daemon's log says \"metrics on URL\")", file=sys.stderr)
            return 2
    if url is None:
        url = f"http://{endpoint[0]}:{endpoint[1]}/metrics"
    rc = 0
    try:
        print(format_status(scrape(url)))
    except MocapError as e:
        # without -c and --url only the default port was tried: a daemon whose config sets
        # another [metrics] port is reached with that config
        hint = ("" if args.config or args.url is not None else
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
