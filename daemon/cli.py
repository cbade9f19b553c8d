"""The ``mocapd`` command. Every verb is registered here, in one place.

A verb is a module with ``add_arguments(parser)`` and ``main(args) -> int``;
it is imported only when that verb runs (or its --help is asked for), so a
webcam machine never imports depthai, torch or the browser test kit.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# numpy's BLAS works on the per-frame fit's tiny matrices: extra BLAS threads only add
# hand-over cost, and while perception keeps the other cores busy a 130x86 J^T J took
# 5 ms instead of 20 us (measured on the demo). The daemon parallelises across its stage
# threads instead; ONNX Runtime and torch keep their own thread settings. Set before
# anything imports numpy; an explicit setting in the environment wins.
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# verb -> (module, one-line help)
VERBS: dict[str, tuple[str, str]] = {
    "run": ("mocapd.daemon.cli_run", "run the capture daemon in the foreground"),
    "replay": ("mocapd.daemon.cli_replay", "replay videos or an MCAP recording through the pipeline"),
    "record": ("mocapd.daemon.cli_record", "record cameras to MCAP without fitting"),
    "demo": ("mocapd.daemon.cli_demo", "run the full pipeline on the Pose2Sim demo footage"),
    "calibrate": ("mocapd.calibration.cli", "camera intrinsics, extrinsics and calibration files"),
    "fit": ("mocapd.fitting.cli_fit", "fit SMPL poses to 3D keypoints (npz in, npz out)"),
    "keypoints": ("mocapd.fitting.cli_keypoints", "detect 2D/3D keypoints in a video or image folder"),
    "refine": ("mocapd.daemon.cli_refine", "A-NeRF refinement of a recording (one job, or the worker)"),
    "bench": ("mocapd.daemon.cli_bench", "run the benchmarks in bench/ and print their tables"),
    "status": ("mocapd.daemon.cli_status", "print a running daemon's metrics as a table"),
    "check-config": ("mocapd.daemon.cli_check_config", "validate a config file"),
    "warm": ("mocapd.daemon.cli_warm", "compile the fitting kernels into numba's disk cache (once per install)"),
    "estop": ("mocapd.daemon.cli_estop", "latch (or clear) the emergency stop of the running daemon and replays"),
    "person": ("mocapd.daemon.cli_person", "whom a running daemon follows (several people in view); --next, --reacquire"),
    "recover": ("mocapd.daemon.cli_recover", "write the npz of an AMASS take a crash interrupted"),
}


def _load(verb: str):
    mod, _ = VERBS[verb]
    return importlib.import_module(mod)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mocapd",
        description="Realtime markerless motion capture: cameras -> keypoints -> SMPL -> robots and avatars.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="verb", metavar="VERB")
    for verb, (_, helptext) in VERBS.items():
        sp = sub.add_parser(verb, help=helptext, description=helptext)
        if verb == only:
            _load(verb).add_arguments(sp)
    return p


def setup_logging(verbose: bool = False, level: str = "info") -> None:
    """journald-friendly: one line per record, no timestamps (journald adds them), on the
    stderr of the moment (:mod:`mocapd.daemon.logsetup`: called again, it replaces its
    handler, and leaves other handlers alone)."""
    from mocapd.daemon import logsetup

    lvl = logging.DEBUG if verbose else getattr(logging, level.upper(), logging.INFO)
    logsetup.install(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.getLogger().setLevel(lvl)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    verb = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(verb if verb in VERBS else None)
    args = parser.parse_args(argv)
    if not args.verb:
        parser.print_help()
        return 2
    from mocapd.daemon import logsetup
    from mocapd.daemon.errors import MocapError

    level = logging.getLogger().level
    setup_logging(args.verbose)
    try:
        return int(_load(args.verb).main(args) or 0)
    except MocapError as e:
        msg = f"mocapd {args.verb}: error: {e}"
        if os.environ.get("JOURNAL_STREAM"):  # under systemd: filed at error, as the log lines are
            msg = "\n".join(f"<3>{line}" for line in msg.splitlines())
        print(msg, file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `mocapd status | head`: the reader left; no traceback
        _quiet_stdout()
        return 141  # 128 + SIGPIPE, as a shell reports it
    finally:  # the root logger as it was (a caller in this process, a test, keeps its own)
        logsetup.uninstall()
        logging.getLogger().setLevel(level)


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's own flush at exit does not
    raise again into a closed pipe (Python's documented recipe for SIGPIPE)."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
