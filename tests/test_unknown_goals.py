"""Unknown goals (paper eq. 7): the others plan an agent's prediction set over its declared goal
candidates; it flies to its true goal from within that union, so the guarantee holds."""
import numpy as np

from taichi_porous import scenario
from taichi_porous.cli import _planner_options, run_plan
from taichi_porous.planning.single import AgentState, Context, PlannerOptions
from taichi_porous.planning import single


def _doc(candidates):
    a = {"id": "a", "start": [-1.5, -1.0, 0.0], "goal": [1.5, 1.0, 0.0], "arrival_time": 14.0,
         "v_min": 0.3, "v_max": 1.0, "omega_max": 1.5}
    if candidates:
        a["goal_candidates"] = [[1.5, 1.0, 0.0], [1.5, -1.0, 0.0]]
    b = {"id": "b", "start": [1.5, 0.0, 0.0], "goal": [-1.5, 1.2, 0.0], "arrival_time": 14.0,
         "v_min": 0.3, "v_max": 1.0, "omega_max": 1.5}
    return {"version": 1, "name": "unknown-goals", "separation": 0.2, "time_step": 0.1,
            "domain": {"min": [-2, -2, 0], "max": [2, 2, 0], "cells": [64, 64, 1]}, "agents": [a, b]}


def test_shared_family_is_the_union_over_candidates_and_own_choice_is_the_true_goal():
    s = scenario.from_dict(_doc(True))
    ctx = Context.build(s, PlannerOptions())
    a = s.agent("a")
    shared, own = single.shared_family(ctx, a, AgentState(ctx.planar_point(a.start), 0.0))
    ends = shared.vertices[:, -1, :2]
    assert set(np.unique(shared.goal_index)) == {0, 1}
    assert np.allclose(ends[shared.goal_index == 1], [1.5, -1.0])
    assert own.size and np.allclose(own.vertices[:, -1, :2], [1.5, 1.0])
    # own choices are a subset of what the others see
    assert all(any(np.allclose(o, v) for v in shared.vertices) for o in own.vertices)


def test_plan_with_goal_candidates_verifies_and_reaches_the_true_goal():
    s = scenario.from_dict(_doc(True))
    p, report, _ = run_plan(s, "decentralized", _planner_options(64, 1.0, 0.1), None)
    assert p.status == "solved", p.failures
    assert report.ok
    assert np.allclose(p.agent("a").positions[-1, :2], [1.5, 1.0])
