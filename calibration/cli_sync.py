"""``mocapd calibrate sync``: time offsets of cameras recorded without a shared clock.

    mocapd keypoints cam01.mp4 --out cam01.npz     # (each view's 2D keypoints, once)
    mocapd calibrate sync --calib calib.toml cam01.npz cam02.npz cam03.npz
    mocapd calibrate sync take.mcap                # a recording's own keypoints and calibration

Prints each camera's offset against the reference (the first, or ``--ref``), as the
``time_offset_ms`` its ``[[cameras]]`` entry takes (see :mod:`mocapd.calibration.sync`). Exit
status 1 when an offset could not be determined, naming the camera and why (the person hardly
moved, or the views share too few keypoints; fewer than ``MIN_FRAMES`` frames with the person in
both views; the best score at the last offset searched, ``--max-offset-s``); its line is then left
out of the TOML lines.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def add_parser(sub, number_arg) -> None:
    p = sub.add_parser("sync", help="time offsets of cameras recorded without a shared clock (from 2D keypoints)")
    p.add_argument("inputs", nargs="+", help="`mocapd keypoints` .npz files (one per camera) or one .mcap recording")
    p.add_argument("--calib", default=None, help="calibration (TOML or .qca.txt); default: the recording's")
    p.add_argument("--ref", default=None, help="the camera the others are timed against (default: the first)")
    p.add_argument("--max-offset-s", type=number_arg(), default=2.0, help="search offsets within this (seconds)")
    p.add_argument("--min-conf", type=number_arg(float, 0.0, 1.0, low_inclusive=True), default=0.5,
                   help="keypoints below this confidence are not used")


def _tracks(inputs: list[str]):
    """({camera: Track}, {camera: frame size}, the recording's calibration or None)."""
    from mocapd.calibration.sync import Track, track_of
    from mocapd.daemon.errors import ConfigError

    paths = [Path(p).expanduser() for p in inputs]
    for p in paths:
        if not p.is_file():
            raise ConfigError(f"{p}: no such file")
    if len(paths) == 1 and paths[0].suffix.lower() == ".mcap":
        from mocapd.drivers.recording import first_frame_sizes, read_recording

        rec = read_recording(paths[0], images=False)
        if not any(rec.keypoints.values()):
            raise ConfigError(f"{paths[0]}: no 2D keypoints in this recording (a `mocapd record` take holds frames "
                              f"only): `mocapd replay {paths[0]} --out-poses P.npz --out-recording KP.mcap` records "
                              "them, then give KP.mcap")
        tracks = {name: tr for name, kps in sorted(rec.keypoints.items()) if (tr := track_of(kps)) is not None}
        return tracks, first_frame_sizes(paths[0], list(tracks)), rec.calibration or None
    tracks, sizes = {}, {}
    for p in paths:
        if p.suffix.lower() != ".npz":
            raise ConfigError(f"{p}: not a `mocapd keypoints` .npz (or give exactly one .mcap)")
        with np.load(p, allow_pickle=False) as d:
            missing = [k for k in ("camera", "timestamps_ns", "kp2d", "conf", "size_wh") if k not in d]
            if missing:
                raise ConfigError(f"{p}: not a `mocapd keypoints` file (no {', '.join(missing)})")
            name = str(d["camera"])
            if name in tracks:
                raise ConfigError(f"{p}: camera {name!r} twice")
            uv = np.asarray(d["kp2d"], np.float64)
            tracks[name] = Track(np.asarray(d["timestamps_ns"], np.int64), uv, np.asarray(d["conf"], np.float64))
            sizes[name] = tuple(int(x) for x in d["size_wh"])
    return tracks, sizes, None


def _npz_camera(path: str) -> str | None:
    """The camera a `mocapd keypoints` .npz is of (read back to name it in an error)."""
    with np.load(Path(path).expanduser(), allow_pickle=False) as d:
        return str(d["camera"]) if "camera" in d else None


def main(args) -> int:
    from mocapd.calibration.formats import load_calibration
    from mocapd.calibration.sync import MIN_FRAMES, estimate_offset, pair_checks
    from mocapd.daemon.errors import ConfigError

    tracks, sizes, calib = _tracks(args.inputs)
    from_recording = Path(args.inputs[0]).suffix.lower() == ".mcap"
    if args.calib:
        calib = load_calibration(args.calib)
    if not calib:
        raise ConfigError("--calib: a calibration is needed (the views are compared through it)")
    names = list(tracks)
    if len(names) < 2:
        raise ConfigError(f"two cameras or more are needed (got {names or 'none'} with keypoints)")
    unknown = [n for n in names if n not in calib]
    if unknown:
        raise ConfigError(f"camera(s) {unknown} not in the calibration (it has {sorted(calib)})")
    ref = args.ref or names[0]
    if ref not in tracks:
        raise ConfigError(f"--ref {ref!r}: no keypoints of that camera (have {names})")
    cams = {}
    for n in names:
        try:
            cams[n] = calib[n].for_image_size(tuple(sizes[n])) if sizes.get(n) else calib[n]
        except ValueError as e:  # (a traceback before)
            src = args.inputs[0] if from_recording else next(
                p for p in args.inputs if _npz_camera(p) == n)
            raise ConfigError(f"{src}: {e} (calibration {args.calib or 'of the recording'})") from e
    # (a recording's stamps already carry its cameras' offsets: what is found is on top of them)
    recorded = " on top of any time_offset_ms it was recorded with" if from_recording else ""
    print(f"offsets against {ref} (add to each camera's frame times: [[cameras]] time_offset_ms{recorded})")
    # (±: the offset's standard error, how far it moves with a fifth of the frames left out;
    # span: how far apart the offsets scoring within NEAR_BEST of the best lie, 0: sharper than a frame)
    print(f"  {'camera':<12} {'offset ms':>10} {'± ms':>7} {'span ms':>8} {'residual px':>12} {'frames':>7}")
    bad, lines, good = [], [], {}
    for n in names:
        if n == ref:
            continue
        r = estimate_offset(cams[ref], tracks[ref], cams[n], tracks[n], max_offset_s=args.max_offset_s,
                            min_conf=args.min_conf)
        note = "" if r.reliable else "  not determined"
        print(f"  {n:<12} {r.offset_ms:>10.1f} {r.se_ms:>7.1f} {r.ambiguity_ms:>8.1f} {r.residual_px:>12.1f} "
              f"{r.frames:>7d}{note}")
        if r.reliable:
            lines.append(f"# [[cameras]] name = {n!r}\ntime_offset_ms = {r.offset_ms:.1f}")
            good[n] = r.offset_ms
        else:
            bad.append((n, r))
    checks = pair_checks(cams, tracks, good, max_offset_s=args.max_offset_s, min_conf=args.min_conf)
    if checks:
        # the offsets are relative: a pair not through the reference must agree with them
        print(f"\npairs timed directly, against their offsets through {ref} (ms)")
        for c in checks:
            print(f"  {c.a} -> {c.b}: {c.pair_ms:+.1f} (through {ref}: {c.through_ms:+.1f}, off by {c.off_ms:+.1f})")
        worst = max(abs(c.off_ms) for c in checks)
        period = float(np.median(np.diff(tracks[ref].t_ns))) / 1e6
        print(f"  the pairs agree within {worst:.1f} ms ({worst / period:.1f} frames of {ref})"
              + ("" if worst <= period else ": the offsets are good to about that, not to a millisecond"))
    if lines:
        print("\n" + "\n".join(lines))
    top = max(good.values(), default=0.0)
    if top > 0:
        # a live camera (v4l2, OAK) takes 0 or less: the same offsets, the latest-stamped at 0
        every = {ref: 0.0, **good}
        print(f"\n# for live cameras (0 or less), the same offsets from {max(every, key=every.get)}:")
        for n in [m for m in names if m in every]:  # (the inputs' order; no "-0.0" for the latest)
            print(f"# [[cameras]] name = {n!r}\ntime_offset_ms = {round(every[n] - top, 1) + 0.0:.1f}")
    if bad:
        print()
        for n, r in bad:  # (each with its own reason and what to do about it)
            if r.frames < MIN_FRAMES or not np.isfinite(r.offset_ms):
                todo = f"both {ref} and {n} must see the person"
            elif r.at_edge:
                todo = "a larger --max-offset-s searches further"
            else:
                todo = "record a longer take with clear movement"
            print(f"no offset for {n}: {r.problem}; {todo}")
        return 1
    return 0
