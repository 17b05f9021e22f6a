"""MILP baseline: cases with hand-derived optima; separation, speed and clearance checked directly in
continuous time (closest approach of linear segments), independently of the planner's model."""
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from taichi_porous import scenario, verify
from taichi_porous.planning import milp
from taichi_porous.scenario import MeshObstacle

FINE = math.cos(math.pi / milp._POLISH_SIDES)


def _scenario(agents, obstacles=(), lo=(-2.0, -2.0, 0.0), hi=(2.0, 2.0, 0.0), **top):
    doc = {"version": 1, "name": "milp-test", "separation": 0.2, "time_step": 0.1,
           "domain": {"min": list(lo), "max": list(hi), "cells": [16, 16, 1 if lo[2] == hi[2] else 8]},
           "agents": [{"id": f"a{n}", "v_min": 0.0, "v_max": 1.0, "omega_max": 1.0, **a} for n, a in enumerate(agents)],
           "obstacles": list(obstacles), **top}
    return scenario.from_dict(doc)


def _closest_approach(a, b):
    """Minimum distance (m) of two trajectories (T, 3), linear between samples, NaN rows absent."""
    r0, r1 = a[:-1] - b[:-1], a[1:] - b[1:]
    ok = np.isfinite(r0).all(axis=1) & np.isfinite(r1).all(axis=1)
    r0, dr = r0[ok], (r1 - r0)[ok]
    s = np.clip(-np.einsum("ij,ij->i", r0, dr) / np.maximum(np.einsum("ij,ij->i", dr, dr), 1e-300), 0.0, 1.0)
    d = np.linalg.norm(r0 + s[:, None] * dr, axis=1)
    both = np.isfinite(a - b).all(axis=1)
    return min(d.min(initial=np.inf), np.linalg.norm((a - b)[both], axis=1).min(initial=np.inf))


def _enters_box(p, lo, hi):
    """(T-1,) bool: segment p[k] -> p[k+1] enters the open box (lo, hi) (Liang-Barsky)."""
    p0, d = p[:-1], np.diff(p, axis=0)
    t0, t1 = np.zeros(len(d)), np.ones(len(d))
    for a in range(len(lo)):
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (lo[a] - p0[:, a]) / d[:, a], (hi[a] - p0[:, a]) / d[:, a]
        still = np.abs(d[:, a]) < 1e-15
        inside = (p0[:, a] > lo[a]) & (p0[:, a] < hi[a])
        t0 = np.where(still, np.where(inside, t0, 1.0), np.maximum(t0, np.minimum(ta, tb)))
        t1 = np.where(still, np.where(inside, t1, 0.0), np.minimum(t1, np.maximum(ta, tb)))
    return t0 < t1


def _check_kinematics(scn, plan):
    """Speed (and climb) limits, arrival by the deadline, pairwise separation in continuous time."""
    dt = np.diff(plan.time)
    for a, ap in zip(scn.agents, plan.agents):
        v = np.diff(ap.positions, axis=0) / dt[:, None]
        speed = np.linalg.norm(v, axis=1)
        assert np.nanmax(speed) <= a.v_max * (1 + 1e-7)
        if a.climb_max is not None:
            assert np.nanmax(np.abs(v[:, 2])) <= a.climb_max * (1 + 1e-7)
        assert ap.arrived_at is not None and ap.arrived_at <= a.arrival_time + 1e-9
    for i in range(len(plan.agents)):
        for j in range(i + 1, len(plan.agents)):
            assert _closest_approach(plan.agents[i].positions, plan.agents[j].positions) >= scn.separation * (1 - 1e-9)


def _verified(scn, plan):
    """The project's verifier passes every check but those of what the model leaves out: the turn
    rate, and v_min (only agents with v_min > 0 can fail it)."""
    report = verify.verify(scn, json.loads(json.dumps(plan.to_dict())))
    allowed = {"turn_rate"} | ({"speed_min"} if any(a.v_min > 0 for a in scn.agents) else set())
    assert set(report.failed) <= allowed, report.failed
    assert report.check("separation").ok and report.check("speed_max").ok and report.check("clearance").ok


