"""SMPL-layout body models in numpy: the npz format, linear blend skinning, O(joints) keypoints.

The body-model file (``.npz``, read with ``allow_pickle=False``)
----------------------------------------------------------------
==================  ==================  ===========================================
key                 shape / dtype       meaning
==================  ==================  ===========================================
``kind``            str                 ``"mocapd-body-model"``
``format_version``  int                 1
``name``            str                 e.g. ``"open"``
``v_template``      (V, 3) float        rest-pose vertices, metres, y up, facing +z
``shapedirs``       (V, 3, B) float     shape blend shapes (per unit beta)
``posedirs``        (V, 3, 207) float   optional pose blend shapes (SMPL layout)
``J_regressor``     (24, V) float       joints as linear functions of vertices
``weights``         (V, 24) float       skinning weights, rows sum to 1
``parents``         (24,) int           SMPL parents, root = -1
``faces``           (F, 3) int          triangles
``kp_regressor``    (26, V) float       Halpe-26 keypoints from vertices
``joint_names``     (24,) str           optional
``keypoint_names``  (26,) str           optional
``licence``         str                 optional, free text
``provenance``      str                 optional, free text (JSON)
``gender``          str                 optional: ``"neutral"``, ``"male"`` or ``"female"``
==================  ==================  ===========================================

``BodyModel.gender`` is the body's gender when it is known (AMASS's ``gender``: "neutral",
"male" or "female"), else None: the npz's ``gender`` key; for a user's SMPL file its own
``gender`` key, else the official file name (:func:`mocapd.fitting.smpl_io.smpl_gender`);
the open body is ``"neutral"`` (:data:`OPEN_BODY_GENDER`).

Forward pass (SMPL's, numbered as in the code below)::

    1. v_shaped = v_template + shapedirs . betas           (T?, V, 3)
    2. J        = J_regressor @ v_shaped                    (T?, 24, 3)
    3. R        = rodrigues(pose)                           (T, 24, 3, 3)
    4. v_posed  = v_shaped + posedirs . (R[1:] - I)         (only with posedirs)
    5. forward kinematics: global rotations G_j, posed joints P_j
    6. skinning transforms A_j(x) = G_j (x - J_j) + P_j
    7. v        = sum_j weights[:, j] A_j(v_posed)
    8. out      = scale * v + trans

Keypoints without a skinning pass: ``kp_k = sum_i K_ki v_i`` and v_i is a
weight-blend of the A_j, so ``kp_k = sum_j (G_j p_kj + (P_j - G_j J_j) c_kj)``
with ``c_kj = sum_i K_ki w_ij`` and ``p_kj = sum_i K_ki w_ij v_i`` — fixed
joint-frame offsets (``p_kj`` linear in betas, precomputed as a template part
plus a shape part). Only the (keypoint, joint) pairs with a non-zero ``c_kj``
are kept (a few per keypoint), so a frame costs ~100 3x3 products. With
posedirs the pose-blend offsets of step 4 enter the same sum through a
precomputed per-pair (3, 207) matrix, so keypoints stay EXACTLY equal to
``kp_regressor @ vertices`` (cost ~100 x 621 MACs, still no per-vertex work).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mocapd.daemon.errors import ModelError
from mocapd.fitting.rotations import rotvec_to_rotmat
from mocapd.fitting.types import HALPE_26, HALPE_BONES, N_JOINTS, N_KP, SMPL_JOINTS, SMPL_PARENTS

__all__ = ["BodyModel", "GENDERS", "KeypointPairs", "load_body_model", "save_body_model", "OPEN_BODY_GENDER",
           "OPEN_BODY_PATH"]

FORMAT_KIND = "mocapd-body-model"
FORMAT_VERSION = 1
OPEN_BODY_PATH = Path(__file__).resolve().parent.parent / "models" / "open_body.npz"
_N_POSE_FEAT = (N_JOINTS - 1) * 9  # 207
#: the genders a body model can be (AMASS's ``gender`` values; readers pick the SMPL file by it)
GENDERS = ("neutral", "male", "female")
#: the open body's: its shape space was sampled over the whole of anny's gender range
#: (``provenance`` sampling.gender uniform 0..1), so it is neither male nor female
OPEN_BODY_GENDER = "neutral"


@dataclass(frozen=True)
class KeypointPairs:
    """The O(joints) keypoint structure: ``kp[k] += G[j] @ p + (P[j] - G[j] @ J[j]) * c``
    summed over pairs ``(k, j)``.

    kp_index, joint_index: (N,) int — the pair's keypoint and joint.
    c: (N,) — summed skinning weight of the pair (sums to 1 per keypoint).
    p_template: (N, 3), p_dirs: (N, 3, B) — weighted rest-pose vertex sum,
        ``p = p_template + p_dirs @ betas``.
    p_posedirs: (N, 3, 207) or None — same sum over posedirs.
    scatter: (26, N) 0/1 — sums pair contributions into keypoints.
    """

    kp_index: np.ndarray
    joint_index: np.ndarray
    c: np.ndarray
    p_template: np.ndarray
    p_dirs: np.ndarray
    p_posedirs: np.ndarray | None
    scatter: np.ndarray  # (26, N) 0/1: sums pair contributions into keypoints


class BodyModel:
    """An SMPL-layout body model with numpy forward passes.

    Poses: (T, 72) / (T, 24, 3) local axis-angle, or one pose (72,) / (24, 3)
    (then T = 1). betas: (B',) or (T, B'); B' < B: the missing ones are 0; B' > B: the
    extra ones must be 0 (so a consumer written for 10 betas may pass zero-padded betas to
    a model with fewer).
    trans: (3,) or (T, 3). scale: scalar or (T,), > 0. Posed point =
    scale * model-space point + trans. Every output has a leading T axis. Other shapes, NaN
    or inf in any argument, and scale <= 0 (a collapsed or mirrored body) are a ValueError
    naming the argument. Long sequences are computed in chunks of frames (the temporaries
    stay those of a chunk). stature_m / bone_lengths / rest_keypoints describe one shape:
    betas (B,).
    """

    def __init__(
        self,
        v_template,
        shapedirs,
        J_regressor,
        weights,
        parents,
        faces,
        kp_regressor,
        posedirs=None,
        name: str = "body",
        joint_names=SMPL_JOINTS,
        keypoint_names=HALPE_26,
        meta: dict | None = None,
        gender: str | None = None,
    ) -> None:
        f = np.float64
        self.name = str(name)
        who = f"body model {self.name!r}"
        if gender is not None and gender not in GENDERS:
            raise ModelError(f"{who}: gender must be one of {', '.join(GENDERS)} (or unknown), got {gender!r}")
        self.gender = gender  # None: not known
        self.v_template = _dense(v_template, f, "v_template", who)
        if self.v_template.ndim != 2 or self.v_template.shape[1] != 3:
            raise ModelError(f"{who}: v_template must be (V, 3), got {self.v_template.shape}")
        V = self.v_template.shape[0]
        if V == 0:  # (numpy's "cannot reshape array of size 0" from the blend shapes, before)
            raise ModelError(f"{who}: v_template has no vertices (V = 0)")
        self.shapedirs = _blend_shapes(_dense(shapedirs, f, "shapedirs", who), V, "shapedirs", who)
        if self.shapedirs.shape[2] == 0:
            raise ModelError(f"{who}: shapedirs {self.shapedirs.shape} has no shape components "
                             "(B = 0 betas)")  # fmt: skip
        self.J_regressor = _dense(J_regressor, f, "J_regressor", who)
        self.weights = _dense(weights, f, "weights", who)
        self.parents = _dense(parents, np.int64, "parents", who)
        self.parents[self.parents >= 2**31] = -1  # SMPL pkl: root parent 4294967295
        self.faces = _dense(faces, np.int64, "faces", who)
        self.kp_regressor = _dense(kp_regressor, f, "kp_regressor", who)
        if posedirs is not None:
            pd = _blend_shapes(_dense(posedirs, f, "posedirs", who), V, "posedirs", who)
            posedirs = pd if np.any(pd) else None
        self.posedirs = posedirs
        self.joint_names = tuple(str(n) for n in joint_names)
        self.keypoint_names = tuple(str(n) for n in keypoint_names)
        self.meta = dict(meta or {})
        self._validate()
        # Rows meant to sum to 1 (skin weights; regressors that are affine averages)
        # are renormalised in float64, so float32 storage does not leak into the
        # translation part (keypoints then equal kp_regressor @ vertices to ~1e-15).
        self.weights /= self.weights.sum(1, keepdims=True)
        for reg in (self.J_regressor, self.kp_regressor):
            rs = reg.sum(1, keepdims=True)
            near = np.abs(rs - 1.0) < 1e-3
            reg /= np.where(near, rs, 1.0)
        # precomputed: joints of the template and per beta
        self._J_template = self.J_regressor @ self.v_template  # (24, 3)
        self._J_dirs = (self.J_regressor @ self.shapedirs.reshape(V, -1)).reshape(
            N_JOINTS, 3, -1
        )  # (24, 3, B)
        self.kp_pairs = self._build_pairs()
        depth = np.zeros(N_JOINTS, dtype=np.int64)
        for j in range(1, N_JOINTS):
            depth[j] = depth[self.parents[j]] + 1
        self._levels = [
            (np.nonzero(depth == d)[0], self.parents[depth == d]) for d in range(1, depth.max() + 1)
        ]

    # ------------------------------------------------------------------ checks
    @property
    def n_betas(self) -> int:
        return self.shapedirs.shape[2]

    @property
    def n_vertices(self) -> int:
        return self.v_template.shape[0]

    def _validate(self) -> None:
        V = self.n_vertices
        # (each with the shape it must have: "weights (6890, 23)" alone did not say which axis)
        checks = [
            (self.v_template.shape == (V, 3), f"v_template {self.v_template.shape}, must be (V, 3)"),
            (self.shapedirs.shape[:2] == (V, 3), f"shapedirs {self.shapedirs.shape}, must be ({V}, 3, B)"),
            (self.J_regressor.shape == (N_JOINTS, V),
             f"J_regressor {self.J_regressor.shape}, must be ({N_JOINTS}, {V})"),
            (self.weights.shape == (V, N_JOINTS), f"weights {self.weights.shape}, must be ({V}, {N_JOINTS})"),
            (self.parents.shape == (N_JOINTS,), f"parents {self.parents.shape}, must be ({N_JOINTS},)"),
            (self.faces.ndim == 2 and self.faces.shape[1] == 3, f"faces {self.faces.shape}, must be (F, 3)"),
            (self.kp_regressor.shape == (N_KP, V),
             f"kp_regressor {self.kp_regressor.shape}, must be ({N_KP}, {V})"),
            (
                self.posedirs is None or self.posedirs.shape == (V, 3, _N_POSE_FEAT),
                "posedirs " + str(None if self.posedirs is None else self.posedirs.shape)
                + f", must be ({V}, 3, {_N_POSE_FEAT})",
            ),
        ]  # fmt: skip
        bad = [msg for ok, msg in checks if not ok]
        if bad:
            raise ModelError(f"body model {self.name!r}: bad array shapes: {', '.join(bad)}")
        if self.parents[0] != -1 or np.any(
            (self.parents[1:] < 0) | (self.parents[1:] >= np.arange(1, N_JOINTS))
        ):
            raise ModelError(f"body model {self.name!r}: parents must be topologically ordered")
        if not np.array_equal(self.parents, SMPL_PARENTS):  # KAMA's rules, the prior's axes and
            # every pose consumer read joint j as SMPL's joint j: another tree is another body
            j = int(np.argmax(self.parents != SMPL_PARENTS))
            raise ModelError(f"body model {self.name!r}: parents are not SMPL's joint tree (joint {j} "
                             f"{SMPL_JOINTS[j]!r} has parent {int(self.parents[j])}, SMPL's is "
                             f"{int(SMPL_PARENTS[j])})")  # fmt: skip
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= V):
            raise ModelError(f"body model {self.name!r}: face index out of range")
        for nm in ("v_template", "shapedirs", "J_regressor", "weights", "kp_regressor", "posedirs"):
            a = getattr(self, nm)
            if a is not None and not np.all(np.isfinite(a)):
                raise ModelError(f"body model {self.name!r}: {nm} has NaN/inf")
        if np.any(nil := self.weights.sum(1) <= 0):  # (the vertices named: which row to look at)
            ids = np.flatnonzero(nil)
            raise ModelError(f"body model {self.name!r}: {ids.size} vertices have no skin weight (their "
                             f"weights rows sum to 0 or less: vertex {', '.join(map(str, ids[:5]))}"
                             f"{', ...' if ids.size > 5 else ''})")  # fmt: skip
        # SMPL's skinning is convex: a negative weight skins a vertex by extrapolation (posed,
        # it leaves the body). Rounding noise of a float32 file is let through.
        if np.any(neg := self.weights.min(1) < -1e-6):
            ids = np.flatnonzero(neg)
            raise ModelError(f"body model {self.name!r}: {ids.size} vertices have negative skin weights "
                             f"(down to {self.weights.min():.3g}: vertex {', '.join(map(str, ids[:5]))}"
                             f"{', ...' if ids.size > 5 else ''})")  # fmt: skip
        # Joints and keypoints are weighted averages of vertices: a row that does not sum to 1
        # puts its point towards the origin whatever the body (a row of zeros: at it).
        for nm, names in (("J_regressor", SMPL_JOINTS), ("kp_regressor", HALPE_26)):
            rs = getattr(self, nm).sum(1)
            if bad := list(np.flatnonzero(np.abs(rs - 1.0) > 1e-2)):
                what = "joint" if nm == "J_regressor" else "keypoint"
                raise ModelError(f"body model {self.name!r}: {nm} rows must sum to 1 ({what}s are averages of "
                                 "vertices): " + ", ".join(f"{what} {i} {names[i]!r} sums to {rs[i]:.3g}"
                                                           for i in bad[:5])
                                 + (", ..." if len(bad) > 5 else ""))  # fmt: skip

    def _build_pairs(self) -> KeypointPairs:
        K, W = self.kp_regressor, self.weights
        C = K @ W  # (26, 24) summed weight per (keypoint, joint)
        # keep every pair with any weight at all, so the result stays exact
        mask = (np.abs(K) @ np.abs(W)) > 0.0
        kp_idx, j_idx = np.nonzero(mask)
        # p_kj = sum_i K_ki w_ij v_i
        KW = K[kp_idx] * W[:, j_idx].T  # (N, V)
        p_t = KW @ self.v_template
        V = self.n_vertices
        p_d = (KW @ self.shapedirs.reshape(V, -1)).reshape(-1, 3, self.n_betas)
        p_p = None
        if self.posedirs is not None:
            p_p = (KW @ self.posedirs.reshape(V, -1)).reshape(-1, 3, _N_POSE_FEAT)
        scatter = np.zeros((N_KP, kp_idx.size))
        scatter[kp_idx, np.arange(kp_idx.size)] = 1.0
        return KeypointPairs(kp_idx, j_idx, C[kp_idx, j_idx], p_t, p_d, p_p, scatter)

    # ------------------------------------------------------------------ inputs
    def _betas(self, betas, T: int | None = None) -> np.ndarray:
        """-> (B,) or (T, B) float64, padded with zeros."""
        B = self.n_betas
        if betas is None:
            return np.zeros(B)
        b = np.asarray(betas, dtype=np.float64)
        if b.ndim not in (1, 2):
            raise ValueError(f"betas must be (B,) or (T, B), got {b.shape}")
        _finite(b, "betas hold")
        if b.shape[-1] > B:
            if np.any(b[..., B:] != 0):
                raise ValueError(f"{b.shape[-1]} betas given, the model has {B} (the extra "
                                 "ones must be 0)")  # fmt: skip
            b = b[..., :B]
        if b.shape[-1] < B:
            b = np.concatenate([b, np.zeros(b.shape[:-1] + (B - b.shape[-1],))], -1)
        if b.ndim == 2 and T is not None and b.shape[0] not in (1, T):
            raise ValueError(f"betas {b.shape} do not match T={T}")
        if b.ndim == 2 and b.shape[0] == 1:
            b = b[0]
        return b

    @staticmethod
    def _poses(poses) -> np.ndarray:
        p = np.asarray(poses, dtype=np.float64)
        if p.shape == (N_JOINTS * 3,) or p.shape == (N_JOINTS, 3):
            p = p.reshape(1, N_JOINTS, 3)
        elif p.ndim == 2 and p.shape[1] == N_JOINTS * 3:
            p = p.reshape(-1, N_JOINTS, 3)
        elif not (p.ndim == 3 and p.shape[1:] == (N_JOINTS, 3)):
            raise ValueError(f"poses must be (T,72), (72,), (T,24,3) or (24,3); got {p.shape}")
        _finite(p, "poses hold")
        return p

    @staticmethod
    def _trans_scale(T: int, trans, scale) -> tuple[np.ndarray | None, np.ndarray | None]:
        t = s = None
        if trans is not None:
            t = np.asarray(trans, np.float64)
            if t.shape not in ((3,), (1, 3), (T, 3)):
                raise ValueError(f"trans must be (3,) or (T, 3) with T = {T}, got {t.shape}")
            _finite(t, "trans holds")
            if t.shape != (T, 3):
                t = np.broadcast_to(t.reshape(-1, 3), (T, 3))
        if scale is not None and np.ndim(scale) == 0 and math.isfinite(v := float(scale)) and v > 0:
            s = np.full(T, v)  # one number, as every frame's call gives it: checked cheaply
        elif scale is not None:
            s = np.asarray(scale, np.float64)
            if s.shape not in ((), (1,), (T,)):
                raise ValueError(f"scale must be a number or (T,) with T = {T}, got {s.shape}")
            s = np.broadcast_to(_finite(s, "scale holds").reshape(-1), (T,))
            if (s <= 0).any():  # 0 collapses the body to a point, < 0 mirrors it
                i = int(np.argmax(s <= 0))
                where = f" (frame {i})" if T > 1 else ""
                raise ValueError(f"scale must be > 0, got {s[i]:g}{where}")
        return t, s

    @staticmethod
    def _place(x: np.ndarray, t, s) -> np.ndarray:
        """x (T, N, 3) model space -> scale * x + trans."""
        if s is not None:
            x = x * s[:, None, None]
        if t is not None:
            x = x + t[:, None, :]
        return x

    # -------------------------------------------------------------- rest pose
    def shaped_vertices(self, betas=None) -> np.ndarray:
        """Rest-pose vertices for ``betas``: (V, 3), or (T, V, 3) for (T, B) betas."""
        b = self._betas(betas)
        return self.v_template + self.shapedirs @ b if b.ndim == 1 else (
            self.v_template + np.einsum("vcb,tb->tvc", self.shapedirs, b)
        )  # fmt: skip

    def rest_joints(self, betas=None) -> np.ndarray:
        """Rest-pose joint positions (24, 3) (or (T, 24, 3) for (T, B) betas), model space."""
        b = self._betas(betas)
        if b.ndim == 1:
            return self._J_template + self._J_dirs @ b
        return self._J_template + np.einsum("jcb,tb->tjc", self._J_dirs, b)

    def _one_shape(self, betas) -> np.ndarray:
        """-> (B,) for the helpers that describe one body; (T, B) betas (T > 1) are refused
        (they gave a wrong stature silently, or an IndexError)."""
        b = self._betas(betas)
        if b.ndim != 1:
            raise ValueError(f"one shape: betas (B,), got {np.shape(betas)}")
        return b

    def rest_keypoints(self, betas=None) -> np.ndarray:
        """Rest-pose (zero pose) keypoints (26, 3), model space."""
        return self.keypoints(np.zeros(N_JOINTS * 3), betas=self._one_shape(betas))[0]

    def stature_m(self, betas=None) -> float:
        """Standing height in the rest T-pose: top of the head to the lowest sole vertex (m)."""
        v = self.shaped_vertices(self._one_shape(betas))
        return float(v[:, 1].max() - v[:, 1].min())

    def bone_lengths(self, betas=None) -> np.ndarray:
        """(24,) distance of each rest joint from its parent (0 for the root), metres."""
        J = self.rest_joints(self._one_shape(betas))
        d = np.zeros(N_JOINTS)
        d[1:] = np.linalg.norm(J[1:] - J[self.parents[1:]], axis=-1)
        return d

    def keypoint_bone_lengths(self, betas=None, bones=HALPE_BONES) -> np.ndarray:
        """(len(bones),) rest-pose distances between keypoint pairs (default: HALPE_BONES)."""
        kp = self.rest_keypoints(betas)
        b = np.asarray(bones, dtype=np.int64)
        return np.linalg.norm(kp[b[:, 1]] - kp[b[:, 0]], axis=-1)

    # ---------------------------------------------------------- forward passes
    def forward_kinematics(self, rotmats: np.ndarray, rest_joints: np.ndarray):
        """Local rotations (T, 24, 3, 3) + rest joints (24, 3) or (T, 24, 3) ->
        (global rotations (T, 24, 3, 3), posed joints (T, 24, 3)), model space."""
        T = rotmats.shape[0]
        J = np.broadcast_to(rest_joints, (T, N_JOINTS, 3))
        G = np.empty((T, N_JOINTS, 3, 3))
        P = np.empty((T, N_JOINTS, 3))
        G[:, 0] = rotmats[:, 0]
        P[:, 0] = J[:, 0]
        # one vectorised step per tree level (9 levels for SMPL instead of 23 joints)
        for js, ps in self._levels:
            Gp = G[:, ps]
            G[:, js] = Gp @ rotmats[:, js]
            P[:, js] = (Gp @ (J[:, js] - J[:, ps])[..., None])[..., 0] + P[:, ps]
        return G, P

    def _prepare(self, poses, betas):
        p = self._poses(poses)
        T = p.shape[0]
        b = self._betas(betas, T)
        R = rotvec_to_rotmat(p)  # 3. (T, 24, 3, 3)
        J = self.rest_joints(b)  # 2. (24, 3) or (T, 24, 3)
        G, P = self.forward_kinematics(R, J)  # 5.
        return T, b, R, J, G, P

    def joints(self, poses, betas=None, trans=None, scale=None) -> np.ndarray:
        """Posed joints (T, 24, 3)."""
        T, _, _, _, _, P = self._prepare(poses, betas)
        t, s = self._trans_scale(T, trans, scale)
        return self._place(P, t, s)

    def global_transforms(self, poses, betas=None, trans=None, scale=None) -> np.ndarray:
        """(T, 24, 4, 4) world pose of each joint's frame: rotation block = global
        rotation (no scale), translation = posed joint position (scale and trans applied)."""
        T, _, _, _, G, P = self._prepare(poses, betas)
        t, s = self._trans_scale(T, trans, scale)
        M = np.zeros((T, N_JOINTS, 4, 4))
        M[:, :, :3, :3] = G
        M[:, :, :3, 3] = self._place(P, t, s)
        M[:, :, 3, 3] = 1.0
        return M

    def _chunked(self, f, per_frame: int, poses, betas, trans, scale):
        """``f(poses, betas, trans, scale)`` over slices of the frames, each ~_CHUNK values of
        ``per_frame`` per frame, into one (T, ...) result (a tuple of them when ``f`` returns a
        tuple): the temporaries of a long sequence stay those of a chunk (None when one chunk
        holds them all: ``f`` is called as is)."""
        n = max(1, _CHUNK // max(per_frame, 1))
        if np.size(poses) <= n * N_JOINTS * 3:  # one chunk (a frame's call): poses checked once, by f
            return None
        p = self._poses(poses)
        T = p.shape[0]
        b = self._betas(betas, T)
        t, s = self._trans_scale(T, trans, scale)
        out = None
        for i in range(0, T, n):
            k = slice(i, i + n)
            r = f(p[k], b[k] if b.ndim == 2 else b, None if t is None else t[k], None if s is None else s[k])
            parts = r if isinstance(r, tuple) else (r,)  # (several results: each one (T, ...))
            if out is None:
                out = tuple(np.empty((T,) + a.shape[1:], a.dtype) for a in parts)
            for o, a in zip(out, parts, strict=True):
                o[k] = a
        return out if isinstance(r, tuple) else out[0]

    def vertices(self, poses, betas=None, trans=None, scale=None) -> np.ndarray:
        """Skinned vertices (T, V, 3) — the full LBS pass."""
        out = self._chunked(self.vertices, 12 * self.n_vertices, poses, betas, trans, scale)  # (V, 3, 4)
        if out is not None:
            return out
        T, b, R, J, G, P = self._prepare(poses, betas)
        v = self.shaped_vertices(b)  # 1. (V, 3) or (T, V, 3)
        v = np.broadcast_to(v, (T,) + self.v_template.shape)
        if self.posedirs is not None:  # 4.
            pf = (R[:, 1:] - np.eye(3)).reshape(T, _N_POSE_FEAT)
            V = self.n_vertices
            v = v + (pf @ self.posedirs.reshape(V * 3, _N_POSE_FEAT).T).reshape(T, V, 3)
        # 6. A_j = [G_j | P_j - G_j J_j]
        Jb = np.broadcast_to(J, (T, N_JOINTS, 3))
        A = np.concatenate([G, (P - np.einsum("tjab,tjb->tja", G, Jb))[..., None]], -1)
        # 7. per-vertex blended transform (T, V, 3, 4)
        Tv = np.einsum("vj,tjab->tvab", self.weights, A)
        out = np.einsum("tvab,tvb->tva", Tv[..., :3], v) + Tv[..., 3]
        t, s = self._trans_scale(T, trans, scale)
        return self._place(out, t, s)

    def keypoints(self, poses, betas=None, trans=None, scale=None) -> np.ndarray:
        """Posed keypoints (T, 26, 3) == kp_regressor @ vertices(...), in O(joints)."""
        out = self._chunked(self.keypoints, self._kp_per_frame(), poses, betas, trans, scale)
        if out is not None:
            return out
        T, b, R, J, G, P = self._prepare(poses, betas)
        return self.keypoints_from_fk(G, P, J, b, R if self.posedirs is not None else None,
                                      trans=trans, scale=scale)  # fmt: skip

    def _kp_per_frame(self) -> int:
        """keypoints' largest per-frame temporary (values): G[:, j] of each pair, or p_posedirs."""
        return self.kp_pairs.c.size * (9 if self.posedirs is None else 3 * _N_POSE_FEAT)

    def joints_and_keypoints(self, poses, betas=None, trans=None, scale=None):
        """-> (joints (T, 24, 3), keypoints (T, 26, 3), rotations_finite (T,) bool) from one
        forward pass, in keypoints' chunks of frames: the same numbers as :meth:`joints` and
        :meth:`keypoints` give, without running the rotations and forward kinematics twice.
        rotations_finite: every local rotation of the frame is finite (finite poses whose
        angle is past float64 make none: NaN)."""
        out = self._chunked(self.joints_and_keypoints, self._kp_per_frame(), poses, betas, trans, scale)
        if out is not None:
            return out
        T, b, R, J, G, P = self._prepare(poses, betas)
        t, s = self._trans_scale(T, trans, scale)  # (checked once, for both)
        K = self.keypoints_from_fk(G, P, J, b, R if self.posedirs is not None else None)  # model space
        return self._place(P, t, s), self._place(K, t, s), np.isfinite(R).all(axis=(1, 2, 3))

    def keypoints_from_fk(self, G, P, J, betas, rotmats=None, trans=None, scale=None):
        """Keypoints (T, 26, 3) from forward-kinematics results.

        G: (T, 24, 3, 3) global rotations; P: (T, 24, 3) posed joints; J: (24, 3)
        or (T, 24, 3) rest joints; betas (B,) or (T, B) (already padded);
        rotmats: local rotations (T, 24, 3, 3), needed only with posedirs.
        """
        T = G.shape[0]
        pr = self.kp_pairs
        j = pr.joint_index
        b = np.asarray(betas, dtype=np.float64)
        if b.ndim == 1:
            p = pr.p_template + pr.p_dirs @ b  # (N, 3)
            p = np.broadcast_to(p, (T,) + p.shape)
        else:
            p = pr.p_template + np.einsum("ncb,tb->tnc", pr.p_dirs, b)
        if pr.p_posedirs is not None:
            if rotmats is None:
                raise ValueError("this model has posedirs: pass the local rotations")
            pf = (rotmats[:, 1:] - np.eye(3)).reshape(T, _N_POSE_FEAT)
            p = p + np.einsum("ncq,tq->tnc", pr.p_posedirs, pf)
        Jb = np.broadcast_to(J, (T, N_JOINTS, 3))
        Gj = G[:, j]  # (T, N, 3, 3)
        # G_j p + (P_j - G_j J_j) c = G_j (p - c J_j) + c P_j
        q = p - pr.c[None, :, None] * Jb[:, j]
        contrib = np.einsum("tnab,tnb->tna", Gj, q) + pr.c[None, :, None] * P[:, j]
        out = np.einsum("kn,tnc->tkc", pr.scatter, contrib)
        t, s = self._trans_scale(T, trans, scale)
        return self._place(out, t, s)

    # ------------------------------------------------------------------- i/o
    def to_arrays(self) -> dict:
        d = {
            "kind": np.array(FORMAT_KIND),
            "format_version": np.array(FORMAT_VERSION),
            "name": np.array(self.name),
            "v_template": self.v_template,
            "shapedirs": self.shapedirs,
            "J_regressor": self.J_regressor,
            "weights": self.weights,
            "parents": self.parents,
            "faces": self.faces,
            "kp_regressor": self.kp_regressor,
            "joint_names": np.array(self.joint_names),
            "keypoint_names": np.array(self.keypoint_names),
        }
        if self.posedirs is not None:
            d["posedirs"] = self.posedirs
        for key in ("licence", "provenance"):
            if key in self.meta:
                v = self.meta[key]
                d[key] = np.array(v if isinstance(v, str) else json.dumps(v))
        if self.gender is not None:
            d["gender"] = np.array(self.gender)
        return d

    def __repr__(self) -> str:
        return (
            f"BodyModel({self.name!r}, V={self.n_vertices}, B={self.n_betas}, "
            f"posedirs={'yes' if self.posedirs is not None else 'no'})"
        )


