"""Engines change where families are computed, not the plan: Ray workers (a local instance of 2
CPUs, each worker its own Taichi runtime) against this process, on a 3D scenario with obstacles."""
import json
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from taichi_porous import cli, engine, scenario
from taichi_porous.cli import _planner_options, run_plan
from taichi_porous.planning import decentralized, sequential

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def ray_engine():
    e = engine.engine_for("ray", num_cpus=2)
    yield e
    e.close()


@pytest.fixture(scope="module")
def city(scenarios_dir):
    return scenario.load(scenarios_dir / "city3d.toml")


def _same_plan(a, b):
    assert a.status == b.status and a.failures == b.failures
    for pa, pb in zip(a.agents, b.agents):
        assert pa.id == pb.id and pa.arrived_at == pb.arrived_at
        assert np.array_equal(np.isnan(pa.positions), np.isnan(pb.positions))
        np.testing.assert_allclose(pa.positions, pb.positions, atol=1e-6, equal_nan=True)


@pytest.mark.parametrize("round_update", ["sequential", "simultaneous"])
def test_ray_engine_gives_the_local_plan_decentralized(ray_engine, city, round_update):
    options = replace(_planner_options(32, None, 0.1), round_update=round_update)
    local = decentralized.plan(city, options)
    remote = decentralized.plan(city, options, engine=ray_engine)
    _same_plan(local.plan, remote.plan)
    # every solve ran on a worker or here, and the same number of them
    assert remote.plan.metrics["solver"]["solves"] == local.plan.metrics["solver"]["solves"]
    assert ray_engine.describe()["workers"] == 2


def test_ray_engine_gives_the_local_plan_sequential_and_reports_itself(ray_engine, city):
    options = _planner_options(32, None, 0.1)
    _same_plan(sequential.plan(city, options).plan, sequential.plan(city, options, engine=ray_engine).plan)
    plan, report, _ = run_plan(city, "decentralized", options, engine=ray_engine)
    assert report.ok and plan.status == "solved"
    assert plan.metrics["engine"]["name"] == "ray" and plan.metrics["engine"]["worker_seconds"]["fields"] > 0


def test_simultaneous_round_fields_do_not_depend_on_the_order_within_a_round(city):
    # Jacobi: each field of round r sees round r-1's sets only, so the families an engine may run in
    # parallel are the same whatever order they are computed in; the agent order (priority) stays
    options = replace(_planner_options(32, None, 0.1), round_update="simultaneous", rounds=2)

    class Reversed(engine.Local):
        def families(self, ctx, tasks, progress=None):
            return super().families(ctx, tasks[::-1], progress)[::-1]

    _same_plan(decentralized.plan(city, options).plan, decentralized.plan(city, options, engine=Reversed()).plan)


def test_default_engine_leaves_the_milp_alone(scenarios_dir, tmp_path):
    # the MILP has no per-agent work and takes no engine: the default (local) must not pass one
    out = tmp_path / "milp.json"
    r = CliRunner().invoke(cli.main, ["plan", str(scenarios_dir / "paper-fig6.toml"), "--method", "milp",
                                      "--out", str(out), "--quiet"])
    assert r.exit_code == 0, (r.output, repr(r.exception))
    assert "engine" not in json.loads(out.read_text())["metrics"]


def test_engine_options_are_checked_before_planning(scenarios_dir, tmp_path):
    path = str(scenarios_dir / "paper-fig6.toml")
    out = str(tmp_path / "p.json")
    for args, key in ((["--engine", "ray", "--method", "milp"], "--engine"), (["--workers", "2"], "--workers"),
                      (["--address", "auto"], "--address")):
        r = CliRunner().invoke(cli.main, ["plan", path, "--out", out, "--quiet", *args])
        assert r.exit_code == 2, r.output
        assert key in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "p.json").exists()
    # an absent head is refused at once (Ray itself retries for minutes)
    for address in ("127.0.0.1:1", "ray://127.0.0.1:1", "no-port"):
        r = CliRunner().invoke(cli.main, ["plan", path, "--out", out, "--quiet", "--engine", "ray", "--address", address])
        assert r.exit_code == 2 and "--address" in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "p.json").exists()
