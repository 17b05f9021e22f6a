"""Engines change where families are computed, not the plan: worker processes (``processes``, 2
workers) and Ray (a local instance of 2 CPUs), each worker its own Taichi runtime of one thread,
against this process, on a 3D scenario with obstacles."""
import json
from dataclasses import replace

import pytest
from click.testing import CliRunner

from taichi_porous import cli, engine
from conftest import assert_same_plan
from taichi_porous.cli import _planner_options, run_plan
from taichi_porous.planning import decentralized, sequential


@pytest.fixture(scope="module", params=["processes", "ray"])
def remote(request):
    if request.param == "ray":
        pytest.importorskip("ray")
        e = engine.engine_for("ray", num_cpus=2)
    else:
        e = engine.engine_for("processes", workers=2)
    yield e
    e.close()


@pytest.mark.parametrize("round_update, warm_start", [("sequential", False), ("simultaneous", False),
                                                      ("simultaneous", True)])
def test_an_engine_gives_the_local_plan_decentralized(remote, city3d, round_update, warm_start):
    """With warm starts on, they travel with every task of a simultaneous round and come back."""
    options = replace(_planner_options(32, None, 0.1), round_update=round_update, warm_start=warm_start)
    local = decentralized.plan(city3d, options)
    far = decentralized.plan(city3d, options, engine=remote)
    assert_same_plan(local.plan, far.plan)
    # every solve ran on a worker or here, and the same number of them
    assert far.plan.metrics["solver"]["solves"] == local.plan.metrics["solver"]["solves"]
    assert remote.describe()["workers"] == 2


def test_an_engine_gives_the_local_plan_sequential_and_reports_itself(remote, city3d):
    options = _planner_options(32, None, 0.1)
    assert_same_plan(sequential.plan(city3d, options).plan, sequential.plan(city3d, options, engine=remote).plan)
    plan, report, _ = run_plan(city3d, "decentralized", options, engine=remote)
    assert report.ok and plan.status == "solved"
    metrics = plan.metrics["engine"]
    assert metrics["name"] == remote.name and metrics["threads_per_worker"] == 1
    assert metrics["worker_seconds"]["fields"] > 0
    assert 0 < metrics["worker_peak_rss_mb"] < 4096  # each worker reports its own peak


def test_simultaneous_round_fields_do_not_depend_on_the_order_within_a_round(city3d):
    # Jacobi: each field of round r sees round r-1's sets only, so the families an engine may run in
    # parallel are the same whatever order they are computed in; the agent order (priority) stays
    options = replace(_planner_options(32, None, 0.1), round_update="simultaneous", rounds=2)

    class Reversed(engine.Local):
        def families(self, ctx, tasks, progress=None):
            return super().families(ctx, tasks[::-1], progress)[::-1]

    assert_same_plan(decentralized.plan(city3d, options).plan, decentralized.plan(city3d, options, engine=Reversed()).plan)


def test_kernels_use_strict_floating_point():
    """The driver and every worker initialise Taichi through ``runtime.init``, which turns fast
    math off: a family must not depend on how a host CPU may fuse, reorder or approximate the
    arithmetic (every UAV recomputes the others' families)."""
    import taichi as ti
    from taichi_porous import runtime

    runtime.ensure()
    assert ti.lang.impl.current_cfg().fast_math is False


def test_default_engine_leaves_the_milp_alone(scenarios_dir, tmp_path):
    # the MILP has no per-agent work and takes no engine: the default (local) must not pass one
    out = tmp_path / "milp.json"
    r = CliRunner().invoke(cli.main, ["plan", str(scenarios_dir / "paper-fig6.toml"), "--method", "milp",
                                      "--out", str(out), "--quiet"])
    assert r.exit_code == 0, (r.output, repr(r.exception))
    assert "engine" not in json.loads(out.read_text())["metrics"]


def test_engine_options_are_checked_before_planning(scenarios_dir, tmp_path):
    pytest.importorskip("ray")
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
