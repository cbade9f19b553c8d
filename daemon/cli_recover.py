"""``mocapd recover FILE.npz.partial ...``: the npz of an AMASS take a crash interrupted.

An AMASS sink writes its take to a journal beside the npz as it comes (see
:mod:`mocapd.drivers.outputs.amass`); after a SIGKILL or a power loss the journal is
left. The next sink on the same path recovers it by itself; this verb does it now, or
for a path no sink uses any more. Each npz goes beside its journal (the take's own
name when that is free, else the next take number); the journal is removed once the npz
is on disk. Exit status 0 when every file was recovered, 1 when one is still being
written (locked by a running sink) or held no frame, 2 on an error (named).
"""

from __future__ import annotations

from pathlib import Path


def add_arguments(p) -> None:
    p.add_argument("journals", nargs="+", type=Path, metavar="FILE.npz.partial",
                   help="journal(s) an interrupted AMASS take left")  # fmt: skip


def main(args) -> int:
    from mocapd.drivers.outputs.amass import recover

    rc = 0
    for j in args.journals:
        dest = recover(j)
        if dest is None:
            print(f"{j}: not recovered (still being written by a running sink, or no frame in it)")
            rc = 1
        else:
            print(f"{j} -> {dest}")
    return rc
