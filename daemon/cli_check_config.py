"""``mocapd check-config FILE``: print "ok" or every problem with file:line: key: message.

It checks what :func:`~mocapd.daemon.config.load_config` checks (what ``mocapd run``
refuses at start-up: fields, rules across keys, the files the config names, the
outputs' drivers) and what only ``mocapd run`` needs: at least one camera."""

from __future__ import annotations

import re
import sys

from mocapd.daemon.config import NO_CAMERAS, load_config
from mocapd.daemon.errors import ConfigError, format_problem


def add_arguments(p) -> None:
    p.add_argument("file", nargs="+", help="config TOML file(s) to validate")
    p.add_argument("--replay", action="store_true",
                   help="a config for `mocapd replay -c` (its inputs are the cameras): no [[cameras]] needed, "
                        "nor their files")


def main(args) -> int:
    bad = 0
    for f in args.file:
        try:
            load_config(f, check_files=True)  # as mocapd run loads it (cameras needed too)
        except ConfigError as e:
            probs = list(e.problems or [])
            if getattr(args, "replay", False):
                # replay replaces [[cameras]] by its inputs: none is needed and their files are
                # never opened; but replay -c validates the entries' keys, so those still count
                probs = [q for q in probs if not (q[2] == "cameras" or re.fullmatch(r"cameras\[\d+\]\.path", q[2]))]
                if e.problems and not probs:
                    print(f"{f}: ok (for mocapd replay -c)")
                    continue
            bad += 1
            for prob in probs:
                if prob[2] == "cameras" and prob[3] == NO_CAMERAS:
                    prob = (*prob[:3], f"{NO_CAMERAS} (a config for `mocapd replay -c`, whose inputs are "
                                       "its cameras: check it with --replay)")
                print(format_problem(*prob), file=sys.stderr)
            if not probs:
                print(str(e), file=sys.stderr)
            continue
        print(f"{f}: ok")
    return 1 if bad else 0
