"""Shared fixtures: real data from the registry (fetched once into the cache)."""

from __future__ import annotations

import pytest

from mocapd.daemon.errors import DatasetUnavailable


@pytest.fixture(scope="session")
def pose2sim_demo():
    """Path of Pose2Sim's Demo_SinglePerson folder (videos, calibration, checkerboards)."""
    from mocapd.daemon.datasets import pose2sim_demo as fetch

    try:
        return fetch()
    except DatasetUnavailable as e:  # only when the registry cannot be reached
        pytest.skip(f"Pose2Sim demo not available: {e}")
