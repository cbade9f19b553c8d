"""An open pose prior: anatomical joint limits in swing-twist form plus a small pull to rest.

SMPLify's GMM and VPoser carry non-commercial licences; this prior is built
only from published clinical ranges of motion (ROM):

- American Academy of Orthopaedic Surgeons, *Joint Motion: Method of
  Measuring and Recording* (AAOS, 1965; reprinted 1988) and Greene &
  Heckman, *The Clinical Measurement of Joint Motion* (AAOS, 1994): shoulder,
  elbow, forearm, wrist, hip, knee, ankle, toe, cervical and thoracolumbar
  spine ranges;
- Soucie J.M. et al., "Range of motion measurements: reference values and a
  database for comparison studies", *Haemophilia* 17(3):500-507, 2011
  (healthy males/females 2-69 y): hip, knee, ankle, shoulder, elbow, wrist
  means, used to check the AAOS values;
- Ludewig P.M. et al., "Motion of the shoulder complex during multiplanar
  humeral elevation", *J Bone Joint Surg Am* 91(2):378-389, 2009: clavicle
  elevation / protraction / axial rotation (for SMPL's collar joints).

How a range becomes a limit. SMPL poses are local rotations in the model's
frame (x = body left, y = up, z = forward; T-pose). Each joint gets a twist
axis (the model axis along its bone: y for spine, neck and legs, x for
arms, z for the ankle's foot bone) and the local rotation is split as
``R = swing @ twist`` (``rotations.swing_twist``'s convention): the twist
angle ``tau`` about that axis and the swing rotation vector ``s``
perpendicular to it, whose components ``(s1, s2)`` are rotations about the two
other model axes (in the cyclic order after the twist axis). Limits:

- twist: ``lo <= tau <= hi``; penalty ``max(0, tau - hi)^2 + max(0, lo - tau)^2``;
- swing: an ellipse per quadrant, semi-axes from the two ranges (``hi`` for a
  positive component, ``-lo`` for a negative one), ``e = |(s1/A1, s2/A2)|``,
  penalty ``max(0, e - 1)^2`` (dimensionless; C1 across quadrants);
- pull to rest: ``w_rest * |theta_j|^2`` — tiny, it only decides the degrees of
  freedom the keypoints do not (twists, spine split, wrists, hands).

Where SMPL splits one anatomical range over several joints (thoracolumbar
spine over spine1..3, cervical spine over neck and head), each joint gets its
share. Ranges are in degrees in :data:`LIMITS_DEG` as ``(lo, hi)`` about the
model's x, y and z axes; the twist axis entry is the twist range. Signs
follow the right-hand rule in the model frame (e.g. hip flexion is a
negative x rotation, knee flexion a positive one; the left side's abduction
is +z for the hip and shoulder, the right side's −z). The table, its sources
and the sign conventions are repeated in docs/architecture.md.

Everything is analytic: residuals and their Jacobian with respect to the
axis-angle pose (chain rule through the quaternion and the swing-twist
split), for Gauss-Newton and for Adam gradients (``2 J^T r``).
"""

from __future__ import annotations

import numpy as np

from mocapd.fitting._jit import carray, njit
from mocapd.fitting.types import N_JOINTS, SMPL_JOINTS

__all__ = ["LIMITS_DEG", "TWIST_AXIS", "PosePrior", "swing_twist_params", "sample_limited_poses"]

