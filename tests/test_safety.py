"""Safety on random scenarios: every plan a planner calls solved passes the independent verifier;
every other plan is infeasible with a stated reason for a named agent; no planner raises.

30 seeded small planar scenarios (``benchmarks/safety.py``: 2-4 agents, 32/48/64 cells per axis,
0-3 boxes) x decentralized (information updates every tenth of the horizon), sequential and
centralized, in this process. ``benchmarks/safety.py --count 200`` runs the full set. The solved
fraction per method is printed (``pytest -s``); the floors sit well below the measured fractions
(seeds 0-29: decentralized 0.40, sequential 0.77, centralized 0.70) and guard against a planner that
turns everything down, which would be safe and useless.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

_BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "safety.py"
_spec = importlib.util.spec_from_file_location("benchmarks_safety", _BENCH)
safety = sys.modules.setdefault(_spec.name, importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(safety)

SEEDS = range(30)
FLOOR = {"decentralized": 0.25, "sequential": 0.5, "centralized": 0.45}


def _problems(outcomes) -> list[str]:
    """What a sweep must not hold: violations, unexplained infeasibility, errors."""
    return [f"seed {o.seed}: {o.kind}: {o.detail}" for o in outcomes if o.kind in ("violation", "unexplained", "error")]


@pytest.mark.parametrize("method", safety.METHODS)
def test_random_scenarios_solved_and_verified_or_infeasible_with_reason(method):
    outcomes = [safety.run_case(seed, method) for seed in SEEDS]
    s = safety.summary(outcomes)
    print(f"\n{method}: solved {s['solved_fraction']:.0%}, infeasible with reason {s['infeasible_fraction']:.0%}, "
          f"violations {s['violations']}, unexplained {s['unexplained']}, errors {s['errors']}, "
          f"median {s['median_seconds'] or float('nan'):.2f} s ({len(outcomes)} scenarios)")
    problems = _problems(outcomes)
    assert not problems, "\n".join(problems)
    assert s["solved_fraction"] >= FLOOR[method], s


def test_judge_calls_a_failed_verification_of_a_solved_plan_a_violation():
    """The judge itself: a plan marked solved whose agent teleports is a violation, never solved;
    an infeasible plan without a reason is unexplained."""
    from taichi_porous import scenario, verify

    doc = safety.case(0)
    s = scenario.from_dict(doc)
    t = [round(0.1 * k, 9) for k in range(int(round(s.horizon / 0.1)) + 1)]
    agents = [{"id": a.id, "positions": [list(a.start)] * (len(t) - 1) + [list(a.goal)], "arrived_at": t[-1],
               "length": 1.0} for a in s.agents]
    plan = {"schema": "taichi-porous/plan@1", "scenario": s.name, "method": "x", "status": "solved", "time": t,
            "agents": agents, "failures": []}
    kind, detail = safety.judge(s, plan, verify.verify(s, plan))
    assert kind == "violation" and "speed_max" in detail
    plan.update(status="infeasible", failures=[{"agent": s.agents[0].id, "reason": " "}])
    assert safety.judge(s, plan, verify.verify(s, plan))[0] == "unexplained"
    plan.update(failures=[{"agent": s.agents[0].id, "reason": "covered at t=1"}])
    assert safety.judge(s, plan, verify.verify(s, plan))[0] == "infeasible"


# Found by ``benchmarks/safety.py --count 200`` (seeds outside SEEDS): each must end solved and
# verified or infeasible with a reason.
REGRESSIONS = [
    (43, "decentralized"),  # arrived_at between samples; the sampled path reached the goal one sample later
    (178, "centralized"),  # the same
    (183, "centralized"),  # LevelSetDensity capacity fixed by the first choices; a re-planned path was longer
    (187, "centralized"),  # a turn flown at v_min: the sampled chord is shorter than the arc (verifier floor)
]


@pytest.mark.parametrize("seed, method", REGRESSIONS, ids=[f"{m}-{seed}" for seed, m in REGRESSIONS])
def test_regressions(seed, method):
    o = safety.run_case(seed, method)
    assert o.kind in ("solved", "infeasible"), o.detail


def test_arrived_low_priority_agent_is_avoided(monkeypatch):
    """Seed 52 with 0.1 s slabs: a1 and a2 arrive before the update at t = 2 s and hold their
    goals; a0, of higher priority, replans through a1's goal unless an agent that holds its goal
    ranks above every flying one (it did: separation 0.106 m of 0.2)."""
    from dataclasses import replace

    monkeypatch.setattr(safety, "options", lambda s, m, base=safety.options: replace(base(s, m), slab_count=200))
    o = safety.run_case(52, "decentralized")
    assert o.kind in ("solved", "infeasible"), o.detail


# Small 3D cities (``benchmarks/safety.py --kind city``): climb limits, later departures, hovering
# UAVs, unknown goals and landing orders; a few seeds here, ``--kind city --count 100`` runs the set.
CITY_SEEDS = (0, 4, 5, 10, 11)


@pytest.mark.parametrize("method", safety.METHODS)
def test_random_cities_solved_and_verified_or_infeasible_with_reason(method):
    outcomes = [safety.run_case(seed, method, safety.city_case(seed)) for seed in CITY_SEEDS]
    problems = _problems(outcomes)
    assert not problems, "\n".join(problems)
    assert any(o.kind == "solved" for o in outcomes)


# Found by ``--kind city --count 100`` (12-20): each must end solved and verified or infeasible
# with a reason
CITY_REGRESSIONS = [
    (6, "decentralized"),  # a fixed-wing (v_min > climb_max) ordered to land: its speeds were cut below v_min
    # and the speed-profile kernel raised; past that, it kept to its old path and "arrived" there
    (68, "decentralized"),  # a landing order after the UAV had arrived and left: the verifier's goal was NaN
]


@pytest.mark.parametrize("seed, method", CITY_REGRESSIONS, ids=[f"{m}-city-{seed}" for seed, m in CITY_REGRESSIONS])
def test_city_regressions(seed, method):
    o = safety.run_case(seed, method, safety.city_case(seed))
    assert o.kind in ("solved", "infeasible"), o.detail


# Planar crossings with hovering, unknown goals, landing orders, departures and leaving on arrival
# mixed in (``--kind mixed``); found by ``--kind mixed`` (12-20), each solved and verified now
MIXED_REGRESSIONS = [
    60,  # a planar landing order (the UAV stops where it is) and leaving on arrival: the verifier took
    # the UAV, which "arrived" at the order's time, for gone, and judged its old goal
    123,  # a planar landing order to a UAV holding at its goal: its arrival time became the order's,
    # leaving null rows between the two
]


@pytest.mark.parametrize("seed", MIXED_REGRESSIONS)
def test_mixed_regressions(seed):
    o = safety.run_case(seed, "decentralized", safety.mixed_case(seed))
    assert o.kind == "solved", o.detail


@pytest.mark.parametrize("method", safety.METHODS)
def test_random_mixed_crossings_solved_and_verified_or_infeasible_with_reason(method):
    outcomes = [safety.run_case(seed, method, safety.mixed_case(seed)) for seed in range(10)]
    problems = _problems(outcomes)
    assert not problems, "\n".join(problems)
    assert any(o.kind == "solved" for o in outcomes)
