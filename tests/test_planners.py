"""The planners on the shipped scenarios: every plan called solved passes the independent verifier;
the guarantees each planner states hold; infeasibility is reported with the paper's Theorem 2
condition."""
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from taichi_porous import scenario, verify
from taichi_porous.cli import _planner_options, run_plan
from taichi_porous.io import plan as plan_io
from taichi_porous.planning import centralized, decentralized

from conftest import SCENARIOS


def _plan(name, method, update_interval=None, yield_to="priority", **kw):
    s = scenario.load(SCENARIOS / f"{name}.toml")
    p, report, _ = run_plan(s, method, _planner_options(64, update_interval, 0.1, yield_to=yield_to), None, **kw)
    return s, p, report


@pytest.fixture(scope="module")
def fig6():
    return {m: _plan("paper-fig6", m, 1.0 if m == "decentralized" else None)
            for m in ("decentralized", "sequential", "centralized")}


@pytest.mark.parametrize("method", ["decentralized", "sequential", "centralized"])
def test_fig6_every_method_solves_and_verifies(fig6, method):
    s, p, report = fig6[method]
    assert p.status == "solved", p.failures
    assert report.ok, verify.format_report(report)
    # the plan file round-trips and verifies again from disk
    doc = json.loads(json.dumps(p.to_dict()))
    assert verify.verify(s, doc).ok
    sep = report.check("separation").worst
    assert sep >= s.separation


def test_fig6_costs_order(fig6):
    """Centralized <= sequential <= decentralized in total length, within 2% (the paper's order:
    more information, shorter paths). A margin because all three use the same discrete families."""
    length = {m: fig6[m][1].metrics["total_length"] for m in fig6}
    assert length["centralized"] <= length["sequential"] * 1.02
    assert length["sequential"] <= length["decentralized"] * 1.02


def test_decentralized_without_updates_reports_theorem2_condition():
    """A single prediction-set computation is too conservative for the paper's Fig. 6 crossing
    (as the paper reports for its 8-agent case): infeasible, with the covered slab named."""
    s, p, report = _plan("paper-fig6", "decentralized", None)
    assert p.status == "infeasible"
    reasons = " ".join(f["reason"] for f in p.failures)
    assert "covered by the" in reasons and "t=" in reasons


def test_fig11_pair_behaviour():
    """Fig. 11: the two paths cross where both agents arrive at the same time at any admissible
    speed. Under the paper's rule (each avoids the other's set) and without updates the sets
    cover each other, as the paper reports; with 1 s updates (paper section 8.2) the pair is
    planned. By priority one agent yields to the other: solved without updates too."""
    s, p, _ = _plan("paper-fig11", "decentralized", None, yield_to="all")
    assert p.status == "infeasible"
    assert any("covered" in f["reason"] for f in p.failures)
    for update_interval, rule in ((1.0, "all"), (None, "priority"), (1.0, "priority")):
        s, p, report = _plan("paper-fig11", "decentralized", update_interval, yield_to=rule)
        assert p.status == "solved" and report.ok, (update_interval, rule, p.failures)


def test_emergency_landing_experiment():
    """Paper section 10: uav2 is told at t = 4 s to land within 7 s; it hovers to turn, descends
    to the ground below it; the others replan; the verifier checks the changed goal and deadline."""
    s, p, report = _plan("paper-experiment", "decentralized", None)
    assert p.status == "solved", p.failures
    assert report.ok, verify.format_report(report)
    lander = p.agent("uav2")
    ev = s.events[0]
    at = int(round(ev.at / s.time_step))
    assert lander.positions[-1, 2] == pytest.approx(s.domain.min[2])
    assert np.allclose(lander.positions[-1, :2], lander.positions[at, :2])
    assert lander.arrived_at <= ev.at + ev.within


@pytest.mark.parametrize("method", ["sequential", "centralized"])
def test_planners_without_replanning_name_the_events_they_ignore(method):
    """Sequential and centralized plans are made once: the emergency landing is not flown, the
    verifier rejects the plan, and the failure says why (the event, its time, the planner that does)."""
    s, p, report = _plan("paper-experiment", method, None)
    ev = s.events[0]
    assert p.status == "infeasible" and not report.ok
    named = [f for f in p.failures if f["agent"] == ev.agent and f["time"] == ev.at]
    assert len(named) == 1 and "emergency_landing" in named[0]["reason"] and "decentralized" in named[0]["reason"]
    assert named[0]["reason"].startswith(f"{method}:")


