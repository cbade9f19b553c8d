"""Lifting 2.5D keypoints to metric 3D in camera space.

The root (pelvis) depth is unknown from one image; a known metric length pins
it (Iqbal et al., ECCV 2018: with the scale-normalised relative depths and the
known length of a reference bone, the root depth solves a quadratic in closed
form).  Here the "known lengths" are the reference bones of a body of the
given stature (from the shipped body model's rest keypoints, scaled to the
stature; or an anthropometric table when no body model is available), and
several bones are combined for robustness.

Methods (``method=``):

* ``"world"`` (for models that give metric root-relative keypoints, BlazePose's
  world landmarks): the world landmarks are rescaled so that their
  reference bones have the stature's lengths, then the root translation ``T``
  is solved in closed form (linear least squares) so that ``T + W_k`` projects
  onto the 2D keypoints (``n_k × (T + W_k) = 0``, confidence-weighted).
* ``"rel_depth"`` (default): relative depth along the rays.  ``depth_unit = "pixels"``
  (BlazePose's z: hip-relative depth in the image's x scale, so the metric
  offset is ``z_px Z / fx``) makes every keypoint ``X_k = n_k Z (1 + z_k / f)``,
  linear in the root depth ``Z``; ``"metres"`` / ``"bone"`` (a heatmap model's
  relative depth, metric or in units of the reference-bone sum) gives Iqbal's
  quadratic ``|Z p + q|² = L²`` per bone, whose larger root is taken and the
  bones' roots combined by a weighted median.

Measured on the Pose2Sim demo against a four-view triangulation (stature
1.70 m assumed, all 4 views x 100 frames): root-depth error 1.9 % with
BlazePose's relative z (scaled by the spec's measured ``depth_scale``) against
3.4 % with its world landmarks, root-relative keypoint error 110 vs 114 mm
(open body's bones; with the anthropometric table 4.5 % vs 8.1 %).
So "auto" uses the relative depth (tests/test_perception_real.py re-measures it).

A depth sensor's metric depth at the root (``root_depth_m``, or ``depth_m`` —
an (H, W) depth image aligned to the colour image, OAK stereo) wins over the
estimate: the root depth is fixed and only the lateral position is solved.
"""

from __future__ import annotations

import functools
import logging

import numpy as np

from mocapd.calibration.camera import CameraModel
from mocapd.daemon.errors import MocapError
from mocapd.fitting.types import HALPE_INDEX, Keypoints2p5D, Keypoints3D

log = logging.getLogger(__name__)

DEFAULT_STATURE_M = 1.70
HIP = HALPE_INDEX["hip"]
# Reference bones: torso sides and the limbs (widths are left out: hip keypoint
# conventions differ most between models and body models).
REF_BONES = (
    (5, 11), (6, 12),            # shoulder - hip
    (11, 13), (12, 14),          # thigh
    (13, 15), (14, 16),          # shank
    (5, 7), (6, 8),              # upper arm
    (7, 9), (8, 10),             # forearm
)  # fmt: skip
# Anthropometric fallback (fraction of stature; Winter, "Biomechanics and Motor
# Control of Human Movement", segment lengths after Drillis & Contini):
# trunk side = shoulder height 0.818 − hip height 0.530; thigh 0.245; shank 0.246;
# upper arm 0.186; forearm 0.146.
ANTHROPOMETRIC_FRACTIONS = np.array(
    [0.288, 0.288, 0.245, 0.245, 0.246, 0.246, 0.186, 0.186, 0.146, 0.146]
)
# a depth sensor sees the body's surface; the pelvis keypoint is about this far behind it
SURFACE_TO_ROOT_M = 0.10


@functools.lru_cache(maxsize=4)
def _body_fractions(body: str = "open") -> tuple[np.ndarray, str]:
    try:
        from mocapd.fitting.body_model import load_body_model

        bm = load_body_model(body)
        kp = bm.rest_keypoints()
        h = bm.stature_m()
        b = np.asarray(REF_BONES)
        frac = np.linalg.norm(kp[b[:, 1]] - kp[b[:, 0]], axis=-1) / h
        if not np.all(np.isfinite(frac)) or np.any(frac <= 0):
            raise ValueError("degenerate body-model bones")
        return frac, f"body model {bm.name!r}"
    except (MocapError, OSError, ValueError, AttributeError, ImportError) as e:
        log.info("reference bones from the anthropometric table (no body model: %s)", e)
        return ANTHROPOMETRIC_FRACTIONS.copy(), "anthropometric table"


