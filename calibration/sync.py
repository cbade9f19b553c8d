"""Time offsets between cameras recorded without a shared clock, from the person's 2D keypoints.

Videos from separate devices (phones, webcams recorded one by one) start at different moments,
so frame k of one is not frame k of another, and a replay on one timeline triangulates
different instants. With the rig calibrated, the right offset is the one at which the two
views agree through the calibration: a keypoint seen by the reference camera at time τ and by
the other camera at the same instant lies on the epipolar line of the first. For each
candidate offset the other camera's keypoints are interpolated to the reference's frame times
(between the two frames that bracket each, as the pipeline aligns a set's views) and scored by
the symmetric epipolar distance in pixels; the offset is the minimum of the per-frame median
distance, averaged over the frames both saw: scored at the offsets (within ``±max_offset_s``)
that put the reference's frame times on the other camera's own frames (one frame period
apart), then refined between the best one's neighbours by the parabola through the three
scores. (Scored between frames, an interpolated keypoint is the mean of two detections, less
noisy than one, and the minimum drifted half a frame: -8 ms both ways between two views on
the Pose2Sim demo.) A person who
stands still gives every offset the same score: ``ambiguity_ms`` is the span of the offsets
scored within :data:`NEAR_BEST` of the best one, how sharply the offset is determined; an
estimate is not to be trusted when it spans more than :data:`MAX_AMBIGUITY_PERIODS` frame
periods, fewer than :data:`MIN_FRAMES` frames were scored, the best score is the first or
last offset searched (the true offset may lie beyond ``max_offset_s``), or its error bar
``se_ms`` (block jackknife over :data:`JACKKNIFE_BLOCKS` parts of the reference's frames) is
more than :data:`MAX_AMBIGUITY_PERIODS` frame periods; ``problem`` says which.

Sign: ``offset_ms`` is what to add to the other camera's frame times to put them on the
reference camera's clock, which is ``[[cameras]] time_offset_ms`` (a camera whose recording
started 2 s before the reference's sees each moment 2 s later in its file: -2000 ms).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from mocapd.calibration.camera import CameraModel
from mocapd.fitting.types import LR_GROUPS, LR_MIRROR

#: scores within this fraction of the best are as good as it (the detector's own noise)
NEAR_BEST = 0.01
#: an estimate whose near-best offsets span more frame periods than this is not trusted (the
#: person hardly moved, or the views share too few keypoints)
MAX_AMBIGUITY_PERIODS = 2.0
#: frames the two views must share at the best offset
MIN_FRAMES = 10
#: an offset is scored only where the views share at least this fraction of the frames they
#: share at the offset that overlaps most (an offset that leaves a few frames of a short take
#: in common scores by chance: 11 of 100 frames gave cam02 -> cam03 of the demo 1.47 s)
MIN_OVERLAP = 0.5
#: keypoints a frame must share to be scored
MIN_KEYPOINTS = 6
#: two frames of one camera farther apart than this are not interpolated between
MAX_GAP_S = 0.1
#: the offset's error bar: estimated again with each of this many contiguous blocks of the
#: reference's frames left out (block jackknife); more than MAX_AMBIGUITY_PERIODS frame
#: periods is not trusted
JACKKNIFE_BLOCKS = 5


class Track(NamedTuple):
    """One camera's 2D keypoints over time: t_ns (T,), uv_px (T, N, 2), conf (T, N)."""

    t_ns: np.ndarray
    uv_px: np.ndarray
    conf: np.ndarray


def track_of(keypoints) -> Track | None:
    """The Track of one camera's ``Keypoints2p5D`` (any order; a frame time seen twice counted
    once), or None with fewer than two frames."""
    by_t: dict[int, object] = {}
    for kp in keypoints:
        by_t.setdefault(int(kp.timestamp_ns), kp)
    if len(by_t) < 2:
        return None
    ts = sorted(by_t)
    return Track(np.array(ts, np.int64), np.stack([by_t[t].uv_px for t in ts]).astype(np.float64),
                 np.stack([by_t[t].conf for t in ts]).astype(np.float64))


