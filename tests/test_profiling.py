"""profiling.profile / onboard on a small scenario: each runs in its own spawned process (the kernel
profiler is a ti.init option; onboard needs a one-thread runtime), so these tests also check that
results and errors cross the process boundary."""
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from taichi_porous import profiling, scenario
from taichi_porous.planning.field import FieldOptions
from taichi_porous.planning.single import PlannerOptions


def _small():
    doc = {
        "version": 1, "name": "profile-small", "separation": 0.3, "obstacle_clearance": 0.05, "time_step": 0.1,
        "domain": {"min": [-2.0, -2.0, 0.0], "max": [2.0, 2.0, 0.0], "cells": [32, 32, 1]},
        "agents": [  # three lanes west to east; the box sits in the middle one
            {"id": "a", "start": [-1.6, -1.5, 0.0], "goal": [1.6, -1.5, 0.0], "arrival_time": 7.0,
             "v_min": 0.5, "v_max": 1.0, "omega_max": 1.5},
            {"id": "b", "start": [-1.6, 0.0, 0.0], "goal": [1.6, 0.1, 0.0], "arrival_time": 7.0,
             "v_min": 0.5, "v_max": 1.0, "omega_max": 1.5},
            {"id": "c", "start": [-1.6, 1.5, 0.0], "goal": [1.6, 1.5, 0.0], "arrival_time": 7.0,
             "v_min": 0.5, "v_max": 1.0, "omega_max": 1.5},
        ],
        "obstacles": [{"kind": "box", "min": [-0.25, -0.25, 0.0], "max": [0.25, 0.25, 0.0]}],
    }
    return scenario.from_dict(doc)


OPTIONS = PlannerOptions(field=FieldOptions(seeds=16), slab_count=32)


@pytest.fixture(scope="module")
def prof():
    return profiling.profile(_small(), "decentralized", OPTIONS)


def test_profile_phases_cover_the_wall_time(prof):
    assert prof["wall_seconds"] > 0 and prof["first_run_seconds"] > 0
    assert prof["compile_seconds"] >= 0
    shares = [p["share"] for p in prof["phases"]]
    assert math.isclose(sum(shares), 1.0, rel_tol=1e-9)
    assert all(0 <= s <= 1 for s in shares)
    names = {p["name"] for p in prof["phases"]}
    assert {"fields", "candidates", "speed_profiles"} <= names
    # the phases (with "other") add up to the measured wall time
    assert math.isclose(sum(p["seconds"] for p in prof["phases"]), prof["wall_seconds"], rel_tol=1e-6)


def test_profile_reports_kernels(prof):
    ks = prof["kernels"]
    assert 1 <= len(ks) <= profiling.TOP_KERNELS
    assert any(k["calls"] > 0 for k in ks)
    assert all(k["seconds"] >= 0 and k["calls"] >= 1 for k in ks)
    assert [k["seconds"] for k in ks] == sorted((k["seconds"] for k in ks), reverse=True)
    assert 0 < sum(k["share"] for k in ks) <= 1 + 1e-9
    # kernel time is device time inside the planner's wall time
    assert 0 < prof["kernel_seconds"] <= prof["wall_seconds"]
    text = profiling.format_profile(prof)
    assert "fields" in text and ks[0]["name"][:40] in text


def test_onboard_replan_time_and_memory():
    d = profiling.onboard(_small(), "b", OPTIONS)
    assert d["agent"] == "b" and d["neighbours"] == 2 and d["threads"] == 1
    assert math.isfinite(d["wall_seconds"]) and 0 < d["wall_seconds"] < 60
    assert 0 < d["baseline_rss_bytes"] <= d["peak_rss_bytes"] < 4 * 2**30
    assert math.isclose(sum(p["share"] for p in d["phases"]), 1.0, rel_tol=1e-9)
    assert d["solved"], d["reason"]
    assert d["arrival_time"] <= 7.0 + 1e-9
    assert "onboard replan of b" in profiling.format_profile(d)


def test_onboard_replan_is_hard_over_the_planners_window():
    """As the decentralized planner's first epoch: clear of the others over the commit window and
    the next (2 s with 1 s updates), not the commit window alone."""
    with_updates = profiling.onboard(_small(), "b", replace(OPTIONS, update_interval=1.0))
    assert with_updates["solved"], with_updates["reason"]
    assert with_updates["hard_until_seconds"] == pytest.approx(2.0)


def test_onboard_unknown_agent_fails_before_spawning():
    with pytest.raises(KeyError):
        profiling.onboard(_small(), "nobody")


def test_profile_errors_come_back_as_runtime_errors():
    with pytest.raises(ValueError):
        profiling.profile(_small(), "no-such-method")


