"""``mocapd check-config FILE``: print "ok" or every problem with file:line: key: message.

It checks what :func:`~mocapd.daemon.config.load_config` checks (what ``mocapd run``
refuses at start-up: fields, rules across keys, the files the config names, the
outputs' drivers) and what only ``mocapd run`` needs: at least one camera."""

from __future__ import annotations

import sys

from mocapd.daemon.config import load_config
from mocapd.daemon.errors import ConfigError, format_problem


def add_arguments(p) -> None:
    p.add_argument("file", nargs="+", help="config TOML file(s) to validate")


def main(args) -> int:
    bad = 0
    for f in args.file:
        try:
            load_config(f, check_files=True)  # as mocapd run loads it (cameras needed too)
        except ConfigError as e:
            bad += 1
            if e.problems:
                for prob in e.problems:
                    print(format_problem(*prob), file=sys.stderr)
            else:
                print(str(e), file=sys.stderr)
            continue
        print(f"{f}: ok")
    return 1 if bad else 0