_CHUNK = 1 << 20  # values of the largest per-frame temporary in one chunk of frames (8 MB)


def _finite(a: np.ndarray, what: str) -> np.ndarray:
    """``a``, or ValueError "<what> NaN or inf" naming the first bad frame (leading axis)."""
    if not np.isfinite(a).all():
        where = ""
        if a.ndim > 1:
            where = f" (first at frame {int(np.argwhere(~np.isfinite(a))[0][0])})"
        raise ValueError(f"{what} NaN or inf{where}")
    return a


def _dense(a, dtype, name: str = "array", who: str = "body model") -> np.ndarray:
    """``a`` (array-like or scipy.sparse) as an own C-contiguous copy of ``dtype`` (normalised
    in place later); ModelError naming the array if it does not hold numbers."""
    if hasattr(a, "toarray"):  # scipy.sparse
        a = a.toarray()
    try:
        arr = np.asarray(a)
        if arr.dtype.kind not in "biuf":
            raise ValueError(f"dtype {arr.dtype}")
        return np.array(arr, dtype=dtype, order="C", copy=True)
    except (TypeError, ValueError) as e:
        raise ModelError(f"{who}: {name} must be an array of numbers ({e})") from e


def _blend_shapes(a: np.ndarray, V: int, name: str, who: str) -> np.ndarray:
    """(V, 3, B) blend shapes from (V, 3, B) or SMPL's flat (V*3, B); ModelError otherwise."""
    if a.ndim == 2:
        if a.shape[0] != 3 * V:
            raise ModelError(f"{who}: flat {name} must be (V*3, B) = ({3 * V}, B) for V = {V} "
                             f"vertices, got {a.shape}")  # fmt: skip
        a = a.reshape(V, 3, -1)
    if a.ndim != 3 or a.shape[:2] != (V, 3):
        raise ModelError(f"{who}: {name} must be (V, 3, B) with V = {V}, got {a.shape}")
    return np.ascontiguousarray(a)


