"""The fused solvers (fitting/_fused.py) and the fused KAMA against their references
(Refiner.evaluate / solve_lm_reference / solve_adam_reference, Kama.call_reference) and
finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.fitting import _fused
from mocapd.fitting.kama import Kama
from mocapd.fitting.prior import sample_limited_poses
from mocapd.fitting.refine import FitState, FrameData, Refiner, View
from mocapd.fitting.rotations import rotvec_to_rotmat

#: a temporal weight per pose parameter, all different (streaming weighs the ankles and feet
#: more: streaming.temporal_weights), so every check below sees each parameter's own weight
TEMPORAL_W = np.random.default_rng(5).uniform(0.5, 4.0, 72)


@pytest.fixture(scope="module")
def refs(toy):
    kama = Kama(toy)
    return kama, {fs: Refiner(toy, kin=kama.kin, w_temporal=TEMPORAL_W, w_2d=1e-3, fit_shape=fs)
                  for fs in (True, False)}  # fmt: skip


def _views(rng):
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    out = []
    for rv, tv in (([0, 0.3, 0], [0.5, 0, 0.5]), ([0.1, -0.4, 0.05], [-0.8, 0.1, 0.6])):
        out.append((K, rotvec_to_rotmat(np.array(rv)), np.array(tv)))
    return out


def _frame(ref, rng, views=True, temporal=True, noise=0.02):
    st = FitState(rng.normal(scale=0.3, size=(24, 3)), rng.normal(scale=0.5, size=ref.nb), 1.05,
                  np.array([0.1, -0.2, 3.0]))  # fmt: skip
    kp = ref.kin.forward(st.theta, ref.kin.shape(st.betas)).kp * st.scale + st.trans
    X = kp + rng.normal(scale=noise, size=kp.shape)
    conf = rng.uniform(0.3, 1.0, 26)
    conf[[3, 7]] = 0.0
    vs = []
    if views:
        for K, R, t in _views(rng):
            h = (X @ R.T + t) @ K.T
            uv = h[:, :2] / h[:, 2:] + rng.normal(scale=2.0, size=(26, 2))
            vc = rng.uniform(0.2, 1.0, 26)
            vc[5] = 0.0
            vs.append(View(K, R, t, uv, vc))
    th_prev = st.theta + rng.normal(scale=0.05, size=(24, 3)) if temporal else None
    start = FitState(st.theta + rng.normal(scale=0.1, size=(24, 3)), st.betas * 0.5, 1.0,
                     st.trans + 0.02)  # fmt: skip
    return start, FrameData(X, conf, vs, theta_prev=th_prev)


@pytest.mark.parametrize("fit_shape", [True, False])
@pytest.mark.parametrize("views", [False, True])
def test_fused_evaluate_matches_refiner(refs, fit_shape, views):
    _, R = refs
    ref = R[fit_shape]
    rng = np.random.default_rng(11 + fit_shape + 2 * views)
    for _ in range(3):
        st, fd = _frame(ref, rng, views=views)
        x = ref.pack(st)
        c, H, g = ref.evaluate(x, fd, st.betas)
        args = ref._fused_args(fd, st.betas)
        c2, H2, g2, kp, gj = _fused.evaluate(x, 2, *args)
        c1, _, g1, _, _ = _fused.evaluate(x, 1, *args)
        c0, _, _, kp0, gj0 = _fused.evaluate(x, 0, *args)
        assert c2 == pytest.approx(c, rel=1e-12) and c1 == c2 and c0 == c2
        np.testing.assert_allclose(H2, H, rtol=1e-10, atol=1e-10 * np.abs(H).max())
        np.testing.assert_allclose(g2, g, rtol=1e-10, atol=1e-10 * np.abs(g).max())
        np.testing.assert_allclose(g1, g, rtol=1e-10, atol=1e-10 * np.abs(g).max())
        fk = ref.kin.forward(st.theta, ref.kin.shape(st.betas))
        np.testing.assert_allclose(kp0, fk.kp, atol=1e-13)
        np.testing.assert_allclose(gj0, fk.g, atol=1e-13)


def test_fused_gradient_against_finite_differences(refs):
    _, R = refs
    ref = R[True]
    rng = np.random.default_rng(5)
    st, fd = _frame(ref, rng)
    x = ref.pack(st)
    args = ref._fused_args(fd, st.betas)
    g = _fused.evaluate(x, 1, *args)[2]
    eps = 1e-6
    num = np.array([(_fused.evaluate(x + d, 0, *args)[0] - _fused.evaluate(x - d, 0, *args)[0])
                    / (2 * eps) for d in np.eye(x.size) * eps])  # fmt: skip
    np.testing.assert_allclose(2.0 * g, num, rtol=1e-5, atol=1e-5 * np.abs(num).max())


@pytest.mark.parametrize("fit_shape", [True, False])
def test_fused_lm_matches_reference(refs, fit_shape):
    _, R = refs
    ref = R[fit_shape]
    rng = np.random.default_rng(21 + fit_shape)
    for i in range(6):
        st, fd = _frame(ref, rng, views=bool(i % 2), temporal=i < 3)
        for kw in ({"iters": 1}, {"iters": 5}, {"iters": 8, "tol": 0.01}):
            a, ia = ref.solve_lm(st, fd, **kw)
            b, ib = ref.solve_lm_reference(st, fd, **kw)
            assert ia.accepted == ib.accepted
            assert ia.cost == pytest.approx(ib.cost, rel=1e-9)
            assert ia.cost_init == pytest.approx(ib.cost_init, rel=1e-12)
            np.testing.assert_allclose(a.theta, b.theta, atol=1e-8)
            np.testing.assert_allclose(a.betas, b.betas, atol=1e-8)
            np.testing.assert_allclose(a.trans, b.trans, atol=1e-9)
            np.testing.assert_allclose(ref.last_fk.kp, ref.kin.forward(a.theta, ref.kin.shape(a.betas)).kp,
                                       atol=1e-12)  # fmt: skip


def test_fused_adam_matches_reference(refs):
    _, R = refs
    ref = R[True]
    rng = np.random.default_rng(31)
    st, fd = _frame(ref, rng)
    # a few iterations: the same iterates (Adam normalises the gradient per coordinate, so
    # rounding-level differences in near-zero gradient components grow over long runs)
    a, ia = ref.solve_adam(st, fd, iters=3)
    b, ib = ref.solve_adam_reference(st, fd, iters=3)
    np.testing.assert_allclose(a.theta, b.theta, atol=1e-9)
    assert ia.cost == pytest.approx(ib.cost, rel=1e-9)
    a, ia = ref.solve_adam(st, fd, iters=100)
    b, ib = ref.solve_adam_reference(st, fd, iters=100)
    assert ia.cost == pytest.approx(ib.cost, rel=2e-2) and ia.cost < 0.5 * ia.cost_init


def test_adam_returns_its_best_iterate_never_worse_than_its_start(refs):
    """From a good start (here the solution itself, nudged) Adam's first steps move every
    parameter by about its step size whatever its gradient, so its 5th iterate is worse than
    its start; the solver returns the best iterate, the fused kernel and the reference alike."""
    _, R = refs
    ref = R[True]
    rng = np.random.default_rng(41)
    for _ in range(3):
        st, fd = _frame(ref, rng)
        good = ref.solve_lm(st, fd, iters=20)[0]
        for solve in (ref.solve_adam, ref.solve_adam_reference):
            for n in (1, 5):
                out, info = solve(good, fd, iters=n, lr=0.02)
                assert info.cost <= info.cost_init
                c = ref.evaluate(ref.pack(out), fd, out.betas, jac=False)[0]
                assert c == pytest.approx(info.cost, rel=1e-12)  # the cost is the returned state's
                np.testing.assert_allclose(ref.last_fk.kp, ref.kin.forward(out.theta, ref.kin.shape(out.betas)).kp,
                                           atol=1e-12)  # fmt: skip


def test_cholesky_kernel_solves_and_refuses_indefinite():
    rng = np.random.default_rng(2)
    B = rng.normal(size=(30, 30))
    A = B @ B.T + np.eye(30)
    b = rng.normal(size=30)
    x, ok = _fused._cholesky_solve(A.copy(), b.copy())
    assert ok
    np.testing.assert_allclose(A @ x, b, atol=1e-9)
    A[4, 4] = -1.0
    assert not _fused._cholesky_solve(A.copy(), b.copy())[1]
    A[4, 4] = np.nan
    assert not _fused._cholesky_solve(A.copy(), b.copy())[1]


def test_fused_kama_matches_reference(toy, refs):
    kama, _ = refs
    rng = np.random.default_rng(7)
    th = sample_limited_poses(40, rng, frac=0.8)
    th[:, 0] = rng.normal(scale=1.0, size=(40, 3))
    th[5, kama.kin.parents.tolist().index(0)] = 0.0
    be = rng.normal(scale=0.7, size=(40, 10))
    for i in range(40):
        b = be[i] if i % 2 else None
        X = toy.keypoints(th[i].reshape(1, 72), b)[0] + rng.normal(scale=0.02, size=(26, 3))
        conf = np.ones(26)
        if i % 3 == 1:
            conf[rng.uniform(size=26) < 0.3] = 0.0
        if i % 7 == 2:  # whole torso sets missing: the fallbacks
            conf[[0, 1, 2, 3, 4, 17, 18]] = 0.0
        if i % 5 == 3:
            X[6] = np.nan
        if i == 9:  # a straight-on (antiparallel) bone: the swing fallback
            X[7] = X[5] + (X[5] - X[7])
        a = kama(X, conf, b)
        r = kama.call_reference(X, conf, b)
        np.testing.assert_array_equal(a.determined, r.determined)
        np.testing.assert_allclose(a.pose_aa, r.pose_aa, atol=1e-9, err_msg=str(i))
        assert a.scale == pytest.approx(r.scale, rel=1e-12)
        np.testing.assert_allclose(a.trans, r.trans, atol=1e-12)
        np.testing.assert_allclose(a.kp_model, r.kp_model, atol=1e-12)
        assert np.isfinite(a.pose_aa).all()


def test_log_near_pi_matches_rotations():
    from mocapd.fitting.kama import _log_into
    from mocapd.fitting.rotations import rotmat_to_rotvec

    rng = np.random.default_rng(3)
    for _ in range(20):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        for ang in (np.pi - 1e-4, np.pi - 5e-4, np.pi, 0.3):
            R = rotvec_to_rotmat(n * ang)
            a = np.empty(3)
            _log_into(R, a)
            np.testing.assert_allclose(rotvec_to_rotmat(a), R, atol=1e-9)
            b = rotmat_to_rotvec(R)
            if ang < np.pi:
                np.testing.assert_allclose(a, b, atol=1e-7)


def test_shape_information_matches_reference(refs):
    _, R = refs
    ref = R[True]
    rng = np.random.default_rng(41)
    st, fd = _frame(ref, rng)
    fd.shape_prior = (rng.normal(size=ref.nb), 3.0 * np.eye(ref.nb))
    a = ref.shape_information(st, fd)
    b = ref.shape_information_reference(st, fd)
    np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9 * np.abs(b).max())
    assert np.linalg.eigvalsh(a).min() > -1e-6 * np.abs(a).max()
    # the shape prior as given (mean, precision) enters the cost and its derivatives
    x = ref.pack(st)
    c, H, g = ref.evaluate(x, fd, st.betas)
    c2, H2, g2, _, _ = _fused.evaluate(x, 2, *ref._fused_args(fd, st.betas))
    assert c2 == pytest.approx(c, rel=1e-12)
    np.testing.assert_allclose(H2, H, rtol=1e-10, atol=1e-10 * np.abs(H).max())
    np.testing.assert_allclose(g2, g, rtol=1e-10, atol=1e-10 * np.abs(g).max())


def test_jacobi_kabsch_matches_lapack_kabsch():
    from mocapd.fitting.kama import _kabsch3_into, kabsch
    from mocapd.fitting.rotations import rotvec_to_rotmat

    rng = np.random.default_rng(9)
    for i in range(200):
        n = int(rng.integers(2, 7))
        a = rng.normal(size=(n, 3))
        if i % 4 == 1:  # collinear: rank 1
            a = np.outer(rng.normal(size=n), rng.normal(size=3))
        if i % 4 == 2:  # planar: rank 2
            a[:, 2] = 0.0
        R0 = rotvec_to_rotmat(rng.normal(size=3))
        b = a @ R0.T + rng.normal(size=3) + rng.normal(scale=0.01 * (i % 3), size=(n, 3))
        w = rng.uniform(0.0, 1.0, n) * (rng.uniform(size=n) > 0.2)
        R1, r1 = kabsch(a, b, w)
        R2 = np.empty((3, 3))
        r2 = _kabsch3_into(a, b, w, R2, np.empty((4, 3, 3)))
        assert r1 == r2, i
        if r1 >= 2:
            np.testing.assert_allclose(R2, R1, atol=1e-9, err_msg=str(i))
            np.testing.assert_allclose(R2 @ R2.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(R2) > 0


def test_a_new_temporal_weight_is_the_one_a_refiner_built_with_it_has(toy):
    """``set_w_temporal`` (the streaming fitter's share of the weight, each frame): a refiner
    given new weights solves as one built with them, compiled and reference (whose Hessian
    diagonal carries the weight), and a weight of 0 drops the term."""
    kama = Kama(toy)
    rng = np.random.default_rng(31)
    w = TEMPORAL_W * rng.uniform(0.1, 0.9, 72)
    moved = Refiner(toy, kin=kama.kin, w_temporal=TEMPORAL_W, w_2d=1e-3)
    moved.set_w_temporal(w)
    built = Refiner(toy, kin=kama.kin, w_temporal=w, w_2d=1e-3)
    none = Refiner(toy, kin=kama.kin, w_temporal=0.0, w_2d=1e-3)
    for _ in range(2):
        st, fd = _frame(built, rng)
        for solve in ("solve_lm", "solve_lm_reference"):
            a, ia = getattr(moved, solve)(st, fd, iters=5)
            b, ib = getattr(built, solve)(st, fd, iters=5)
            assert ia.cost == ib.cost and np.array_equal(a.theta, b.theta), solve
        moved.set_w_temporal(0.0)
        for solve in ("solve_lm", "solve_lm_reference"):
            a, ia = getattr(moved, solve)(st, fd, iters=5)
            b, ib = getattr(none, solve)(st, fd, iters=5)
            assert ia.cost == ib.cost and np.array_equal(a.theta, b.theta), solve
        moved.set_w_temporal(w)
    with pytest.raises(ValueError, match="w_temporal"):
        moved.set_w_temporal(np.full(72, np.nan))