class SyncResult(NamedTuple):
    offset_ms: float  # add to the camera's frame times to put them on the reference's clock
    residual_px: float  # mean per-frame median epipolar distance at the offset
    frames: int  # frames scored at the offset
    ambiguity_ms: float  # the span of the offsets scored within NEAR_BEST of the best
    period_ms: float  # the camera's frame period (the grid's step)
    #: the best score was the first or last offset searched (the scores may fall further on)
    at_edge: bool = False
    #: the offset's standard error: how far it moves with a fifth of the frames left out
    #: (block jackknife over JACKKNIFE_BLOCKS; inf where some such estimate found nothing)
    se_ms: float = 0.0

    @property
    def reliable(self) -> bool:
        return self.problem is None

    @property
    def problem(self) -> str | None:
        """Why the offset is not to be trusted, in words (None: it is)."""
        if self.frames < MIN_FRAMES or not np.isfinite(self.offset_ms):
            return f"{self.frames} frame(s) with the person seen in both views, fewer than {MIN_FRAMES}"
        if self.at_edge:
            return (f"the best score, at {self.offset_ms:+.1f} ms, is the last one searched: the camera may be "
                    "further off")
        if not self.ambiguity_ms <= MAX_AMBIGUITY_PERIODS * self.period_ms:
            return (f"the offsets within {NEAR_BEST:.0%} of the best span {self.ambiguity_ms:.1f} ms, more than "
                    f"{MAX_AMBIGUITY_PERIODS:g} frames (the person hardly moved, or the views share too few keypoints)")
        if not self.se_ms <= MAX_AMBIGUITY_PERIODS * self.period_ms:
            return (f"the offset moves by ±{self.se_ms:.1f} ms when a fifth of the frames is left out, more than "
                    f"{MAX_AMBIGUITY_PERIODS:g} frames (too short a take, or too little movement in it)")
        return None


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def essential(ref: CameraModel, cam: CameraModel) -> np.ndarray:
    """E with x_camᵀ E x_ref = 0 for normalised coordinates of one world point."""
    R = cam.R @ ref.R.T
    t = cam.t - R @ ref.t
    return _skew(t) @ R


def _normalised(cam: CameraModel, tr: Track, min_conf: float):
    uv = np.asarray(tr.uv_px, np.float64)
    ok = (np.asarray(tr.conf, np.float64) >= min_conf) & np.isfinite(uv).all(-1)
    xn = np.full(uv.shape, np.nan)
    if ok.any():
        xn[ok] = cam.undistort_points(uv[ok])
    return xn, ok


def _interpolate(t_ns: np.ndarray, xn: np.ndarray, ok: np.ndarray, at_ns: np.ndarray, max_gap_ns: float):
    """(M, N, 2) the track's keypoints at ``at_ns`` between the two frames bracketing each
    (NaN where a frame did not see one, or the two are more than ``max_gap_ns`` apart)."""
    i = np.searchsorted(t_ns, at_ns, side="right") - 1
    inside = (i >= 0) & (i < len(t_ns) - 1)
    i = np.clip(i, 0, max(len(t_ns) - 2, 0))
    j = np.minimum(i + 1, len(t_ns) - 1)
    span = (t_ns[j] - t_ns[i]).astype(np.float64)
    inside &= (span > 0) & (span <= max_gap_ns)
    w = np.where(inside, (at_ns - t_ns[i]) / np.where(span > 0, span, 1.0), 0.0)[:, None, None]
    out = (1.0 - w) * xn[i] + w * xn[j]
    good = inside[:, None] & ok[i] & ok[j]
    return np.where(good[..., None], out, np.nan)