def save_body_model(model: BodyModel, path, dtype=np.float32, compress: bool = True) -> Path:
    """Write ``model`` in the mocapd body-model npz format (floats as ``dtype``)."""
    path = Path(path)
    arrs = {}
    for k, v in model.to_arrays().items():
        if v.dtype.kind == "f":
            v = v.astype(dtype)
        elif k in ("faces",):
            v = v.astype(np.int32)
        elif k == "parents":
            v = v.astype(np.int32)
        arrs[k] = v
    (np.savez_compressed if compress else np.savez)(path, **arrs)
    return path


def _str(d, key, default=""):
    return str(d[key][()]) if key in d else default


_REQUIRED = ("v_template", "shapedirs", "J_regressor", "weights", "parents", "faces", "kp_regressor")


def _from_mocapd_npz(d, path: Path) -> BodyModel:
    missing = [k for k in _REQUIRED if k not in d]
    if missing:
        raise ModelError(f"{path}: mocapd body model without {', '.join(missing)} "
                         f"(needs {', '.join(_REQUIRED)})")  # fmt: skip
    meta = {k: _str(d, k) for k in ("licence", "provenance") if k in d}
    return BodyModel(
        v_template=d["v_template"],
        shapedirs=d["shapedirs"],
        J_regressor=d["J_regressor"],
        weights=d["weights"],
        parents=d["parents"],
        faces=d["faces"],
        kp_regressor=d["kp_regressor"],
        posedirs=d["posedirs"] if "posedirs" in d else None,
        name=_str(d, "name", path.stem),
        joint_names=tuple(d["joint_names"]) if "joint_names" in d else SMPL_JOINTS,
        keypoint_names=tuple(d["keypoint_names"]) if "keypoint_names" in d else HALPE_26,
        meta=meta,
        gender=_str(d, "gender") or None,
    )