def test_centralized_fallback_names_itself_in_the_events_it_ignores():
    """With no sweep allowed centralized falls back to its priority pass at once; the pass's
    failures are the centralized plan's, and say so."""
    s = scenario.load(SCENARIOS / "paper-experiment.toml")
    p = centralized.plan(s, _planner_options(64, None, 0.1), max_sweeps=0).plan
    assert p.method == "centralized" and "fallback" in p.metrics
    ev = s.events[0]
    named = [f for f in p.failures if f["agent"] == ev.agent and f["time"] == ev.at]
    assert len(named) == 1 and named[0]["reason"].startswith("centralized: event 'emergency_landing'")


def test_centralized_head_on_pair_converges():
    doc = {"version": 1, "name": "head-on", "separation": 0.3, "time_step": 0.1,
           "domain": {"min": [-2, -1, 0], "max": [2, 1, 0], "cells": [96, 48, 1]},
           "agents": [{"id": "a", "start": [-1.6, 0, 0], "goal": [1.6, 0, 0], "arrival_time": 12,
                       "v_min": 0.4, "v_max": 1.0, "omega_max": 1.5},
                      {"id": "b", "start": [1.6, 0.05, 0], "goal": [-1.6, 0.05, 0], "arrival_time": 12,
                       "v_min": 0.4, "v_max": 1.0, "omega_max": 1.5}]}
    s = scenario.from_dict(doc)
    p, report, _ = run_plan(s, "centralized", _planner_options(64, None, 0.1), None)
    assert p.status == "solved", p.failures
    assert report.ok
    sweeps = p.metrics["conflicts_per_sweep"]
    assert len(sweeps) <= 4 and sweeps[-1] == 0


def _pair(crossing: bool, lead: float = 0.0):
    """Two planar agents: a flies east; b flies east on a lane 3 m north, or (``crossing``) north
    across a's path, where both arrive at the same times at any admissible speed (a starting
    ``lead`` m nearer the crossing: earlier)."""
    agent = {"arrival_time": 12, "v_min": 0.4, "v_max": 1.0, "omega_max": 1.5}
    b = ({"start": [0, -1.6, 0], "goal": [0, 1.6, 0]} if crossing else
         {"start": [-1.6, 1.5, 0], "goal": [1.6, 1.5, 0]})
    return scenario.from_dict({
        "version": 1, "name": "pair", "separation": 0.3, "time_step": 0.1,
        "domain": {"min": [-2, -2, 0], "max": [2, 2, 0], "cells": [96, 96, 1]},
        "agents": [{"id": "a", "start": [-1.6 + lead, -1.5 if not crossing else 0.0, 0],
                    "goal": [1.6, -1.5 if not crossing else 0.0, 0], **agent}, {"id": "b", **b, **agent}]})


@pytest.mark.parametrize("round_update, tests_per_round", [("sequential", 1), ("priority", 0)])
def test_each_round_with_updates_tests_every_moving_agent_once_per_epoch(round_update, tests_per_round):
    """--rounds 2 against the default 3 on two agents far apart: no field steered; a sequential
    round tests every moving agent once (3 rounds: twice the tests of 2), priority rounds test it
    once per epoch whatever the rounds (a second round would repeat the first); the same plan."""
    two, report, _ = run_plan(_pair(False), "decentralized",
                              _planner_options(64, 1.0, 0.1, rounds=2, round_update=round_update), None)
    three, _, _ = run_plan(_pair(False), "decentralized", _planner_options(64, 1.0, 0.1, round_update=round_update),
                           None)
    assert two.status == "solved" and report.ok
    assert two.metrics["steering"]["steered"] == three.metrics["steering"]["steered"] == 0
    kept = two.metrics["steering"]["kept"]
    assert kept > 0 and three.metrics["steering"]["kept"] == kept + tests_per_round * kept
    assert np.array_equal(two.agent("a").positions, three.agent("a").positions)


