"""StreamingFitter's compile modes: "background" fits on the numpy path (nothing compiled)
until the kernels are ready, then switches; "wait" compiles first. Python twins of kernels."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from mocapd.daemon.config import FittingConfig
from mocapd.fitting import _fused
from mocapd.fitting._jit import python_twin
from mocapd.fitting.streaming import StreamingFitter
from mocapd.fitting.types import Keypoints3D

sys.path.insert(0, str(Path(__file__).parent))
from motions import smooth_motion  # noqa: E402


def _frames(toy, T, seed=0):
    rng = np.random.default_rng(seed)
    th, trans = smooth_motion(T, rng)  # (the noise below goes on from the same stream)
    out = []
    for t in range(T):
        xyz = toy.keypoints(th[t], None, trans[t], 1.0)[0] + rng.normal(0, 0.01, (26, 3))
        conf = np.ones(26)
        conf[rng.choice(26, 3, replace=False)] = 0.0  # some missing keypoints
        out.append(Keypoints3D(timestamp_ns=t, xyz_m=xyz, conf=conf, frame="camera:c", seq=t))
    return out


def _held(monkeypatch):
    """Hold the background warm-up until the returned event is set."""
    gate = threading.Event()
    orig = StreamingFitter._warm_up_kernels

    def held(self):
        assert gate.wait(60)
        orig(self)

    monkeypatch.setattr(StreamingFitter, "_warm_up_kernels", held)
    return gate


@pytest.mark.parametrize("solver", ["lm", "adam"])
def test_background_fits_on_numpy_path_then_switches(toy, monkeypatch, caplog, solver):
    cfg = FittingConfig(iters=5, solver=solver)
    frames = _frames(toy, 10)
    ref = StreamingFitter(toy, cfg)  # compile = "wait"
    assert ref.path == "compiled" and ref.wait_compiled(0)
    want = [ref.fit(k) for k in frames]
    gate = _held(monkeypatch)
    caplog.set_level(logging.INFO, logger="mocapd.fitting.streaming")
    f = StreamingFitter(toy, cfg, compile="background")
    assert f.path == "numpy" and not f.wait_compiled(0)
    got = [f.fit(k) for k in frames[:6]]
    assert f.path == "numpy"  # still held: every one of these frames ran on the numpy path
    # the same algorithm on both paths: rounding-level differences (LM); Adam's normalised
    # steps amplify them a little over a warm-started sequence
    tol, ktol = (1e-7, 1e-8) if solver == "lm" else (2e-5, 2e-5)  # rad, m
    for p, q in zip(got, want[:6], strict=True):
        assert p.tracking == q.tracking
        np.testing.assert_allclose(p.pose_aa, q.pose_aa, atol=tol)
        np.testing.assert_allclose(p.betas, q.betas, atol=tol)
        np.testing.assert_allclose(p.keypoints_m, q.keypoints_m, atol=ktol)
        np.testing.assert_allclose(p.scale, q.scale, atol=ktol)
    gate.set()
    assert f.wait_compiled(60) and f.compile_error is None and f.compile_s > 0
    assert f.path == "numpy"  # switches between frames, at the next fit
    for k, q in zip(frames[6:], want[6:], strict=True):
        p = f.fit(k)
        assert f.path == "compiled"
        np.testing.assert_allclose(p.pose_aa, q.pose_aa, atol=tol)
        np.testing.assert_allclose(p.keypoints_m, q.keypoints_m, atol=ktol)
    assert caplog.text.count("switched from the numpy path") == 1  # logged once


def test_background_compile_failure_stays_on_numpy(toy, monkeypatch, caplog):
    def boom(self):
        raise RuntimeError("no compiler")

    monkeypatch.setattr(StreamingFitter, "_warm_up_kernels", boom)
    f = StreamingFitter(toy, FittingConfig(iters=3), compile="background")
    f._thread.join(10)
    assert isinstance(f.compile_error, RuntimeError) and not f.wait_compiled(0)
    p = f.fit(_frames(toy, 1)[0])
    assert f.path == "numpy" and p.is_finite() and p.tracking == "tracking"
    assert "numpy path" in caplog.text


def test_compile_mode_is_checked(toy):
    with pytest.raises(ValueError, match="compile"):
        StreamingFitter(toy, compile="later")


def test_numpy_path_compiles_nothing(tmp_path):
    """In a fresh process with an empty numba cache, a held background fitter fits frames
    without a single numba compile (or cache load), in milliseconds."""
    code = textwrap.dedent("""
        import threading, time
        import numpy as np
        from numba.core import dispatcher
        seen = []
        orig = dispatcher.Dispatcher.compile
        def rec(self, sig):
            seen.append((threading.current_thread().name, self.py_func.__name__))
            return orig(self, sig)
        dispatcher.Dispatcher.compile = rec
        from mocapd.daemon.config import FittingConfig
        from mocapd.fitting.streaming import StreamingFitter
        from mocapd.fitting.toy_body import make_toy_body
        from mocapd.fitting.types import Keypoints3D
        gate = threading.Event()
        StreamingFitter._warm_up_kernels = lambda self: gate.wait()
        toy = make_toy_body()
        f = StreamingFitter(toy, FittingConfig(iters=5), compile="background")
        th = np.zeros((24, 3)); th[18, 1] = 0.5
        ms = []
        for t in range(5):
            xyz = toy.keypoints(th + 0.01 * t, None, np.array([0, 0.9, 3.5]), 1.0)[0]
            t0 = time.perf_counter()
            p = f.fit(Keypoints3D(timestamp_ns=t, xyz_m=xyz, conf=np.ones(26)))
            ms.append((time.perf_counter() - t0) * 1e3)
        assert p.tracking == "tracking" and f.path == "numpy", (p.tracking, f.path)
        print("compiles", seen)
        print("ms", sorted(ms[1:])[len(ms[1:]) // 2])
        gate.set()  # (the process's exit waits for a compile still running)
    """)
    env = {"NUMBA_CACHE_DIR": str(tmp_path), "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "compiles []" in r.stdout, r.stdout
    # a few ms a frame (the median of four, so one descheduled frame does not count); a lazy
    # compile would take seconds
    assert float(r.stdout.split("ms ")[1]) < 500


@pytest.mark.parametrize("compile_mode", ["wait", "background"])
def test_multi_view_frames_compile_nothing_once_the_kernels_are_ready(compile_mode):
    """Frames as the pipeline hands them over: triangulated keypoints with each camera's 2D
    keypoints (``uv_px``, L2D on several views, a view dropping out, a keypoint missing in one
    view), the shape fitted and then fixed. Once the kernels are ready (compiled or loaded
    from the cache), no frame may compile one: a lazy compile on a frame stalls the daemon for
    seconds (and one still running at exit can abort it)."""
    code = textwrap.dedent(f"""
        import threading
        import numpy as np
        from numba.core import dispatcher
        seen = []
        orig = dispatcher.Dispatcher.compile
        def rec(self, sig):
            seen.append((threading.current_thread().name, self.py_func.__name__, str(sig)))
            return orig(self, sig)
        dispatcher.Dispatcher.compile = rec
        from mocapd.calibration.camera import CameraModel
        from mocapd.daemon.config import FittingConfig
        from mocapd.fitting.rotations import rotvec_to_rotmat
        from mocapd.fitting.streaming import StreamingFitter
        from mocapd.fitting.toy_body import make_toy_body
        from mocapd.fitting.types import Keypoints3D
        toy = make_toy_body()
        K = np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]])
        centre = np.array([0.0, 0.9, 0.0])
        cams = {{}}
        for name, yaw in (("a", 0.0), ("b", 1.2), ("c", -1.2)):
            R = rotvec_to_rotmat(np.array([0.0, yaw, 0.0]))
            cams[name] = CameraModel(name, K, np.array([0.02, -0.01, 0, 0, 0]), (1280, 720), R,
                                     np.array([0, 0, 3.5]) - R @ centre)
        f = StreamingFitter(toy, FittingConfig(iters=5), shape_frames=5, compile="{compile_mode}")
        assert f.wait_compiled(600)
        rng = np.random.default_rng(0)
        ready = len(seen)
        for t in range(12):
            th = np.zeros((24, 3)); th[18, 1] = 0.3 + 0.05 * t
            xyz = toy.keypoints(th, None, centre, 1.0)[0]
            names = ("a", "b", "c") if t % 4 else ("a", "c")  # a view dropping out now and then
            uv, uc = [], []
            for n in names:
                uv.append(cams[n].project(xyz) + rng.normal(0, 1.0, (26, 2)))
                uc.append(np.full(26, 0.9))
            uv, uc = np.array(uv), np.array(uc)
            uv[0, 5] = np.nan  # a keypoint one view did not see
            uc[0, 5] = 0.0
            conf = np.ones(26); conf[7] = 0.0
            kp = Keypoints3D(timestamp_ns=t * 16_666_667, xyz_m=xyz + rng.normal(0, 0.01, (26, 3)), conf=conf,
                             frame="world", cameras=names, uv_px=uv, uv_conf=uc, seq=t)
            pose = f.fit(kp, cams)
        assert pose.tracking == "tracking" and f.path == "compiled", (pose.tracking, f.path)
        print("compiles", seen[ready:])
    """)
    env = {**os.environ}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "compiles []" in r.stdout, r.stdout[-3000:]


def test_python_twin_matches_kernel():
    """A twin runs the kernel's own code (callees twinned too) in plain Python."""
    tw = python_twin(_fused._cholesky_solve)
    assert tw is python_twin(_fused._cholesky_solve)  # memoised
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    A = A @ A.T + 6 * np.eye(6)
    b = rng.normal(size=6)
    x1, ok1 = _fused._cholesky_solve(A.copy(), b.copy())
    x2, ok2 = tw(A.copy(), b.copy())
    assert ok1 and ok2
    np.testing.assert_allclose(x2, x1, rtol=1e-12)
    np.testing.assert_allclose(A @ x2, b, atol=1e-10)
    # callees are twins, not dispatchers
    assert tw.__globals__ is not _fused._cholesky_solve.py_func.__globals__
    lm = python_twin(_fused.lm_solve)
    assert not hasattr(lm.__globals__["_evaluate"], "overloads")
    assert python_twin(np.sum) is np.sum  # not a kernel: itself