def test_bench_scale_rows_and_growth_exponent():
    """`bench scale`'s machinery on a small city: one spawned process per N, phases, peak memory
    and a finite growth exponent."""
    from taichi_porous.bench import plan as bench_plan

    city = dict(bench_plan.SCALE_CITY, cells=(32, 32, 8))
    r = bench_plan.run([2, 4], seed=1, update_interval=30.0, city=city)
    assert [row["agents"] for row in r["rows"]] == [2, 4] and r["grid"] == [32, 32, 8]
    for row in r["rows"]:
        assert row["status"] in ("solved", "infeasible") and row["wall_seconds"] > 0
        assert row["peak_rss_mb"] > 50 and row["phases"]["fields"] > 0
        assert row["verified"] == (row["status"] == "solved")
        assert row["arrived"] + row["grounded"] + row["unfinished"] == row["agents"]
    assert np.isfinite(r["growth_exponent"])
    assert json.loads(json.dumps(r)) == r  # what `--json` prints (numpy integers made it crash)


def test_bench_fleets_above_the_reference_keep_departure_rate_and_slab_length_and_errors_are_rows():
    """Past the city's reference fleet the departure window grows with N and the slabs keep the
    reference length; a fleet that cannot be placed comes back as an error row, not a crash."""
    from taichi_porous.bench import plan as bench_plan

    assert bench_plan.city_for(3, dict(bench_plan.SCALE_CITY, slab_seconds=2.5))[1] == 2.5  # given: at every N
    city = dict(bench_plan.SCALE_CITY, cells=(32, 32, 8), reference=(1, 6.0))
    assert bench_plan.city_for(1, city)[0]["departure_window"] == 120.0 and bench_plan.city_for(1, city)[1] is None
    assert bench_plan.city_for(3, city) == ({**bench_plan.city_for(1, city)[0], "departure_window": 360.0}, 6.0)
    r = bench_plan.run([3], seed=1, city=city)
    row = r["rows"][0]
    assert row["status"] in ("solved", "infeasible") and row["departure_window"] == 360.0
    assert row["slab_seconds"] <= 6.0 and row["slabs"] > 64
    cramped = dict(city, size=(150.0, 150.0, 120.0), towers=0, departure_window=0.0, reference=None)
    row = bench_plan.run([40], seed=1, city=cramped)["rows"][0]
    assert row["status"] == "error" and "cannot place 40 agents" in row["failures"][0]


def test_bench_plan_engines_and_repeats_report_ratio_and_first_call():
    """Two engines on one small city: a row per (N, engine), the wall ratio, and with repeats the
    first plan's wall time apart; the same scenario gives the same outcome on both engines."""
    pytest.importorskip("ray")
    from taichi_porous.bench import plan as bench_plan

    city = dict(bench_plan.SCALE_CITY, cells=(32, 32, 8))
    r = bench_plan.run([3], seed=2, update_interval=30.0, city=city, engines=("local", "ray"), repeats=2)
    local, remote = r["rows"]
    assert (local["engine"], remote["engine"]) == ("local", "ray") and remote["engine_start_seconds"] > 0
    assert (local["status"], local["arrived"]) == (remote["status"], remote["arrived"])
    assert all(row["first_wall_seconds"] > 0 for row in r["rows"])
    assert r["wall_ratio"]["ray/local"]["3"] == pytest.approx(remote["wall_seconds"] / local["wall_seconds"])


def test_gpu_script_reports_each_arch_and_an_unavailable_one_as_a_row():
    from taichi_porous.bench import gpu

    r = gpu.run(arches=("cpu", "no-such-arch"), n=16, seeds=64, agents=0)
    cpu, bad = r["rows"]
    assert cpu["solve_iterations"] > 0 and cpu["trace_steps_per_second"] > 0 and cpu["solve_seconds"] > 0
    assert "error" in bad and "no-such-arch" in bad["error"]
    assert "MGPCG 16^3 s" in gpu._table(r)


def test_json_outputs_take_numpy_values_and_profile_json_parses():
    """Every ``--json`` goes through ``cli._json``: numpy scalars and arrays come out as plain JSON
    values (not strings, not a crash); ``profile --onboard --json`` parses whole."""
    from click.testing import CliRunner

    from taichi_porous import cli

    doc = {"n": np.int64(3), "x": np.float32(0.5), "ok": np.bool_(True), "v": np.arange(3)}
    assert json.loads(cli._json(doc)) == {"n": 3, "x": 0.5, "ok": True, "v": [0, 1, 2]}
    with pytest.raises(TypeError):
        cli._json({"s": {1, 2}})
    r = CliRunner().invoke(cli.main, ["profile", "scenarios/paper-fig11.toml", "--onboard", "green", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["mode"] == "onboard" and out["agent"] == "green" and out["wall_seconds"] > 0


def test_a_phase_inside_another_counts_once():
    """The planners time a phase inside another (a speed profile inside aggregation): the outer
    phase excludes the inner one's time, so the phases never add up to more than the wall time."""
    import time

    from taichi_porous.runtime import Timer

    timer = Timer()
    t0 = time.perf_counter()
    with timer.phase("outer"):
        time.sleep(0.02)
        with timer.phase("inner"):
            time.sleep(0.03)
        with timer.phase("outer"):  # the same name again inside itself
            time.sleep(0.01)
    wall = time.perf_counter() - t0
    assert timer.seconds["inner"] >= 0.03
    assert 0.03 <= timer.seconds["outer"] <= wall - timer.seconds["inner"]
    assert sum(timer.seconds.values()) <= wall
