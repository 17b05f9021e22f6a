"""The independent plan verifier, on plans built by hand with numpy (no planner code).

Every negative test plants exactly one defect and asserts that exactly the matching check fails.
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from taichi_porous import scenario as scenario_mod
from taichi_porous import verify as V

SCHEMA = "taichi-porous/plan@1"


def make_scenario(agents, *, obstacles=(), time_step=0.1, planar=True, **top):
    doc = {"version": 1, "name": "t", "separation": 0.2, "obstacle_clearance": 0.05, "time_step": time_step,
           "domain": {"min": [-2.0, -2.0, 0.0], "max": [2.0, 2.0, 0.0 if planar else 4.0],
                      "cells": [64, 64, 1 if planar else 16]},
           "agents": [{"arrival_time": 10.0, "v_min": 0.5, "v_max": 1.0, "omega_max": 1.0, **a} for a in agents],
           "obstacles": list(obstacles), **top}
    return scenario_mod.from_dict(doc)


def time_base(end, dt):
    return np.round(np.arange(int(round(end / dt)) + 1) * dt, 9)


def fly(points, t, speed):
    """Motion along a polyline from t[0], holding the last point after arrival.
    speed: scalar or (len(t) - 1,) per-interval speeds (m/s). Returns ((K, 3) positions, arrived_at):
    with linear motion between samples the UAV reaches its goal at the first sample there."""
    pts = np.asarray(points, float)
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    v = np.broadcast_to(np.asarray(speed, float), (len(t) - 1,))
    s_raw = np.r_[0.0, np.cumsum(v * np.diff(t))]
    s = np.minimum(s_raw, cum[-1])
    pos = np.stack([np.interp(s, cum, pts[:, a]) for a in range(3)], axis=1)
    k = int(np.searchsorted(s_raw, cum[-1] - 1e-9))  # cumulative sums round: 1e-9 m is "there"
    pos[k:] = pts[-1]
    return pos, float(t[k])


def plan_doc(t, agents):
    """agents: {id: (positions (K, 3) with NaN rows for null, arrived_at)}."""
    def rows(p):
        return [None if np.isnan(r).any() else [float(v) for v in r] for r in p]
    return {"schema": SCHEMA, "scenario": "t", "method": "hand", "status": "solved", "time": [float(v) for v in t],
            "agents": [{"id": k, "positions": rows(p), "arrived_at": a, "length": 0.0} for k, (p, a) in agents.items()]}


RED = {"id": "red", "start": [-1.5, 1.0, 0.0], "goal": [1.5, 1.0, 0.0]}
BLUE = {"id": "blue", "start": [-1.5, -1.0, 0.0], "goal": [1.5, -1.0, 0.0]}
BOX = {"kind": "box", "min": [-0.3, -0.3, 0.0], "max": [0.3, 0.3, 0.0]}


def two_lanes(**kw):
    scn = make_scenario([RED, BLUE], obstacles=[BOX], **kw)
    t = time_base(10.0, scn.time_step)
    return scn, t, {"red": fly([RED["start"], RED["goal"]], t, 0.6), "blue": fly([BLUE["start"], BLUE["goal"]], t, 0.6)}


def failing(report):
    return set(report.failed)


# ------------------------------------------------------------------------------------- valid plans


def test_valid_two_agent_plan_passes_with_true_figures():
    scn, t, agents = two_lanes()
    rep = V.verify(scn, plan_doc(t, agents))
    assert rep.ok, V.format_report(rep)
    assert rep.check("separation").worst == pytest.approx(2.0)
    assert rep.check("clearance").worst == pytest.approx(0.7)  # lane y = 1 to the box's y = 0.3 face
    assert rep.check("speed_max").worst == pytest.approx(0.6)
    assert rep.check("arrival").worst == pytest.approx(5.0)


def test_valid_remove_plan_with_off_grid_start_and_arrival():
    """after_arrival = remove: null rows after the first sample at or after arrived_at; start_time
    0.35 s is off the grid, so the row at 0.3 s is the backward extrapolation of the first segment."""
    red = {**RED, "start_time": 0.35}
    scn = make_scenario([red, BLUE], obstacles=[BOX], after_arrival="remove")
    t = time_base(10.0, 0.1)
    pr, ar = fly([[-1.5 - 0.03, 1.0, 0.0], RED["goal"]], t, 0.6)  # at (-1.5, 1) at t = 0.05 + 0.3
    pr = np.roll(pr, 3, axis=0)
    pr[:3] = np.nan
    ar += 0.3
    pb, ab = fly([BLUE["start"], BLUE["goal"]], t, 0.7)  # the 4.3 s sample is the goal ...
    ab -= 0.005  # ... and the last segment enters the goal tolerance (6.25 mm) 3 mm out, at 4.295 s
    for p, a in ((pr, ar), (pb, ab)):
        p[t > a + 0.1 - 1e-9] = np.nan
    rep = V.verify(scn, plan_doc(t, {"red": (pr, ar), "blue": (pb, ab)}))
    assert rep.ok, V.format_report(rep)
    assert rep.check("start").worst < 1e-9


# ----------------------------------------------------------------------------------- planted defects


def test_conflict_at_a_sample():
    scn = make_scenario([{"id": "a", "start": [-1.5, 0, 0], "goal": [1.5, 0, 0]},
                         {"id": "b", "start": [0, -1.5, 0], "goal": [0, 1.5, 0]}])
    t = time_base(10.0, 0.1)
    agents = {"a": fly([[-1.5, 0, 0], [1.5, 0, 0]], t, 0.6), "b": fly([[0, -1.5, 0], [0, 1.5, 0]], t, 0.6)}
    rep = V.verify(scn, plan_doc(t, agents))
    assert failing(rep) == {"separation"}
    assert rep.check("separation").worst == pytest.approx(0.0, abs=1e-9)
    assert "t=2.5" in rep.check("separation").detail


def test_conflict_between_samples_needs_continuous_time():
    """Head-on on lanes 0.1 m apart: every sample is >= 0.4 m apart, the pass itself is 0.1 m."""
    scn = make_scenario([{"id": "a", "start": [-1.8, 0.05, 0], "goal": [1.8, 0.05, 0]},
                         {"id": "b", "start": [1.8, -0.05, 0], "goal": [-1.8, -0.05, 0]}], time_step=0.5)
    t = time_base(10.0, 0.5)
    agents = {"a": fly([[-1.8, 0.05, 0], [1.8, 0.05, 0]], t, 0.8),
              "b": fly([[1.8, -0.05, 0], [-1.8, -0.05, 0]], t, 0.8)}
    sampled = np.linalg.norm(agents["a"][0] - agents["b"][0], axis=1).min()
    assert sampled > 2 * scn.separation  # a sample-only check would pass
    rep = V.verify(scn, plan_doc(t, agents))
    assert failing(rep) == {"separation"}
    assert rep.check("separation").worst == pytest.approx(0.1, abs=1e-9)
    assert "t=2.25 s" in rep.check("separation").detail


def test_obstacle_crossed_between_samples():
    """A 1 mm thin wall at x in [0.02, 0.021]: the samples at x = 0 and 0.06 are clear of it."""
    wall = {"kind": "box", "min": [0.02, 0.5, 0.0], "max": [0.021, 1.5, 0.0]}
    scn = make_scenario([RED, BLUE], obstacles=[wall], obstacle_clearance=0.005)
    t = time_base(10.0, 0.1)
    agents = {"red": fly([RED["start"], RED["goal"]], t, 0.6), "blue": fly([BLUE["start"], BLUE["goal"]], t, 0.6)}
    p = agents["red"][0][:, :2]
    assert V._sdf_box(p, np.array([0.02, 0.5]), np.array([0.021, 1.5])).min() > 0.019  # samples are clear
    rep = V.verify(scn, plan_doc(t, agents))
    assert failing(rep) == {"clearance"}
    assert rep.check("clearance").worst == pytest.approx(-0.0005, abs=1e-9)  # deepest point: mid-wall


@pytest.mark.parametrize("defect, check", [
    ("fast", "speed_max"), ("slow", "speed_min"), ("turn", "turn_rate"), ("late", "arrival"),
    ("start", "start"), ("rows", "format"), ("drift", "hold"), ("short", "goal"), ("outside", "domain")])
def test_planted_defect_fails_only_its_check(defect, check):
    scn, t, agents = two_lanes()
    pr, ar = agents["red"]
    if defect in ("fast", "slow"):
        v = np.full(len(t) - 1, 0.6)
        v[10] = 1.2 if defect == "fast" else 0.3
        pr, ar = fly([RED["start"], RED["goal"]], t, v)
    elif defect == "turn":  # two 90 degree corners, each on a sample: pi/2 per 0.1 s
        pr, ar = fly([RED["start"], [0.0, 1.0, 0.0], [0.0, 1.48, 0.0], [1.5, 1.48, 0.0]], t, 0.6)
        scn = make_scenario([{**RED, "goal": [1.5, 1.48, 0.0]}, BLUE], obstacles=[BOX])
    elif defect == "late":
        scn = make_scenario([{**RED, "arrival_time": 4.0}, BLUE], obstacles=[BOX])
    elif defect == "start":
        pr = pr.copy()
        pr[0, 1] += 1e-3
    elif defect == "rows":
        pr = pr[:-1]
    elif defect == "drift":
        pr = pr.copy()
        pr[-1, 0] -= 1e-7  # above the 1e-9 m hold tolerance, below the 1e-6 m hover threshold
    elif defect == "short":
        ar -= 0.1  # claims arrival one sample early, 6 cm short of the goal
    elif defect == "outside":  # a detour 0.1 m beyond the north edge, at legal speed and turn rate
        scn = make_scenario([{**RED, "start": [-1.5, 1.95, 0.0], "goal": [1.5, 1.95, 0.0]}, BLUE], obstacles=[BOX])
        pr, ar = fly([[-1.5, 1.95, 0.0], [1.5, 1.95, 0.0]], t, 0.6)
        pr = pr.copy()
        pr[:, 1] += 0.1 * np.sin(np.pi * np.clip(t / ar, 0, 1))
    rep = V.verify(scn, plan_doc(t, {"red": (pr, ar), "blue": agents["blue"]}))
    assert failing(rep) == {check}, V.format_report(rep)
    assert "red" in rep.check(check).detail


@pytest.mark.parametrize("scale, passes", [(1.0, False), (1.0 / np.sinc(0.05 / np.pi), True)])
def test_speed_min_holds_each_chord_to_v_min_also_in_a_turn(scale, passes):
    """A full-rate turn (omega_max = 1 rad/s) on a circle of radius v_min / omega_max: flown at v_min
    its sampled chords are v_min dt sinc(omega dt / 2) long (4e-4 short of the arc), and motion
    between samples is linear, so it flies them below v_min and fails speed_min only; the turn at
    the same rate on a circle wider by 1 / sinc(omega dt / 2), so flown that much faster (its
    chords at v_min exactly), passes."""
    v, omega = 0.5, 1.0  # the scenario defaults' v_min and omega_max
    r = scale * v / omega
    a = {"id": "arc", "start": [0.0, -r, 0.0], "goal": [0.0, r, 0.0]}
    scn = make_scenario([a], obstacles=[])
    t = time_base(10.0, 0.1)
    theta = np.minimum(omega * t, np.pi) - np.pi / 2  # half a circle, counter-clockwise from the bottom
    pos = np.stack([r * np.cos(theta), r * np.sin(theta), np.zeros_like(t)], axis=1)
    k = int(np.searchsorted(omega * t, np.pi - 1e-12))
    pos[k:] = a["goal"]
    rep = V.verify(scn, plan_doc(t, {"arc": (pos, float(t[k]))}))
    assert failing(rep) == (set() if passes else {"speed_min"}), V.format_report(rep)


def test_climb_violation_in_3d():
    a = {"id": "up", "start": [-1.5, 0.0, 0.5], "goal": [1.5, 0.0, 3.5], "climb_max": 0.5}
    scn = make_scenario([a], planar=False)
    t = time_base(10.0, 0.1)
    pos, arr = fly([a["start"], a["goal"]], t, 0.9)  # |vz| = 0.9 / sqrt(2) = 0.64 m/s
    rep = V.verify(scn, plan_doc(t, {"up": (pos, arr)}))
    assert failing(rep) == {"climb"}
    assert rep.check("climb").worst == pytest.approx(0.9 / math.sqrt(2))
    ok = V.verify(make_scenario([{**a, "climb_max": 0.7}], planar=False), plan_doc(t, {"up": (pos, arr)}))
    assert ok.ok, V.format_report(ok)


def test_emergency_landing_moves_goal_and_deadline():
    """Landing at t = 2 s within 5 s: the goal becomes the ground point below the position at 2 s."""
    a = {"id": "ev", "start": [-1.5, 0.0, 2.0], "goal": [1.5, 0.0, 2.0], "v_min": 0.0, "omega_max": 20.0}
    scn = make_scenario([a], planar=False, events=[{"kind": "emergency_landing", "agent": "ev", "at": 2.0,
                                                      "within": 5.0}])
    t = time_base(10.0, 0.1)
    landing, arr = fly([a["start"], [-0.3, 0.0, 2.0], [-0.3, 0.0, 0.0]], t, 0.6)  # down from t = 2 s
    assert V.verify(scn, plan_doc(t, {"ev": (landing, arr)})).ok
    onward, arr = fly([a["start"], a["goal"]], t, 0.6)  # ignores the event
    assert failing(V.verify(scn, plan_doc(t, {"ev": (onward, arr)}))) == {"goal", "hold"}  # held elsewhere
    late, arr = fly([a["start"], [-0.3, 0.0, 2.0], [-0.3, 0.0, 0.0]], t, np.where(t[:-1] < 2, 0.6, 0.3))
    assert failing(V.verify(scn, plan_doc(t, {"ev": (late, arr)}))) == {"arrival"}  # lands at 8.7 s > 7 s


def test_landing_order_to_a_uav_that_has_left():
    """An order at t = 8 s (before its deadline, as the scenario format requires) to a UAV that
    arrived at 5 s and left the airspace (``after_arrival = "remove"``) changes nothing: it made
    the goal NaN, and a solved plan failed ``goal``. One arriving at the order's time is not gone."""
    a = {"id": "ev", "start": [-1.5, 0.0, 2.0], "goal": [1.5, 0.0, 2.0], "v_min": 0.0, "omega_max": 20.0}
    t = time_base(10.0, 0.1)
    pos, arr = fly([a["start"], a["goal"]], t, 0.6)  # arrives at 5.0 s
    pos[t > arr + 1e-9] = np.nan  # removed
    scn = make_scenario([a], planar=False, after_arrival="remove",
                        events=[{"kind": "emergency_landing", "agent": "ev", "at": 8.0, "within": 1.0}])
    assert V.verify(scn, plan_doc(t, {"ev": (pos, arr)})).ok
    # one that arrives at the order's time is still there: in a planar problem it lands (stops)
    # where it is, and that is its goal (the first form of the rule took it for gone)
    flat = {**a, "start": [-1.5, 0.0, 0.0], "goal": [1.5, 0.0, 0.0]}
    stop = make_scenario([flat], after_arrival="remove",
                         events=[{"kind": "emergency_landing", "agent": "ev", "at": 2.0, "within": 1.0}])
    pos, _ = fly([flat["start"], flat["goal"]], t, 0.6)
    pos[t > 2.0 + 1e-9] = np.nan  # stopped at 2 s (-0.3, 0, 0), then removed
    rep = V.verify(stop, plan_doc(t, {"ev": (pos, 2.0)}))
    assert rep.ok, V.format_report(rep)