def _guarantee(info, length, optimum):
    """The documented bound chain: lower_bound <= optimum and length within gap + polygon errors
    (the model keeps its distances a margin of 1e-6 x the domain size above the limits)."""
    assert info["status"] == "solved" and info["lower_bound"] <= optimum * (1 + 1e-5)
    coarse = math.cos(math.pi / 256)  # the default polygon_sides, planar
    assert length <= optimum * (1 + info["gap"]) / (coarse * FINE) + 1e-9


def test_single_agent_takes_the_shortest_path_around_a_box():
    scn = _scenario([{"start": [-1.5, 0.0, 0.0], "goal": [1.5, 0.0, 0.0], "arrival_time": 10.0}],
                    [{"kind": "box", "min": [-0.5, -0.3, 0.0], "max": [0.5, 0.3, 0.0]}], obstacle_clearance=0.1)
    plan = milp.plan(scn, steps=6).plan
    # the box dilated by the clearance: tangent to two corners and along one side
    optimum = 2 * math.hypot(0.9, 0.4) + 1.2
    length = plan.metrics["total_length"]
    assert plan.status == "solved"
    assert optimum * (1 - 1e-6) <= length <= optimum * (1 + 1e-4)
    _guarantee(plan.metrics["milp"], length, optimum)
    p = plan.agents[0].positions
    assert not _enters_box(p[:, :2], np.array([-0.6, -0.4]) + 1e-6, np.array([0.6, 0.4]) - 1e-6).any()
    _check_kinematics(scn, plan)
    _verified(scn, plan)
    assert "turn-rate" in plan.metrics["milp"]["note"]


def test_crossing_pair_waits_instead_of_detouring():
    # both straight lines meet at the origin: at constant speed they would collide there; with
    # lengths only, one lets the other pass, so the optimum is the sum of the straight lengths
    scn = _scenario([{"start": [-1.0, 0.0, 0.0], "goal": [1.0, 0.0, 0.0], "arrival_time": 10.0},
                     {"start": [0.0, -1.0, 0.0], "goal": [0.0, 1.0, 0.0], "arrival_time": 10.0}])
    plan = milp.plan(scn).plan
    length = plan.metrics["total_length"]
    assert 4.0 * (1 - 1e-9) <= length <= 4.0 * (1 + 1e-4)
    _guarantee(plan.metrics["milp"], length, 4.0)
    _check_kinematics(scn, plan)
    _verified(scn, plan)


def test_parked_agent_forces_the_square_detour():
    # b must go straight to its goal at the origin by t = 1 s and stays there; a cannot get near the
    # origin before t = 2 s, so it goes around b's separation square (the model's axis-aligned
    # polygon circumscribing the 0.2 m disc): via its corners (-0.2, +-0.2) and (0.2, +-0.2)
    scn = _scenario([{"start": [-2.0, 0.0, 0.0], "goal": [2.0, 0.0, 0.0], "arrival_time": 12.0},
                     {"start": [0.0, -1.0, 0.0], "goal": [0.0, 0.0, 0.0], "arrival_time": 1.0, "v_max": 1.2}],
                    lo=(-2.5, -2.5, 0.0), hi=(2.5, 2.5, 0.0))
    plan = milp.plan(scn).plan
    optimum = 1.0 + 2 * math.hypot(1.8, 0.2) + 0.4
    length = plan.metrics["total_length"]
    assert optimum * (1 - 1e-5) <= length <= optimum * (1 + 1e-4)
    _guarantee(plan.metrics["milp"], length, optimum)
    assert plan.metrics["milp"]["certified_gap"] <= 0.01
    _check_kinematics(scn, plan)
    _verified(scn, plan)


