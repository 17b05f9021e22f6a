"""Shared fixtures: one Taichi runtime per test process (CPU unless TAICHI_POROUS_ARCH says otherwise)."""
import os
from pathlib import Path

import pytest

from taichi_porous import runtime

runtime.init(os.environ.get("TAICHI_POROUS_ARCH", "cpu"))

SCENARIOS = Path(__file__).resolve().parents[1] / "taichi_porous" / "scenarios"


def block_mean(a, factors):
    """(nx, ny, nz) -> (nx / fx, ny / fy, nz / fz): the mean of each block of ``factors`` cells (numpy
    reference for Grid.blocks and the block permeability)."""
    (nx, ny, nz), (fx, fy, fz) = a.shape, factors
    return a.reshape(nx // fx, fx, ny // fy, fy, nz // fz, fz).mean(axis=(1, 3, 5))


def assert_same_plan(a, b):
    """Two Plan objects agree: status, failures, arrivals and positions (to 1e-6 m, NaN alike)."""
    import numpy as np

    assert a.status == b.status and a.failures == b.failures
    for pa, pb in zip(a.agents, b.agents):
        assert pa.id == pb.id and pa.arrived_at == pb.arrived_at
        assert np.array_equal(np.isnan(pa.positions), np.isnan(pb.positions))
        np.testing.assert_allclose(pa.positions, pb.positions, atol=1e-6, equal_nan=True)


@pytest.fixture(scope="session")
def scenarios_dir() -> Path:
    return SCENARIOS


@pytest.fixture(scope="session")
def city3d():
    """The shipped 3D city with obstacles (4 agents)."""
    from taichi_porous import scenario

    return scenario.load(SCENARIOS / "city3d.toml")