def _epipolar(E: np.ndarray, f_ref: float, f_cam: float, x_ref: np.ndarray, x_cam: np.ndarray) -> np.ndarray:
    """(M, N) symmetric epipolar distance in pixels of each keypoint (NaN where either is unseen)."""
    a = np.concatenate([x_ref, np.ones(x_ref.shape[:-1] + (1,))], axis=-1)
    b = np.concatenate([x_cam, np.ones(x_cam.shape[:-1] + (1,))], axis=-1)
    la = a @ E.T  # lines in the camera's image: E x_ref
    lb = b @ E  # lines in the reference's image: Eᵀ x_cam
    num = np.abs(np.sum(b * la, axis=-1))
    return 0.5 * (f_cam * num / np.hypot(la[..., 0], la[..., 1]) + f_ref * num / np.hypot(lb[..., 0], lb[..., 1]))


_GROUP_KPS = [np.array([k for pair in g for k in pair]) for g in LR_GROUPS]


def _frame_scores(E: np.ndarray, f_ref: float, f_cam: float, x_ref: np.ndarray, x_cam: np.ndarray) -> np.ndarray:
    """(M,) each reference frame's median symmetric epipolar distance in pixels (NaN: fewer than
    MIN_KEYPOINTS keypoints seen in both). A left/right group (legs, arms, face) the camera's detector labelled the other way round
    in a frame is scored exchanged back: per frame and group, the labelling whose mean
    distance is lower (as the fusion undoes such swaps; the Pose2Sim demo's cam02 exchanges
    its legs and arms for 40 frames, which otherwise outweighs the timing in its scores)."""
    d = _epipolar(E, f_ref, f_cam, x_ref, x_cam)
    flip = _epipolar(E, f_ref, f_cam, x_ref, x_cam[:, LR_MIRROR])
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # (a group unseen in a frame: NaN means)
        for g in _GROUP_KPS:
            better = np.nanmean(flip[:, g], axis=1) < np.nanmean(d[:, g], axis=1)
            d[:, g] = np.where(better[:, None], flip[:, g], d[:, g])
    valid = np.isfinite(d)
    use = valid.sum(axis=1) >= MIN_KEYPOINTS
    out = np.full(len(d), np.nan)
    if use.any():
        out[use] = np.nanmedian(np.where(valid[use], d[use], np.nan), axis=1)
    return out