def test_decentralized_rounds_steer_only_agents_without_a_clear_profile():
    """A family round re-solves an agent's field only when no speed profile on its family keeps out
    of the others' sets: two lanes 3 m apart keep their map-only families (one solve each); two
    crossing paths are steered, and the crossing is planned."""
    options = _planner_options(64, None, 0.1)
    far, report, _ = run_plan(_pair(False), "decentralized", options, None)
    assert far.status == "solved" and report.ok
    assert far.metrics["steering"] == {"steered": 0, "kept": 2 * (options.rounds - 1), "adopted": 0}
    assert far.metrics["solver"]["solves"] == 2
    cross, report, _ = run_plan(_pair(True), "decentralized", options, None)
    assert cross.metrics["steering"]["steered"] >= 1
    assert cross.metrics["solver"]["solves"] == 2 + cross.metrics["steering"]["steered"]
    assert cross.status == "solved" and report.ok, cross.failures


def test_priority_rounds_steer_an_agent_by_the_sets_above_it_only():
    """With updates the default rounds are "priority": in the first epoch the crossing pair's
    higher agent a has no set above it and is not steered, b (whose family crosses a's set) is.
    With 2 s updates b's steered family is still covered there; promoted above a, it is placed
    first and a is steered by b's set in that placement pass: the crossing is planned. Sequential
    rounds steer a in the first epoch too (b's set is among the others')."""
    steered, plans = {}, {}
    for rounds in ("priority", "sequential"):
        names = steered.setdefault(rounds, [])
        options = _planner_options(64, 2.0, 0.1, round_update=None if rounds == "priority" else rounds)
        plans[rounds], report, _ = run_plan(
            _pair(True), "decentralized", options,
            lambda msg: names.append(msg.rsplit(" ", 1)[-1]) if msg.startswith("epoch 1/") and ": field " in msg
            and " round 1:" not in msg else None)
        assert plans[rounds].status == "solved" and report.ok, (rounds, plans[rounds].failures)
    assert steered["priority"] == ["b"] and plans["priority"].metrics["steering"]["resteered"] >= 1
    assert "a" in steered["sequential"]


def test_a_priority_round_steers_only_an_agent_blocked_by_the_sets_above_it():
    """With updates a priority round steers an agent only when no speed profile on its family
    keeps out of the sets above it (``priority_steer_when="blocked"``, the default): b crosses
    a's path after a has passed at any admissible speed, so b is not steered, though its family
    meets a's set in slabs in which b can be there (the "overlap" test, which steers b). b, placed
    under a, yields by its speed profile. Both plans verify."""
    s = _pair(True, lead=1.2)  # a is at the crossing within [0.4, 1] s, b within [1.6, 4] s
    steered = {}
    for when in ("blocked", "overlap"):
        names = steered.setdefault(when, [])
        options = _planner_options(64, 2.0, 0.1, steer_when=when)  # plan --steer-when
        p, report, _ = run_plan(s, "decentralized", options,
                                lambda msg: names.append(msg.rsplit(" ", 1)[-1]) if msg.startswith("epoch 1/")
                                and ": field " in msg and " round 1:" not in msg else None)
        assert p.status == "solved" and report.ok, (when, p.failures)
    assert steered["blocked"] == [] and steered["overlap"] == ["b"], steered


def test_an_agent_in_the_air_continues_its_path_until_steered():
    """With updates (``continue_in_air``) an agent in the air starts each epoch from the rest of
    its last path: no map-only field is solved for it, only the fields that steer it; without the
    option every epoch solves one from where it is. Both plans verify."""
    from dataclasses import replace

    from taichi_porous.engine import Local
    from taichi_porous.planning import decentralized

    for resume in (True, False):
        tasks = []

        class Counting(Local):
            def families(self, ctx, batch, progress=None):
                # one arrived holds at its goal: its family is that point (nothing solved)
                tasks.extend(t.state.airborne for t in batch if t.risk is None and not t.state.arrived)
                return super().families(ctx, batch, progress)

        s = _pair(True)
        result = decentralized.plan(s, replace(_planner_options(64, 2.0, 0.1), continue_in_air=resume),
                                    engine=Counting())
        assert result.plan.status == "solved" and verify.verify(s, result.plan).ok
        assert tasks.count(False) == 2  # each agent's map-only family at its start
        assert (tasks.count(True) == 0) if resume else (tasks.count(True) >= 2)
        if resume:
            assert result.plan.metrics["steering"]["continued"] >= 2