def load_body_model(name_or_path="open") -> BodyModel:
    """Load a body model.

    ``"open"``: the shipped open body (``models/open_body.npz``; gender
    :data:`OPEN_BODY_GENDER`). A path: a
    mocapd body-model npz, or a user's own SMPL model file (the official
    ``.npz``, or the ``.pkl`` with chumpy objects, read without chumpy), to
    which the SMPL keypoint regressor is added (see
    :mod:`mocapd.fitting.smpl_io`). Raises ModelError if the file is missing
    or not a body model.
    """
    if isinstance(name_or_path, BodyModel):
        return name_or_path
    if str(name_or_path) == "open":
        path = OPEN_BODY_PATH
        if not path.exists():
            raise ModelError(
                f"open body model not found at {path}; build it with tools/build_open_body.py"
            )
    elif not str(name_or_path).strip():  # (Path("") is the working directory: "Is a directory")
        raise ModelError('body model: an empty path ("open" = the shipped body, else a file)')
    else:
        path = Path(name_or_path).expanduser()
    if not path.exists():
        raise ModelError(f"body model file not found: {path}")
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as e:
        raise ModelError(f"{path}: cannot read the body model file ({e})") from e
    try:
        model = _load_file(path, head)
    except ModelError as e:  # every message names the file
        if str(e).startswith(str(path)):
            raise
        raise ModelError(f"{path}: {e}") from e
    except (ValueError, TypeError, IndexError, KeyError) as e:  # a malformed file not foreseen
        raise ModelError(f"{path}: not a valid body model ({type(e).__name__}: {e})") from e
    if model.gender is None and _same_path(path, OPEN_BODY_PATH):  # "open", or its file by its path
        model.gender = OPEN_BODY_GENDER
    return model