def test_warm_verb_prints_cache_and_time(capsys):
    import argparse

    from mocapd.daemon import cli_warm
    from mocapd.daemon.cli import VERBS
    from mocapd.fitting._jit import cache_location

    assert VERBS["warm"][0] == "mocapd.daemon.cli_warm"
    p = argparse.ArgumentParser()
    cli_warm.add_arguments(p)
    assert cli_warm.main(p.parse_args([])) == 0
    out = capsys.readouterr().out
    assert f"numba cache: {cache_location()}" in out
    assert "KAMA, lm, shape information" in out and " s " in out
    assert cli_warm.main(p.parse_args(["--config", "/nonexistent.toml"])) == 2


def test_warm_prints_its_errors_on_stderr(tmp_path, capsys):
    """A config or body model warm cannot load: exit 2 with the error on stderr (it was
    printed on stdout), nothing on stdout but the cache line before the body model."""
    import argparse

    from mocapd.daemon import cli_warm

    p = argparse.ArgumentParser()
    cli_warm.add_arguments(p)
    assert cli_warm.main(p.parse_args(["--config", str(tmp_path / "nonexistent.toml")])) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("mocapd warm: ") and "nonexistent.toml" in err
    (tmp_path / "body.npz").write_bytes(b"not a body model")
    cfg = tmp_path / "c.toml"
    cfg.write_text('[fitting]\nbody = "body.npz"\n')
    assert cli_warm.main(p.parse_args(["--config", str(cfg)])) == 2
    out, err = capsys.readouterr()
    assert out.startswith("numba cache: ") and "mocapd warm" not in out
    assert err.startswith("mocapd warm: ") and "body.npz" in err, err