def test_format_problems_are_reported_not_raised():
    scn, t, agents = two_lanes()
    doc = plan_doc(t, agents)
    doc["schema"] = "other@2"
    doc["agents"].append(dict(doc["agents"][0]))  # red twice
    doc["agents"][1]["positions"][5] = [float("nan"), 0.0, 0.0]  # blue: non-finite
    rep = V.verify(scn, doc)
    fmt = rep.check("format")
    assert not fmt.ok and fmt.worst == 3
    assert "schema" in fmt.detail and "'red' appears 2 times" in fmt.detail and "non-finite" in fmt.detail
    doc = plan_doc(t, agents)
    doc["time"][40] += 0.05  # not uniform
    assert failing(V.verify(scn, doc)) >= {"format"}


# --------------------------------------------------------------------------------- clearance geometry


@pytest.mark.parametrize("planar", [True, False])
def test_convex_segment_distance_matches_dense_sampling(planar):
    """Golden-section minimum of the signed distance along random segments vs 20001 samples each."""
    rng = np.random.default_rng(3)
    nd = 2 if planar else 3
    a, b = rng.uniform(-2, 2, (150, nd)), rng.uniform(-2, 2, (150, nd))
    shapes = [lambda p: V._sdf_box(p, np.array([-0.5, -0.2, 0.0][:nd]), np.array([0.4, 0.3, 1.0][:nd])),
              lambda p: V._sdf_cylinder(p, (0.3, -0.4), 0.5, (0.5, 1.5)),
              lambda p: V._sdf_sphere(p, (0.2, 0.1, 0.3), 0.6, z_plane=0.0)]
    s = np.linspace(0, 1, 8001)
    pts = (a[:, None] + (b - a)[:, None] * s[None, :, None]).reshape(-1, nd)
    step = np.linalg.norm(b - a, axis=1) / 8000
    for sdf in shapes:
        value, tau, bound = V._convex_min(a, b, lambda p, _: sdf(p), thr=np.inf)  # thr = inf: refine every segment
        dense = sdf(pts).reshape(len(a), -1).min(axis=1)
        assert np.all(value <= dense + 1e-12)  # the search never misses the minimum ...
        assert np.all(value >= dense - step)  # ... and dense sampling is within its spacing of it
        assert np.all(bound < 1e-12)


