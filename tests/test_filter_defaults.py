"""The default One Euro settings must suit keypoints in metres: no visible lag on a person's
motion, and still less jitter.

Defaults: min_cutoff 1.7 Hz, beta 20 Hz per m/s. (The first defaults, beta 0.05, were a pixel-scale choice: on the Pose2Sim demo the filtered
keypoints trailed the triangulated ones by 7 frames at 60 fps, 117 ms, and reprojected 32 px
from the 2D keypoints instead of 16.)"""

import numpy as np

from mocapd.daemon.config import FilterConfig
from mocapd.fitting.filters import OneEuroFilter


def walking_keypoints(rng, fps=60.0, seconds=4.0, noise_m=0.012):
    """26 keypoints swinging like limbs in a walk (0.9 Hz, up to 0.35 m amplitude) while the body
    walks at 1.2 m/s; isotropic noise of ``noise_m`` per axis."""
    t = np.arange(int(fps * seconds)) / fps
    amp = rng.uniform(0.02, 0.35, size=(26, 1))
    phase = rng.uniform(0, 2 * np.pi, size=(26, 1))
    truth = np.zeros((t.size, 26, 3))
    truth[..., 0] = 1.2 * t[:, None]
    truth[..., 2] = (amp * np.sin(2 * np.pi * 0.9 * t[None, :] + phase)).T
    truth[..., 1] = 0.03 * np.sin(2 * np.pi * 1.8 * t)[:, None]
    return t, truth, truth + rng.normal(scale=noise_m, size=truth.shape)


def run_filter(cfg, t, x):
    f = OneEuroFilter(cfg.min_cutoff_hz, cfg.beta, cfg.d_cutoff_hz)
    return np.stack([f(x[i], int(round(t[i] * 1e9))) for i in range(len(t))])


def lag_frames(y, truth, skip=30):
    errs = [np.mean(np.linalg.norm(y[skip + k:] - truth[skip:len(truth) - k], axis=-1)) for k in range(15)]
    return int(np.argmin(errs))


def accel_rms(x):
    return float(np.sqrt(np.mean(np.sum((x[2:] - 2 * x[1:-1] + x[:-2]) ** 2, -1))))


def test_default_filter_follows_a_walking_person_without_lag_and_still_smooths():
    rng = np.random.default_rng(0)
    t, truth, noisy = walking_keypoints(rng)
    cfg = FilterConfig()
    y = run_filter(cfg, t, noisy)
    assert lag_frames(y, truth) <= 1
    err_filtered = np.mean(np.linalg.norm(y[30:] - truth[30:], axis=-1))
    err_raw = np.mean(np.linalg.norm(noisy[30:] - truth[30:], axis=-1))
    assert err_filtered < err_raw  # closer to the truth than the measurements
    assert accel_rms(y - truth) < 0.67 * accel_rms(noisy - truth)  # jitter down by a third while walking


def test_default_filter_steadies_a_person_standing_still():
    rng = np.random.default_rng(1)
    t = np.arange(240) / 60.0
    truth = np.broadcast_to(rng.uniform(-1, 1, size=(26, 3)), (240, 26, 3))
    noisy = truth + rng.normal(scale=0.012, size=truth.shape)
    y = run_filter(FilterConfig(), t, noisy)
    assert accel_rms(y[30:] - truth[30:]) < 0.2 * accel_rms(noisy[30:] - truth[30:])
    assert np.mean(np.linalg.norm(y[30:] - truth[30:], axis=-1)) < 0.5 * np.mean(
        np.linalg.norm(noisy[30:] - truth[30:], axis=-1))


def test_the_old_pixel_scale_setting_lags_which_is_what_the_defaults_test_catches():
    rng = np.random.default_rng(0)
    t, truth, noisy = walking_keypoints(rng)
    old = FilterConfig(min_cutoff_hz=1.0, beta=0.05)
    assert lag_frames(run_filter(old, t, noisy), truth) >= 4