def _same_path(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


def _load_file(path: Path, head: bytes) -> BodyModel:
    import zipfile
    import zlib

    # what the file holds decides, its name only for a pickle of protocol 0/1 (no magic bytes):
    # an npz saved as .pkl is still read as the npz it is
    if head[:1] == b"\x80" or (path.suffix.lower() == ".pkl" and head != b"PK\x03\x04"):
        from mocapd.fitting.smpl_io import load_smpl_pkl

        return load_smpl_pkl(path)
    if head != b"PK\x03\x04":
        raise ModelError(f"{path}: not a body model: neither an .npz (zip) nor an SMPL .pkl "
                         f"(starts with {head!r})")  # fmt: skip
    with open(path, "rb") as fh:  # (np.load leaves its own file open when a zip is corrupt)
        try:
            z = np.load(fh, allow_pickle=False)
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, RuntimeError) as e:
            raise ModelError(f"{path}: not a readable npz file ({type(e).__name__}: {e})") from e  # corrupt zip
        with z:  # only the members a loader asks for are read (an unused one may be anything)
            d = _NpzMembers(z, path)
            if _str(d, "kind") == FORMAT_KIND:
                return _from_mocapd_npz(d, path)
            if "kintree_table" in d or "f" in d:
                from mocapd.fitting.smpl_io import smpl_arrays_to_model

                return smpl_arrays_to_model(d, name=path.stem, source=path)
    raise ModelError(f"{path}: neither a mocapd body model nor an SMPL model file")


