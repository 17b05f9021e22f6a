"""Real airspace: the Berlin LoD2 building tile (3D, a triangle mesh) and the Boston MovingAI city map
(planar, a grid map), planned by the decentralized and the sequential planner and checked by the
independent verifier (separation in continuous time, clearance against the true triangles and map
cells, speed, turn and climb limits, deadlines).

The scenario checks come first: every start and goal lies in a cell that the clearance-dilated solid
mask leaves free (conservative: every point of such a cell keeps the clearance), buildings block the
straight flight, and the deadlines leave the advertised slack. The CI variants are planned in the
default run; the full scenarios are marked slow (minutes on 2 cores).
"""
import numpy as np
import pytest

from taichi_porous import obstacles, scenario
from taichi_porous.cli import _planner_options, run_plan

CI = ("berlin-ci.toml", "boston-ci.toml")
FULL = ("berlin.toml", "boston.toml")
SLACK = {"berlin": (0.6, 1.0), "boston": (0.4, 1.0)}  # deadline slack over the straight flight at v_max


def _load(scenarios_dir, name):
    return scenario.load(scenarios_dir / name)


def _family(s) -> str:
    return s.name.split("-")[0]


@pytest.mark.parametrize("name", CI + FULL)
def test_endpoints_in_free_space(scenarios_dir, name):
    s = _load(scenarios_dir, name)
    grid = s.grid
    solid = obstacles.solid_mask(s, grid)  # obstacles dilated by obstacle_clearance
    for a in s.agents:
        for what, p in (("start", a.start), ("goal", a.goal)):
            p = np.asarray(p, float)
            assert grid.contains(p[None]).all(), f"{a.id} {what} {p} outside the domain"
            cell = tuple(grid.cell_of(p))
            assert not solid[cell], f"{a.id} {what} {p} is within the clearance of an obstacle"
    # UAVs waiting to start at the same time, and UAVs holding at their goals, must be separated
    # (a pad may serve several departures: a later one starts long after the earlier one left)
    for i, a in enumerate(s.agents):
        for b in s.agents[i + 1:]:
            if a.start_time == b.start_time:
                assert np.linalg.norm(np.subtract(a.start, b.start)) > 2 * s.separation, (a.id, b.id)
            if s.after_arrival == "hold":
                assert np.linalg.norm(np.subtract(a.goal, b.goal)) > 2 * s.separation, (a.id, b.id)


@pytest.mark.parametrize("name", CI + FULL)
def test_buildings_in_the_way_and_deadline_slack(scenarios_dir, name):
    """Every straight start-goal line crosses solid cells (the planner has to go around or over),
    and each deadline leaves the stated slack over that line flown at v_max."""
    s = _load(scenarios_dir, name)
    grid = s.grid
    solid = obstacles.solid_mask(s, grid)
    lo, hi = SLACK[_family(s)]
    for a in s.agents:
        start, goal = np.asarray(a.start, float), np.asarray(a.goal, float)
        line = start + np.linspace(0.0, 1.0, 2000)[:, None] * (goal - start)
        idx = grid.cell_of(line)
        assert solid[idx[:, 0], idx[:, 1], idx[:, 2]].any(), f"{a.id}: nothing in the way"
        straight = np.linalg.norm(goal - start) / a.v_max
        slack = (a.arrival_time - a.start_time) / straight - 1.0
        assert lo <= slack <= hi, f"{a.id}: slack {slack:.2f}"
        if not s.planar:
            assert 12.0 <= start[2] <= 30.0 and 12.0 <= goal[2] <= 30.0


def _plan_and_verify(s, method, update_interval=None):
    plan, report, _ = run_plan(s, method, _planner_options(64, update_interval, 0.1), None)
    assert plan.status == "solved", plan.failures
    assert report.ok, [(c.name, c.worst, c.limit, c.detail) for c in report.checks if not c.ok]
    assert all(a.arrived_at is not None and a.arrived_at <= s.agent(a.id).arrival_time + 1e-9 for a in plan.agents)
    checked = {c.name: c for c in report.checks}
    assert checked["clearance"].worst >= s.obstacle_clearance
    assert checked["separation"].worst >= s.separation
    return plan, report


@pytest.mark.parametrize("method", ["decentralized", "sequential"])
@pytest.mark.parametrize("name", CI)
def test_ci_scenarios_plan_and_verify(scenarios_dir, name, method):
    _plan_and_verify(_load(scenarios_dir, name), method)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["decentralized", "sequential"])
@pytest.mark.parametrize("name", FULL)
def test_full_scenarios_plan_and_verify(scenarios_dir, name, method):
    _plan_and_verify(_load(scenarios_dir, name), method)
