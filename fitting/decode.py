"""Decoding model outputs to keypoints in the model's input crop.

2.5D integral regression (Iqbal et al., "Hand pose estimation via latent 2.5D
heatmap regression", ECCV 2018; Sun et al., "Integral human pose regression"):
per keypoint k the raw heatmap H_k is turned into a probability map by a
spatial softmax, ``P_k = softmax(beta * H_k)`` over all pixels; the 2D position
is its expectation (soft-argmax) ``u_k = sum P_k(u, v) u``, ``v_k = sum P_k v``,
and the relative depth is the heatmap-weighted depth map
``z_k = sum P_k(u, v) D_k(u, v)``.

Positions come out in input-pixel coordinates of the crop: heatmap pixel
centres map to input pixels by ``x_in = (x_hm + 0.5) * in_w / hm_w - 0.5``.
"""

from __future__ import annotations

import numpy as np

from mocapd.daemon.errors import ModelError
from mocapd.fitting.onnx_runtime import ModelSpec, OutputSpec


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


def to_khw(a: np.ndarray, layout: str, n_kp: int | None = None) -> np.ndarray:
    """(1, K, H, W) / (1, H, W, K) / (K, H, W) → (K, H, W) float64."""
    a = np.asarray(a, np.float64)
    if a.ndim == 4:
        if a.shape[0] != 1:
            raise ModelError(f"heatmaps must have batch 1, got shape {a.shape}")
        a = a[0]
    if a.ndim != 3:
        raise ModelError(f"heatmaps must be 3-D or 4-D, got shape {a.shape}")
    if layout.upper() == "NHWC":
        a = a.transpose(2, 0, 1)
    if n_kp is not None and a.shape[0] != n_kp:
        raise ModelError(f"heatmaps have {a.shape[0]} channels, the spec lists {n_kp} keypoints")
    return a


