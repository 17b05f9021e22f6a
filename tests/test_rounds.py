"""Decentralized family rounds. "batched" is block Gauss-Seidel over the agent order: with batches of
one agent it is the sequential round exactly; batches only ever hold agents whose sets' slab boxes
are apart; its plans verify; the processes engine gives the same plan."""
from dataclasses import replace

import numpy as np
import pytest

from taichi_porous import engine, scenario
from taichi_porous.bench.scenarios import random_city
from conftest import assert_same_plan
from taichi_porous.cli import _planner_options
from taichi_porous.planning import decentralized
from taichi_porous.planning.decentralized import _boxes_meet
from taichi_porous.verify import verify


@pytest.fixture(scope="module")
def city():
    # a small city whose fleet needs steering in the later rounds
    return scenario.from_dict(random_city(12, 0, cells=(64, 64, 16), size=(600.0, 600.0, 100.0), towers=10,
                                          departure_window=20.0))


def _options(**kw):
    return replace(_planner_options(16, None, 0.1), **kw)


def test_boxes_meet_only_when_they_share_a_cell_in_one_slab():
    empty = [1 << 30, -1] * 3
    a = np.array([[0, 4, 0, 4, 0, 2], empty])
    assert _boxes_meet(a, np.array([[4, 9, 4, 9, 2, 3], empty]))  # a corner cell in slab 0
    assert not _boxes_meet(a, np.array([[5, 9, 0, 4, 0, 2], [0, 4, 0, 4, 0, 2]]))  # apart in 0, a empty in 1
    assert not _boxes_meet(a, np.array([[0, 4, 0, 4, 3, 5], empty]))  # above it
    assert not _boxes_meet(np.array([empty]), np.array([empty]))


def test_batches_of_one_are_the_sequential_rounds(city):
    seq = decentralized.plan(city, _options(round_update="sequential"))
    one = decentralized.plan(city, _options(round_update="batched", round_batch=1))
    assert_same_plan(seq.plan, one.plan)
    steering = one.plan.metrics["steering"]
    assert steering["steered"] == seq.plan.metrics["steering"]["steered"] > 0
    assert steering["batches"] == steering["steered"]


def test_batched_rounds_steer_apart_agents_together_and_verify(city):
    result = decentralized.plan(city, _options(round_update="batched"))
    steering = result.plan.metrics["steering"]
    assert 0 < steering["batches"] < steering["steered"]  # some batch held several agents
    report = verify(city, result.plan)
    # every check but the null rows of agents grounded at take-off holds
    assert all(c.ok for c in report.checks if c.name != "format"), [c for c in report.checks if not c.ok]


def test_batched_rounds_give_the_same_plan_on_the_processes_engine(city):
    e = engine.engine_for("processes", workers=2)
    try:
        options = _options(round_update="batched")
        assert_same_plan(decentralized.plan(city, options).plan, decentralized.plan(city, options, engine=e).plan)
    finally:
        e.close()


def test_round_options_are_checked(city):
    with pytest.raises(ValueError, match="round_update"):
        decentralized.plan(city, _options(round_update="random"))
    with pytest.raises(ValueError, match="round_batch"):
        decentralized.plan(city, _options(round_update="batched", round_batch=0))