def test_sequential_priority_order_is_respected():
    s = scenario.load(SCENARIOS / "paper-fig6.toml")
    order = ["blue", "green", "red"]
    p, report, _ = run_plan(s, "sequential", _planner_options(64, None, 0.1), None, priority_order=order)
    assert report.ok
    # the top-priority agent flies its unconstrained best: the same as when planned alone
    alone = scenario.from_dict({**_doc(s), "agents": [_agent_doc(s.agent("blue"))]})
    q, _, _ = run_plan(alone, "sequential", _planner_options(64, None, 0.1), None)
    assert np.allclose(p.agent("blue").positions, q.agent("blue").positions, equal_nan=True)


def _agent_doc(a):
    return {"id": a.id, "start": list(a.start), "goal": list(a.goal), "arrival_time": a.arrival_time,
            "v_min": a.v_min, "v_max": a.v_max, "omega_max": a.omega_max}


def _doc(s):
    return {"version": 1, "name": s.name, "separation": s.separation, "obstacle_clearance": s.obstacle_clearance,
            "time_step": s.time_step, "domain": {"min": list(s.domain.min), "max": list(s.domain.max),
                                                 "cells": list(s.domain.cells)}}


def test_plan_written_atomically_and_readable(tmp_path, fig6):
    s, p, _ = fig6["sequential"]
    out = tmp_path / "plan.json"
    plan_io.write(p, out)
    back = plan_io.read(out)
    assert back.status == "solved"
    assert np.allclose(back.agent("red").positions, p.agent("red").positions, atol=1e-8, equal_nan=True)
    assert not list(tmp_path.glob(".*.part"))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000))
def test_closest_approach_of_two_linear_motions_matches_dense_sampling(seed):
    """The planner's exact check between two kept trajectories (``decentralized._closest_approach``):
    the least distance of two UAVs moving linearly between common samples, NaN where one is gone."""
    rng = np.random.default_rng(seed)
    t = int(rng.integers(2, 12))
    a = np.cumsum(rng.normal(0.0, 3.0, (t, 3)), axis=0)
    b = a + rng.normal(0.0, 5.0, (t, 3))
    if t > 3:
        b[int(rng.integers(0, t))] = np.nan  # one UAV not in the airspace at that sample
    exact = decentralized._closest_approach(a, b)
    d0, d1 = a[:-1] - b[:-1], a[1:] - b[1:]
    tau = np.linspace(0.0, 1.0, 4001)[:, None, None]
    dense = np.linalg.norm(d0 * (1 - tau) + d1 * tau, axis=-1)
    finite = np.isfinite(dense)
    if not finite.any():
        assert exact == np.inf
        return
    step = np.nanmax(np.linalg.norm(d1 - d0, axis=-1)) / 4000
    assert exact <= dense[finite].min() + 1e-9
    assert dense[finite].min() <= exact + step + 1e-9


def test_an_agent_covered_at_an_update_holds_its_trajectory_and_the_plan_stays_safe():
    """With updates every 15 s, 30 UAVs over a 1 km city (16 seeds per field): agents in the air
    whose new sets are covered by higher ones at an update keep the trajectory they fly, ranked
    above the others, instead of stopping the planning. Every agent that takes off arrives, and
    separation, clearance and every limit hold; the only failed check is the format's, for the
    agents grounded at take-off (rows null, their failure named)."""
    from taichi_porous.bench.scenarios import random_city

    s = scenario.from_dict(random_city(30, 1, cells=(64, 64, 8), size=(1000.0, 1000.0, 120.0), towers=12,
                                       departure_window=40.0, start_spacing=80.0, after_arrival="remove"))
    p, report, _ = run_plan(s, "decentralized", _planner_options(16, 15.0, 0.1), None)
    assert p.metrics["steering"].get("held_trajectories", 0) >= 1  # the rule was exercised
    flew = [a for a in p.agents if np.isfinite(a.positions[:, 0]).any()]
    assert flew and all(a.arrived_at is not None for a in flew)
    grounded = {a.id for a in p.agents} - {a.id for a in flew}
    assert grounded == {f["agent"] for f in p.failures}
    # an agent is grounded only at the last update by its departure (one departing at the next
    # update flies this one's plan): before, it is not placed
    start = {a.id: a.start_time for a in s.agents}
    assert all(f["time"] <= start[f["agent"]] <= f["time"] + 15.0 for f in p.failures), p.failures
    assert p.metrics["steering"].get("later_departures", 0) >= 1  # that rule was exercised too
    assert {c.name for c in report.checks if not c.ok} <= {"format"}
    checked = {c.name for c in report.checks if c.checked}
    assert {"separation", "clearance", "speed_max", "speed_min", "turn_rate", "climb"} <= checked