def reference_bone_lengths(
    stature_m: float = DEFAULT_STATURE_M, body: str | None = "open"
) -> np.ndarray:
    """(len(REF_BONES),) metric lengths of the reference bones for a body of ``stature_m``:
    the body model's rest-pose keypoint distances scaled to the stature, or the
    anthropometric fractions when ``body`` is None or cannot be loaded."""
    frac = ANTHROPOMETRIC_FRACTIONS if body is None else _body_fractions(body)[0]
    return np.asarray(frac) * float(stature_m)


def _bone_weights(conf: np.ndarray) -> np.ndarray:
    b = np.asarray(REF_BONES)
    return np.minimum(conf[b[:, 0]], conf[b[:, 1]])


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    o = np.argsort(x)
    cw = np.cumsum(w[o])
    return float(x[o][np.searchsorted(cw, 0.5 * cw[-1])])


def solve_root_translation(
    n: np.ndarray, W: np.ndarray, w: np.ndarray, z_fixed: float | None = None
) -> np.ndarray:
    """Closed-form T (3,) with ``n_k × (T + W_k) ≈ 0`` for normalised image points n (K, 2),
    root-relative metric points W (K, 3), weights w (K,). ``z_fixed``: T_z known (depth sensor)."""
    x, y = n[:, 0], n[:, 1]
    sw = np.sqrt(np.clip(w, 0, None))
    # rows: [1, 0, -x] T = x Wz - Wx ; [0, 1, -y] T = y Wz - Wy
    A = np.zeros((2 * len(n), 3))
    A[0::2, 0] = 1
    A[0::2, 2] = -x
    A[1::2, 1] = 1
    A[1::2, 2] = -y
    b = np.empty(2 * len(n))
    b[0::2] = x * W[:, 2] - W[:, 0]
    b[1::2] = y * W[:, 2] - W[:, 1]
    ws = np.repeat(sw, 2)
    A *= ws[:, None]
    b *= ws
    if z_fixed is not None:
        b = b - A[:, 2] * z_fixed
        txy = np.linalg.lstsq(A[:, :2], b, rcond=None)[0]
        return np.array([txy[0], txy[1], z_fixed])
    return np.linalg.lstsq(A, b, rcond=None)[0]


def iqbal_root_depth(
    n: np.ndarray, dz_m: np.ndarray, bones_m: np.ndarray, w_bone: np.ndarray
) -> float | None:
    """Iqbal et al.'s closed-form root depth: for each reference bone (a, b) of known length L,
    with X_k = (n_k, 1) (Z + dz_k), solve |Z p + q|² = L² (p = n̄_a − n̄_b, q = n̄_a dz_a − n̄_b dz_b)
    and take the larger root; bones are combined by their confidence-weighted median."""
    nh = np.concatenate([n, np.ones((len(n), 1))], axis=1)
    roots, ws = [], []
    for (a, b), L, w in zip(REF_BONES, bones_m, w_bone, strict=False):
        if w <= 0:
            continue
        p = nh[a] - nh[b]
        q = nh[a] * dz_m[a] - nh[b] * dz_m[b]
        A, B, C = p @ p, 2 * p @ q, q @ q - L * L
        disc = B * B - 4 * A * C
        if A <= 1e-12 or disc < 0:
            continue
        roots.append((-B + np.sqrt(disc)) / (2 * A))
        ws.append(w)
    if not roots:
        return None
    return _weighted_median(np.asarray(roots), np.asarray(ws))


def root_depth_from_image(
    depth_m: np.ndarray, uv_px: np.ndarray, conf: np.ndarray, radius: int = 6
) -> float | None:
    """Median metric depth (> 0) in small windows around the pelvis and hips, plus
    :data:`SURFACE_TO_ROOT_M`; None if the sensor has nothing there."""
    h, w = depth_m.shape
    vals = []
    for k in (HIP, HALPE_INDEX["l_hip"], HALPE_INDEX["r_hip"]):
        if not (conf[k] > 0 and np.isfinite(uv_px[k]).all()):
            continue
        u, v = (int(round(c)) for c in uv_px[k])
        if not (0 <= u < w and 0 <= v < h):
            continue
        win = depth_m[max(0, v - radius) : v + radius + 1, max(0, u - radius) : u + radius + 1]
        vals.append(win[np.isfinite(win) & (win > 0)])
    vals = np.concatenate(vals) if vals else np.zeros(0)
    if vals.size < 3:
        return None
    return float(np.median(vals)) + SURFACE_TO_ROOT_M


