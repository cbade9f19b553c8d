"""``mocapd check-config FILE``: print "ok" or every problem with file:line: key: message.

It checks what :func:`~mocapd.daemon.config.load_config` checks (what ``mocapd run``
refuses at start-up: fields, rules across keys, the files the config names, the
outputs' drivers) and what only ``mocapd run`` needs: at least one camera."""

from __future__ import annotations

import sys

from mocapd.daemon.config import NO_CAMERAS, live_notes, load_config
from mocapd.daemon.errors import ConfigError, format_problem


def add_arguments(p) -> None:
    p.add_argument("file", nargs="+", help="config TOML file(s) to validate")
    p.add_argument("--replay", action="store_true",
                   help="a config for `mocapd replay -c` (its inputs are the cameras): no [[cameras]] needed, "
                        "nor their files")


def main(args) -> int:
    bad = 0
    replay = getattr(args, "replay", False)
    for f in args.file:
        try:
            # as mocapd run loads it (cameras needed too), or as replay -c does (--replay)
            cfg = load_config(f, check_files=True, own_cameras=not replay)
        except ConfigError as e:
            bad += 1
            for prob in e.problems or []:
                if prob[2] == "cameras" and prob[3] == NO_CAMERAS:
                    prob = (*prob[:3], f"{NO_CAMERAS} (a config for `mocapd replay -c`, whose inputs are "
                                       "its cameras: check it with --replay)")
                print(format_problem(*prob), file=sys.stderr)
            if not e.problems:
                print(str(e), file=sys.stderr)
            continue
        print(f"{f}: ok (for mocapd replay -c)" if replay else f"{f}: ok")
        from mocapd.drivers.outputs.hardware import budget_notes

        # valid, but not what a live rig wants; a rig that does not fit its link (replay drives it too)
        for note in ([] if replay else live_notes(cfg)) + budget_notes(cfg.outputs):
            print(f"{f}: note: {note}", file=sys.stderr)
    return 1 if bad else 0