# joint: (twist axis 0/1/2, ((lo, hi) about x, (lo, hi) about y, (lo, hi) about z)) in degrees.
# Sources per line: AAOS 1965/1994 unless noted; "/3" and "/2" = share of a multi-joint range.
LIMITS_DEG: dict[str, tuple[int, tuple[tuple[float, float], ...]]] = {
    # thoracolumbar: flexion 80, extension 25, lateral bending 35, rotation 45 (AAOS), /3
    "spine1": (1, ((-8.3, 26.7), (-15.0, 15.0), (-11.7, 11.7))),
    "spine2": (1, ((-8.3, 26.7), (-15.0, 15.0), (-11.7, 11.7))),
    "spine3": (1, ((-8.3, 26.7), (-15.0, 15.0), (-11.7, 11.7))),
    # cervical: flexion 45, extension 45, lateral 45, rotation 60 (AAOS), /2 neck + head
    "neck": (1, ((-22.5, 22.5), (-30.0, 30.0), (-22.5, 22.5))),
    "head": (1, ((-22.5, 22.5), (-30.0, 30.0), (-22.5, 22.5))),
    # hip: flexion 120 (-x), extension 30, abduction 45, adduction 30, int/ext rotation 45
    # (AAOS; Soucie 2011: flexion 120-130)
    "l_hip": (1, ((-120.0, 30.0), (-45.0, 45.0), (-30.0, 45.0))),
    "r_hip": (1, ((-120.0, 30.0), (-45.0, 45.0), (-45.0, 30.0))),
    # knee: flexion 135 (+x) (Soucie 2011: 136-145), hyperextension 5; tibial rotation ~20; varus/valgus ~5
    "l_knee": (1, ((-5.0, 145.0), (-20.0, 20.0), (-5.0, 5.0))),
    "r_knee": (1, ((-5.0, 145.0), (-20.0, 20.0), (-5.0, 5.0))),
    # ankle (foot bone along +z): plantarflexion 50 (+x), dorsiflexion 20; inversion 35 / eversion 15
    # about the foot axis (twist, z); forefoot ab/adduction ~25 (y)
    "l_ankle": (2, ((-20.0, 50.0), (-25.0, 25.0), (-35.0, 15.0))),
    "r_ankle": (2, ((-20.0, 50.0), (-25.0, 25.0), (-15.0, 35.0))),
    # toes (MTP): extension 70 (-x), flexion 45
    "l_foot": (2, ((-70.0, 45.0), (-10.0, 10.0), (-10.0, 10.0))),
    "r_foot": (2, ((-70.0, 45.0), (-10.0, 10.0), (-10.0, 10.0))),
    # clavicle (Ludewig 2009): elevation ~30-45 (left +z), depression 10, protraction/retraction ~25 (y),
    # axial rotation ~30 (x)
    "l_collar": (0, ((-30.0, 30.0), (-25.0, 25.0), (-10.0, 45.0))),
    "r_collar": (0, ((-30.0, 30.0), (-25.0, 25.0), (-45.0, 10.0))),
    # shoulder from T-pose (arm along +x at 90 abduction): abduction 180 / adduction 45 from arm-down
    # -> z in [-135, 90] (left); horizontal flexion 135 (-y, left) / extension 45; rotation 70 int / 90 ext
    "l_shoulder": (0, ((-90.0, 90.0), (-135.0, 45.0), (-135.0, 90.0))),
    "r_shoulder": (0, ((-90.0, 90.0), (-45.0, 135.0), (-90.0, 135.0))),
    # elbow: flexion 150 (-y left, +y right; Soucie 2011: 145-150), hyperextension 5; pronation /
    # supination 80 (forearm, carried by SMPL's elbow twist); carrying angle ~10
    "l_elbow": (0, ((-80.0, 80.0), (-150.0, 5.0), (-10.0, 10.0))),
    "r_elbow": (0, ((-80.0, 80.0), (-5.0, 150.0), (-10.0, 10.0))),
    # wrist: flexion 80 (-z left), extension 70; radial 20 / ulnar 30 deviation (y); little twist
    "l_wrist": (0, ((-20.0, 20.0), (-30.0, 30.0), (-80.0, 70.0))),
    "r_wrist": (0, ((-20.0, 20.0), (-30.0, 30.0), (-70.0, 80.0))),
    # hand (SMPL's knuckle joint: finger curl ~90 MCP flexion, AAOS)
    "l_hand": (0, ((-15.0, 15.0), (-15.0, 15.0), (-90.0, 30.0))),
    "r_hand": (0, ((-15.0, 15.0), (-15.0, 15.0), (-30.0, 90.0))),
}

TWIST_AXIS = np.array(
    [LIMITS_DEG[n][0] if n in LIMITS_DEG else 1 for n in SMPL_JOINTS], dtype=np.int64
)


def _tables():
    lo = np.zeros((N_JOINTS, 3))
    hi = np.zeros((N_JOINTS, 3))
    for j, n in enumerate(SMPL_JOINTS):
        if n in LIMITS_DEG:
            r = np.deg2rad(np.array(LIMITS_DEG[n][1]))
            lo[j], hi[j] = r[:, 0], r[:, 1]
    return lo, hi


LIMIT_LO, LIMIT_HI = _tables()


def _perm(axis: np.ndarray) -> np.ndarray:
    """(n,) twist axes -> (n, 3) component order (twist, swing1, swing2) (cyclic)."""
    return (axis[:, None] + np.arange(3)[None]) % 3