@pytest.mark.parametrize("has3, hess, nb", [(True, True, 10), (False, True, 10), (True, False, 0)])
def test_normal_eq_numpy_matches_kernel(has3, hess, nb):
    from mocapd.fitting.refine import _normal_eq, _normal_eq_numpy

    rng = np.random.default_rng(5)
    n_params = 72 + nb + 4
    Jt = rng.normal(size=(26, 3, 72))
    Jb = rng.normal(size=(26, 3, nb)) if nb else np.zeros((0, 3, 10))
    kp = rng.normal(0, 0.5, (26, 3))
    X = kp + rng.normal(0, 0.01, (26, 3))
    sel = np.array([k for k in range(26) if k % 5 != 2], dtype=np.int64)
    wq3 = rng.uniform(1, 20, sel.size)
    s, t = 1.1, np.array([0.1, 0.9, 3.5])
    nv = 2
    Ks = np.stack([np.array([[1000.0, 0, 500], [0, 1000, 400], [0, 0, 1]])] * nv)
    Rs = np.stack([np.eye(3), np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])])
    ts = np.array([[0.0, 0, 0], [-3.5, 0, 4.0]])
    uvs = rng.uniform(0, 1000, (nv, 26, 2))
    vconf = rng.uniform(0, 1, (nv, 26)) * (rng.uniform(size=(nv, 26)) > 0.3)
    args = (Jt, Jb, kp, X, sel, wq3, s, t, n_params, 72 + nb, has3, Ks, Rs, ts, uvs, vconf, 1.0,
            hess)  # fmt: skip
    c1, H1, g1 = _normal_eq(*args)
    c2, H2, g2 = _normal_eq_numpy(*args)
    np.testing.assert_allclose(c2, c1, rtol=1e-12)
    np.testing.assert_allclose(g2, g1, rtol=1e-10, atol=1e-8)
    assert H2.shape == H1.shape
    np.testing.assert_allclose(H2, H1, rtol=1e-10, atol=1e-8)