def integral_2p5d(
    heatmaps: np.ndarray, depthmaps: np.ndarray, beta: float = 1.0, conf: str = "peak_sigmoid"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integral regression of (K, H, W) heatmaps and depth maps.

    Returns ``uv (K, 2)`` in heatmap pixels (x = column, y = row, pixel centres
    at integers), ``depth (K,)`` = sum softmax(beta H) * D, ``conf (K,)``:
    ``peak_sigmoid`` = sigmoid of the largest raw heatmap value, ``peak_prob`` =
    the largest softmax probability (1 for a one-pixel peak), ``none`` = ones.
    """
    H = np.asarray(heatmaps, np.float64)
    D = np.asarray(depthmaps, np.float64)
    if H.shape != D.shape or H.ndim != 3:
        raise ModelError(f"heatmaps {H.shape} and depth maps {D.shape} must be the same (K, H, W)")
    k, h, w = H.shape
    flat = beta * H.reshape(k, -1)
    flat = flat - flat.max(axis=1, keepdims=True)
    p = np.exp(flat)
    p /= p.sum(axis=1, keepdims=True)
    p = p.reshape(k, h, w)
    xs = np.arange(w, dtype=np.float64)
    ys = np.arange(h, dtype=np.float64)
    u = (p.sum(axis=1) * xs).sum(axis=1)
    v = (p.sum(axis=2) * ys).sum(axis=1)
    z = (p * D).sum(axis=(1, 2))
    if conf == "peak_sigmoid":
        c = _sigmoid(H.reshape(k, -1).max(axis=1))
    elif conf == "peak_prob":
        c = p.reshape(k, -1).max(axis=1)
    elif conf == "none":
        c = np.ones(k)
    else:
        raise ModelError(f"unknown heatmap confidence rule {conf!r}")
    return np.stack([u, v], axis=1), z, c


def heatmap_to_input(
    uv_hm: np.ndarray, hm_wh: tuple[int, int], in_wh: tuple[int, int]
) -> np.ndarray:
    """Heatmap pixel coordinates → input-crop pixel coordinates (pixel-centre convention)."""
    sx = in_wh[0] / hm_wh[0]
    sy = in_wh[1] / hm_wh[1]
    uv = np.asarray(uv_hm, np.float64)
    return np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], axis=1)


def decode_heatmaps_2p5d(outputs: dict, spec: ModelSpec, o: OutputSpec) -> dict:
    """``heatmaps_2p5d`` output → ``uv (K, 2)`` input pixels, ``z (K,)`` model depth unit, ``conf (K,)``."""
    layout = o.get("layout", "NCHW")
    n = len(spec.keypoints)
    H = to_khw(outputs[o.name], layout, n)
    D = to_khw(outputs[o.get("depth")], layout, n)
    uv_hm, z, c = integral_2p5d(H, D, float(o.get("beta", 1.0)), str(o.get("conf", "peak_sigmoid")))
    uv = heatmap_to_input(uv_hm, (H.shape[2], H.shape[1]), (spec.width, spec.height))
    return {"uv": uv, "z": z * float(o.get("depth_scale", 1.0)), "conf": c}


def refine_from_heatmaps(
    uv: np.ndarray,
    heatmaps: np.ndarray,
    in_wh: tuple[int, int],
    kernel: int = 7,
    min_conf: float = 0.5,
) -> np.ndarray:
    """Refine regressed points (K', 2) (input pixels, pixel centres) with (K, h, w) heatmap logits:
    each point moves to the sigmoid-weighted mean position of a ``kernel``² window of its
    heatmap around it, if the window's peak confidence reaches ``min_conf`` (MediaPipe's
    RefineLandmarksFromHeatmap, with pixel centres at +0.5). Points beyond K are left as they are."""
    uv = np.array(uv, np.float64)
    k, h, w = heatmaps.shape
    sx, sy = w / in_wh[0], h / in_wh[1]
    off = (kernel - 1) // 2
    for i in range(min(k, len(uv))):
        c = int((uv[i, 0] + 0.5) * sx)
        r = int((uv[i, 1] + 0.5) * sy)
        if not (0 <= c < w and 0 <= r < h):
            continue
        r0, r1, c0, c1 = max(0, r - off), min(h, r + off + 1), max(0, c - off), min(w, c + off + 1)
        win = _sigmoid(heatmaps[i, r0:r1, c0:c1])
        tot = win.sum()
        if win.max() < min_conf or tot <= 0:
            continue
        rows, cols = np.mgrid[r0:r1, c0:c1]
        uv[i, 0] = ((win * cols).sum() / tot + 0.5) / sx - 0.5
        uv[i, 1] = ((win * rows).sum() / tot + 0.5) / sy - 0.5
    return uv


def decode_regressed(outputs: dict, spec: ModelSpec, o: OutputSpec) -> dict:
    """``regressed`` output: (K * F) values with ``fields``; x, y in input pixels
    (``origin = "corner"``: continuous coordinates with 0 at the crop's edge, MediaPipe's)."""
    fields = list(o.get("fields", ["x", "y", "z", "visibility", "presence"]))
    n_all = int(o.get("count", len(spec.keypoints)))
    a = np.asarray(outputs[o.name], np.float64).reshape(-1)
    if a.size != n_all * len(fields):
        raise ModelError(
            f"{spec.path.name}: output {o.name!r} has {a.size} values, spec expects {n_all} x {len(fields)}"
        )
    a = a.reshape(n_all, len(fields))
    col = {f: a[:, i] for i, f in enumerate(fields)}
    act = set(o.get("activation", []))
    for f in act:
        col[f] = _sigmoid(col[f])
    n = len(spec.keypoints)
    conf_fields = [f for f in ("visibility", "presence", "score") if f in col]
    conf = np.ones(n_all)
    for f in conf_fields:
        conf = np.minimum(conf, col[f])
    uv = np.stack([col["x"], col["y"]], axis=1)
    if (
        o.get("origin", "centre") == "corner"
    ):  # continuous coords (0 = the crop's edge) → pixel centres
        uv = uv - 0.5
    hmo = spec.output("heatmaps")
    if hmo is not None and int(hmo.get("refine_kernel", 0)) > 0:
        uv = refine_from_heatmaps(
            uv,
            to_khw(outputs[hmo.name], hmo.get("layout", "NHWC")),
            (spec.width, spec.height),
            int(hmo.get("refine_kernel")),
            float(hmo.get("refine_min_conf", 0.5)),
        )
    out = {
        "uv": uv[:n],
        "z": (col["z"] if "z" in col else np.zeros(n_all))[:n] * float(o.get("depth_scale", 1.0)),
        "conf": conf[:n],
        "all_uv": uv,
        "z_crop_px": bool(o.get("depth_in_crop_pixels", False)),
    }
    return out


def decode(outputs: dict, spec: ModelSpec) -> dict:
    """All outputs of one inference → a dict with ``uv``, ``z``, ``conf`` (per model keypoint, crop pixels)
    and, when the spec has them, ``all_uv`` (every regressed point), ``presence`` (float),
    ``mask`` ((h, w) probabilities in the crop), ``world`` ((K, 3) metres)."""
    kind = spec.main_kind
    o = spec.output(kind)
    res = (
        decode_heatmaps_2p5d(outputs, spec, o)
        if kind == "heatmaps_2p5d"
        else decode_regressed(outputs, spec, o)
    )
    p = spec.output("presence")
    if p is not None:
        val = float(np.asarray(outputs[p.name]).reshape(-1)[0])
        res["presence"] = float(_sigmoid(val)) if p.get("activation") == "sigmoid" else val
    mk = spec.output("mask")
    if mk is not None:
        m = np.asarray(outputs[mk.name], np.float32)
        m = m.reshape(m.shape[-3:] if m.ndim == 4 else m.shape)
        if m.ndim == 3:
            m = m[..., 0] if mk.get("layout", "NHWC") == "NHWC" else m[0]
        res["mask"] = (
            (1.0 / (1.0 + np.exp(-np.clip(m, -30, 30)))).astype(np.float32)
            if mk.get("activation") == "sigmoid"
            else m
        )
    wo = spec.output("world")
    if wo is not None:
        w = np.asarray(outputs[wo.name], np.float64).reshape(-1, 3)
        res["world"] = w[: len(spec.keypoints)]
    return res