def swing_twist_params(theta: np.ndarray, axis: np.ndarray, jac: bool = False):
    """Twist angle and swing components of local rotations, with Jacobians.

    theta: (n, 3) axis-angle; axis: (n,) twist axis index (model x/y/z).
    Returns ``(P (n, 3), dP (n, 3, 3) | None)`` with ``P = (tau, s1, s2)``:
    ``R(theta) = swing(s1 e1 + s2 e2) @ twist(tau about e0)`` where
    ``(e0, e1, e2)`` are the model axes in cyclic order from ``axis``
    (right-handed). ``dP[i] = d P[i] / d theta[i]`` (3 x 3).

    Derivation: q = (v, w) = (sin(phi/2) theta/phi, cos(phi/2)) (sign flipped so
    w >= 0); with (p, a1, a2) = v in (e0, e1, e2): tau = 2 atan2(p, w);
    n = |(p, w)|, m = |(a1, a2)|, sigma = 2 atan2(m, n) (swing angle),
    f = sigma / (m n); swing quaternion vector = (u1 e1 + u2 e2)/n with
    u1 = w a1 - p a2, u2 = w a2 + p a1, so s = f (u1, u2).
    """
    theta = np.asarray(theta, dtype=np.float64)
    n_ = theta.shape[0]
    phi2 = np.einsum("ni,ni->n", theta, theta)
    phi = np.sqrt(phi2)
    small = phi < 1e-4
    ps = np.where(small, 1.0, phi)
    k = np.where(small, 0.5 - phi2 / 48.0, np.sin(0.5 * ps) / ps)
    w = np.cos(0.5 * phi)
    sign = np.where(w < 0, -1.0, 1.0)
    v = theta * (k * sign)[:, None]
    w = w * sign
    perm = _perm(axis)
    vp = np.take_along_axis(v, perm, axis=1)
    p, a1, a2 = vp[:, 0], vp[:, 1], vp[:, 2]
    n2 = p * p + w * w
    nn = np.sqrt(n2)
    m2 = a1 * a1 + a2 * a2
    m = np.sqrt(m2)
    tau = 2.0 * np.arctan2(p, w)
    sig = 2.0 * np.arctan2(m, nn)
    msmall = m < 1e-6
    mm = np.where(msmall, 1.0, m)
    f = np.where(msmall, 2.0 / n2 - (2.0 / 3.0) * m2 / (n2 * n2), sig / (mm * nn))
    u1 = w * a1 - p * a2
    u2 = w * a2 + p * a1
    P = np.stack([tau, f * u1, f * u2], -1)
    if not jac:
        return P, None
    # d/d(p, a1, a2, w)
    q2 = m2 + n2
    sig_m = 2.0 * nn / q2
    sig_n = -2.0 * m / q2
    # g_m = (df/dm)/m, f_n = df/dn (Taylor for small m: -4/(3 n^4), -4/n^3)
    g_m = np.where(msmall, -4.0 / (3.0 * n2 * n2), (sig_m / (mm * nn) - sig / (mm * mm * nn)) / mm)
    f_n = np.where(msmall, -4.0 / (n2 * nn), sig_n / (mm * nn) - sig / (mm * n2))
    df = np.stack([f_n * p / nn, g_m * a1, g_m * a2, f_n * w / nn], -1)  # (n, 4)
    du1 = np.stack([-a2, w, -p, a1], -1)
    du2 = np.stack([a1, p, w, a2], -1)
    dtau = np.stack([2 * w / n2, np.zeros(n_), np.zeros(n_), -2 * p / n2], -1)
    dP_dq = np.stack(
        [dtau, df * u1[:, None] + f[:, None] * du1, df * u2[:, None] + f[:, None] * du2], 1
    )
    # dq/dtheta (permuted vector part, then w): v = k theta, w = cos(phi/2)
    kp_over = np.where(small, -1.0 / 24.0 + phi2 / 960.0,
                       (0.5 * ps * np.cos(0.5 * ps) - np.sin(0.5 * ps)) / (ps * ps * ps))  # fmt: skip
    dv = (
        k[:, None, None] * np.eye(3)
        + kp_over[:, None, None] * theta[:, :, None] * theta[:, None, :]
    )
    dv *= sign[:, None, None]
    dvp = np.take_along_axis(dv, perm[:, :, None], axis=1)  # rows permuted
    dw = (-0.5 * k * sign)[:, None] * theta
    dq = np.concatenate([dvp, dw[:, None, :]], 1)  # (n, 4, 3)
    return P, dP_dq @ dq


