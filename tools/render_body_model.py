"""Render a body model to a PNG (front, side and top views) to check it by eye.

    .venv/bin/python tools/render_body_model.py [--body open|PATH] [--pose zero|elbow|sample]
        [--betas B0,B1,...] --out out/open_body.png

Flat-shaded orthographic views (painter's algorithm, OpenCV), with the 24
joints (blue) and the 26 Halpe keypoints (red, labelled) drawn on top. Views:
front (looking along -z at the body's front: the body's left is on the
image's right), left side (looking along -x), top (looking down -y).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from mocapd.fitting import load_body_model
from mocapd.fitting.types import HALPE_26, SMPL_JOINTS

# view name -> (right axis, up axis, towards-viewer axis) in model coordinates
VIEWS = {
    "front (+z to viewer)": (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])),
    "left side (+x to viewer)": (
        np.array([0, 0, -1.0]),
        np.array([0, 1.0, 0]),
        np.array([1.0, 0, 0]),
    ),
    "top (+y to viewer)": (np.array([1.0, 0, 0]), np.array([0, 0, -1.0]), np.array([0, 1.0, 0])),
}


def render_view(verts, faces, joints, kps, axes, size=700, label_kp=True, title=""):
    right, up, toward = axes
    pts = np.concatenate([verts, joints, kps])
    lo = np.array([pts @ right, pts @ up]).min(1)
    hi = np.array([pts @ right, pts @ up]).max(1)
    scale = 0.9 * size / max(hi - lo)
    ctr = (lo + hi) / 2

    def proj(p):
        u = (p @ right - ctr[0]) * scale + size / 2
        v = size / 2 - (p @ up - ctr[1]) * scale
        return np.stack([u, v], -1)

    img = np.full((size, size, 3), 255, np.uint8)
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    light = toward + 0.5 * up
    light /= np.linalg.norm(light)
    shade = np.clip(np.abs(n @ light), 0.15, 1.0)
    depth = tri.mean(1) @ toward
    uv = proj(tri.reshape(-1, 3)).reshape(-1, 3, 2)
    for f in np.argsort(depth):
        c = int(60 + 180 * shade[f])
        cv2.fillConvexPoly(img, np.round(uv[f] * 4).astype(np.int32), (c, c, c), cv2.LINE_AA, 2)
    for p in proj(joints):
        cv2.circle(img, tuple(np.round(p).astype(int)), 4, (255, 80, 0), -1, cv2.LINE_AA)
    for i, p in enumerate(proj(kps)):
        q = tuple(np.round(p).astype(int))
        cv2.circle(img, q, 3, (0, 0, 255), -1, cv2.LINE_AA)
        if label_kp:
            cv2.putText(img, HALPE_26[i], (q[0] + 4, q[1] - 3), cv2.FONT_HERSHEY_SIMPLEX,
                        0.3, (0, 0, 160), 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, title, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--body", default="open")
    ap.add_argument("--pose", default="zero", choices=["zero", "elbow", "sample"])
    ap.add_argument("--betas", default="")
    ap.add_argument("--out", type=Path, default=Path("out/open_body.png"))
    ap.add_argument("--size", type=int, default=700)
    args = ap.parse_args(argv)
    m = load_body_model(args.body)
    betas = np.array([float(x) for x in args.betas.split(",")]) if args.betas else None
    pose = np.zeros((24, 3))
    if args.pose == "elbow":
        idx = {n: i for i, n in enumerate(SMPL_JOINTS)}
        pose[idx["l_elbow"]] = [0, -np.pi / 2, 0]
        pose[idx["l_shoulder"]] = [0, 0, 0.6]
        pose[idx["r_knee"]] = [np.pi / 2, 0, 0]
        pose[idx["head"]] = [0, 0.6, 0]
    elif args.pose == "sample":
        pose = np.random.default_rng(0).normal(scale=0.3, size=(24, 3))
    v = m.vertices(pose, betas)[0]
    j = m.joints(pose, betas)[0]
    k = m.keypoints(pose, betas)[0]
    tiles = [
        render_view(v, m.faces, j, k, ax, args.size, title=f"{m.name}: {name}")
        for name, ax in VIEWS.items()
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), np.concatenate(tiles, 1))
    print(f"wrote {args.out}; stature {m.stature_m(betas):.3f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
