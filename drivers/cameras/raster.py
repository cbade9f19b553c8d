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
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    idx = f.ravel()                                   # each face's normal to its 3 vertices
    n = np.stack([np.bincount(idx, np.repeat(fn[:, c], 3), minlength=len(v)) for c in range(3)], 1)
    return n / np.maximum(np.sqrt((n * n).sum(1, keepdims=True)), 1e-12)


def winding_sign(verts: np.ndarray, faces: np.ndarray, max_open: float = 0.005) -> int:
    """For back-face culling: -1 when the mesh is closed (up to ``max_open`` of its
    edges on a boundary) and consistently wound with outward counter-clockwise faces
    (front faces then have negative pixel-space area, see :func:`rasterize`), +1 when
    wound inward, 0 when culling would be wrong (open tubes, flipped faces)."""
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    m = int(f.max()) + 1
    key = e[:, 0] * m + e[:, 1]
    if len(np.unique(key)) != len(key):        # a directed edge used twice: flipped faces
        return 0
    boundary = ~np.isin(key, e[:, 1] * m + e[:, 0])   # no face on the other side of the edge
    if boundary.mean() > max_open:             # open mesh: its inside can be seen
        return 0
    v = np.asarray(verts, np.float64)
    vol = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum()
    return -1 if vol > 0 else 1


def rasterize(uv_px: np.ndarray, z_m: np.ndarray, faces: np.ndarray, colors: np.ndarray,
              size_wh: tuple[int, int], background: np.ndarray | None = None, cull: int = 0,
              max_candidates: int = 2_000_000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render triangles.

    uv_px: (V, 2) vertex pixels (integer = pixel centre); z_m: (V,) camera depth;
    faces: (F, 3) vertex ids; colors: (V, 3) BGR in [0, 255];
    background: optional (H, W, 3) uint8; cull: keep only faces whose pixel-space
    signed area has this sign (-1 / +1, see :func:`winding_sign`), 0 = keep all.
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

    zf = z[faces]                                                   # (F, 3)
    p = uv[faces]                                                   # (F, 3, 2)
    px_, py_ = p[..., 0], p[..., 1]
    area = (px_[:, 1] - px_[:, 0]) * (py_[:, 2] - py_[:, 0]) - (py_[:, 1] - py_[:, 0]) * (px_[:, 2] - px_[:, 0])
    lo, hi = p.min(1), p.max(1)                                     # (F, 2) bounding boxes
    keep = (zf.min(1) > NEAR_M) & (np.abs(area) > 1e-9)
    keep &= (hi[:, 0] >= 0) & (lo[:, 0] <= W - 1) & (hi[:, 1] >= 0) & (lo[:, 1] <= H - 1)
    if cull:
        keep &= np.sign(area) == np.sign(cull)
    ids = np.nonzero(keep)[0]
    x0 = np.ceil(lo[ids, 0]).clip(0, W - 1).astype(np.int64)          # pixel centres inside the box
    x1 = np.floor(hi[ids, 0]).clip(0, W - 1).astype(np.int64)
    y0 = np.ceil(lo[ids, 1]).clip(0, H - 1).astype(np.int64)
    y1 = np.floor(hi[ids, 1]).clip(0, H - 1).astype(np.int64)
    bw = x1 - x0 + 1
    bh = y1 - y0 + 1
    ok = (bw > 0) & (bh > 0)
    ids, x0, y0, bw, bh = ids[ok], x0[ok], y0[ok], bw[ok], bh[ok]

    # per face: barycentrics w0, w1 and 1/z are affine in the pixel (x, y): c0 x + c1 y + c2
    P, A, Z = p[ids], area[ids], zf[ids]

    def affine(i, j):
        xi, yi, xj, yj = P[:, i, 0], P[:, i, 1], P[:, j, 0], P[:, j, 1]
        return np.stack([-(yj - yi), xj - xi, (yj - yi) * xi - (xj - xi) * yi], 1) / A[:, None]

    e0, e1 = affine(1, 2), affine(2, 0)
    iz = 1.0 / Z
    e2 = np.zeros_like(e0)
    e2[:, 2] = 1.0
    e2 -= e0 + e1                                                   # w2 = 1 - w0 - w1
    inv = e0 * iz[:, :1] + e1 * iz[:, 1:2] + e2 * iz[:, 2:3]
    coef = np.concatenate([e0, e1, inv], 1)                         # (n, 9)

    counts = bw * bh
    cum = np.cumsum(counts)
    start = 0
    while start < len(ids):
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + max_candidates, side="right")), start + 1)
        n = counts[start:stop]
        f = np.repeat(np.arange(start, stop), n)
        k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        dy, dx = np.divmod(k, bw[f])
        X = (x0[f] + dx).astype(np.float64)
        Y = (y0[f] + dy).astype(np.float64)
        c = coef[f]
        w0 = c[:, 0] * X + c[:, 1] * Y + c[:, 2]
        w1 = c[:, 3] * X + c[:, 4] * Y + c[:, 5]
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w0 + w1 <= 1 + 1e-9)
        f, X, Y, c = f[inside], X[inside], Y[inside], c[inside]
        zc = 1.0 / (c[:, 6] * X + c[:, 7] * Y + c[:, 8])
        pid = Y.astype(np.int64) * W + X.astype(np.int64)
        order = np.lexsort((zc, pid))
        pid_s = pid[order]
        first = np.ones(len(order), bool)
        first[1:] = pid_s[1:] != pid_s[:-1]
        win = order[first]
        pw, zw = pid[win], zc[win]
        nearer = zw < zbuf[pw]
        zbuf[pw[nearer]] = zw[nearer]
        fid[pw[nearer]] = ids[f[win[nearer]]]
        start = stop

    hit = np.nonzero(fid >= 0)[0]
    img = np.zeros((H * W, 3), np.uint8) if background is None else \
        np.asarray(background, np.uint8).reshape(H * W, 3).copy()
    if len(hit):
        # colours of the winners only: perspective-correct barycentric blend
        fh = fid[hit]
        X = (hit % W).astype(np.float64)
        Y = (hit // W).astype(np.float64)
        pf = uv[faces[fh]]
        a = area[fh]

        def edge(i, j):
            return ((pf[:, j, 0] - pf[:, i, 0]) * (Y - pf[:, i, 1]) - (pf[:, j, 1] - pf[:, i, 1]) * (X - pf[:, i, 0])) / a

        w = np.stack([edge(1, 2), edge(2, 0)], 1)
        w = np.concatenate([w, 1.0 - w.sum(1, keepdims=True)], 1) / zf[fh]
        cval = (w[:, :, None] * col[faces[fh]]).sum(1) / w.sum(1, keepdims=True)
        img[hit] = np.clip(cval + 0.5, 0, 255).astype(np.uint8)
    depth = np.where(fid >= 0, zbuf, 0.0).astype(np.float32)
    return img.reshape(H, W, 3), depth.reshape(H, W), fid.reshape(H, W).astype(np.int32)