@njit
def _limit_kernel(theta, perm, lo_t, hi_t, Ap, An, w_limit, w_rest, jac):
    """:meth:`PosePrior.limit_terms` in compiled scalar loops over joints 1..23.

    theta (24, 3); perm (n, 3) model axes of (twist, swing1, swing2); lo_t, hi_t (n,)
    twist range; Ap, An (2, n) swing semi-axes for positive / negative components.
    -> (cost, g (24, 3), H_limit (n, 3, 3), active (n,) bool, r2 (n,))."""
    n = perm.shape[0]
    g = np.zeros((theta.shape[0], 3))
    Hl = np.zeros((n, 3, 3))
    act = np.zeros(n, dtype=np.bool_)
    r2v = np.zeros(n)
    cost_l = 0.0
    cost_r = 0.0
    j0 = np.empty(3)
    j1 = np.empty(3)
    for i in range(n):
        t0, t1, t2 = theta[i + 1, 0], theta[i + 1, 1], theta[i + 1, 2]
        phi2 = t0 * t0 + t1 * t1 + t2 * t2
        phi = np.sqrt(phi2)
        small = phi < 1e-4
        ps = 1.0 if small else phi
        sh = np.sin(0.5 * ps)
        ch = np.cos(0.5 * ps)
        if small:
            k = 0.5 - phi2 / 48.0
            w = 1.0 - phi2 / 8.0
        else:
            k = sh / ps
            w = ch
        sg = 1.0
        if w < 0:  # beyond pi: the other quaternion sign (w >= 0)
            sg = -1.0
            k = -k
            w = -w
        h0, h1, h2 = theta[i + 1, perm[i, 0]], theta[i + 1, perm[i, 1]], theta[i + 1, perm[i, 2]]
        p = h0 * k
        a1 = h1 * k
        a2 = h2 * k
        m2 = a1 * a1 + a2 * a2
        n2 = p * p + w * w
        m = np.sqrt(m2)
        nn = np.sqrt(n2)
        tau = 2.0 * np.arctan2(p, w)
        sig = 2.0 * np.arctan2(m, nn)
        ms = m < 1e-6
        f = 2.0 / n2 if ms else sig / (m * nn)
        u1 = w * a1 - p * a2
        u2 = w * a2 + p * a1
        s1 = f * u1
        s2 = f * u2
        rt = max(tau - hi_t[i], 0.0) + min(tau - lo_t[i], 0.0)
        A1 = Ap[0, i] if s1 >= 0 else An[0, i]
        A2 = Ap[1, i] if s2 >= 0 else An[1, i]
        z1 = s1 / A1
        z2 = s2 / A2
        e = np.sqrt(z1 * z1 + z2 * z2)
        rs = max(e - 1.0, 0.0)
        r2 = rt * rt + rs * rs
        r2v[i] = r2
        cost_l += r2
        cost_r += phi2
        active = rs > 0.0 or rt != 0.0
        act[i] = active
        if not jac:
            continue
        g[i + 1, 0] = w_rest * t0
        g[i + 1, 1] = w_rest * t1
        g[i + 1, 2] = w_rest * t2
        if not active:
            continue
        # see swing_twist_params for the derivation: d tau and d s_i as combinations of
        # dp, da1, da2, dw (rows of dq/dtheta: d v_r = k e_r + kp_over theta_r theta
        # (permuted), dw = -k/2 theta)
        q2 = m2 + n2
        if ms:
            g_m = -4.0 / (3.0 * n2 * n2)
            f_n = -4.0 / (n2 * nn)
        else:
            g_m = (2.0 / q2 - sig / (m * nn)) / (m * m)
            f_n = (-2.0 * m / q2 - sig / nn) / (m * nn)
        if rs > 0.0:
            c1 = z1 / (A1 * e)
            c2 = z2 / (A2 * e)
        else:
            c1 = 0.0
            c2 = 0.0
        cu = c1 * u1 + c2 * u2
        fnn = f_n * cu / nn
        cp = fnn * p + f * (c2 * a1 - c1 * a2)
        ca1 = g_m * cu * a1 + f * (w * c1 + p * c2)
        ca2 = g_m * cu * a2 + f * (w * c2 - p * c1)
        cw = fnn * w + f * (c1 * a1 + c2 * a2)
        jt_c = 2.0 / n2 if rt != 0.0 else 0.0
        if small:
            kpo = (-1.0 / 24.0 + phi2 / 960.0) * sg
        else:
            kpo = (0.5 * ps * ch - sh) / (ps * ps * ps) * sg
        sc0 = jt_c * (w * h0 * kpo + 0.5 * p * k)
        sc1 = (cp * h0 + ca1 * h1 + ca2 * h2) * kpo - 0.5 * k * cw
        j0[0], j0[1], j0[2] = sc0 * t0, sc0 * t1, sc0 * t2
        j1[0], j1[1], j1[2] = sc1 * t0, sc1 * t1, sc1 * t2
        j0[perm[i, 0]] += k * jt_c * w
        j1[perm[i, 0]] += k * cp
        j1[perm[i, 1]] += k * ca1
        j1[perm[i, 2]] += k * ca2
        for r in range(3):
            for c in range(3):
                Hl[i, r, c] = w_limit * (j0[r] * j0[c] + j1[r] * j1[c])
            g[i + 1, r] += w_limit * (rt * j0[r] + rs * j1[r])
    return w_limit * cost_l + w_rest * cost_r, g, Hl, act, r2v


