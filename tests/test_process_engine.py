"""The processes engine beyond what every engine guarantees (``test_engine.py``): a lost worker is
one clear exception, errors cross processes whole, the CLI runs it and checks its options, and a
script that uses it needs no ``__main__`` guard."""
import json
import pickle
import subprocess
import sys
import textwrap

import pytest
from click.testing import CliRunner

from taichi_porous import cli
from taichi_porous.cli import _planner_options
from taichi_porous.errors import SolverError
from taichi_porous.planning import decentralized
from taichi_porous.process_engine import ProcessEngine, WorkerLost


def test_a_worker_that_dies_is_one_clear_error_and_the_engine_starts_again(city3d):
    e = ProcessEngine(workers=1)
    try:
        e.start()
        e._procs[0].kill()
        with pytest.raises(WorkerLost, match="exit code"):
            decentralized.plan(city3d, _planner_options(32, None, 0.1), engine=e)
        assert e._procs == []  # closed: nothing left running
        # the next plan spawns a new worker
        assert decentralized.plan(city3d, _planner_options(32, None, 0.1), engine=e).plan.status == "solved"
    finally:
        e.close()


def test_a_lone_task_runs_in_the_driver_with_the_local_result(city3d):
    """A call with one task (a sequential round's steered field) gains nothing from a worker: it
    runs in the driver, starts no worker and gives what ``Local`` gives."""
    import numpy as np

    from taichi_porous.engine import FamilyTask, Local
    from taichi_porous.planning.single import AgentState, Context

    options = _planner_options(32, None, 0.1)
    a = city3d.agents[0]
    tasks = lambda: [FamilyTask(a, AgentState(np.asarray(a.start, float), 0.0))]
    e = ProcessEngine(workers=1)
    try:
        (shared, own), = e.families(Context.build(city3d, options), tasks())
        assert e._procs == []
    finally:
        e.close()
    (shared_local, _), = Local().families(Context.build(city3d, options), tasks())
    assert shared.size > 0 and np.array_equal(shared.vertices, shared_local.vertices)


def test_solver_errors_cross_processes_with_their_history():
    err = pickle.loads(pickle.dumps(SolverError("mg diverged", [1.0, 2.0e4])))
    assert isinstance(err, SolverError) and str(err) == "mg diverged" and err.residual_history == [1.0, 2.0e4]


def test_cli_plan_with_processes_and_its_option_checks(scenarios_dir, tmp_path):
    path = str(scenarios_dir / "paper-fig6.toml")
    out = tmp_path / "p.json"
    r = CliRunner().invoke(cli.main, ["plan", path, "--out", str(out), "--quiet", "--engine", "processes",
                                      "--workers", "2", "--update-interval", "1"])
    assert r.exit_code == 0, (r.output, repr(r.exception))
    assert json.loads(out.read_text())["metrics"]["engine"]["workers"] == 2
    r = CliRunner().invoke(cli.main, ["plan", path, "--out", str(tmp_path / "q.json"), "--quiet", "--engine",
                                      "processes", "--address", "auto"])
    assert r.exit_code == 2 and "--address" in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "q.json").exists()


def test_a_script_without_a_main_guard_can_use_the_engine(scenarios_dir, tmp_path):
    # multiprocessing's spawn would re-run this script in each worker (and refuse to start); the
    # workers are ``python -m taichi_porous.process_engine``
    script = tmp_path / "unguarded.py"
    script.write_text(textwrap.dedent(f"""
        from taichi_porous import engine, scenario
        from taichi_porous.cli import _planner_options
        from taichi_porous.planning import sequential
        e = engine.engine_for("processes", workers=1)
        s = scenario.load({str(scenarios_dir / "paper-fig6.toml")!r})
        print("status", sequential.plan(s, _planner_options(32, None, 0.1), engine=e).plan.status)
        e.close()
    """))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.count("status solved") == 1  # printed once: the script ran once