def test_late_start_and_removal_after_arrival():
    # off the 0.1 s time base: rows begin at the sample before the start, the deadline is floored
    scn = _scenario([{"start": [-1.5, 0.0, 0.0], "goal": [1.5, 0.0, 0.0], "arrival_time": 8.05},
                     {"start": [0.0, -1.5, 0.0], "goal": [0.0, 1.5, 0.0], "arrival_time": 9.0, "start_time": 2.05}],
                    after_arrival="remove")
    plan = milp.plan(scn).plan
    late = plan.agents[1]
    assert np.isnan(late.positions[:20]).all() and np.allclose(late.positions[20:22], scn.agents[1].start)
    for ap in plan.agents:
        assert np.isnan(ap.positions[plan.time > ap.arrived_at + 1e-9]).all()
        assert np.allclose(ap.positions[np.searchsorted(plan.time, ap.arrived_at)], scn.agent(ap.id).goal)
    _check_kinematics(scn, plan)
    _verified(scn, plan)
    assert plan.metrics["total_length"] >= 6.0 * (1 - 1e-9)


def test_3d_crossing_keeps_separation_speed_and_climb():
    scn = _scenario([{"start": [-1.5, 0.0, 1.0], "goal": [1.5, 0.0, 1.2], "arrival_time": 8.0, "climb_max": 0.3},
                     {"start": [0.0, -1.5, 1.1], "goal": [0.0, 1.5, 1.0], "arrival_time": 8.0, "climb_max": 0.3}],
                    [{"kind": "cylinder", "center": [1.0, 1.0], "radius": 0.2}],
                    lo=(-2.0, -2.0, 0.0), hi=(2.0, 2.0, 2.0), obstacle_clearance=0.1)
    plan = milp.plan(scn, steps=8).plan
    assert plan.status == "solved"
    _check_kinematics(scn, plan)
    straight = sum(math.dist(a.start, a.goal) for a in scn.agents)
    assert straight * (1 - 1e-9) <= plan.metrics["total_length"] <= straight * (1 + 1e-3)
    for ap in plan.agents:  # the cylinder's true clearance
        assert (np.hypot(*(ap.positions[:, :2] - [1.0, 1.0]).T) >= 0.3 - 1e-9).all()
    _verified(scn, plan)


def test_random_table1_agents_solve_with_a_certified_gap():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1.8, 1.8, (6, 2))
    while min(math.dist(p, q) for n, p in enumerate(pts) for q in pts[n + 1:]) < 0.4:
        pts = rng.uniform(-1.8, 1.8, (6, 2))
    scn = _scenario([{"start": [*pts[n], 0.0], "goal": [*pts[n + 3], 0.0], "arrival_time": 20.0, "v_min": 0.5}
                     for n in range(3)])
    plan = milp.plan(scn, time_limit=20.0).plan
    info = plan.metrics["milp"]
    straight = sum(math.dist(a.start, a.goal) for a in scn.agents)
    assert plan.status == "solved" and info["lower_bound"] <= plan.metrics["total_length"]
    assert plan.metrics["total_length"] >= straight * (1 - 1e-9)
    assert info["certified_gap"] == pytest.approx(plan.metrics["total_length"] / info["lower_bound"] - 1)
    assert {v["agent"] for v in info["v_min_violations"]} <= {a.id for a in scn.agents}  # reported, not modelled
    _check_kinematics(scn, plan)
    _verified(scn, plan)


def test_failures_name_the_cause():
    fast = _scenario([{"start": [-1.5, 0.0, 0.0], "goal": [1.5, 0.0, 0.0], "arrival_time": 2.0}])
    plan = milp.plan(fast).plan
    assert plan.status == "infeasible" and "out of reach" in plan.failures[0]["reason"]
    assert np.isnan(plan.agents[0].positions).all()
    # goals closer than the separation, both held there to the end
    close = _scenario([{"start": [-1.5, 0.0, 0.0], "goal": [1.0, 0.0, 0.0], "arrival_time": 8.0},
                       {"start": [-1.5, 1.0, 0.0], "goal": [1.1, 0.05, 0.0], "arrival_time": 8.0}])
    plan = milp.plan(close).plan
    assert plan.status == "infeasible" and "separation cannot hold" in plan.failures[0]["reason"]
    mesh = replace(fast, obstacles=(MeshObstacle(Path("city.obj")),))
    plan = milp.plan(mesh).plan
    assert plan.status == "infeasible" and "'mesh' is not modelled" in plan.failures[0]["reason"]
    with pytest.raises(ValueError):
        milp.plan(fast, polygon_sides=12)