def test_kept_marks_give_the_same_plan_as_marking_again():
    """Decentralized planning with updates puts an agent's set back from its copy (rounds and
    placement passes, ``PlannerOptions.cache_marks``) instead of marking it again: the same plan."""
    from dataclasses import replace

    from conftest import assert_same_plan
    from taichi_porous.bench.scenarios import random_city
    from taichi_porous.planning import decentralized

    s = scenario.from_dict(random_city(12, 2, cells=(48, 48, 8), size=(800.0, 800.0, 120.0), towers=8,
                                       departure_window=30.0, start_spacing=80.0, after_arrival="remove"))
    options = _planner_options(16, 15.0, 0.1)
    kept = decentralized.plan(s, options).plan
    again = decentralized.plan(s, replace(options, cache_marks=False)).plan
    assert kept.metrics["marks"]["restored"] > 0 and "marks" not in again.metrics
    assert_same_plan(kept, again)


def test_a_placement_pass_that_repeats_the_last_one_keeps_its_count_and_choices(monkeypatch):
    """A pass after a promotion places the agents above the promoted one's old place against the
    same sets as the last pass: it keeps the last pass's count up to there (the sets put after it
    taken out, or with many of them the count zeroed and the repeated ones put back) and its
    choices (``PlannerOptions.repeat_choices``) instead of zeroing the count and searching again,
    and the plan is the one every search gives."""
    from dataclasses import replace

    from conftest import assert_same_plan
    from taichi_porous.bench.scenarios import random_city
    from taichi_porous.planning import decentralized

    s = scenario.from_dict(random_city(30, 1, cells=(64, 64, 8), size=(1000.0, 1000.0, 120.0), towers=12,
                                       departure_window=40.0, start_spacing=80.0, after_arrival="remove"))
    options = _planner_options(16, 15.0, 0.1)
    searched = decentralized.plan(s, replace(options, repeat_choices=False)).plan
    assert "repeated" not in searched.metrics["steering"]
    taken_out = decentralized.plan(s, options).plan
    monkeypatch.setattr(decentralized, "_REBUILD_PUTS", -10**9)  # always zeroed and put back
    put_back = decentralized.plan(s, options).plan
    for repeated in (taken_out, put_back):
        assert repeated.metrics["steering"].get("repeated", 0) > 0
        assert_same_plan(repeated, searched)


def test_a_waiting_agent_gets_one_map_only_family_and_is_known_an_update_before_it_departs():
    """With updates, an agent waiting at its start has one map-only (round 0) family, a function
    of the agent alone while it waits; it is planned from the epoch whose read window its set
    reaches into, so not from t = 0 when it departs late, and always at least one update before
    its departure (the others see its set then). The plan's checks still hold."""
    from taichi_porous.bench.scenarios import random_city
    from taichi_porous.engine import Local

    interval = 10.0
    s = scenario.from_dict(random_city(8, 2, cells=(48, 48, 8), size=(800.0, 800.0, 100.0), towers=6,
                                       departure_window=120.0, after_arrival="remove"))
    tasks = []

    class Counting(Local):
        def families(self, ctx, batch, progress=None):
            tasks.extend((t.agent.id, t.state.time, t.state.airborne, t.risk is None) for t in batch)
            return super().families(ctx, batch, progress)

    result = decentralized.plan(s, _planner_options(16, interval, 0.1), engine=Counting())
    for a in s.agents:
        waiting = [t for aid, t, airborne, map_only in tasks if aid == a.id and map_only and not airborne]
        assert len(waiting) <= 1, (a.id, waiting)
        first = min(t for aid, t, *_ in tasks if aid == a.id)
        if a.start_time >= interval:
            assert first <= a.start_time - interval + 1e-9, (a.id, first, a.start_time)
    late = max(s.agents, key=lambda a: a.start_time)
    assert late.start_time > 60.0 and min(t for aid, t, *_ in tasks if aid == late.id) > 0.0
    report = verify.verify(s, result.plan)
    assert {c.name for c in report.checks if not c.ok} <= {"format"}, [c for c in report.checks if not c.ok]


