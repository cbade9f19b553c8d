"""A smooth test motion for the fitting tests (one helper, so every test sees the same frames)."""

from __future__ import annotations

import numpy as np

from mocapd.fitting.prior import sample_limited_poses


def smooth_motion(T: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(theta (T, 24, 3), trans (T, 3)): a cosine blend between two limited poses, the root
    turning (camera space: y down, the person upright, 3.5 m away). Draws from rng, so a
    caller can go on drawing its noise from the same stream."""
    a, b = sample_limited_poses(2, rng, frac=0.5, twist=False)
    w = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, T))
    th = a[None] * (1 - w[:, None, None]) + b[None] * w[:, None, None]
    th[:, 0] = np.stack([np.full(T, np.pi), np.linspace(0, 0.6, T), np.zeros(T)], -1)
    trans = np.stack([np.linspace(-0.2, 0.2, T), np.full(T, 0.9), np.full(T, 3.5)], -1)
    return th, trans