def lift(
    kp: Keypoints2p5D,
    camera: CameraModel,
    scale_m: float | None = None,
    root_depth_m: float | None = None,
    depth_m: np.ndarray | None = None,
    method: str = "auto",
    depth_unit: str = "pixels",
    body: str | None = "open",
) -> Keypoints3D:
    """2.5D keypoints of one view → metric camera-space :class:`Keypoints3D` (frame ``camera:<name>``).

    scale_m: the person's stature in metres (default 1.70; a fitter passes its
        body model's stature times its current scale). The reference bones of
        that stature fix the metric scale.
    root_depth_m: metric depth (camera z) of the pelvis from a sensor: wins.
    depth_m: (H, W) metric depth image aligned with the colour image; used
        for the root depth when ``root_depth_m`` is not given.
    method: "auto" (rel_depth, or world when the model gives no relative depth), "world", "rel_depth".
    depth_unit: for rel_depth — "pixels" (BlazePose z), "metres", or "bone"
        (units of the reference-bone sum).
    Keypoints with confidence 0 are placed at the root (confidence stays 0).
    When the root depth cannot be determined (no confident reference bone and no
    sensor depth) or falls behind the camera, ``xyz_m`` is all NaN.
    """
    import time

    t0 = time.perf_counter()
    stature = DEFAULT_STATURE_M if scale_m is None else float(scale_m)
    bones = reference_bone_lengths(stature, body)
    conf = np.asarray(kp.conf, np.float64)
    w = conf.copy()
    n = camera.undistort_points(kp.uv_px)
    if root_depth_m is None and depth_m is not None:
        root_depth_m = root_depth_from_image(np.asarray(depth_m), kp.uv_px, conf)
    if (
        method == "auto"
    ):  # measured: relative depth lifts better than the world landmarks (module doc)
        method = "rel_depth" if (np.any(kp.rel_depth != 0) or kp.world_m is None) else "world"
    wb = _bone_weights(conf)
    b = np.asarray(REF_BONES)
    if method == "world":
        if kp.world_m is None:
            raise ValueError("method 'world' needs Keypoints2p5D.world_m")
        W = np.asarray(kp.world_m, np.float64)
        lw = np.linalg.norm(W[b[:, 1]] - W[b[:, 0]], axis=-1)
        s = float((wb * bones).sum() / max((wb * lw).sum(), 1e-9)) if wb.sum() > 0 else 1.0
        W = W * s
        T = solve_root_translation(n, W, w, root_depth_m)
        X = T + W
    elif method == "rel_depth":
        f = camera.K[0, 0]  # the z is in the image's x scale: fx (a mean with fy was off where fy != fx)
        rd = np.asarray(kp.rel_depth, np.float64)
        nh = np.concatenate([n, np.ones((26, 1))], axis=1)
        if depth_unit == "pixels":
            R = nh * (1.0 + rd / f)[:, None]  # X = Z * R
            if root_depth_m is not None:
                Z = float(root_depth_m)
            elif wb.sum() > 0:
                lr = np.linalg.norm(R[b[:, 1]] - R[b[:, 0]], axis=-1)
                Z = float((wb * bones * lr).sum() / max((wb * lr * lr).sum(), 1e-12))
            else:
                Z = float("nan")  # no reference bone seen: the metric scale is unknown
            X = Z * R
        elif depth_unit in ("metres", "bone"):
            dz = rd * (bones.sum() if depth_unit == "bone" else 1.0)
            Z = root_depth_m if root_depth_m is not None else iqbal_root_depth(n, dz, bones, wb)
            if Z is None:
                Z = float("nan")
            X = nh * (Z + dz)[:, None]
        else:
            raise ValueError(f"unknown depth_unit {depth_unit!r}")
    else:
        raise ValueError(f"unknown lifting method {method!r}")
    if not np.isfinite(X[HIP]).all() or X[HIP, 2] <= 0:
        # root depth undetermined (no reference bone seen, no sensor depth) or behind
        # the camera: NaN (callers drop it), never points at the camera centre with a confidence
        log.debug("lift %s: root depth undetermined (root at %s)", kp.camera, X[HIP])
        X = np.full((26, 3), np.nan)
    X = np.where((conf > 0)[:, None], X, X[HIP])
    ms = (time.perf_counter() - t0) * 1e3
    return Keypoints3D(
        timestamp_ns=kp.timestamp_ns,
        xyz_m=X,
        conf=conf,
        frame=f"camera:{kp.camera}",
        cameras=(kp.camera,),
        uv_px=np.asarray(kp.uv_px)[None],
        uv_conf=conf[None],
        seq=kp.seq,
        timings_ms={**kp.timings_ms, "lift": ms},
    )
