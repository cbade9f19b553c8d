"""Multi-view triangulation: confidence-weighted DLT with outlier views dropped.

Pixels are undistorted first (each camera's own distortion model), then the
linear system is built in normalised image coordinates, one pair of rows per
view weighted by that view's confidence. Outlier views are found by
consensus over view pairs (an exhaustive RANSAC: C ≤ ~10 cameras gives at most
45 pairs, all solved at once for every point): each pair's triangulation is
scored by how many views reproject within the outlier threshold and by their
weighted error; the best pair's inliers are solved again with every inlier
view, and a few Gauss-Newton steps then minimise the weighted reprojection
error itself. Each inlier view is then judged at that final point (with four or more
views by its deletion residual, see :func:`_deletion_error_px`, else by its reprojection
error): the worst one beyond the threshold is dropped and the point solved again, until
none is. Everything is batched over the N points.

Depth needs parallax: rays that are nearly parallel (two cameras close together, a
point far away, all but two close views rejected) meet anywhere along their length, and
a pixel of noise moves the point far along them. The conditioning of each point is read
from the Gauss-Newton normal matrix of the views used (:func:`conditioning`): the
eigenvalues of H = sum_c J_c^T J_c (pixels per metre) give the standard deviation of the
position along its worst direction (the depth) and across it; their ratio is an
effective parallax angle (for two views at equal distances exactly the angle between the
rays, or 180 deg minus it: two cameras facing each other are as blind along the line
joining them as two side by side, so the largest angle between rays is not the measure).
Below ``full_parallax_deg`` the point's confidence falls with the depth
information, to 0 at ``min_parallax_deg``, where the point is dropped.
"""

from __future__ import annotations

from itertools import combinations
from typing import NamedTuple

import numpy as np

from mocapd.calibration.camera import CameraModel

DEFAULT_ERROR_FRAC = 0.03  # outlier threshold as a fraction of the longer image side
# Effective parallax (degrees) at and above which a point keeps its full confidence, and at
# and below which it is dropped. The depth standard deviation is 1/sin(parallax/2) times the
# lateral one: 7.7x at 15 deg, 38x at 3 deg. On the Pose2Sim demo rig (f 1680 px, 3.4 m) a
# two-view point's lateral std is 1.4 mm per pixel of keypoint noise, so its depth std is
# 11 mm/px at 15 deg and 55 mm/px at 3 deg (5 px of noise: 5.5 cm and 27 cm, a forearm).
DEFAULT_FULL_PARALLAX_DEG = 15.0
DEFAULT_MIN_PARALLAX_DEG = 3.0
# From this many inlier views on, a view is judged by its deletion residual (see
# _deletion_error_px); with fewer, by its reprojection error from the final point. With
# three, leaving one out leaves a pair that checks itself only across its epipolar lines,
# so which of the three is off is often a guess: on the Pose2Sim demo (cam01-03, held-out
# cam04) judging three views so made the held-out error worse (mean 28.3 -> 28.9 px).
DELETION_MIN_VIEWS = 4


def undistort_views(cams: list[CameraModel], uv_px: np.ndarray) -> np.ndarray:
    """(C, N, 2) distorted pixels → (C, N, 2) normalised coordinates; NaN stays NaN."""
    uv = np.asarray(uv_px, dtype=np.float64)
    out = np.full(uv.shape, np.nan)
    for c, cam in enumerate(cams):
        ok = np.isfinite(uv[c]).all(-1)
        if ok.any():
            out[c, ok] = cam.undistort_points(uv[c, ok])
    return out


def _extrinsics(cams: list[CameraModel]) -> np.ndarray:
    """(C, 3, 4) [R | t] of every camera."""
    return np.stack([np.hstack([c.R, c.t[:, None]]) for c in cams])


def _focal_px(cams: list[CameraModel]) -> np.ndarray:
    """(C,) mean focal length in pixels: turns normalised residuals into pixels."""
    return np.array([0.5 * (c.K[0, 0] + c.K[1, 1]) for c in cams])


def _thresholds(cams: list[CameraModel], max_error_px: float | None) -> np.ndarray:
    """(C,) outlier threshold in pixels: max_error_px, or a fraction of each image's longer side."""
    if max_error_px is None:
        return np.array([DEFAULT_ERROR_FRAC * max(c.size_wh) for c in cams])
    return np.full(len(cams), float(max_error_px))