def scenario_with(tmp_path, obstacle, planar=False):
    """A scenario whose one obstacle reads a data file from tmp_path."""
    z = 0.0 if planar else 1.0
    doc = {"version": 1, "separation": 0.2, "obstacle_clearance": 0.05, "time_step": 0.1,
           "domain": {"min": [-2.0, -2.0, 0.0], "max": [2.0, 2.0, 0.0 if planar else 4.0],
                      "cells": [64, 64, 1 if planar else 16]},
           "agents": [{"id": "red", "start": [-1.5, 1.0, z], "goal": [1.5, 1.0, z],
                       "arrival_time": 10.0, "v_min": 0.5, "v_max": 1.0, "omega_max": 1.0}],
           "obstacles": [obstacle]}
    return scenario_mod.from_dict(doc, tmp_path / "s.toml", tmp_path)


def test_mesh_clearance_agrees_with_the_box_it_triangulates(tmp_path):
    """The mesh path (OBJ file -> open3d distance, Lipschitz refinement) vs the exact box distance."""
    lo, hi = np.array([-0.5, -0.2, 0.5]), np.array([0.4, 0.3, 1.5])
    corners = [np.where([(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1], hi, lo) for i in range(8)]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    (tmp_path / "box.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in corners)
                                      + "".join("f " + " ".join(str(i + 1) for i in q) + "\n" for q in quads))
    scn = scenario_with(tmp_path, {"kind": "mesh", "path": "box.obj"})
    rng = np.random.default_rng(5)
    a = rng.uniform(lo - 0.3, hi + 0.3, (400, 3))
    b = a + rng.normal(0, 0.2, (400, 3))
    outside = (V._sdf_box(a, lo, hi) > 0) & (V._sdf_box(b, lo, hi) > 0)
    a, b = a[outside], b[outside]
    value, tau, bound = V._mesh_clearance(scn, 0, scn.obstacles[0], a, b, 0.05)
    exact, _, _ = V._convex_min(a, b, lambda p, _: V._sdf_box(p, lo, hi), np.inf)
    exact = np.maximum(exact, 0.0)  # the mesh distance is unsigned
    f32 = 1e-6
    assert np.all(value >= exact - f32)  # a sampled value is attained ...
    assert np.all(value - bound <= exact + f32)  # ... and the certified bound is below the truth
    near = exact < 0.05
    assert near.sum() > 10 and np.all(value[near] - bound[near] < 0.05)  # every near pass is flagged
    clear = exact > 0.06
    assert np.all(value[clear] - bound[clear] >= 0.05 - 1e-9)  # and every clear one is certified


@pytest.mark.parametrize("planar", [True, False])
def test_grid_map_clearance_equals_the_minimum_over_its_cells(tmp_path, planar):
    rows = ["........", "..@@@...", "..@.....", "......@.", "@......."]  # row 0 is the max-y edge
    (tmp_path / "m.map").write_text("type octile\nheight 5\nwidth 8\nmap\n" + "\n".join(rows) + "\n")
    obstacle = {"kind": "grid_map", "path": "m.map", "cell_size": 0.5, "origin": [-2.0, -1.25]}
    if not planar:
        obstacle["height"] = 2.0
    scn = scenario_with(tmp_path, obstacle, planar)
    nd = 2 if planar else 3
    rng = np.random.default_rng(7)
    a = rng.uniform([-2, -2, 0][:nd], [2, 2, 4][:nd], (300, nd))
    b = a + rng.normal(0, 0.3, (300, nd))
    value, _, _ = V._grid_map_clearance(scn, 0, scn.obstacles[0], a, b, 0.3)
    # brute force: every blocked cell as a box, no index (cell [x, y] counted from the map's bottom row)
    cells = [(x, 4 - r) for r, row in enumerate(rows) for x, ch in enumerate(row) if ch == "@"]
    per_cell = []
    for x, y in cells:
        lo = np.array([-2.0 + 0.5 * x, -1.25 + 0.5 * y, 0.0][:nd])
        hi = np.array([-1.5 + 0.5 * x, -0.75 + 0.5 * y, 2.0][:nd])
        per_cell.append(V._convex_min(a, b, lambda p, _: V._sdf_box(p, lo, hi), np.inf)[0])
    brute = np.min(per_cell, axis=0)
    decided = brute < 0.3  # below the threshold the result is exact; above it a bound >= 0.3
    assert decided.sum() > 20
    assert np.allclose(value[decided], brute[decided], atol=1e-12)
    assert np.all(value[~decided] >= 0.3 - 1e-12)


def test_path_through_a_grid_map_cell_fails_clearance(tmp_path):
    (tmp_path / "m.map").write_text("type octile\nheight 2\nwidth 2\nmap\n.@\n..\n")
    scn = scenario_with(tmp_path, {"kind": "grid_map", "path": "m.map", "cell_size": 0.4, "origin": [-0.4, 0.6]},
                        planar=True)  # the blocked cell spans x in [0, 0.4], y in [1.0, 1.4]
    t = time_base(10.0, 0.1)
    rep = V.verify(scn, plan_doc(t, {"red": fly([RED["start"], RED["goal"]], t, 0.6)}))
    assert failing(rep) == {"clearance"} and rep.check("clearance").worst == pytest.approx(-0.0)


# --------------------------------------------------------------------------------- separation scaling


def test_near_pairs_equal_all_pairs_within_reach_with_a_few_long_segments():
    rng = np.random.default_rng(11)
    mid = rng.uniform(0, 100, (600, 3))
    half = rng.uniform(0, 1, 600)
    half[:4] = [30.0, 55.0, 80.0, 200.0]  # fast or teleporting agents
    pairs = V._near_pairs(mid, half, 2.0)
    i, j = np.triu_indices(600, 1)
    keep = np.linalg.norm(mid[i] - mid[j], axis=1) - half[i] - half[j] <= 2.0
    assert {tuple(p) for p in pairs} == set(zip(i[keep], j[keep]))
    assert len(pairs) == keep.sum()  # no duplicates


def brute_force_min(t, pos, s, e):
    """Closest approach over all pairs and intervals, no index (O(N^2 K)), written independently."""
    n = pos.shape[0]
    i, j = np.triu_indices(n, 1)
    best = np.inf
    for k in range(len(t) - 1):
        dt = t[k + 1] - t[k]
        lo = (np.maximum(np.maximum(s[i], s[j]), t[k]) - t[k]) / dt
        hi = (np.minimum(np.minimum(e[i], e[j]), t[k + 1]) - t[k]) / dt
        p, q = pos[i, k], pos[j, k]
        dp = (pos[i, k + 1] - p) - (pos[j, k + 1] - q)
        r0 = p - q
        a2 = (dp * dp).sum(1)
        tau = np.clip(np.divide(-(r0 * dp).sum(1), a2, out=np.zeros_like(a2), where=a2 > 0), lo, hi)
        d = np.linalg.norm(r0 + dp * tau[:, None], axis=1)
        ok = (lo <= hi) & np.isfinite(d)
        if ok.any():
            best = min(best, d[ok].min())
    return best


def random_traffic(n, steps, seed=0):
    """n agents in a 1 km square at 5-15 m/s with random headings that drift, dt = 1 s."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps + 1, dtype=float)
    heading = rng.uniform(0, 2 * np.pi, n)[:, None] + np.cumsum(rng.normal(0, 0.05, (n, steps)), axis=1)
    v = rng.uniform(5, 15, n)[:, None]
    step = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], axis=-1) * v[..., None]
    pos = np.concatenate([np.zeros((n, 1, 3)), np.cumsum(step, axis=1)], axis=1)
    pos[..., :2] += rng.uniform(100, 900, (n, 1, 2))
    return t, pos


def test_separation_at_scale_equals_brute_force():
    n, steps = 1000, 100
    t, pos = random_traffic(n, steps)
    agents = [{"id": f"u{i}", "start": pos[i, 0].tolist(), "goal": pos[i, -1].tolist(), "arrival_time": 1e3,
               "v_min": 0.0, "v_max": 20.0, "omega_max": 10.0} for i in range(n)]

    def scn_for(sel):
        doc = {"version": 1, "separation": 5.0, "time_step": 1.0, "after_arrival": "hold",
               "domain": {"min": [-1e4, -1e4, 0.0], "max": [1e4, 1e4, 0.0], "cells": [64, 64, 1]},
               "agents": [agents[i] for i in sel]}
        return scenario_mod.from_dict(doc)

    def doc_for(sel):
        return plan_doc(t, {f"u{i}": (pos[i], None) for i in sel})

    full = V.verify(scn_for(range(n)), doc_for(range(n)))  # 1000 x 100: the indexed path at scale
    assert full.check("separation").checked
    s, e = np.zeros(n), np.full(n, t[-1])
    # the index finds exactly the pairs a brute force finds, over a few intervals of the full set
    for k in (0, 37, 99):
        window = slice(k, k + 2)
        pairs, dist, _, best = V.closest_approaches(t[window], pos[:, window], s, e, 30.0, ndim=2)
        i, j = np.triu_indices(n, 1)
        p0, q0 = pos[i, k, :2], pos[j, k, :2]
        w = (pos[i, k + 1, :2] - p0) - (pos[j, k + 1, :2] - q0)
        tau = np.clip(-((p0 - q0) * w).sum(1) / (w * w).sum(1), 0, 1)
        d = np.linalg.norm(p0 - q0 + w * tau[:, None], axis=1)
        assert {tuple(x) for x in pairs[:, :2]} == set(zip(i[d < 30.0], j[d < 30.0]))
        assert best[0] == pytest.approx(d.min(), abs=1e-12)
    # the whole verifier on a dense 50-agent subset equals the O(N^2) minimum over every interval
    centre = pos[:, 50, :2]
    sel = np.argsort(np.linalg.norm(centre - np.median(centre, axis=0), axis=1))[:50]
    sub = V.verify(scn_for(sel), doc_for(sel))
    brute = brute_force_min(t, pos[sel][..., :2], s[:50], e[:50])
    assert sub.check("separation").worst == pytest.approx(brute, abs=1e-12)


# ------------------------------------------------------------------------------------------ the CLI


def test_cli_exit_codes(tmp_path, capsys):
    scn_file = tmp_path / "s.toml"
    scn_file.write_text("""version = 1
separation = 0.2
obstacle_clearance = 0.05
[domain]
min = [-2.0, -2.0, 0.0]
max = [2.0, 2.0, 0.0]
cells = [64, 64, 1]
[[agents]]
id = "red"
start = [-1.5, 1.0, 0.0]
goal = [1.5, 1.0, 0.0]
arrival_time = 10.0
v_min = 0.5
v_max = 1.0
omega_max = 1.0
""")
    scn = scenario_mod.load(scn_file)
    t = time_base(10.0, 0.1)
    good = plan_doc(t, {"red": fly([RED["start"], RED["goal"]], t, 0.6)})
    plan_file = tmp_path / "p.json"
    plan_file.write_text(json.dumps(good))
    assert V.run_cli(scn_file, plan_file, as_json=False) == 0
    assert "PASS" in capsys.readouterr().out
    assert V.verify_files(scn_file, plan_file).ok and V.verify(scn, good).ok

    bad = json.loads(json.dumps(good))
    bad["agents"][0]["arrived_at"] = 11.0
    plan_file.write_text(json.dumps(bad))
    assert V.run_cli(scn_file, plan_file, as_json=True) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is False and {c["name"] for c in out["checks"] if not c["ok"]} >= {"arrival"}

    for text, key in (("{not json", "<syntax>"), (json.dumps({"schema": SCHEMA, "time": [0.0]}), "agents"),
                      (json.dumps({**good, "agents": [{"id": "red", "positions": [[0, 0]]}]}),
                       "agents[0].positions[0]")):
        plan_file.write_text(text)
        assert V.run_cli(scn_file, plan_file, as_json=False) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(plan_file) in err[0] and key in err[0]
    assert V.run_cli(scn_file, tmp_path / "missing.json", as_json=False) == 2


def test_unusable_time_base_and_unknown_obstacles_are_not_passed():
    scn, t, agents = two_lanes()
    doc = plan_doc(t, agents)
    doc["time"][3] = doc["time"][2]  # not increasing
    rep = V.verify(scn, doc)
    assert not rep.ok and rep.check("format").status == "FAIL"
    assert all(c.status == "not checked" for c in rep.checks[1:])

    class Cone:  # a kind the verifier has no distance for
        kind = "cone"
    odd = dataclasses.replace(scn, obstacles=scn.obstacles + (Cone(),))
    rep = V.verify(odd, plan_doc(t, agents))
    c = rep.check("clearance")
    assert failing(rep) == {"clearance"} and c.status == "not checked" and "obstacles[1] (cone" in c.detail
    assert "not checked" in V.format_report(rep)


def test_report_table_and_dict():
    scn, t, agents = two_lanes()
    rep = V.verify(scn, plan_doc(t, agents))
    table = V.format_report(rep)
    assert table.splitlines()[0].split() == ["check", "worst", "limit", "ok", "where"]
    assert all(c.name in table for c in rep.checks)
    json.dumps(rep.to_dict(), allow_nan=False)