def _best(grid: np.ndarray, scores: np.ndarray, step: float, keep: np.ndarray | None = None):
    """The offset (ns) whose mean per-frame score (``scores`` (G, M), over the reference frames
    ``keep``) is lowest, refined between its neighbours by the parabola through the three:
    (offset, its score, frames scored, index in grid, the costs (G,)), or None where no offset
    has enough frames."""
    sc = scores if keep is None else np.where(keep[None], scores, np.nan)
    frames = np.isfinite(sc).sum(axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # (an offset with no frame: its mean NaN)
        costs = np.where(frames >= max(MIN_FRAMES, MIN_OVERLAP * frames.max(initial=0)), np.nanmean(sc, axis=1), np.inf)
    if not np.isfinite(costs).any():
        return None
    i = int(np.argmin(costs))
    off, res = grid[i], float(costs[i])
    if 0 < i < len(grid) - 1 and np.isfinite(costs[i - 1]) and np.isfinite(costs[i + 1]):
        cm, c0, cp = costs[i - 1], costs[i], costs[i + 1]
        curv = cm - 2 * c0 + cp
        if curv > 0:
            off += 0.5 * step * (cm - cp) / curv
            res = float(c0 - (cm - cp) ** 2 / (8 * curv))
    return off, res, int(frames[i]), i, costs


def estimate_offset(ref: CameraModel, ref_track: Track, cam: CameraModel, track: Track, *,
                    max_offset_s: float = 2.0, min_conf: float = 0.5) -> SyncResult:
    """The time offset of ``track``'s camera against ``ref_track``'s (see the module)."""
    t_r = np.asarray(ref_track.t_ns, np.int64)
    t_c = np.asarray(track.t_ns, np.int64)
    for name, t in (("reference", t_r), ("camera", t_c)):
        if t.ndim != 1 or len(t) < 2 or np.any(np.diff(t) <= 0):
            raise ValueError(f"sync: the {name}'s frame times must be at least two, increasing")
    x_r, _ = _normalised(ref, ref_track, min_conf)  # (NaN where unseen)
    x_c, ok_c = _normalised(cam, track, min_conf)
    E = essential(ref, cam)
    f_r, f_c = float(np.mean(np.diag(ref.K)[:2])), float(np.mean(np.diag(cam.K)[:2]))
    gap = MAX_GAP_S * 1e9

    def scores(off_ns: float) -> np.ndarray:
        return _frame_scores(E, f_r, f_c, x_r, _interpolate(t_c, x_c, ok_c, t_r - off_ns, gap))

    # candidates where the reference's frame times fall on the camera's own frames (its frame
    # period apart): an interpolated keypoint is the mean of two detections, less noisy than
    # one, so scoring between frames would favour offsets half a frame off; the minimum is
    # then refined between its two neighbours by the parabola through the three scores
    step = float(np.median(np.diff(t_c)))
    base = float(t_r[0] - t_c[0])
    k = np.arange(np.floor((-max_offset_s * 1e9 - base) / step), np.ceil((max_offset_s * 1e9 - base) / step) + 1)
    grid = base + k * step
    per_frame = np.stack([scores(o) for o in grid])  # (G, reference frames)
    best = _best(grid, per_frame, step)
    if best is None:
        n_max = int(np.isfinite(per_frame).sum(axis=1).max(initial=0))
        return SyncResult(float("nan"), float("nan"), n_max, float("inf"), step / 1e6)
    off, res, n, i, costs = best
    near = grid[costs <= costs[i] * (1 + NEAR_BEST)]
    # the error bar: the same estimate with each of JACKKNIFE_BLOCKS contiguous blocks of the
    # reference's frames left out (the span of near-best scores said 0 ms for offsets that moved
    # by 25 ms when a fifth of the demo's frames went, and by 60 ms on a fifth of the take)
    blocks = np.array_split(np.arange(len(t_r)), JACKKNIFE_BLOCKS)
    held = [_best(grid, per_frame, step, ~np.isin(np.arange(len(t_r)), b)) for b in blocks]
    if any(h is None for h in held):
        se = float("inf")
    else:
        th = np.array([h[0] for h in held])
        se = float(np.sqrt((len(th) - 1) / len(th) * np.sum((th - th.mean()) ** 2)))
    # the best at the first or last offset searched is no minimum: the true offset may lie
    # beyond --max-offset-s (it was taken as that edge, with a span of 0)
    return SyncResult(off / 1e6, res, n, float(near.max() - near.min()) / 1e6, step / 1e6,
                      at_edge=i in (0, len(grid) - 1), se_ms=se / 1e6)


class PairCheck(NamedTuple):
    """Two cameras other than the reference timed against each other: ``pair_ms`` (what to add
    to ``b``'s frame times to put them on ``a``'s clock, :func:`estimate_offset` of the pair)
    against ``through_ms`` (what their offsets against the reference say: o_b - o_a)."""

    a: str
    b: str
    pair_ms: float
    through_ms: float

    @property
    def off_ms(self) -> float:
        return self.pair_ms - self.through_ms


def pair_checks(cams: dict, tracks: dict, offsets_ms: dict, **kw) -> list[PairCheck]:
    """Each pair of the cameras in ``offsets_ms`` (their offsets against one reference, which
    is not among them) timed directly, where that pair's own estimate is determined: offsets
    that add up around every triangle agree within the detector's noise; on the Pose2Sim demo
    they did not (cam02 -> cam03 -17.7 ms, -58.5 through cam01), a bias of the epipolar score
    that no single pair shows. ``kw`` goes to :func:`estimate_offset`."""
    names = list(offsets_ms)
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            r = estimate_offset(cams[a], tracks[a], cams[b], tracks[b], **kw)
            if r.reliable:
                out.append(PairCheck(a, b, r.offset_ms, offsets_ms[b] - offsets_ms[a]))
    return out