class PosePrior:
    """Joint-limit + pull-to-rest prior as least-squares residuals.

    ``L_pose(theta) = sum_j w_limit (r_twist_j^2 + r_swing_j^2) + w_rest |theta_j|^2``
    over joints 1..23 (the root's global orientation is free).
    """

    def __init__(self, w_limit: float = 10.0, w_rest: float = 0.02, lo=None, hi=None) -> None:
        self.w_limit = float(w_limit)
        self.w_rest = float(w_rest)
        self.joints = np.arange(1, N_JOINTS)
        self.axis = TWIST_AXIS[self.joints]
        lo = LIMIT_LO if lo is None else np.asarray(lo)
        hi = LIMIT_HI if hi is None else np.asarray(hi)
        self._limits = (lo, hi)  # model-axis tables (24, 3), as given: violation() uses them
        perm = _perm(self.axis)
        self.lo = np.take_along_axis(lo[self.joints], perm, 1)  # (n, 3) in (twist, s1, s2)
        self.hi = np.take_along_axis(hi[self.joints], perm, 1)
        self.n_res = 5 * self.joints.size
        nj0 = self.joints.size
        self._fperm = (3 * np.arange(nj0)[:, None] + perm).ravel()
        self._E = np.eye(3)[perm]  # (n, 3, 3): row r = unit vector of model axis perm[j, r]
        amin = np.deg2rad(1.0)
        self._A1p, self._A1n = np.maximum(self.hi[:, 1], amin), np.maximum(-self.lo[:, 1], amin)
        self._A2p, self._A2n = np.maximum(self.hi[:, 2], amin), np.maximum(-self.lo[:, 2], amin)
        self.last_active = np.zeros(self.joints.size, dtype=bool)
        self.last_r2 = np.zeros(self.joints.size)
        # limit_terms' stacked tables: twist range, swing semi-axes (2, n) by sign
        self._lo_t, self._hi_t = self.lo[:, 0].copy(), self.hi[:, 0].copy()
        self._Ap = np.stack([self._A1p, self._A2p])
        self._An = np.stack([self._A1n, self._A2n])
        self._pm = np.array([[-1.0], [1.0]])
        self._perm_rows = perm  # (n, 3) model axes of (twist, swing1, swing2) per joint
        self._mp = np.array([[1.0], [-1.0]])
        self._H_rest = np.broadcast_to(self.w_rest * np.eye(3), (nj0, 3, 3)).copy()
        nj = self.joints.size
        # Jacobian layout: rows 5 per joint (twist, swing, rest x/y/z), cols theta (72)
        self._rows = (5 * np.arange(nj)[:, None, None] + np.arange(5)[None, :, None]).repeat(3, 2)
        self._cols = (3 * self.joints[:, None, None] + np.arange(3)[None, None, :]).repeat(5, 1)

    def normal_terms(self, theta):
        """Gauss-Newton terms of L_pose at theta (24, 3) (the hot path of the refinement):
        ``(cost, g (24, 3) = J^T r, H (n, 3, 3) = J^T J per limited joint)``.

        The swing-twist Jacobian is only evaluated when a joint is beyond a limit; inside
        the limits only the pull to rest acts (constant H)."""
        cost, g, Hl = self.limit_terms(theta)
        return cost, g, self._H_rest if Hl is None else self._H_rest + Hl

    def limit_terms(self, theta, jac: bool = True):
        """Like :meth:`normal_terms`, with the limits' part of H alone: ``(cost, g (24, 3),
        H_limit (n, 3, 3) | None)`` (None: no joint beyond a limit); the pull to rest adds
        the constant ``w_rest I`` per limited joint. ``jac=False``: ``(cost, None, None)``.
        Either way ``last_active`` (n,) and ``last_r2`` (n,) (squared limit residuals) are
        left for the caller. One compiled kernel (:func:`_limit_kernel`)."""
        th = carray(theta).reshape(N_JOINTS, 3)
        cost, g, Hl, act, r2 = _limit_kernel(th, self._perm_rows, self._lo_t, self._hi_t,
                                             self._Ap, self._An, self.w_limit, self.w_rest,
                                             bool(jac))  # fmt: skip
        self.last_active = act
        self.last_r2 = r2
        if not jac:
            return cost, None, None
        if not act.any():
            return cost, g, None
        return cost, g, Hl

    def limit_terms_numpy(self, theta, jac: bool = True):
        """:meth:`limit_terms` in numpy (the reference the tests compare the kernel with).
        Like :meth:`normal_terms`, with the limits' part of H alone: ``(cost, g (24, 3),
        H_limit (n, 3, 3) | None)`` (None: no joint beyond a limit); the pull to rest adds
        the constant ``w_rest I`` per limited joint. ``jac=False``: ``(cost, None, None)``.
        Either way ``last_active`` (n,) and ``last_r2`` (n,) (squared limit residuals) are
        left for the caller. Written for few numpy calls: the two swing components (and
        the two angles) are handled as one stacked array."""
        th = np.asarray(theta, dtype=np.float64).reshape(N_JOINTS, 3)[1:]
        n = th.shape[0]
        phi2 = np.einsum("ni,ni->n", th, th)
        phi = np.sqrt(phi2)
        small = phi < 1e-4
        ps = np.where(small, 1.0, phi)
        sh, ch = np.sin(0.5 * ps), np.cos(0.5 * ps)
        k = np.where(small, 0.5 - phi2 / 48.0, sh / ps)
        w = np.where(small, 1.0 - phi2 / 8.0, ch)
        flip = bool((w < 0).any())  # beyond pi: the other quaternion sign (w >= 0)
        sg = np.where(w < 0, -1.0, 1.0) if flip else 1.0
        if flip:
            k = k * sg
            w = w * sg
        thp_ = th.ravel()[self._fperm].reshape(n, 3)  # (twist, swing1, swing2) order
        vT = (thp_ * k[:, None]).T  # (3, n): p, a1, a2
        p, a = vT[0], vT[1:]
        m2 = np.einsum("in,in->n", a, a)
        n2 = p * p + w * w
        mn = np.sqrt(np.stack([m2, n2]))
        m, nn = mn[0], mn[1]
        ang = 2.0 * np.arctan2(np.stack([p, m]), np.stack([w, nn]))
        tau, sig = ang[0], ang[1]
        ms = m < 1e-6
        mm = np.where(ms, 1.0, m)
        f = np.where(ms, 2.0 / n2, sig / (mm * nn))
        arot = a[::-1] * self._pm  # (-a2, a1)
        u = w * a + p * arot  # (2, n): u1, u2
        sw = f * u  # (2, n) swing components
        r_tw = np.maximum(tau - self._hi_t, 0.0) + np.minimum(tau - self._lo_t, 0.0)
        A = np.where(sw >= 0, self._Ap, self._An)
        z = sw / A
        e = np.sqrt(np.einsum("in,in->n", z, z))
        r_sw = np.maximum(e - 1.0, 0.0)
        r2 = r_tw * r_tw + r_sw * r_sw
        cost = self.w_limit * float(r2.sum()) + self.w_rest * float(phi2.sum())
        act_s = r_sw > 0.0
        act = act_s | (r_tw != 0.0)
        self.last_active = act  # (n,) joints beyond a limit at this theta
        self.last_r2 = r2  # (n,) their squared limit residuals
        if not jac:
            return cost, None, None
        g = np.zeros((N_JOINTS, 3))
        g[1:] = self.w_rest * th
        if not act.any():
            return cost, g, None
        # Jacobians of the few joints beyond a limit (typically 1-4 of 23): plain float math
        # per joint is cheaper than ~45 numpy calls on all joints. See swing_twist_params for
        # the derivation: d tau and d s_i as combinations of dp, da1, da2, dw (the rows of
        # dq/dtheta: d v_r = k e_r + kp_over theta_r theta (permuted), dw = -k/2 theta).
        idx = np.nonzero(act)[0]
        sgv = sg if flip else np.ones(n)
        V = np.stack([th[:, 0], th[:, 1], th[:, 2], thp_[:, 0], thp_[:, 1], thp_[:, 2], k, w, p,
                      a[0], a[1], m2, n2, m, nn, sig, f, u[0], u[1], A[0], A[1], z[0], z[1], e,
                      r_tw, r_sw, phi2, ps, sh, ch, sgv])[:, idx].T.tolist()  # fmt: skip
        perms = self._perm_rows[idx].tolist()
        wl = self.w_limit
        Hs, gs = [], []
        for (t0, t1, t2, h0, h1, h2, k_, w_, p_, a1, a2, m2_, n2_, m_, nn_, sig_, f_, u1, u2,
             A1_, A2_, z1, z2, e_, rt, rs, phi2_, ps_, sh_, ch_, sg_), pr in zip(V, perms, strict=True):  # fmt: skip
            q2 = m2_ + n2_
            if m_ < 1e-6:
                g_m = -4.0 / (3.0 * n2_ * n2_)
                f_n = -4.0 / (n2_ * nn_)
            else:
                g_m = (2.0 / q2 - sig_ / (m_ * nn_)) / (m_ * m_)
                f_n = (-2.0 * m_ / q2 - sig_ / nn_) / (m_ * nn_)
            if rs > 0.0:
                c1, c2 = z1 / (A1_ * e_), z2 / (A2_ * e_)
            else:
                c1 = c2 = 0.0
            cu = c1 * u1 + c2 * u2
            fnn = f_n * cu / nn_
            cp = fnn * p_ + f_ * (c2 * a1 - c1 * a2)
            ca1 = g_m * cu * a1 + f_ * (w_ * c1 + p_ * c2)
            ca2 = g_m * cu * a2 + f_ * (w_ * c2 - p_ * c1)
            cw = fnn * w_ + f_ * (c1 * a1 + c2 * a2)
            jt_c = 2.0 / n2_ if rt != 0.0 else 0.0
            if phi2_ < 1e-8:
                kpo = (-1.0 / 24.0 + phi2_ / 960.0) * sg_
            else:
                kpo = (0.5 * ps_ * ch_ - sh_) / (ps_ * ps_ * ps_) * sg_
            sc0 = jt_c * (w_ * h0 * kpo + 0.5 * p_ * k_)
            sc1 = (cp * h0 + ca1 * h1 + ca2 * h2) * kpo - 0.5 * k_ * cw
            j0 = [sc0 * t0, sc0 * t1, sc0 * t2]
            j1 = [sc1 * t0, sc1 * t1, sc1 * t2]
            j0[pr[0]] += k_ * jt_c * w_
            j1[pr[0]] += k_ * cp
            j1[pr[1]] += k_ * ca1
            j1[pr[2]] += k_ * ca2
            Hs.append([[wl * (j0[r] * j0[c] + j1[r] * j1[c]) for c in range(3)] for r in range(3)])
            gs.append([wl * (rt * j0[c] + rs * j1[c]) for c in range(3)])
        Hl = np.zeros((n, 3, 3))
        Hl[idx] = Hs
        g[1 + idx] += gs
        return cost, g, Hl

    def residual_blocks(self, theta_sel, jac: bool = False, rows=None):
        """Residuals per limited joint: theta_sel (23, 3) (joints 1..23, or the subset
        ``rows`` of them) -> (r (n, 5) = twist, swing, rest x/y/z; J (n, 5, 3) | None)."""
        th = np.asarray(theta_sel, dtype=np.float64)
        sel = slice(None) if rows is None else rows
        P, dP = swing_twist_params(th, self.axis[sel], jac)
        sl, sr = np.sqrt(self.w_limit), np.sqrt(self.w_rest)
        tau = P[:, 0]
        lo, hi = self.lo[sel], self.hi[sel]
        r_tw = np.maximum(tau - hi[:, 0], 0.0) + np.minimum(tau - lo[:, 0], 0.0)
        s = P[:, 1:]
        A = np.where(s >= 0, hi[:, 1:], -lo[:, 1:])
        A = np.maximum(A, np.deg2rad(1.0))
        z = s / A
        e = np.sqrt(np.einsum("ni,ni->n", z, z))
        r_sw = np.maximum(e - 1.0, 0.0)
        nj = th.shape[0]
        r = np.empty((nj, 5))
        r[:, 0] = sl * r_tw
        r[:, 1] = sl * r_sw
        r[:, 2:] = sr * th
        if not jac:
            return r, None
        blk = np.zeros((nj, 5, 3))
        blk[:, 0] = np.where((r_tw != 0.0)[:, None], sl * dP[:, 0], 0.0)
        act_s = r_sw > 0
        es = np.where(act_s, e, 1.0)
        de_ds = z / A / es[:, None]  # (n, 2)
        blk[:, 1] = np.where(act_s[:, None], sl * np.einsum("ni,nij->nj", de_ds, dP[:, 1:]), 0.0)
        blk[:, 2:] = sr * np.eye(3)
        return r, blk

    def residuals(self, theta, jac: bool = False):
        """theta (24, 3) -> (r (5*23,), J (5*23, 72) | None); ``L_pose = |r|^2``."""
        th = np.asarray(theta, dtype=np.float64).reshape(N_JOINTS, 3)[self.joints]
        r, blk = self.residual_blocks(th, jac)
        if not jac:
            return r.ravel(), None
        J = np.zeros((self.n_res, N_JOINTS * 3))
        J[self._rows, self._cols] = blk
        return r.ravel(), J

    def value_grad(self, theta):
        """(L_pose, dL/dtheta (24, 3))."""
        r, J = self.residuals(theta, jac=True)
        return float(r @ r), (2.0 * J.T @ r).reshape(N_JOINTS, 3)

    def violation(self, theta) -> np.ndarray:
        """(24,) limit violation per joint (0 = within limits), radians-ish."""
        th = np.asarray(theta, dtype=np.float64).reshape(N_JOINTS, 3)
        lo, hi = self._limits
        r, _ = PosePrior(w_limit=1.0, w_rest=0.0, lo=lo, hi=hi).residuals(th)
        out = np.zeros(N_JOINTS)
        rr = r.reshape(-1, 5)
        out[self.joints] = np.sqrt(rr[:, 0] ** 2 + rr[:, 1] ** 2)
        return out


