"""Shared fixtures: one Taichi runtime per test process (CPU unless TAICHI_POROUS_ARCH says otherwise)."""
import os
from pathlib import Path

import pytest

from taichi_porous import runtime

runtime.init(os.environ.get("TAICHI_POROUS_ARCH", "cpu"))

SCENARIOS = Path(__file__).resolve().parents[1] / "taichi_porous" / "scenarios"


@pytest.fixture(scope="session")
def scenarios_dir() -> Path:
    return SCENARIOS