def _dlt(Rt: np.ndarray, xn: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted DLT. Rt (C,3,4), xn (C,N,2) normalised, w (C,N) ≥ 0 → (N,3) (NaN if degenerate)."""
    x = np.nan_to_num(xn[..., 0])
    y = np.nan_to_num(xn[..., 1])
    P1, P2, P3 = Rt[:, 0], Rt[:, 1], Rt[:, 2]  # (C, 4)
    rows_x = x[..., None] * P3[:, None, :] - P1[:, None, :]  # (C, N, 4)
    rows_y = y[..., None] * P3[:, None, :] - P2[:, None, :]
    A = np.concatenate([rows_x * w[..., None], rows_y * w[..., None]], axis=0)  # (2C, N, 4)
    A = np.transpose(A, (1, 0, 2))  # (N, 2C, 4)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1, :]  # (N, 4)
    with np.errstate(divide="ignore", invalid="ignore"):
        xyz = X[:, :3] / X[:, 3:4]
    bad = (np.abs(X[:, 3]) < 1e-12) | ((w > 0).sum(0) < 2)
    xyz[bad] = np.nan
    return xyz


def _residuals_px(Rt: np.ndarray, f_px: np.ndarray, xyz: np.ndarray, xn: np.ndarray):
    """Per-view reprojection error in (approximate) pixels and depth: (C,N), (C,N)."""
    Xc = np.einsum("cij,nj->cni", Rt[:, :, :3], xyz) + Rt[:, None, :, 3]  # (C, N, 3)
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = Xc[..., :2] / z[..., None]
    err = np.linalg.norm(proj - xn, axis=-1) * f_px[:, None]
    return err, z


def _jacobian(Rt: np.ndarray, xyz: np.ndarray):
    """Normalised projections p (C, N, 2) of xyz (N, 3), their Jacobians d p / d X (C, N, 2, 3)
    and the depths z (C, N) in each camera."""
    R = Rt[:, :, :3]
    Xc = xyz[None] @ np.swapaxes(R, 1, 2) + Rt[:, None, :, 3]
    z = Xc[..., 2]
    z_safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
    p = Xc[..., :2] / z_safe[..., None]
    # d proj / d Xc = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]]
    J_c = np.zeros(Xc.shape[:2] + (2, 3))
    J_c[..., 0, 0] = 1 / z_safe
    J_c[..., 1, 1] = 1 / z_safe
    J_c[..., 0, 2] = -p[..., 0] / z_safe
    J_c[..., 1, 2] = -p[..., 1] / z_safe
    return p, J_c @ R[:, None], z


def _information(Rt: np.ndarray, f_px: np.ndarray, xyz: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, 3, 3) normal matrix sum_c f_c^2 J_c^T J_c over the views in mask (C, N), in pixels^2
    per metre^2: the inverse covariance of the position for 1 px of noise in every view (the
    confidences are not a noise model and are left out). Zero where xyz is not finite."""
    fin = np.isfinite(xyz).all(-1)
    _, J, _ = _jacobian(Rt, np.where(fin[:, None], xyz, 0.0))
    J = J * np.where(mask & fin[None], f_px[:, None], 0.0)[..., None, None]
    return (np.swapaxes(J, -1, -2) @ J).sum(0)


def _parallax_sin2(lam: np.ndarray) -> np.ndarray:
    """(N,) sin^2(parallax / 2) = smallest / largest eigenvalue of the normal matrix, from its
    eigenvalues lam (N, 3) ascending: (lateral std / depth std)^2; 0 where it is singular
    (one view or none)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        q = lam[:, 0] / lam[:, 2]
    return np.where(lam[:, 2] > 0, np.clip(np.nan_to_num(q), 0.0, 1.0), 0.0)


def conditioning(
    cams: list[CameraModel], xyz: np.ndarray, used: np.ndarray, noise_px: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """How well the views ``used`` (C, N) determine the points xyz (N, 3).

    Returns ``parallax_deg (N,)``, the effective angle between the rays: 2 asin(sqrt(l_min /
    l_max)) of the normal matrix (its eigenvalues l), for two views at equal distances the
    angle a between their rays or 180 - a, whichever is smaller, 0 with fewer than two views; and ``depth_std_m (N,)``, the standard
    deviation of the position along its worst direction (nearly along the rays) for
    ``noise_px`` of pixel noise in every view (inf where undetermined, NaN where xyz is).
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    used = np.asarray(used, dtype=bool).reshape(len(cams), -1)
    H = _information(_extrinsics(cams), _focal_px(cams), xyz, used)
    lam = np.linalg.eigvalsh(H)
    par = np.degrees(2 * np.arcsin(np.sqrt(_parallax_sin2(lam))))
    with np.errstate(divide="ignore"):
        std = float(noise_px) / np.sqrt(np.maximum(lam[:, 0], 0.0))
    one = used.sum(0) < 2  # (rank 2 at most: rounding leaves a tiny smallest eigenvalue)
    par, std = np.where(one, 0.0, par), np.where(one, np.inf, std)
    fin = np.isfinite(xyz).all(-1)
    return np.where(fin, par, np.nan), np.where(fin, std, np.nan)


def _parallax_factor(q: np.ndarray, min_deg: float, full_deg: float) -> np.ndarray:
    """Confidence factor from q = sin^2(parallax / 2): 1 at and above full_deg, 0 at and below
    min_deg, in between linear in q (in the depth information 1 / depth variance)."""
    q_min, q_full = np.sin(np.radians(min_deg) / 2) ** 2, np.sin(np.radians(full_deg) / 2) ** 2
    if q_full <= q_min:
        return (q > q_min).astype(np.float64) if min_deg > 0 else np.ones_like(q)
    return np.clip((q - q_min) / (q_full - q_min), 0.0, 1.0)


def _gauss_newton(Rt, xn, w, xyz, iters: int):
    """Minimise sum_c w_c^2 |proj_c(X) - x_c|^2 over X, batched over N (few iterations): the
    squared weights, as the weighted DLT rows (w_c times each view's equations) have them."""
    for _ in range(iters):
        p, J, _ = _jacobian(Rt, xyz)  # (C, N, 2), (C, N, 2, 3)
        r = np.nan_to_num(p - xn)  # (C, N, 2)
        ww = (w**2)[..., None, None]
        H = np.einsum("cnak,cnal->nkl", J * ww, J) + 1e-12 * np.eye(3)
        g = np.einsum("cnak,cna->nk", J * ww, r)
        try:
            dx = np.linalg.solve(H, -g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        dx = np.where(np.isfinite(dx), dx, 0.0)
        xyz = xyz + dx
        if np.nanmax(np.abs(dx), initial=0.0) < 1e-10:
            break
    return xyz


def _deletion_error_px(Rt, f_px, xn, w, xyz):
    """(C, N) each view's error from the point xyz (N, 3) that the views w (C, N) > 0 give
    (weighted least squares), corrected for the pull the view itself has on that point.

    A view's reprojection error from a solution it is part of understates how far off it is:
    with four views the point moves about a quarter of the way towards a bad one, so a view
    1.3 times the threshold off reprojects within it (and a pair of it and a good view can
    win the pair consensus by putting every view within the threshold). Its error from the
    point the others alone would give overstates it where the others see poorly (two of
    them facing each other: their depth, which the view's error then sets, projects into
    it at several times their pixel noise). Between the two, the deletion residual
    d_v^2 = r_v^T (I - H_vv)^-1 r_v, r_v the view's residual (pixels) and H_vv its 2x2
    block of the (weighted) hat matrix, its leverage: to first order, by how much leaving
    the view out lowers the weighted sum of squared reprojection errors of all the views,
    in the view's own pixels (divided by its weight squared). A good view's d_v has the
    spread of its own pixel noise whatever the geometry. An error that only one other view
    can witness (for the rest it is depth) counts as a disagreement of two views, neither
    to blame: 1/sqrt(2) of it; a direction only the view itself determines (leverage 1)
    cannot show an error and is not counted.
    """
    p, J, z = _jacobian(Rt, xyz)  # (C, N, 2), (C, N, 2, 3), (C, N)
    J = J * f_px[:, None, None, None]  # pixels per metre
    r = np.nan_to_num((p - xn) * f_px[:, None, None])  # (C, N, 2) pixels
    ww = np.where(w > 0, w, 0.0) ** 2
    Jt = np.swapaxes(J, -1, -2)
    H = (Jt @ (J * ww[..., None, None])).sum(0) + 1e-12 * np.eye(3)
    hat = ww[..., None, None] * (J @ np.linalg.inv(H)[None] @ Jt)  # (C, N, 2, 2)
    mu, U = np.linalg.eigh(np.eye(2) - hat)
    proj = np.einsum("cnab,cna->cnb", U, r)  # r in the eigenbasis
    keep = mu > 1e-6  # a direction the view alone determines cannot show its error
    d2 = np.where(keep, proj**2 / np.where(keep, mu, 1.0), 0.0).sum(-1)
    return np.where(z > 0, np.sqrt(d2), np.inf)


def triangulate(
    cams: list[CameraModel],
    uv: np.ndarray,
    conf: np.ndarray | None = None,
    min_views: int = 2,
    max_error_px: float | None = None,
    min_conf: float = 0.0,
    refine_iters: int = 3,
    full_parallax_deg: float = DEFAULT_FULL_PARALLAX_DEG,
    min_parallax_deg: float = DEFAULT_MIN_PARALLAX_DEG,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate N points seen by C cameras.

    cams: C camera models (world → camera extrinsics).
    uv: (C, N, 2) distorted pixels; NaN = not seen.
    conf: (C, N) confidence in [0, 1] (None = all 1); a view with conf ≤ min_conf is unused.
    min_views: fewer consistent views than this → the point is NaN with confidence 0.
    max_error_px: a view whose reprojection error exceeds this is an outlier (at the final
        point; with four or more views its deletion residual, the error corrected for the
        pull the view has on the point: see _deletion_error_px); None =
        3 % of each camera's longer image side (58 px at 1920, 19 px at 640: body
        keypoint noise grows with the image, a fixed number fits no rig).
    refine_iters: Gauss-Newton steps on the weighted reprojection error after the DLT.
    full_parallax_deg, min_parallax_deg: a point whose views used meet at an effective
        parallax (:func:`conditioning`) under full_parallax_deg has its confidence scaled
        by its depth information relative to that at full_parallax_deg, reaching 0 at
        min_parallax_deg, at and below which it is not triangulated (NaN, confidence 0,
        no view used). 0 and 0 turn the check off.

    Returns ``xyz (N, 3)`` world metres (NaN where not triangulated), ``conf (N,)``
    the mean confidence of the views used (0 where not triangulated) times the parallax
    factor, and ``used (C, N)`` bool, the views that went into each point.
    """
    C = len(cams)
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim == 2:
        uv = uv[:, None, :]
    if uv.shape[0] != C or uv.shape[-1] != 2:
        raise ValueError(f"uv must be (C={C}, N, 2), got {uv.shape}")
    if not 0.0 <= min_parallax_deg <= full_parallax_deg < 180.0:
        raise ValueError(f"need 0 <= min_parallax_deg ({min_parallax_deg}) <= full_parallax_deg "
                         f"({full_parallax_deg}) < 180")
    N = uv.shape[1]
    w = np.ones((C, N)) if conf is None else np.asarray(conf, dtype=np.float64).reshape(C, N)
    w = np.where(np.isfinite(w), w, 0.0)
    xn = undistort_views(cams, uv)
    valid = np.isfinite(xn).all(-1) & (w > min_conf)
    w = np.where(valid, w, 0.0)
    min_views = max(2, int(min_views))
    Rt = _extrinsics(cams)
    f_px = _focal_px(cams)
    thr = _thresholds(cams, max_error_px)[:, None]

    xyz = np.full((N, 3), np.nan)
    used = np.zeros((C, N), dtype=bool)
    n_valid = valid.sum(0)
    todo = n_valid >= min_views
    if not todo.any() or C < 2:
        return xyz, np.zeros(N), used

    # 1. all valid views together; points whose views all agree are done.
    X_all = _dlt(Rt, xn, w)
    err, z = _residuals_px(Rt, f_px, X_all, xn)
    ok_view = (err < thr) & (z > 0) & valid
    agree = todo & (ok_view == valid).all(0)
    inl = np.where(agree[None], valid, False)

    # 2. consensus over view pairs for the others.
    rest = todo & ~agree
    if rest.any():
        idx = np.flatnonzero(rest)
        best_n = np.full(idx.size, -1)
        best_cost = np.full(idx.size, np.inf)
        best_inl = np.zeros((C, idx.size), dtype=bool)
        xr, wr, vr = xn[:, idx], w[:, idx], valid[:, idx]
        for a, b in combinations(range(C), 2):
            wp = np.zeros_like(wr)
            wp[a], wp[b] = wr[a], wr[b]
            pair_ok = vr[a] & vr[b]
            if not pair_ok.any():
                continue
            Xp = _dlt(Rt, xr, wp)
            e, zz = _residuals_px(Rt, f_px, Xp, xr)
            il = (e < thr) & (zz > 0) & vr & pair_ok[None]
            n = il.sum(0)
            cost = np.where(il, wr * np.minimum(e, thr), 0).sum(0) / np.maximum(
                np.where(il, wr, 0).sum(0), 1e-12)
            better = pair_ok & ((n > best_n) | ((n == best_n) & (cost < best_cost)))
            best_n = np.where(better, n, best_n)
            best_cost = np.where(better, cost, best_cost)
            best_inl[:, better] = il[:, better]
        inl[:, idx] = best_inl

    enough = inl.sum(0) >= min_views
    inl &= enough[None]

    # 3. final weighted solve on the inliers, then Gauss-Newton; then each inlier view is
    # judged at the final point: a view whose deletion residual (_deletion_error_px; with two
    # views, its reprojection error) exceeds the threshold is no inlier. The worst such view
    # of a point is dropped and the point solved again, until every view passes.
    todo = enough.copy()
    for _ in range(C):  # a drop leaves >= 2 views at most C - 2 times
        sel = np.flatnonzero(todo)
        if sel.size == 0:
            break
        wi = np.where(inl[:, sel], w[:, sel], 0.0)
        Xf = _dlt(Rt, xn[:, sel], wi)
        if refine_iters > 0:
            Xg = _gauss_newton(Rt, xn[:, sel], wi, Xf, refine_iters)
            Xf = np.where(np.isfinite(Xg).all(-1, keepdims=True), Xg, Xf)
        xyz[sel] = Xf
        fin = np.isfinite(Xf).all(-1)
        e, zz = _residuals_px(Rt, f_px, np.where(fin[:, None], Xf, 0.0), xn[:, sel])
        e = np.where(zz > 0, e, np.inf)
        many = wi.astype(bool).sum(0) >= DELETION_MIN_VIEWS
        if many.any():
            e[:, many] = _deletion_error_px(Rt, f_px, xn[:, sel[many]], wi[:, many], np.where(fin[many, None], Xf[many], 0.0))
        s = np.where(inl[:, sel], np.nan_to_num(e, nan=np.inf) / thr, -np.inf)
        worst = np.argmax(s, axis=0)
        out = fin & (s[worst, np.arange(sel.size)] > 1)
        inl[worst[out], sel[out]] = False
        todo[:] = False
        todo[sel[out]] = inl[:, sel[out]].sum(0) >= min_views
        enough[sel[out]] = todo[sel[out]]
        xyz[sel[out]] = np.nan
    inl &= enough[None]
    used = inl & np.isfinite(xyz).all(-1)[None]

    # 4. parallax: the depth of nearly parallel rays is barely determined.
    factor = np.ones(N)
    if full_parallax_deg > 0:
        q = _parallax_sin2(np.linalg.eigvalsh(_information(Rt, f_px, xyz, used)))
        factor = _parallax_factor(q, min_parallax_deg, full_parallax_deg)
        used &= (factor > 0)[None]
    n_used = used.sum(0)
    conf_out = np.where(n_used >= min_views, np.where(used, w, 0).sum(0) / np.maximum(n_used, 1), 0.0) * factor
    xyz[n_used < min_views] = np.nan
    return xyz, conf_out, used


def correct_swaps(
    cams: list[CameraModel],
    uv: np.ndarray,
    conf: np.ndarray,
    groups: list[list[tuple[int, int]]],
    min_conf: float = 0.3,
    max_error_px: float | None = None,
    ratio: float = 0.5,
    prior: np.ndarray | None = None,
    anatomy: Anatomy | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left/right label swaps of single views, found against the other views and undone.

    A 2D detector that sees a person from behind or from the side often labels the left
    leg as the right one in that view only. Per-point consensus cannot always outvote it
    (with three views, a pair of a right and a swapped ray can reproject within the outlier
    threshold and win a tie), so the fused keypoint lands between the legs, tens of cm off.
    Here each view is checked against the triangulation of the others: a group of (left,
    right) point pairs (``groups``, e.g. the legs) whose observations sit more than the
    outlier threshold (as in :func:`triangulate`) from that reference, and less than
    ``ratio`` times as far once the view's left and right are exchanged, is exchanged.
    One (view, group) per round, the clearest first, until none qualifies.

    ``prior`` (N, 3): where the points were a moment ago (the previous frame set's fused
    keypoints, world frame; NaN = unknown). With three views a swapped ray can agree with
    another view's, so the others' DLT may blame the right view; an exchange is not made
    when the view's group as it is lies closer to the prior's projection than exchanged
    (over the pairs whose both points the prior knows, at least two).

    Two views (:func:`_correct_swaps_two`) need the prior or the ``anatomy``: the views can
    show that their labels disagree, never which of them is wrong (exchanging either gives
    the same points, named the other way round), so the prior names them, or, where it knows
    nothing of the group (the first frames, after a gap), the body's handedness does; with
    neither nothing is changed.

    uv (C, N, 2) pixels, conf (C, N); -> (uv, conf) with the swaps undone (copies) and
    ``swapped (C, G)`` bool.
    """
    C = len(cams)
    uv = np.array(uv, dtype=np.float64)
    conf = np.array(conf, dtype=np.float64)
    swapped = np.zeros((C, len(groups)), dtype=bool)
    if C == 2 and groups and (prior is not None or anatomy is not None):
        return _correct_swaps_two(cams, uv, conf, groups, min_conf, max_error_px, ratio, prior, swapped, anatomy)
    if C < 3 or not groups:
        return uv, conf, swapped
    idx = np.array(sorted({i for g in groups for pair in g for i in pair}))
    pos = {k: j for j, k in enumerate(idx)}
    partner = np.arange(len(idx))
    group = np.empty(len(idx), dtype=np.int64)
    for gi, g in enumerate(groups):
        for a, b in g:
            partner[pos[a]], partner[pos[b]] = pos[b], pos[a]
            group[pos[a]] = group[pos[b]] = gi
    thr = _thresholds(cams, max_error_px)
    Rt = _extrinsics(cams)
    f_px = _focal_px(cams)
    known = None
    if prior is not None:
        Xp = np.asarray(prior, dtype=np.float64)[idx]
        fin = np.isfinite(Xp).all(-1)
        known = fin & fin[partner]  # the point and its partner: the exchange can be judged
        if known.sum() < 2:
            known = None
        else:
            prior_px = [np.where(fin[:, None], cam.project(np.where(fin[:, None], Xp, 0.0)), np.nan) for cam in cams]
    for _ in range(C * len(groups)):
        xn = undistort_views(cams, uv[:, idx])
        w = np.where(np.isfinite(xn).all(-1) & (conf[:, idx] > min_conf), conf[:, idx], 0.0)
        # the common case first: all views agree on every point (no view can be swapped)
        err, _z = _residuals_px(Rt, f_px, _dlt(Rt, xn, w), xn)
        if not ((w > 0) & np.isfinite(err) & (err >= thr[:, None])).any():
            break
        best = None
        for v in range(C):
            others = [c for c in range(C) if c != v]
            X = _dlt(Rt[others], xn[others], w[others])  # the reference: the other views' DLT
            seen = np.isfinite(X).all(-1)
            if seen.sum() < 2:
                continue
            P = np.full((len(idx), 2), np.nan)
            P[seen] = cams[v].project(X[seen])
            obs = uv[v, idx]
            e_as = np.linalg.norm(P - obs, axis=-1)  # each observation against its own point
            e_sw = np.linalg.norm(P[partner] - obs, axis=-1)  # ... and against its partner's
            ok = (w[v] > 0) & np.isfinite(e_as) & np.isfinite(e_sw)
            for gi in range(len(groups)):
                m = ok & (group == gi)
                if m.sum() < 2:
                    continue
                m_as, m_sw = float(e_as[m].mean()), float(e_sw[m].mean())
                if not (m_as > thr[v] and m_sw < ratio * m_as and (best is None or m_as - m_sw > best[0])):
                    continue
                if known is not None and (mk := m & known).sum() >= 2:
                    pp = prior_px[v]
                    if np.linalg.norm(pp - obs, axis=-1)[mk].mean() < np.linalg.norm(pp[partner] - obs, axis=-1)[mk].mean():
                        continue  # as it is, the view agrees with where the body just was
                best = (m_as - m_sw, v, gi)
        if best is None:
            break
        _, v, gi = best
        for a, b in groups[gi]:
            uv[v, [a, b]] = uv[v, [b, a]]
            conf[v, [a, b]] = conf[v, [b, a]]
        swapped[v, gi] = ~swapped[v, gi]
    return uv, conf, swapped


class Anatomy(NamedTuple):
    """Keypoint indices that tell a body's left from its right without trusting any view's
    left/right labels (:func:`handedness`): the nose and the (left, right) pairs of the ears,
    shoulders, hips, big toes and heels, whose midpoints do not depend on the labels."""

    nose: int
    ears: tuple[int, int]
    shoulders: tuple[int, int]
    hips: tuple[int, int]
    toes: tuple[int, int]
    heels: tuple[int, int]


HANDEDNESS_MIN = 0.3  # |cos| below which the body's left is not told (a lateral axis ~73 deg off)
MIXED_RATIO = 0.1  # exchanged, a group that reprojects this much better had its labels mixed
# |unit up x (the head's + the feet's unit forward)| below which the body's left is not told:
# the cues lie along the up axis or cancel (bent forward looking ahead; prone, looking ahead,
# toes pointed), and what is left of the cross product is noise. Upright, crouched, sitting or
# lying on the back: 1.4-2
LATERAL_MIN = 0.5


def handedness(cams: list[CameraModel], uv: np.ndarray, conf: np.ndarray, anatomy: Anatomy,
               min_conf: float = 0.3) -> np.ndarray | None:
    """The body's left as a unit vector (world frame), from label-free points only, or None.

    Up runs from the hips' midpoint to the shoulders'; forward is the sum of two unit
    directions, the head's (ears' midpoint to nose) and the feet's (heels' midpoint to big
    toes'), each a midpoint of a left/right pair in every view and so the same whichever way a
    view names them; a person's left is up x forward (x left, y up, z forward: right-handed,
    as a calibration's world frame is). Each point needs two views above ``min_conf``; a cue
    that is missing gives None (either alone told the wrong side on 2 of 135 disagreeing
    pairs of the Pose2Sim demo, the sum on none), and so does a forward along up or one whose
    cues cancel (:data:`LATERAL_MIN`)."""
    def mid(pair):
        a, b = pair
        return (uv[:, a] + uv[:, b]) / 2, np.minimum(conf[:, a], conf[:, b])

    pts = [(uv[:, anatomy.nose], conf[:, anatomy.nose])] + [mid(p) for p in (
        anatomy.ears, anatomy.shoulders, anatomy.hips, anatomy.toes, anatomy.heels)]
    u = np.stack([p for p, _ in pts], 1)
    xn = undistort_views(cams, u)
    w = np.stack([c for _, c in pts], 1)
    w = np.where(np.isfinite(xn).all(-1) & (w > min_conf), w, 0.0)
    if ((w > 0).sum(0) < 2).any():
        return None
    nose, ears, shoulders, hips, toes, heels = _dlt(_extrinsics(cams), xn, w)
    up = shoulders - hips
    fwd = [nose - ears, toes - heels]
    n = [np.linalg.norm(v) for v in [up, *fwd]]
    if not (np.isfinite(n).all() and min(n) > 1e-6):
        return None
    left = np.cross(up / n[0], fwd[0] / n[1] + fwd[1] / n[2])
    nl = np.linalg.norm(left)
    return left / nl if nl >= LATERAL_MIN else None


def _correct_swaps_two(cams, uv, conf, groups, min_conf, max_error_px, ratio, prior, swapped, anatomy=None):
    """:func:`correct_swaps` for two views (uv, conf already copies; a prior (N, 3) or an
    anatomy given).

    Per group, over the points that both views see together with their partners (at least
    two): the group triangulated as it is and with view 1's left and right exchanged, each
    scored by its reprojection errors relative to the outlier threshold (as in
    :func:`triangulate`), the mean over both views. The exchange must explain the views
    better than the labels as they are, and either the labels as they are fail the threshold
    while the exchange errs less than ``ratio`` times as much (the views see different legs
    under one name), or the exchanged points lie less than ``ratio`` times as far from the
    prior as the points as they are (mean distance over the points whose partners the prior
    also knows, at least two): two views can agree within the threshold on a left and a right
    ray when the legs lie along the cameras' epipolar lines. The prior also decides which
    view is exchanged: the one whose labels leave the points farther from it.

    Where the prior knows fewer than two of the group's points with their partners (none
    given, or the body was not seen a moment ago), the body's handedness (:func:`handedness`,
    from ``anatomy``) stands in for it. The group's first pair is its root across the body
    (the hips, the shoulders, the eyes). The labels are taken to be mixed when the first rule
    holds, or the exchange reprojects MIXED_RATIO times as well or better, or (views that
    agree on mixed labels, as in the second rule's case) the root pair as it is lies less
    across the body than exchanged (its cos to the body's left smaller by HANDEDNESS_MIN);
    the exchanged root pair, named as view 0 names it, then points along the body's left or
    against it (|cos| at least HANDEDNESS_MIN), which names the view. Undecided, nothing is
    changed."""
    Rt = _extrinsics(cams)
    f_px = _focal_px(cams)
    thr = _thresholds(cams, max_error_px)[:, None]
    Xp = np.full((uv.shape[1], 3), np.nan) if prior is None else np.asarray(prior, dtype=np.float64)
    # every group's points at once (one undistortion, one DLT as they are and one exchanged):
    # position k holds point idx[k], its partner at partner[k], its group's positions in span
    idx, partner, span = [], [], []
    for g in groups:
        o, n = len(idx), len(g)
        idx += [a for a, _ in g] + [b for _, b in g]
        partner += list(range(o + n, o + 2 * n)) + list(range(o, o + n))
        span.append(slice(o, o + 2 * n))
    idx, partner = np.array(idx), np.array(partner)
    xn = undistort_views(cams, uv[:, idx])
    w = np.where(np.isfinite(xn).all(-1) & (conf[:, idx] > min_conf), conf[:, idx], 0.0)
    both = (w > 0).all(0)
    pair_seen = both & both[partner]
    x_ex, w_ex = xn.copy(), w.copy()
    x_ex[1], w_ex[1] = xn[1, partner], w[1, partner]
    X_as = _dlt(Rt, xn, w)
    X_ex = _dlt(Rt, x_ex, w_ex)  # named as view 0 names them
    fin = pair_seen & np.isfinite(X_as).all(-1) & np.isfinite(X_ex).all(-1)
    e_as, z_as = _residuals_px(Rt, f_px, np.where(fin[:, None], X_as, 0.0), xn)
    e_ex, z_ex = _residuals_px(Rt, f_px, np.where(fin[:, None], X_ex, 0.0), x_ex)
    s_as_k = np.where(z_as > 0, e_as / thr, np.inf).mean(0)  # per position, over both views
    s_ex_k = np.where(z_ex > 0, e_ex / thr, np.inf).mean(0)
    P = Xp[idx]
    known = fin & fin[partner] & np.isfinite(P).all(-1) & np.isfinite(P[partner]).all(-1)
    dist_as = np.linalg.norm(np.nan_to_num(X_as) - np.nan_to_num(P), axis=-1)
    dist_v0 = np.linalg.norm(np.nan_to_num(X_ex) - np.nan_to_num(P), axis=-1)  # view 0 names them right
    dist_v1 = np.linalg.norm(np.nan_to_num(X_ex[partner]) - np.nan_to_num(P), axis=-1)  # view 1 does
    left = None  # the body's left, once a group needs it (False: it cannot be told)
    for gi, (g, sl) in enumerate(zip(groups, span, strict=True)):
        if pair_seen[sl].sum() < 2 or fin[sl].sum() < 2:
            continue
        f = fin[sl]
        s_as, s_ex = float(s_as_k[sl][f].mean()), float(s_ex_k[sl][f].mean())
        if not s_ex < s_as:
            continue
        kn = known[sl]
        if kn.sum() >= 2:
            d_as, d_v0, d_v1 = (float(d[sl][kn].mean()) for d in (dist_as, dist_v0, dist_v1))
            if not ((s_as > 1.0 and s_ex < ratio * s_as) or min(d_v0, d_v1) < ratio * d_as):
                continue
            v = 1 if d_v0 <= d_v1 else 0
        else:  # no prior for the group: the labels mixed (below) and the body's handedness names the view
            if anatomy is None:
                continue
            if left is None:
                left = handedness(cams, uv, conf, anatomy, min_conf)
                if left is None:
                    left = False
            a, b = sl.start, sl.start + len(g)  # the root pair, named as view 0 names it
            if left is False or not (fin[a] and fin[b]):
                continue
            lr = X_ex[a] - X_ex[b]
            c = float(lr @ left) / max(float(np.linalg.norm(lr)), 1e-12)
            if abs(c) < HANDEDNESS_MIN:
                continue
            if not ((s_as > 1.0 and s_ex < ratio * s_as) or s_ex < MIXED_RATIO * s_as):
                # views that agree on mixed labels? As they are, the root pair lies less across
                # the body than exchanged, by a margin
                lr = X_as[a] - X_as[b]
                if not float(lr @ left) < (abs(c) - HANDEDNESS_MIN) * float(np.linalg.norm(lr)):
                    continue
            v = 1 if c > 0 else 0  # view 0 names the body's left as it is: view 1 is wrong
        for a, b in g:
            uv[v, [a, b]] = uv[v, [b, a]]
            conf[v, [a, b]] = conf[v, [b, a]]
        swapped[v, gi] = True
    return uv, conf, swapped

def reprojection_error(
    cams: list[CameraModel], xyz: np.ndarray, uv: np.ndarray, conf: np.ndarray | None = None
) -> np.ndarray:
    """(C, N) pixel distance between the (distorted) projection of xyz (N, 3) and uv (C, N, 2).

    NaN where the point or the observation is missing, or conf (C, N) is 0.
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    uv = np.asarray(uv, dtype=np.float64).reshape(len(cams), -1, 2)
    err = np.full(uv.shape[:2], np.nan)
    okp = np.isfinite(xyz).all(-1)
    for c, cam in enumerate(cams):
        m = okp & np.isfinite(uv[c]).all(-1)
        if conf is not None:
            m &= np.asarray(conf, dtype=np.float64).reshape(len(cams), -1)[c] > 0
        if m.any():
            err[c, m] = np.linalg.norm(cam.project(xyz[m]) - uv[c, m], axis=-1)
    return err


def triangulate_frames(cams, uv: np.ndarray, conf: np.ndarray | None = None, **kw):
    """Batch over frames: uv (C, T, K, 2), conf (C, T, K) → xyz (T, K, 3), conf (T, K), used (C, T, K)."""
    uv = np.asarray(uv, dtype=np.float64)
    C, T, K = uv.shape[:3]
    cf = None if conf is None else np.asarray(conf).reshape(C, T * K)
    xyz, c_out, used = triangulate(cams, uv.reshape(C, T * K, 2), cf, **kw)
    return xyz.reshape(T, K, 3), c_out.reshape(T, K), used.reshape(C, T, K)


def on_rays(cam: CameraModel, uv: np.ndarray, conf: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One view's keypoints placed in 3D by a recent estimate: each at the point of its
    camera ray nearest where ``prior`` (N, 3) world, NaN unknown) had it. What one calibrated
    view tells about a moving body when the others are not in its set (a slower camera's, an
    occluded one's): its own direction to every keypoint, with the depth of a moment ago
    (on the Pose2Sim demo, 60 fps, against the other views' triangulation: 29 mm mean one
    frame after the prior, 48 mm four frames after, against 122 mm for the single view lifted).

    uv (N, 2) distorted pixels, conf (N,) -> (xyz (N, 3) world, zeros where unplaced; conf
    (N,), 0 where the view did not see the keypoint, the prior does not know it, or the point
    would lie behind the camera)."""
    uv = np.asarray(uv, dtype=np.float64)
    conf = np.asarray(conf, dtype=np.float64)
    prior = np.asarray(prior, dtype=np.float64)
    ok = (conf > 0) & np.isfinite(uv).all(-1) & np.isfinite(prior).all(-1)
    xyz = np.zeros((len(uv), 3))
    c = np.zeros(len(uv))
    if not ok.any():
        return xyz, c
    xn = cam.undistort_points(uv[ok])
    d = np.concatenate([xn, np.ones((len(xn), 1))], axis=1)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    d_world = d @ cam.R  # (R^T d per row)
    centre = cam.center_world
    s = np.sum(d_world * (prior[ok] - centre), axis=1)
    front = s > 0
    idx = np.flatnonzero(ok)[front]
    xyz[idx] = centre + s[front, None] * d_world[front]
    c[idx] = conf[idx]
    return xyz, c


def swaps_against_prior(cam: CameraModel, uv: np.ndarray, conf: np.ndarray, groups: list[list[tuple[int, int]]],
                        prior: np.ndarray, min_conf: float = 0.3, max_error_px: float | None = None,
                        ratio: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`correct_swaps` for a view with no other view in its set: a group whose points
    lie farther than the outlier threshold from where ``prior`` (N, 3 world) projects, and
    less than ``ratio`` times as far exchanged (over at least two points seen and known), is
    exchanged. -> (uv, conf) copies, ``swapped (G,)`` bool."""
    uv = np.array(uv, dtype=np.float64)
    conf = np.array(conf, dtype=np.float64)
    prior = np.asarray(prior, dtype=np.float64)
    swapped = np.zeros(len(groups), dtype=bool)
    known = np.isfinite(prior).all(-1)
    if known.sum() < 2:
        return uv, conf, swapped
    P = np.full((len(prior), 2), np.nan)
    P[known] = cam.project(prior[known])
    thr = float(_thresholds([cam], max_error_px)[0])
    for gi, g in enumerate(groups):
        a = np.array([p[0] for p in g])
        b = np.array([p[1] for p in g])
        m = (conf[a] > min_conf) & (conf[b] > min_conf) & known[a] & known[b]
        if m.sum() < 1:  # (a pair: two points)
            continue
        a, b = a[m], b[m]
        e_as = np.concatenate([np.linalg.norm(P[a] - uv[a], axis=1), np.linalg.norm(P[b] - uv[b], axis=1)]).mean()
        e_sw = np.concatenate([np.linalg.norm(P[b] - uv[a], axis=1), np.linalg.norm(P[a] - uv[b], axis=1)]).mean()
        if e_as > thr and e_sw < ratio * e_as:
            uv[a], uv[b] = uv[b].copy(), uv[a].copy()
            conf[a], conf[b] = conf[b].copy(), conf[a].copy()
            swapped[gi] = True
    return uv, conf, swapped


def one_view(cam: CameraModel, uv: np.ndarray, conf: np.ndarray, prior: np.ndarray,
             groups: list[list[tuple[int, int]]] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A set's only calibrated view with a recent estimate ``prior``: its left/right swaps
    against the prior undone (:func:`swaps_against_prior`), then its keypoints on their rays
    (:func:`on_rays`). -> (xyz (N, 3), conf3 (N,), uv, conf (the view's, swaps undone),
    swapped (G,))."""
    if groups:
        uv, conf, swapped = swaps_against_prior(cam, uv, conf, groups, prior)
    else:
        uv, conf, swapped = np.asarray(uv, np.float64), np.asarray(conf, np.float64), np.zeros(0, bool)
    xyz, c3 = on_rays(cam, uv, conf, prior)
    return xyz, c3, uv, conf, swapped


def swaps_against_previous(uv: np.ndarray, conf: np.ndarray, prev_uv: np.ndarray, prev_conf: np.ndarray,
                           groups: list[list[tuple[int, int]]], scale_px: float, min_conf: float = 0.3,
                           min_move: float = 0.3, ratio: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A lone view's left/right swaps against its own previous frame, in the image (no
    camera model needed: an uncalibrated webcam too). Over the pairs seen in both frames
    above ``min_conf``, a group whose points as labelled lie more than ``min_move`` x
    ``scale_px`` from the previous frame's (a swap-free size of the body in pixels: its
    neck-hip length) and less than ``ratio`` times as far exchanged is swapped; one that
    moved that far and is nearer neither way (a frame that exchanged only some of its
    points) is unsure: the caller keeps the previous frame as the group's reference rather
    than this one. A real crossing of the legs or arms moves a few pixels a frame, under
    ``min_move``. -> ``swapped (G,)``, ``unsure (G,)`` bool; the caller exchanges the rows."""
    uv = np.asarray(uv, dtype=np.float64)
    prev_uv = np.asarray(prev_uv, dtype=np.float64)
    swapped = np.zeros(len(groups), dtype=bool)
    unsure = np.zeros(len(groups), dtype=bool)
    if not (np.isfinite(scale_px) and scale_px > 0):
        return swapped, unsure
    for gi, g in enumerate(groups):
        a = np.array([p[0] for p in g])
        b = np.array([p[1] for p in g])
        m = (conf[a] > min_conf) & (conf[b] > min_conf) & (prev_conf[a] > min_conf) & (prev_conf[b] > min_conf)
        if not m.any():
            continue
        a, b = a[m], b[m]
        e_as = np.concatenate([np.linalg.norm(uv[a] - prev_uv[a], axis=1),
                               np.linalg.norm(uv[b] - prev_uv[b], axis=1)]).mean()
        e_sw = np.concatenate([np.linalg.norm(uv[a] - prev_uv[b], axis=1),
                               np.linalg.norm(uv[b] - prev_uv[a], axis=1)]).mean()
        if not (np.isfinite(e_as) and np.isfinite(e_sw)) or e_as <= min_move * scale_px:
            continue
        swapped[gi] = e_sw < ratio * e_as
        unsure[gi] = not swapped[gi] and not e_as < ratio * e_sw
    return swapped, unsure
