"""Shared fixtures: real data from the registry (fetched once into the cache)."""

from __future__ import annotations

import pytest

from mocapd.daemon.errors import DatasetUnavailable


def _dataset(fetch, what: str):
    try:
        return fetch()
    except DatasetUnavailable as e:  # only when the registry cannot be reached
        pytest.skip(f"{what} not available: {e}")


@pytest.fixture(scope="session")
def pose2sim_demo():
    """Path of Pose2Sim's Demo_SinglePerson folder (videos, calibration, checkerboards)."""
    from mocapd.daemon.datasets import pose2sim_demo as fetch

    return _dataset(fetch, "Pose2Sim demo")


@pytest.fixture(scope="session")
def pose2sim_multiperson():
    """Path of Pose2Sim's Demo_MultiPerson folder (4 videos of two people, the same rig's calibration)."""
    from mocapd.daemon.datasets import pose2sim_multiperson_demo as fetch

    return _dataset(fetch, "Pose2Sim multi-person demo")


@pytest.fixture(scope="module")
def toy():
    """The procedural toy body (numpy only, deterministic), one per test module."""
    from mocapd.fitting.toy_body import make_toy_body

    return make_toy_body()


@pytest.fixture
def torch_one_thread():
    """Torch on one thread for the test (2 shared cores: one thread is faster than two
    fighting); the previous setting restored."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