@pytest.mark.parametrize("method", ["decentralized", "sequential", "centralized"])
def test_one_cruise_speed_is_an_answer_not_a_crash(method):
    """v_min = v_max (a fixed cruise speed; the scenario format allows it): a sampled chord across a
    bend is shorter than its arc, so no speed keeps every chord at v_min and under v_max. The plan
    is infeasible with that reason (it was a ValueError from the speed-profile kernel)."""
    agents = [{"id": f"a{i}", "start": [-1.5, y, 0], "goal": [1.5, -y, 0], "arrival_time": 12,
               "v_min": 1.0, "v_max": 1.0, "omega_max": 1.5} for i, y in enumerate((0.6, -0.6))]
    s = scenario.from_dict({"version": 1, "name": "cruise", "separation": 0.2, "time_step": 0.1,
                            "domain": {"min": [-2, -1, 0], "max": [2, 1, 0], "cells": [64, 32, 1]},
                            "agents": agents})
    p, report, _ = run_plan(s, method, _planner_options(32, None, 0.1), None)
    assert p.status == "infeasible" and not report.ok
    assert p.failures and all("no admissible speed" in f["reason"] for f in p.failures), p.failures


def _landing(v_min, arrival_time, at, within):
    """One UAV flying 320 m east at 60 m over a 400 x 400 x 100 m box, ordered to land at ``at``."""
    return scenario.from_dict({
        "version": 1, "name": "landing", "separation": 10.0, "time_step": 0.5,
        "domain": {"min": [0, 0, 0], "max": [400, 400, 100], "cells": [32, 32, 8]},
        "agents": [{"id": "u", "start": [40, 200, 60], "goal": [360, 200, 60], "arrival_time": arrival_time,
                    "v_min": v_min, "v_max": 15.0, "omega_max": 0.6, "climb_max": 4.0}],
        "events": [{"kind": "emergency_landing", "agent": "u", "at": at, "within": within}]})


def test_landing_order_out_of_a_fixed_wing_reach_is_reported():
    """A UAV that cannot fly slower than its climb limit (v_min 8 > climb_max 4 m/s) ordered to land:
    it keeps its speeds and must glide to the point below it, which no candidate reaches within
    the climb limit. Planning stops with that failure; it never keeps to its old path (whose end,
    the old goal, the verifier rejects as the landing goal: a plan that was called solved) nor
    flies below its v_min."""
    s = _landing(8.0, 60, 10.0, 30.0)
    p, report, _ = run_plan(s, "decentralized", _planner_options(32, None, 0.1), None)
    assert p.status == "infeasible"
    (failure,) = [f for f in p.failures if f["agent"] == "u"]
    assert failure["time"] == 10.0 and "exceed the curvature or climb limit" in failure["reason"], failure
    assert report.check("speed_min").ok and report.check("climb").ok


def test_landing_deadline_past_every_arrival_time_is_planned():
    """A hover-capable UAV ordered at 12 s to land within 40 s, in a scenario whose latest arrival
    time is 26 s: its turn onto the descent and the 60 m down at the 4 m/s climb limit cannot end
    by 26 s, and the plan's time base used to end there (infeasible: "did not reach its goal by
    the horizon"). The time base now runs to the landing deadline."""
    s = _landing(0.0, 26, 12.0, 40.0)
    assert s.horizon == 52.0
    p, report, _ = run_plan(s, "decentralized", _planner_options(32, None, 0.1), None)
    assert p.status == "solved" and report.ok, (p.failures, verify.format_report(report))
    lander = p.agent("u")
    assert lander.positions[-1, 2] == pytest.approx(0.0) and 26.0 < lander.arrived_at <= 52.0
