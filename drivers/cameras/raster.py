"""A small numpy triangle rasterizer: z-buffered, per-vertex colour, exact depth.

Vectorised over (triangle, pixel) candidates inside each triangle's bounding
box, processed in batches so memory stays bounded; the nearest candidate per
pixel wins (perspective-correct depth and colour). Enough to render a body
mesh of a few thousand triangles at VGA size in tens of milliseconds.
"""

from __future__ import annotations

import numpy as np

NEAR_M = 0.05


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals: area-weighted mean of the adjacent face normals."""
    v = np.asarray(verts, np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def rasterize(uv_px: np.ndarray, z_m: np.ndarray, faces: np.ndarray, colors: np.ndarray,
              size_wh: tuple[int, int], background: np.ndarray | None = None,
              max_candidates: int = 2_000_000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render triangles.

    uv_px: (V, 2) vertex pixels (integer = pixel centre); z_m: (V,) camera depth;
    faces: (F, 3) vertex ids; colors: (V, 3) BGR in [0, 255];
    background: optional (H, W, 3) uint8.
    Returns image (H, W, 3) uint8, depth (H, W) float32 metres (0 = nothing) and
    face_id (H, W) int32 (-1 = nothing).
    """
    W, H = int(size_wh[0]), int(size_wh[1])
    uv = np.asarray(uv_px, np.float64)
    z = np.asarray(z_m, np.float64)
    faces = np.asarray(faces, np.int64)
    col = np.asarray(colors, np.float64)
    zbuf = np.full(H * W, np.inf)
    fid = np.full(H * W, -1, np.int64)
    cbuf = np.zeros((H * W, 3))

    zf = z[faces]                                                   # (F, 3)
    keep = (zf > NEAR_M).all(1)
    p = uv[faces]                                                   # (F, 3, 2)
    x0 = np.floor(p[..., 0].min(1)).clip(0, W - 1).astype(np.int64)
    x1 = np.ceil(p[..., 0].max(1)).clip(0, W - 1).astype(np.int64)
    y0 = np.floor(p[..., 1].min(1)).clip(0, H - 1).astype(np.int64)
    y1 = np.ceil(p[..., 1].max(1)).clip(0, H - 1).astype(np.int64)
    onscreen = (p[..., 0].max(1) >= 0) & (p[..., 0].min(1) <= W - 1) & (p[..., 1].max(1) >= 0) & (
        p[..., 1].min(1) <= H - 1)
    area = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
            - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0]))
    keep &= onscreen & (np.abs(area) > 1e-9)
    ids = np.nonzero(keep)[0]
    bw = x1[ids] - x0[ids] + 1
    bh = y1[ids] - y0[ids] + 1
    counts = bw * bh

    # batches of faces with at most ~max_candidates pixel candidates each
    cum = np.cumsum(counts)
    start = 0
    while start < len(ids):
        base = cum[start - 1] if start else 0
        stop = int(np.searchsorted(cum, base + max_candidates, side="right"))
        stop = max(stop, start + 1)
        sel = ids[start:stop]
        n = counts[start:stop]
        f = np.repeat(np.arange(len(sel)), n)
        k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        bwr = bw[start:stop][f]
        px = x0[sel][f] + k % bwr
        py = y0[sel][f] + k // bwr
        tri = p[sel][f]                                              # (N, 3, 2)
        a = area[sel][f]

        def edge(i, j, tri=tri, px=px, py=py):
            return ((tri[:, j, 0] - tri[:, i, 0]) * (py - tri[:, i, 1])
                    - (tri[:, j, 1] - tri[:, i, 1]) * (px - tri[:, i, 0]))

        w0 = edge(1, 2) / a
        w1 = edge(2, 0) / a
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        f, px, py, w = f[inside], px[inside], py[inside], np.stack([w0, w1, w2], 1)[inside]
        fs = sel[f]
        zt = zf[fs]                                                  # (N, 3)
        inv = (w / zt).sum(1)
        zc = 1.0 / inv
        pid = py * W + px
        order = np.lexsort((zc, pid))
        pid_s = pid[order]
        first = np.ones(len(order), bool)
        first[1:] = pid_s[1:] != pid_s[:-1]
        win = order[first]
        pw, zw = pid[win], zc[win]
        nearer = zw < zbuf[pw]
        win, pw, zw = win[nearer], pw[nearer], zw[nearer]
        zbuf[pw] = zw
        fid[pw] = fs[win]
        wz = w[win] / zt[win]                                        # perspective-correct weights
        cbuf[pw] = (wz[:, :, None] * col[faces[fs[win]]]).sum(1) / wz.sum(1, keepdims=True)
        start = stop

    hit = fid >= 0
    if background is None:
        img = np.zeros((H * W, 3), np.uint8)
    else:
        img = np.asarray(background, np.uint8).reshape(H * W, 3).copy()
    img[hit] = np.clip(cbuf[hit] + 0.5, 0, 255).astype(np.uint8)
    depth = np.where(hit, zbuf, 0.0).astype(np.float32)
    return img.reshape(H, W, 3), depth.reshape(H, W), fid.reshape(H, W).astype(np.int32)