@pytest.mark.parametrize("solver", ["lm", "adam"])
def test_the_reinit_check_s_loss_is_the_same_on_the_numpy_path(toy, monkeypatch, solver):
    """A warm start far off is tried again from KAMA, the two kept by their loss on the frame
    (``_loss``). On the numpy path (the kernels still compiling) that loss is the reference
    ``evaluate``'s, not the solver kernel's: the same number, so the same fit is kept."""
    from mocapd.fitting.refine import FitState, FrameData

    cfg = FittingConfig(iters=5, solver=solver)
    frames = _frames(toy, 2, seed=3)
    ref = StreamingFitter(toy, cfg)
    gate = _held(monkeypatch)
    f = StreamingFitter(toy, cfg, compile="background")
    try:
        for k in frames:
            ref.fit(k)
            f.fit(k)
        assert f.path == "numpy" and ref.path == "compiled"
        k = frames[-1]
        sp = (ref._betas, ref._shape_prec)
        fd = FrameData(k.xyz_m, k.conf, [], theta_prev=ref._prev.theta, shape_prior=sp)
        good = ref._prev
        off = FitState(good.theta + 0.3, good.betas + 0.1, good.scale * 1.1, good.trans + 0.2)
        got = [f._loss(s, fd) for s in (good, off)]
        want = [ref._loss(s, fd) for s in (good, off)]
        np.testing.assert_allclose(got, want, rtol=1e-9)
        assert got[0] < got[1]
    finally:
        gate.set()
    assert f.wait_compiled(60)