class _NpzMembers(Mapping):
    """An open npz's members by name, each read when first asked for; a member that cannot be
    read (an object array, which needs pickle; a corrupt one) is a ModelError naming it."""

    def __init__(self, z, path: Path) -> None:
        self._z, self._path, self._read = z, path, {}

    def __contains__(self, key) -> bool:  # without reading the member
        return key in self._z.files

    def __getitem__(self, key: str) -> np.ndarray:
        import zipfile
        import zlib

        if key not in self._read:
            if key not in self._z.files:
                raise KeyError(key)
            try:
                self._read[key] = self._z[key]
            except ValueError as e:
                if "pickle" in str(e):  # object arrays need pickle: refused
                    raise ModelError(f"{self._path}: member {key!r} holds pickled objects, which "
                                     f"mocapd refuses to load ({e})") from e  # fmt: skip
                raise ModelError(f"{self._path}: not a readable npz file (member {key!r}: {e})") from e
            except (OSError, EOFError, zipfile.BadZipFile, zlib.error, RuntimeError) as e:
                raise ModelError(f"{self._path}: not a readable npz file (member {key!r}: "
                                 f"{type(e).__name__}: {e})") from e  # fmt: skip
        return self._read[key]

    def __iter__(self):
        return iter(self._z.files)

    def __len__(self) -> int:
        return len(self._z.files)
