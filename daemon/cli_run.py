"""``mocapd run --config FILE``: the capture daemon in the foreground (see mocapd.daemon.service)."""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--config", "-c", metavar="FILE", default=None,
                   help="config TOML (default: the shipped config/default.toml)")


def main(args) -> int:
    from mocapd.daemon.service import Service, setup_service_logging

    setup_service_logging("info", getattr(args, "verbose", False))
    return Service(args.config).run()
