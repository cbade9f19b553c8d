"""The numba kernels of the fitting hot path against their numpy references, and the
kernels' disk cache on a read-only install."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mocapd.fitting.kinematics import Kinematics
from mocapd.fitting.prior import PosePrior
from mocapd.fitting.refine import FitState, FrameData, Refiner
from mocapd.fitting.toy_body import make_toy_body


@pytest.fixture(scope="module")
def body():
    return make_toy_body()


def test_forward_kernel_matches_numpy(body):
    kin = Kinematics(body)
    rng = np.random.default_rng(3)
    for scale in (1e-6, 0.3, 1.0, 2.5):
        th = rng.normal(scale=scale, size=(24, 3))
        th[4] = 0.0  # exactly zero: the Taylor branch
        sh = kin.shape(rng.normal(size=kin.n_betas))
        a = kin.forward(th, sh, jac=True, jac_beta=True)
        b = kin.forward_numpy(th, sh, jac=True, jac_beta=True)
        for f in ("R", "G", "g", "kp", "J_theta", "J_beta"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-12, err_msg=f)
    a = kin.forward(th)
    assert a.J_theta is None and a.J_beta is None


def test_limit_kernel_matches_numpy():
    pr = PosePrior()
    rng = np.random.default_rng(4)
    n_active = 0
    for i in range(60):
        th = rng.normal(scale=(0.2, 0.8, 1.6, 2.8)[i % 4], size=(24, 3))
        if i % 5 == 0:
            th[2:6] = 1e-7
        c, g, H = pr.limit_terms(th)
        act, r2 = pr.last_active.copy(), pr.last_r2.copy()
        c0, g0, H0 = pr.limit_terms_numpy(th)
        np.testing.assert_array_equal(act, pr.last_active)
        np.testing.assert_allclose(r2, pr.last_r2, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(c, c0, rtol=1e-10)
        np.testing.assert_allclose(g, g0, rtol=1e-8, atol=1e-9)
        assert (H is None) == (H0 is None)
        if H is not None:
            np.testing.assert_allclose(H, H0, rtol=1e-8, atol=1e-8 * np.abs(H0).max())
            n_active += 1
        assert pr.limit_terms(th, jac=False)[1] is None
    assert n_active > 10


@pytest.mark.parametrize("with_views", [False, True])
def test_normal_equations_kernel_matches_dense(body, with_views):
    """The data-term kernel (H = J^T J, g = J^T r; L3D, and L2D on two views) against the
    same normal equations built from the residuals' finite-difference Jacobian."""
    from mocapd.fitting.refine import View
    from mocapd.fitting.rotations import rotvec_to_rotmat

    ref = Refiner(body, w_pose=0.0, w_shape=0.0, w_2d=1e-3)
    rng = np.random.default_rng(5)
    st = FitState(rng.normal(scale=0.3, size=(24, 3)), rng.normal(size=ref.nb), 1.1,
                  np.array([0.1, -0.2, 3.0]))  # fmt: skip
    conf = rng.uniform(0.2, 1.0, 26)
    conf[[3, 7]] = 0.0
    x0 = ref.kin.forward(st.theta, ref.kin.shape(st.betas)).kp * 1.1 + st.trans
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    views = []
    if with_views:
        for rv, tv in (([0, 0.3, 0], [0.5, 0, 0.5]), ([0.1, -0.4, 0.05], [-0.8, 0.1, 0.6])):
            Rv = rotvec_to_rotmat(np.array(rv))
            vc = rng.uniform(0.3, 1.0, 26)
            vc[[1, 9]] = 0.0
            Xc = x0 @ Rv.T + tv
            uv = Xc[:, :2] / Xc[:, 2:] * 800 + [320, 240] + rng.normal(scale=3, size=(26, 2))
            views.append(View(K, Rv, np.array(tv, dtype=float), uv, vc))
    fd = FrameData(x0 + rng.normal(scale=0.02, size=(26, 3)), conf, views)
    x = ref.pack(st)
    cost, H, g = ref.evaluate(x, fd)
    sel = np.nonzero(conf > 0)[0]

    def resid(xx):
        s_ = ref.unpack(xx)
        kp = ref.kin.forward(s_.theta, ref.kin.shape(s_.betas)).kp * s_.scale + s_.trans
        out = [((kp[sel] - fd.x[sel]) * np.sqrt(500.0 * conf[sel])[:, None]).ravel()]
        for v in views:
            vs = sel[v.conf[sel] > 0]
            h = (kp[vs] @ v.R.T + v.t) @ v.K.T
            out.append(
                ((h[:, :2] / h[:, 2:] - v.uv[vs]) * np.sqrt(1e-3 * v.conf[vs])[:, None]).ravel()
            )
        return np.concatenate(out)

    r = resid(x)
    J = np.empty((r.size, x.size))
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = 1e-6
        J[:, i] = (resid(x + e) - resid(x - e)) / 2e-6
    np.testing.assert_allclose(cost, r @ r, rtol=1e-10)
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-5, atol=1e-6 * np.abs(J.T @ r).max())
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-5, atol=1e-6 * np.abs(J.T @ J).max())


