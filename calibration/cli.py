"""``mocapd calibrate``: intrinsics, extrinsics, Qualisys import, show a calibration file.

    mocapd calibrate intrinsics IMAGES... --board checkerboard --corners 4x7 --square-mm 60 --out calib.toml
    mocapd calibrate extrinsics --intrinsics calib.toml --camera cam01 DIR_OR_VIDEO --camera cam02 ... --out calib.toml
    mocapd calibrate import-qca Calib.qca.txt --out calib.toml
    mocapd calibrate show calib.toml
    mocapd calibrate board --board charuco --corners 6x4 --square-mm 40 --out board.png
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def _board_args(p) -> None:
    p.add_argument("--board", choices=("checkerboard", "charuco"), default="checkerboard", help="target kind")
    p.add_argument("--corners", default="4x7", help="inner corners, COLSxROWS (ChArUco: squares minus one)")
    p.add_argument("--square-mm", type=float, default=60.0, help="square side in millimetres")
    p.add_argument("--marker-mm", type=float, default=None, help="ChArUco marker side (default 0.75 square)")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="ChArUco ArUco dictionary")
    p.add_argument("--every-s", type=float, default=0.5, help="videos: sample a frame this often (seconds)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="calib_cmd", metavar="COMMAND")
    pi = sub.add_parser("intrinsics", help="one camera's intrinsics from board images or a video")
    pi.add_argument("images", nargs="+", help="image files, folders or videos of the board")
    _board_args(pi)
    pi.add_argument("--name", default=None, help="camera name (default: the first image's folder name)")
    pi.add_argument("--k3", action="store_true", help="also fit the k3 radial term")
    pi.add_argument("--png", default=None, help="detections contact sheet (default: beside --out)")
    pi.add_argument("--out", required=True, help="calibration TOML; an existing file keeps its other cameras")

    pe = sub.add_parser("extrinsics", help="poses of several cameras from synchronised board views")
    pe.add_argument("--intrinsics", required=True, help="calibration TOML or .qca.txt with every camera's intrinsics")
    pe.add_argument("--camera", nargs="+", action="append", required=True, metavar=("NAME", "SOURCE"),
                    help="camera name and its images (sorted order = frame order), a folder or a video; repeat")
    _board_args(pe)
    pe.add_argument("--refine-intrinsics", action="store_true", help="let the bundle adjustment move K and dist")
    pe.add_argument("--out", required=True, help="calibration TOML to write")

    pq = sub.add_parser("import-qca", help="convert a Qualisys .qca.txt calibration to TOML")
    pq.add_argument("file")
    pq.add_argument("--binning", type=int, default=1, help="pixel binning factor (2 for 540p on a 1080p sensor)")
    pq.add_argument("--y-up", action="store_true", help="re-express the z-up Qualisys world with y up")
    pq.add_argument("--out", required=True)

    pb = sub.add_parser("board", help="write a printable board image (PNG)")
    _board_args(pb)
    pb.add_argument("--px-per-square", type=int, default=200, help="resolution of the image")
    pb.add_argument("--out", required=True, help="PNG to write")

    ps = sub.add_parser("show", help="print a calibration file (TOML or .qca.txt)")
    ps.add_argument("file")
    ps.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(_calib_parser=p)


def main(args) -> int:
    cmd = getattr(args, "calib_cmd", None)
    if cmd is None:
        args._calib_parser.print_help()
        return 2
    return {"intrinsics": _intrinsics, "extrinsics": _extrinsics, "import-qca": _import_qca, "board": _board_png,
            "show": _show}[cmd](args)


def _board_png(args) -> int:
    import cv2

    board = _board(args)
    img = board.render(px_per_square=args.px_per_square, margin_px=args.px_per_square // 2)
    if not cv2.imwrite(args.out, img):
        from mocapd.calibration.intrinsics import CalibrationError

        raise CalibrationError(f"cannot write {args.out}")
    c, r = board.corners
    print(f"wrote {args.out}: {board.kind} {c + 1}x{r + 1} squares ({c}x{r} inner corners); print it so a "
          f"square measures {board.square_m * 1000:g} mm")
    return 0


def _board(args):
    from mocapd.calibration.intrinsics import Board

    try:
        return Board.parse(args.board, args.corners, args.square_mm, args.marker_mm, args.dictionary)
    except ValueError as e:
        from mocapd.daemon.errors import ConfigError

        raise ConfigError(str(e)) from e


def _merge_into(out: Path, cams: dict, metadata: dict) -> tuple[dict, dict]:
    """Existing cameras of ``out`` (if any) updated with ``cams``."""
    from mocapd.calibration.formats import read_calibration

    merged, meta = {}, {}
    if out.exists():
        merged, meta = read_calibration(out)
    merged.update(cams)
    meta.update(metadata)
    return merged, meta


def _intrinsics(args) -> int:
    from mocapd.calibration.formats import save_calibration
    from mocapd.calibration.intrinsics import calibrate_intrinsics

    board = _board(args)
    out = Path(args.out)
    first = Path(args.images[0])
    folder = first.name if first.is_dir() else first.parent.name
    m = re.search(r"cam[_-]?\d+", folder, re.IGNORECASE)
    name = args.name or (m.group(0) if m else folder) or "cam"
    png = Path(args.png) if args.png else out.with_name(f"{out.stem}_{name}_detections.png")
    res = calibrate_intrinsics(args.images, board, name=name, progress=not args.no_progress, k3=args.k3,
                               png=png, every_s=args.every_s)
    cams, meta = _merge_into(out, {}, {})
    old = cams.get(name)
    cam = res.camera if old is None else res.camera.with_pose(old.R, old.t)
    cams[name] = cam
    meta[f"intrinsics_rms_px_{name}"] = round(res.rms_px, 4)
    save_calibration(cams, out, meta)
    print(res.summary())
    print(f"wrote {out} ({len(cams)} cameras) and {png}")
    return 0


def _extrinsics(args) -> int:
    from mocapd.calibration.extrinsics import calibrate_extrinsics, detect_views
    from mocapd.calibration.formats import load_calibration, save_calibration
    from mocapd.daemon.errors import ConfigError

    board = _board(args)
    intr = load_calibration(args.intrinsics)
    sources = {}
    for spec in args.camera:
        if len(spec) < 2:
            raise ConfigError(f"--camera {spec[0]}: give the camera's images, folder or video after its name")
        if spec[0] not in intr:
            raise ConfigError(f"--camera {spec[0]}: not in {args.intrinsics} (has {sorted(intr)})")
        sources[spec[0]] = spec[1:]
    dets = detect_views(board, sources, progress=not args.no_progress, every_s=args.every_s)
    for n, d in dets.items():
        log.info("%s: board in %d views", n, len(d))
    res = calibrate_extrinsics(board, {n: intr[n] for n in sources}, dets,
                               refine_intrinsics=args.refine_intrinsics)
    out = Path(args.out)
    cams = dict(intr)
    cams.update(res.cameras)
    save_calibration(cams, out, {"adjusted": True, "error": round(res.rms_px, 4),
                                 "world": "board at frame " + str(res.reference_frame)})
    print(res.summary())
    print(f"wrote {out}")
    return 0


def _import_qca(args) -> int:
    from mocapd.calibration.formats import import_qca, save_calibration, to_y_up

    cams = import_qca(args.file, binning_factor=args.binning)
    if args.y_up:
        cams = to_y_up(cams)
    save_calibration(cams, args.out, {"source": f"qualisys {Path(args.file).name}",
                                      "world_up": "y" if args.y_up else "z"})
    print(f"wrote {args.out}: {len(cams)} cameras ({', '.join(cams)})")
    return 0


def describe(cams: dict, meta: dict | None = None) -> dict:
    """Plain-data description of a calibration (what ``show --json`` prints)."""
    out = {"metadata": dict(meta or {}), "cameras": {}}
    centres = {}
    for n, c in cams.items():
        C = c.center_world
        centres[n] = C
        out["cameras"][n] = {
            "size_wh": list(c.size_wh),
            "fx": float(c.K[0, 0]), "fy": float(c.K[1, 1]), "cx": float(c.K[0, 2]), "cy": float(c.K[1, 2]),
            "hfov_deg": float(np.degrees(2 * np.arctan(0.5 * c.size_wh[0] / c.K[0, 0]))),
            "dist": [float(v) for v in c.dist],
            "centre_m": [float(v) for v in C],
            "view_dir": [float(v) for v in c.R[2]],
        }
    names = list(cams)
    out["baselines_m"] = {f"{a}-{b}": float(np.linalg.norm(centres[a] - centres[b]))
                          for i, a in enumerate(names) for b in names[i + 1:]}
    return out


def _show(args) -> int:
    from mocapd.calibration.formats import read_calibration

    cams, meta = read_calibration(args.file)
    d = describe(cams, meta)
    if args.json:
        print(json.dumps(d, indent=2))
        return 0
    print(f"{args.file}: {len(cams)} cameras")
    for n, c in d["cameras"].items():
        C, v = c["centre_m"], c["view_dir"]
        print(f"  {n}: {c['size_wh'][0]}x{c['size_wh'][1]}  f {c['fx']:.1f} {c['fy']:.1f}  "
              f"c {c['cx']:.1f} {c['cy']:.1f}  hfov {c['hfov_deg']:.1f}°")
        print(f"      dist {' '.join(f'{x:+.5f}' for x in c['dist'])}")
        print(f"      centre [{C[0]:+.3f} {C[1]:+.3f} {C[2]:+.3f}] m  looking [{v[0]:+.2f} {v[1]:+.2f} {v[2]:+.2f}]")
    for k, v in d["baselines_m"].items():
        print(f"  baseline {k}: {v:.3f} m")
    for k, v in d["metadata"].items():
        print(f"  metadata {k} = {v}")
    return 0
