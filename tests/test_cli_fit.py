"""``mocapd fit``: npz in, npz out; 2D with intrinsics; the offline smoothing; NaN/inf refused
with a clear message."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from mocapd.daemon.cli import main
from mocapd.daemon.config import FittingConfig
from mocapd.fitting.body_model import save_body_model
from mocapd.fitting.cli_fit import fit_sequence
from mocapd.fitting.prior import sample_limited_poses
from mocapd.fitting.toy_body import make_toy_body

sys.path.insert(0, str(Path(__file__).parent))
from motions import smooth_motion  # noqa: E402


@pytest.fixture(scope="module")
def body_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("body") / "toy.npz"
    save_body_model(make_toy_body(), p, dtype=np.float64)
    return p


def _seq(T=6):
    body = make_toy_body()
    rng = np.random.default_rng(0)
    a, b = sample_limited_poses(2, rng, frac=0.4, twist=False)
    w = np.linspace(0, 1, T)[:, None, None] * 0.3  # a smooth motion
    th = a * (1 - w) + b * w
    th[:, 0] = [np.pi, 0.3, 0.0]  # camera space: y down, the person upright
    trans = np.array([0.0, 0.2, 3.0]) + np.linspace(0, 0.1, T)[:, None]
    return body, th, trans, body.keypoints(th.reshape(T, 72), None, trans)


def test_fit_round_trip(tmp_path, body_file, capsys):
    body, th, trans, kp = _seq()
    conf = np.ones((6, 26))
    conf[2, 9] = 0.0
    kp[2, 9] = 0.0  # missing: marked by conf
    inp, out = tmp_path / "in.npz", tmp_path / "out.npz"
    np.savez(inp, kp3d=kp, conf=conf)
    rc = main(["fit", str(inp), "--out", str(out), "--body", str(body_file), "--iters", "10"])
    assert rc == 0
    assert "fitted 6 frames" in capsys.readouterr().out
    with np.load(out) as z:
        assert z["poses"].shape == (6, 72) and z["betas"].shape == (10,)
        assert z["trans"].shape == (6, 3) and z["scale"].shape == (6,)
        fit = z["kp3d_fit"]
        # OUT reproduces itself through the body model
        again = body.keypoints(z["poses"], z["betas"], z["trans"], z["scale"])
        np.testing.assert_allclose(fit, again, atol=1e-9)
    ok = conf > 0
    assert np.linalg.norm(fit - kp, axis=-1)[ok].mean() < 0.005


def test_fit_with_kp2d_and_intrinsics(tmp_path, body_file):
    body, th, trans, kp = _seq(3)
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    h = kp @ K.T
    kp2d = h[..., :2] / h[..., 2:]
    inp, out = tmp_path / "in.npz", tmp_path / "out.npz"
    np.savez(inp, kp3d=kp + [0.0, 0.0, 0.04], kp2d=kp2d, K=K)  # depth biased, 2D exact
    assert (
        main(["fit", str(inp), "--out", str(out), "--body", str(body_file), "--iters", "10"]) == 0
    )
    with np.load(out) as z:
        h2 = z["kp3d_fit"] @ K.T
        err_px = np.linalg.norm(h2[..., :2] / h2[..., 2:] - kp2d, axis=-1).mean()
    assert err_px < 2.0


@pytest.mark.parametrize(
    "name,bad", [("kp3d", np.nan), ("kp3d", np.inf), ("conf", np.nan), ("kp2d", np.inf)]
)
def test_nan_or_inf_refused(tmp_path, body_file, capsys, name, bad):
    _, _, _, kp = _seq(4)
    arrs = {"kp3d": kp, "conf": np.ones((4, 26)), "kp2d": np.zeros((4, 26, 2)), "K": np.eye(3)}
    arrs[name][(3, 5) if name != "kp3d" else (3, 5, 1)] = bad
    inp = tmp_path / "in.npz"
    np.savez(inp, **arrs)
    rc = main(["fit", str(inp), "--out", str(tmp_path / "o.npz"), "--body", str(body_file)])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"{name} holds NaN or inf" in err and "frame 3" in err
    assert not (tmp_path / "o.npz").exists()


def test_bad_shapes_and_missing_arrays(tmp_path, body_file, capsys):
    inp = tmp_path / "in.npz"
    np.savez(inp, kp3d=np.zeros((4, 17, 3)))
    assert main(["fit", str(inp), "--out", str(tmp_path / "o.npz"), "--body", str(body_file)]) == 2
    assert "kp3d must be (T,26,3)" in capsys.readouterr().err
    np.savez(inp, points=np.zeros((4, 26, 3)))
    assert main(["fit", str(inp), "--out", str(tmp_path / "o.npz"), "--body", str(body_file)]) == 2
    assert "no 'kp3d'" in capsys.readouterr().err


def test_lost_frames_and_wrong_units_are_reported(tmp_path, body_file, capsys):
    """Frames without enough keypoints, and keypoints in millimetres, are said, not hidden
    behind a 0.0 mm mean error."""
    body, th, trans, kp = _seq()
    inp, out = tmp_path / "in.npz", tmp_path / "out.npz"
    conf = np.ones((6, 26))
    conf[3:] = 0.0  # frames 3-5: nothing seen
    np.savez(inp, kp3d=kp, conf=conf)
    assert main(["fit", str(inp), "--out", str(out), "--body", str(body_file)]) == 0
    err = capsys.readouterr().err
    assert "3 of 6 frames had fewer than 6 keypoints" in err and "metres" not in err
    np.savez(inp, kp3d=kp * 1000.0)  # millimetres
    assert main(["fit", str(inp), "--out", str(out), "--body", str(body_file)]) == 0
    cap = capsys.readouterr()
    assert "kp3d must be metres (kp3d looks like millimetres" in cap.err and "frames had" not in cap.err
    assert np.load(out)["scale"][0] == pytest.approx(1000.0, rel=0.05)  # fitted all the same
    np.savez(inp, kp3d=kp, conf=np.zeros((6, 26)))
    assert main(["fit", str(inp), "--out", str(out), "--body", str(body_file)]) == 0
    cap = capsys.readouterr()
    assert "no frame fitted" in cap.out and "6 of 6 frames" in cap.err


def _motion_keypoints(T, seed, noise_m):
    body = make_toy_body()
    rng = np.random.default_rng(seed)
    th, trans = smooth_motion(T, rng)
    kp = body.keypoints(th.reshape(T, 72), None, trans)
    return body, th, trans, kp, kp + rng.normal(scale=noise_m / np.sqrt(3), size=kp.shape)


@pytest.mark.parametrize("seed", [1, 2])
def test_smoothing_removes_the_causal_lag(seed):
    """The offline fit (forward, backward, two-sided sweep) against the causal pass alone, on
    a moving person: exact keypoints are followed closer (no lag behind the motion) and with
    20 mm noise the joints are nearer the truth (each frame uses both neighbours)."""
    cfg = FittingConfig(fit_shape=False)
    body, th, trans, kp, _ = _motion_keypoints(20, seed, 0.0)
    err = {}
    for smooth in (False, True):
        out = fit_sequence({"kp3d": kp}, body, cfg, smooth=smooth)
        err[smooth] = np.linalg.norm(out["kp3d_fit"] - kp, axis=-1).mean()
    assert err[True] < 0.85 * err[False]
    body, th, trans, kp, noisy = _motion_keypoints(20, seed, 0.02)
    gt = body.joints(th.reshape(20, 72), None, trans)
    for smooth in (False, True):
        out = fit_sequence({"kp3d": noisy}, body, cfg, smooth=smooth)
        J = body.joints(out["poses"], out["betas"], out["trans"], out["scale"])
        err[smooth] = np.linalg.norm(J - gt, axis=-1).mean()
    assert err[True] < 0.98 * err[False]


def test_smoothing_bridges_gaps_and_keeps_the_ends(tmp_path, body_file):
    """Frames without keypoints: inside the sequence they get their neighbours' midpoint (the
    gap is bridged, not held), before the first / after the last seen frame the nearest seen
    pose (not the rest pose at the origin); ``--no-smooth`` is the causal pass alone."""
    body, th, trans, kp, _ = _motion_keypoints(16, 1, 0.0)
    conf = np.ones((16, 26))
    conf[[0, 1, 8, 9, 10, 15]] = 0.0
    inp, out, raw = tmp_path / "in.npz", tmp_path / "out.npz", tmp_path / "raw.npz"
    np.savez(inp, kp3d=kp, conf=conf)
    args = ["fit", str(inp), "--body", str(body_file), "--no-shape"]
    assert main([*args, "--out", str(out)]) == 0
    assert main([*args, "--out", str(raw), "--no-smooth"]) == 0
    z, r = np.load(out), np.load(raw)
    assert list(z["tracking"][[0, 1, 8, 9, 10, 15]]) == ["lost"] * 6
    x = z["trans"][:, 0]  # the person walks along +x
    assert x[7] < x[8] < x[9] < x[10] < x[11]
    np.testing.assert_allclose(z["trans"][[0, 1]], z["trans"][[2, 2]], atol=0.01)
    np.testing.assert_allclose(z["trans"][15], z["trans"][14], atol=0.01)
    np.testing.assert_array_equal(r["trans"][[8, 9, 10]], r["trans"][[7, 7, 7]])  # held
    np.testing.assert_array_equal(r["poses"][[0, 1]], 0.0)  # nothing seen yet: the rest pose
    ok = conf > 0
    for a in (z, r):
        assert np.linalg.norm(a["kp3d_fit"] - kp, axis=-1)[ok].mean() < 0.005


def test_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["fit", "--help"])
    assert e.value.code == 0
    assert "--iters" in capsys.readouterr().out