def sample_limited_poses(n: int, rng: np.random.Generator, frac: float = 0.7,
                         twist: bool = True, joints=None) -> np.ndarray:  # fmt: skip
    """Random local poses (n, 24, 3) within ``frac`` of the joint limits.

    Per joint: twist uniform in frac*[lo, hi] (0 if ``twist`` is False), swing
    components uniform in frac*[lo, hi] and kept inside the swing ellipse;
    R = swing @ twist. The root is left at zero; ``joints`` (iterable of
    indices) restricts which joints move.
    """
    from mocapd.fitting.rotations import rotmat_to_rotvec, rotvec_to_rotmat

    out = np.zeros((n, N_JOINTS, 3))
    sel = range(1, N_JOINTS) if joints is None else joints
    for j in sel:
        ax = int(TWIST_AXIS[j])
        lo, hi = LIMIT_LO[j] * frac, LIMIT_HI[j] * frac
        e1, e2 = (ax + 1) % 3, (ax + 2) % 3
        s = np.zeros((n, 3))
        for i in range(n):
            for _ in range(100):
                a = rng.uniform(lo[e1], hi[e1])
                b = rng.uniform(lo[e2], hi[e2])
                A = hi[e1] if a >= 0 else -lo[e1]
                B = hi[e2] if b >= 0 else -lo[e2]
                if (a / max(A, 1e-9)) ** 2 + (b / max(B, 1e-9)) ** 2 <= 1.0:
                    break
            s[i, e1], s[i, e2] = a, b
        t = np.zeros((n, 3))
        if twist:
            t[:, ax] = rng.uniform(lo[ax], hi[ax], n)
        out[:, j] = rotmat_to_rotvec(rotvec_to_rotmat(s) @ rotvec_to_rotmat(t))
    return out