def test_read_only_install_uses_the_mocapd_cache(tmp_path):
    """A package directory numba cannot write to (simulated: os.access says so): the
    kernels are compiled and cached under the mocapd cache dir, and nothing warns."""
    code = (
        "import os, warnings, pathlib, importlib.util\n"
        "real = os.access\n"
        "pkg = pathlib.Path(importlib.util.find_spec('mocapd.fitting').origin).parent.resolve()\n"
        "os.access = lambda p, m, *a, **k: False if pathlib.Path(p).resolve() in "
        "(pkg, pkg / '__pycache__') else real(p, m, *a, **k)\n"
        "warnings.simplefilter('error')\n"
        "import numba, numpy as np\n"
        "from mocapd.fitting.prior import PosePrior\n"
        "print(PosePrior().limit_terms(np.full((24, 3), 0.1))[0])\n"
        "print(numba.config.CACHE_DIR)\n"
    )
    env = dict(os.environ, MOCAPD_CACHE=str(tmp_path / "cache"))
    env.pop("NUMBA_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    from mocapd.fitting._jit import kernels_key

    keyed = tmp_path / "cache" / "numba" / f"numba-{kernels_key()}"
    assert out.stdout.split()[-1] == str(keyed)
    assert list(keyed.rglob("*.nbi")), "no numba cache index written"


def test_kernel_cache_is_keyed_by_every_kernel_module(tmp_path):
    """numba invalidates a cached kernel only when its own file changes, yet ``_fused``'s
    kernels compile in those of prior, kinematics and kama: the cache folder is keyed by all
    of them, so a change to any one (a git pull that touched prior.py alone) is a new folder,
    never the old compiled code. Every fitting module with kernels is in the key."""
    import shutil

    from mocapd.fitting import _jit

    pkg = Path(_jit.__file__).resolve().parent
    with_kernels = {p.stem for p in pkg.glob("*.py") if "@njit" in p.read_text()}
    assert with_kernels <= set(_jit.KERNEL_MODULES), with_kernels
    for p in pkg.glob("*.py"):
        shutil.copy(p, tmp_path / p.name)
    k0 = _jit.kernels_key(tmp_path)
    assert k0 == _jit.kernels_key(pkg)
    assert Path(_jit.cache_location()).name == f"numba-{k0}"
    (tmp_path / "cli_fit.py").write_text("# not a kernel module\n")
    assert _jit.kernels_key(tmp_path) == k0
    for name in _jit.KERNEL_MODULES:
        f = tmp_path / f"{name}.py"
        src = f.read_bytes()
        f.write_bytes(src + b"\n")
        assert _jit.kernels_key(tmp_path) != k0, name
        f.write_bytes(src)


def test_a_user_numba_cache_dir_gets_the_keyed_folder_and_old_keys_age_out(tmp_path):
    """Under a user's NUMBA_CACHE_DIR (which other installs may share) the kernels go into
    their keyed folder; another key's folder is left while recently used and removed once
    unused for SHARED_KEEP_S."""
    from mocapd.fitting._jit import SHARED_KEEP_S, kernels_key

    recent, stale = tmp_path / "numba-recent", tmp_path / "numba-stale"
    for d in (recent, stale):
        d.mkdir()
        (d / "x.nbi").write_text("")
    old = time.time() - SHARED_KEEP_S - 60
    os.utime(stale / "x.nbi", (old, old))
    code = "import numba, mocapd.fitting._jit\nprint(numba.config.CACHE_DIR)\n"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == str(tmp_path / f"numba-{kernels_key()}")
    assert recent.is_dir() and not stale.exists()


def test_exp_kernel_and_kama_helpers_match_numpy():
    from mocapd.fitting.kama import kabsch, log_rotmat, swing_between
    from mocapd.fitting.kinematics import exp_and_right_jacobian, exp_and_right_jacobian_numpy
    from mocapd.fitting.rotations import rotmat_between, rotvec_to_rotmat

    rng = np.random.default_rng(6)
    th = rng.normal(scale=1.0, size=(40, 3))
    th[0] = 0.0
    th[1] = [1e-6, 0.0, 0.0]
    R, Jr = exp_and_right_jacobian(th)
    R0, Jr0 = exp_and_right_jacobian_numpy(th)
    np.testing.assert_allclose(R, R0, atol=1e-14)
    np.testing.assert_allclose(Jr, Jr0, atol=1e-14)
    assert exp_and_right_jacobian(th, jac=False)[1] is None
    np.testing.assert_allclose(log_rotmat(rotvec_to_rotmat(th)), th, atol=1e-9)
    a, b = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    b[0] = -a[0]  # antiparallel: the fallback
    Rs, aa = swing_between(a, b)
    np.testing.assert_allclose(Rs[1:], rotmat_between(a[1:], b[1:]), atol=1e-12)
    np.testing.assert_allclose(rotvec_to_rotmat(aa), Rs, atol=1e-12)
    bu = b[0] / np.linalg.norm(b[0])
    np.testing.assert_allclose(Rs[0] @ (a[0] / np.linalg.norm(a[0])), bu, atol=1e-12)
    # batched Kabsch (leading batch shape) equals one set at a time
    P = rng.normal(size=(2, 3, 6, 3))
    Q = P @ rotvec_to_rotmat(rng.normal(size=3)).T + 0.01 * rng.normal(size=P.shape)
    W = rng.uniform(0.1, 1.0, size=(2, 3, 6))
    Rb, rk = kabsch(P, Q, W)
    assert Rb.shape == (2, 3, 3, 3) and rk.shape == (2, 3) and (rk == 3).all()
    np.testing.assert_allclose(Rb[1, 2], kabsch(P[1, 2], Q[1, 2], W[1, 2])[0], atol=1e-14)


def test_read_only_and_strided_inputs_compile_nothing_new(body):
    """Kernels see one array type whatever the caller passes (a read-only BodyPose array, a
    strided view): no new numba specialisation, i.e. no compile on a live frame."""
    from mocapd.fitting import kama as kama_mod
    from mocapd.fitting import kinematics, prior, refine
    from mocapd.fitting.kama import Kama

    k = Kama(body)
    ref = Refiner(body, kin=k.kin)
    kernels = [kinematics._fk_kernel, kinematics._exp_jr_kernel, prior._limit_kernel,
               refine._normal_eq, kama_mod._kabsch_kernel, kama_mod._swing_kernel,
               kama_mod._log_kernel]  # fmt: skip
    n0 = [len(f.signatures) for f in kernels]
    rng = np.random.default_rng(7)
    th = rng.normal(scale=0.3, size=(24, 6))[:, ::2]  # strided
    th_ro = np.array(th)
    th_ro.flags.writeable = False
    x = k.kin.forward(th_ro).kp + [0.0, 0.0, 3.0]
    x.flags.writeable = False
    conf = np.ones(26)
    conf.flags.writeable = False
    r = k(x, conf)
    st = FitState(th_ro, np.zeros(ref.nb), r.scale, r.trans)
    ref.solve_lm(st, FrameData(x, conf), iters=2)
    k.kin.forward(th, jac=True, jac_beta=True)
    ref.prior.limit_terms(th_ro)
    assert [len(f.signatures) for f in kernels] == n0


def test_limit_terms_of_a_pure_twist_past_its_limit_match_numpy_and_the_cost():
    """A joint twisted past its limit with no swing at all (the swing's m = 0 branch): the
        kernel and its numpy twin agree, and g is half the cost's gradient (the J^T r convention;
    central differences).
        Nothing past a limit: no limit Hessian (None) on both."""
    pr = PosePrior()
    assert (
        pr.limit_terms(np.zeros((24, 3)))[2] is None
        and pr.limit_terms_numpy(np.zeros((24, 3)))[2] is None
    )
    for i in (0, 5, 15):
        th = np.zeros((24, 3))
        th[i + 1, pr._perm_rows[i, 0]] = pr._hi_t[i] + 0.3
        c, g, H = pr.limit_terms(th)
        assert pr.last_active[i] and pr.last_active.sum() == 1
        c0, g0, H0 = pr.limit_terms_numpy(th)
        np.testing.assert_allclose(c, c0, rtol=1e-12)
        np.testing.assert_allclose(g, g0, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(H, H0, rtol=1e-9, atol=1e-12)
        eps, fd = 1e-6, np.zeros(3)
        for a in range(3):
            d = np.zeros((24, 3))
            d[i + 1, a] = eps
            fd[a] = (
                pr.limit_terms_numpy(th + d, jac=False)[0]
                - pr.limit_terms_numpy(th - d, jac=False)[0]
            ) / (2 * eps)
        np.testing.assert_allclose(2 * g0[i + 1], fd, rtol=1e-5, atol=1e-7)
