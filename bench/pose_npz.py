"""Loading an AMASS-style pose npz for replay (:func:`mocapd.daemon.pose_npz.npz_poses`).

    python bench/pose_npz.py [--frames 1000 36000] [--body open] [--repeat 3]

A synthetic SMPL npz per T: ``poses`` (T, 72) small random angles (0.2 rad), ``trans``,
one ``betas`` row, ``mocap_framerate`` 60 (up "auto": y, no turn). Times are wall-clock
seconds, best of ``--repeat``: ``npz_poses`` in total, and its forward-kinematics part on
the same arrays: ``body.joints_and_keypoints`` (one pass: what npz_poses calls), and the
three it replaces, called apart: ``body.joints``, ``body.keypoints`` and the rotations'
finite check (``rotvec_to_rotmat`` over all poses), with their sum.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def best(f, repeat: int) -> float:
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return min(t)


def measure(body, T: int, tmp: Path, rng, repeat: int) -> dict:
    """-> best-of-``repeat`` seconds of npz_poses on a T-frame npz, and of its parts."""
    from mocapd.daemon.pose_npz import npz_poses
    from mocapd.fitting.rotations import rotvec_to_rotmat

    poses = rng.normal(scale=0.2, size=(T, 72))
    trans = rng.normal(scale=0.5, size=(T, 3))
    betas = rng.normal(scale=0.5, size=body.n_betas)
    path = tmp / f"take_{T}.npz"
    np.savez(path, poses=poses, trans=trans, betas=betas, mocap_framerate=np.array(60.0))
    B, S = np.broadcast_to(betas, (T, betas.size)), np.ones(T)  # (as npz_poses passes them)
    r = {"total": best(lambda: npz_poses(path, body), repeat),
         "joints": best(lambda: body.joints(poses, B, trans, S), repeat),
         "keypoints": best(lambda: body.keypoints(poses, B, trans, S), repeat),
         "rot": best(lambda: np.isfinite(rotvec_to_rotmat(poses.reshape(-1, 24, 3))).all(axis=(1, 2, 3)), repeat)}
    r["apart"] = r["joints"] + r["keypoints"] + r["rot"]
    r["fk"] = best(lambda: body.joints_and_keypoints(poses, B, trans, S), repeat)
    return r


def main(argv=None) -> int:
    from mocapd.fitting import load_body_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[1000, 36000])
    ap.add_argument("--body", default="open")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    body = load_body_model(args.body)
    rng = np.random.default_rng(0)
    print(f"npz_poses on the {args.body} body, best of {args.repeat}, seconds")
    print(f"| {'T':>6} | {'npz_poses':>9} | {'joints_and_keypoints':>20} | {'joints':>7} | {'keypoints':>9} "
          f"| {'rot check':>9} | {'apart':>7} |")
    print(f"|{'-' * 8}|{'-' * 11}|{'-' * 22}|{'-' * 9}|{'-' * 11}|{'-' * 11}|{'-' * 9}|")
    with tempfile.TemporaryDirectory() as tmp:
        for T in args.frames:
            r = measure(body, T, Path(tmp), rng, args.repeat)
            print(f"| {T:>6} | {r['total']:9.3f} | {r['fk']:20.3f} | {r['joints']:7.3f} | {r['keypoints']:9.3f} "
                  f"| {r['rot']:9.3f} | {r['apart']:7.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
