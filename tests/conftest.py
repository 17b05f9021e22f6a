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


@pytest.fixture(scope="session")
def scenarios_dir() -> Path:
    return SCENARIOS
