"""Robustness of ``taichi-porous plan``: nothing lost on interrupt or kill, the same answer twice,
no code from input, infeasibility answered with a reason, and a memory guard before allocation.

Subprocess tests run ``python -m taichi_porous.cli`` as a user would; the rest use click's runner
in this process (one Taichi runtime, see conftest.py).
"""
from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from taichi_porous import cli, resources, scenario, verify
from taichi_porous.bench.scenarios import random_planar
from taichi_porous.errors import InputError
from taichi_porous.io import plan as plan_io
from taichi_porous.io.atomic import atomic_path
from taichi_porous.planning.single import PlannerOptions

REPO = Path(__file__).resolve().parents[1]
PLAN = [sys.executable, "-m", "taichi_porous.cli", "plan"]


# ----------------------------------------------------------------------------- scenario helpers
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(int(v))
    if isinstance(v, float):
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {type(v).__name__}")


def toml_text(doc: dict) -> str:
    """TOML of a scenario dict (scalars, lists, one level of tables and arrays of tables)."""
    def is_tables(v):
        return isinstance(v, list) and v and all(isinstance(t, dict) for t in v)

    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict) and not is_tables(v)]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines += [f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
        elif is_tables(v):
            for t in v:
                lines += [f"[[{k}]]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in t.items()]
    return "\n".join(lines) + "\n"


def write_scenario(folder: Path, doc: dict, name: str = "s.toml") -> Path:
    path = folder / name
    path.write_text(toml_text(doc))
    return path


def agent(aid, start, goal, deadline=20.0, v_min=0.5):
    return {"id": aid, "start": [*start, 0.0], "goal": [*goal, 0.0], "v_min": v_min, "v_max": 1.0,
            "omega_max": 1.0, "arrival_time": deadline}


def planar(agents, boxes=(), cells=64, name="robustness"):
    """4 m square planar scenario, d_c 0.2 m, clearance 0.05 m; boxes as ((x0, y0), (x1, y1))."""
    return {"version": 1, "name": name, "separation": 0.2, "obstacle_clearance": 0.05, "time_step": 0.1,
            "domain": {"min": [-2.0, -2.0, 0.0], "max": [2.0, 2.0, 0.0], "cells": [cells, cells, 1]},
            "agents": list(agents),
            "obstacles": [{"kind": "box", "min": [*lo, 0.0], "max": [*hi, 0.0]} for lo, hi in boxes]}


def invoke(*args):
    """The CLI in this process: click's result (exit_code, stdout, stderr)."""
    return CliRunner().invoke(cli.main, [str(a) for a in args])


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def assert_valid_plan(path: Path, scn) -> dict:
    """A complete plan file: JSON, the schema, one row per time for every agent of ``scn``."""
    doc = json.loads(path.read_text())
    assert doc["schema"] == plan_io.SCHEMA
    assert [a["id"] for a in doc["agents"]] == [a.id for a in scn.agents]
    assert all(len(a["positions"]) == len(doc["time"]) for a in doc["agents"])
    plan_io.read(path)  # and the reader accepts it
    return doc


def temporaries(path: Path) -> list[Path]:
    """Temporary files of an atomic write of ``path`` (io/atomic.py: ``.NAME.*.part``)."""
    return sorted(path.parent.glob(f".{path.name}.*.part"))


# ----------------------------------------------------------------------------- nothing lost
SLOW = random_planar(4, seed=3, cells=(160, 160, 1))  # ~10-15 s with updates every 2 s


@pytest.fixture(scope="module")
def previous_plan(tmp_path_factory):
    """A complete plan file (of a small solved scenario), the 'previous' output a run may replace."""
    folder = tmp_path_factory.mktemp("previous")
    s = scenario.from_dict(random_planar(2, seed=1, cells=(32, 32, 1)), folder / "small.toml")
    p, _, _ = cli.run_plan(s, "sequential", cli._planner_options(16, None, 0.1))
    path = folder / "plan.json"
    plan_io.write(p, path)
    return path.read_bytes()


def _start_and_wait(tmp_path, previous: bytes, ready: str, extra=(), session=False):
    """Start a slow plan (``extra`` arguments; ``session``: in a process group of its own, as a
    terminal's foreground job) over a previous plan file; return (proc, out path, scenario, stderr
    lines) once a progress line starting with ``ready`` is on stderr (planning is under way)."""
    src = write_scenario(tmp_path, SLOW)
    out = tmp_path / "plan.json"
    out.write_bytes(previous)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # SIGINT back to its default in the child: a test run started in the background of a script
    # inherits it ignored (POSIX), and the plan would never see the Ctrl-C these tests send
    proc = subprocess.Popen([*PLAN, str(src), "--update-interval", "2", "--out", str(out), *extra], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=session,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    seen = []
    deadline = time.monotonic() + 120
    for line in proc.stderr:
        seen.append(line)
        if line.startswith(ready) or time.monotonic() > deadline:
            break
    started = any(line.startswith(ready) for line in seen)
    if not started or proc.poll() is not None:
        proc.kill()
        proc.communicate()
        pytest.fail(f"the plan ended before it could be interrupted: {''.join(seen)[-2000:]}")
    return proc, out, scenario.load(src), seen


def _intact(out: Path, previous: bytes, scn) -> None:
    """The previous file byte for byte, or a complete valid new plan."""
    data = out.read_bytes()
    if data != previous:
        assert_valid_plan(out, scn)


def test_sigint_keeps_previous_plan_one_line_exit_130(tmp_path, previous_plan):
    """Ctrl-C mid-run: exit 130, one ``error:`` line and no traceback; the previous plan file is
    untouched and no temporary file is left beside it."""
    proc, out, scn, seen = _start_and_wait(tmp_path, previous_plan, "epoch 1/")
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr
    errors = error_lines(stderr)
    assert len(errors) == 1 and "interrupt" in errors[0], stderr[-2000:]
    assert stderr.rstrip().splitlines()[-1] == errors[0]
    _intact(out, previous_plan, scn)
    assert out.read_bytes() == previous_plan  # interrupted before the end: nothing new was written
    assert temporaries(out) == []


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_ctrl_c_with_worker_processes_stops_them_all(tmp_path, previous_plan):
    """Ctrl-C at a terminal signals the foreground group, here the driver alone (each worker has a
    session of its own): the driver stops its workers. Exit 130, one line, the previous file kept,
    and no worker left."""
    proc, out, scn, seen = _start_and_wait(tmp_path, previous_plan, "epoch 1/",
                                           ("--engine", "processes", "--workers", "2"), session=True)
    workers = _children(proc.pid)
    assert len(workers) == 2
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-2000:]
    errors = error_lines(stderr)
    assert len(errors) == 1 and "interrupt" in errors[0] and "Traceback" not in stderr, stderr[-2000:]
    assert out.read_bytes() == previous_plan and temporaries(out) == []
    for pid in workers:  # the driver waited for them (so none is even a zombie)
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


class _InterruptedLookup:
    """An attribute whose lookup is interrupted by Ctrl-C (the signal is handled inside it)."""

    @property
    def _is_taichi_class(self):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)  # the handler raises here
        return True


def test_ctrl_c_that_taichi_swallows_still_stops_the_run_and_keeps_the_previous_file(tmp_path):
    """Taichi's compiler swallows a KeyboardInterrupt raised inside its bare ``except: pass``
    blocks (``is_taichi_class``, called for every expression it compiles); the CLI's handler records
    the signal, so the next progress step raises again and no output replaces its file."""
    from taichi.lang import util as ti_util

    from taichi_porous import interrupt

    previous = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    interrupt.install()
    try:
        assert ti_util.is_taichi_class(_InterruptedLookup()) is False  # swallowed by Taichi
        out = tmp_path / "plan.json"
        out.write_text("previous")
        with pytest.raises(KeyboardInterrupt):
            with atomic_path(out) as tmp:
                tmp.write_text("new")
        assert out.read_text() == "previous" and temporaries(out) == []
        s = scenario.from_dict(random_planar(2, seed=1, cells=(32, 32, 1)))
        with pytest.raises(KeyboardInterrupt):
            cli.run_plan(s, "sequential", cli._planner_options(16, None, 0.1))
    finally:
        interrupt.reset()
        signal.signal(signal.SIGINT, previous)


def test_sigkill_keeps_previous_plan(tmp_path, previous_plan):
    """SIGKILL mid-run (no handler runs): the plan file is the previous one or a complete new one.
    Killed during planning, before any write started, no temporary file exists either."""
    proc, out, scn, _ = _start_and_wait(tmp_path, previous_plan, "epoch 2/")
    proc.kill()
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    _intact(out, previous_plan, scn)
    assert temporaries(out) == []


_KILL_WHILE_WRITING = textwrap.dedent("""
    import os, signal, sys
    from taichi_porous.io.atomic import atomic_path
    with atomic_path(sys.argv[1]) as tmp:
        with open(tmp, "w") as f:
            f.write('{"schema": "taichi-porous/plan@1", "agents": [')  # half a plan ...
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)  # ... and the process dies mid-write
""")


def test_sigkill_during_write_leaves_previous_plan_and_a_stale_temporary(tmp_path, previous_plan):
    """SIGKILL while the output is being written: the plan file is still the previous one byte for
    byte; the half-written ``.plan.json.*.part`` beside it stays (no handler can run), which is the
    documented leftover of a kill: harmless, ignored by readers, safe to delete."""
    out = tmp_path / "plan.json"
    out.write_bytes(previous_plan)
    proc = subprocess.run([sys.executable, "-c", _KILL_WHILE_WRITING, str(out)], capture_output=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert out.read_bytes() == previous_plan
    stale = temporaries(out)
    assert len(stale) == 1 and stale[0].read_text().startswith('{"schema"')


def test_exception_during_write_removes_temporary(tmp_path, previous_plan):
    """An error (or KeyboardInterrupt) inside the write: previous file intact, no temporary left."""
    out = tmp_path / "plan.json"
    out.write_bytes(previous_plan)
    for exc in (RuntimeError("disk on fire"), KeyboardInterrupt()):
        with pytest.raises(type(exc)):
            with atomic_path(out) as tmp:
                tmp.write_text("{")
                raise exc
        assert out.read_bytes() == previous_plan
        assert temporaries(out) == []


# ----------------------------------------------------------------------------- same answer twice
_DETERMINISM = textwrap.dedent("""
    import sys
    from click.testing import CliRunner
    from taichi_porous import cli
    src, folder = sys.argv[1], sys.argv[2]
    for name, extra in (("dec", []), ("dec-updates", ["--update-interval", "2"]),
                        ("seq", ["--method", "sequential"])):
        r = CliRunner().invoke(cli.main, ["plan", src, "--out", f"{folder}/{name}.json", "--quiet", *extra])
        assert r.exit_code in (0, 3), (name, r.exit_code, r.output, r.exception)
""")


def test_same_answer_twice_in_separate_processes(tmp_path):
    """The same scenario and options in two processes (different hash seeds, run side by side):
    identical time base and identical positions, bit for bit, for decentralized (with and without
    information updates) and sequential."""
    src = write_scenario(tmp_path, random_planar(3, seed=1, cells=(64, 64, 1)))
    procs = []
    for run in ("a", "b"):
        (tmp_path / run).mkdir()
        env = dict(os.environ, PYTHONHASHSEED={"a": "1", "b": "2"}[run])
        procs.append(subprocess.Popen([sys.executable, "-c", _DETERMINISM, str(src), str(tmp_path / run)],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env))
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-3000:]
    for name in ("dec", "dec-updates", "seq"):
        a, b = (json.loads((tmp_path / run / f"{name}.json").read_text()) for run in ("a", "b"))
        assert a["time"] == b["time"], name
        assert [x["id"] for x in a["agents"]] == [x["id"] for x in b["agents"]]
        for x, y in zip(a["agents"], b["agents"]):
            assert x["positions"] == y["positions"], f"{name}: {x['id']} differs between runs"
            assert x["arrived_at"] == y["arrived_at"]
        assert (a["status"], a["failures"]) == (b["status"], b["failures"]), name
    # not a vacuous comparison: the decentralized plans move their agents
    dec = json.loads((tmp_path / "a" / "dec.json").read_text())
    assert dec["status"] == "solved" and all(x["length"] > 0 for x in dec["agents"])


@pytest.mark.parametrize("args, key", [
    (["plan", "scenarios/paper-fig6.toml", "--out", "x.json", "--rounds", "0"], "'--rounds': 0"),
    (["plan", "scenarios/paper-fig6.toml", "--out", "x.json", "--steer-when", "always"], "'--steer-when': 'always'"),
    (["bench", "scale", "--rounds", "abc"], "'--rounds': 'abc'"),
    (["bench", "solve", "--fused-n", "-1"], "'--fused-n': -1"),
    (["plan", "scenarios/paper-fig6.toml", "--no-such-flag"], "'--no-such-flag'"),
    (["plan", "scenarios/paper-fig6.toml", "--out", "x.json", "--update-interval", "1", "--yield-to", "all",
      "--round-update", "priority"], "--round-update = 'priority'"),
    (["plan"], "'SCENARIO'"),
    (["no-such-command"], "'no-such-command'"),
])
def test_a_bad_command_line_is_one_line_and_exit_2(args, key, tmp_path, monkeypatch):
    """click's own checks (ranges, types, unknown options, missing arguments) print its usage and a
    hint before the error; the CLI makes them one line naming the option and the value."""
    monkeypatch.chdir(REPO)
    r = invoke(*[str(tmp_path / a) if a == "x.json" else a for a in args])
    assert r.exit_code == 2, (r.output, r.exception)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: <command line>: ") and key in lines[0], r.stderr
    assert "Traceback" not in r.output and not (tmp_path / "x.json").exists()


# ----------------------------------------------------------------------------- no code from input
def test_mesh_path_outside_the_scenario_folder_is_refused(tmp_path):
    """A mesh path that escapes the scenario's folder (by ``..`` or by a symlink) is bad input:
    exit 2, one line naming the key, before anything is planned or written."""
    outside = tmp_path / "outside.obj"
    outside.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    folder = tmp_path / "scenario"
    folder.mkdir()
    (folder / "link.obj").symlink_to(outside)
    for raw in ("../outside.obj", "link.obj", str(outside)):
        doc = planar([agent("a", (-1.5, 0.0), (1.5, 0.0))])
        doc["obstacles"] = [{"kind": "mesh", "path": raw}]
        src = write_scenario(folder, doc)
        out = folder / "plan.json"
        r = invoke("plan", src, "--out", out, "--quiet")
        assert r.exit_code == 2, (raw, r.output, r.exception)
        errors = error_lines(r.stderr)
        assert len(errors) == 1 and "obstacles[0].path" in errors[0], r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
        assert not out.exists()


def test_code_like_strings_are_just_names(tmp_path):
    """Strings that look like code or shell are names: nothing runs, they come back verbatim."""
    marker = tmp_path / "pwned"
    name = f"__import__('os').system('touch {marker}')"
    aid = f"$(touch {marker}); `touch {marker}` {{0.__class__}} %s"
    doc = planar([agent(aid, (-1.5, 0.5), (1.5, 0.5)), agent("eval('1')", (-1.5, -0.5), (1.5, -0.5))],
                 cells=32, name=name)
    src = write_scenario(tmp_path, doc)
    r = invoke("check", src)
    assert r.exit_code == 0, r.output
    out = tmp_path / "plan.json"
    r = invoke("plan", src, "--method", "sequential", "--out", out, "--quiet")
    assert r.exit_code in (0, 3), (r.output, r.exception)
    assert not marker.exists()
    plan = json.loads(out.read_text())
    assert plan["scenario"] == name
    assert [a["id"] for a in plan["agents"]] == [aid, "eval('1')"]
    assert name in r.stdout


# ----------------------------------------------------------------------------- infeasibility answers
# a 0.28 m slot between two walls: minus the 0.05 m clearance on both sides, 0.18 m of room for the
# centres, less than the 0.2 m separation: one agent passes, two cannot pass each other
CORRIDOR = (((-1.0, 0.14), (1.0, 2.0)), ((-1.0, -2.0), (1.0, -0.14)))
CASES = {
    # (a) 3 m in 2 s at v_max = 1 m/s
    "deadline": planar([agent("late", (-1.5, 0.0), (1.5, 0.0), deadline=2.0)]),
    # (b) start inside a box
    "start_in_solid": planar([agent("buried", (-1.0, 0.0), (1.5, 0.0))], [((-1.3, -0.3), (-0.7, 0.3))]),
    # (c) goal walled in on four sides
    "goal_walled_in": planar([agent("shut", (-1.5, 0.0), (1.0, 0.0))],
                             [((0.6, -0.6), (1.4, -0.4)), ((0.6, 0.4), (1.4, 0.6)),
                              ((0.4, -0.6), (0.6, 0.6)), ((1.4, -0.6), (1.6, 0.6))]),
    # (d) head-on swap through a slot narrower than the separation allows, v_min > 0 (no waiting)
    "swap_in_corridor": planar([agent("east", (-1.6, 0.0), (1.6, 0.0)), agent("west", (1.6, 0.0), (-1.6, 0.0))],
                               CORRIDOR, cells=128),
}
CULPRIT = {"deadline": "late", "start_in_solid": "buried", "goal_walled_in": "shut"}


def _infeasible(tmp_path, case: str, method: str) -> dict:
    src = write_scenario(tmp_path, CASES[case], f"{case}.toml")
    out = tmp_path / f"{case}-{method}.json"
    r = invoke("plan", src, "--method", method, "--out", out, "--quiet")
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code == 3, (r.exit_code, r.output)
    assert "Traceback" not in r.output
    doc = assert_valid_plan(out, scenario.load(src))
    assert doc["status"] == "infeasible"
    assert doc["failures"] and all(f.get("reason", "").strip() for f in doc["failures"]), doc["failures"]
    return doc


@pytest.mark.parametrize("method", ["decentralized", "sequential", "centralized"])
@pytest.mark.parametrize("case", ["deadline", "start_in_solid", "goal_walled_in"])
def test_single_agent_infeasible_exit_3_with_reason(tmp_path, case, method):
    """(a) deadline shorter than the straight flight at v_max, (b) start inside a solid box, (c) goal
    walled in: exit 3, the plan written with status infeasible and a failure naming the agent."""
    doc = _infeasible(tmp_path, case, method)
    assert CULPRIT[case] in {f["agent"] for f in doc["failures"]}


def test_mutual_cover_exit_3_reason_covered(tmp_path):
    """(d) Two agents swapping ends through a slot too narrow to pass each other, neither able to
    wait (v_min > 0): each alone is solved; together their prediction sets cover each other (paper
    Theorem 2): exit 3, the reason says 'covered'."""
    for i, a in enumerate(CASES["swap_in_corridor"]["agents"]):  # either alone gets through
        alone = write_scenario(tmp_path, {**CASES["swap_in_corridor"], "agents": [a]}, f"alone{i}.toml")
        r = invoke("plan", alone, "--out", tmp_path / f"alone{i}.json", "--quiet")
        assert r.exit_code == 0, (a["id"], r.output)
    doc = _infeasible(tmp_path, "swap_in_corridor", "decentralized")
    covered = [f for f in doc["failures"] if "covered" in f["reason"]]
    assert covered and {f["agent"] for f in covered} <= {"east", "west"}, doc["failures"]


REASON = {
    "deadline": r"deadline|arrival_time|v_max",
    "start_in_solid": r"start.*(solid|obstacle|clearance)|(solid|obstacle|clearance).*start",
    "goal_walled_in": r"goal.*(solid|obstacle|enclosed|unreachable|walled)|(enclosed|unreachable|walled).*goal",
}


@pytest.mark.parametrize("case", sorted(REASON))
@pytest.mark.parametrize("method", ["decentralized", "sequential", "centralized"])
def test_single_agent_reason_names_the_failed_condition(tmp_path, case, method):
    """The reason tells the three apart: the deadline (L > v_max (T - t0), Theorem 2), a start in
    solid, a goal that no path reaches."""
    doc = _infeasible(tmp_path, case, method)
    reason = next(f["reason"] for f in doc["failures"] if f["agent"] == CULPRIT[case])
    assert re.search(REASON[case], reason, re.IGNORECASE), reason


# ----------------------------------------------------------------------------- memory guard
def test_parse_size():
    assert resources.parse_size("8G") == 8 * 2**30
    assert resources.parse_size("8GiB") == 8 * 2**30
    assert resources.parse_size("512m") == 512 * 2**20
    assert resources.parse_size("1.5G") == int(1.5 * 2**30)
    assert resources.parse_size("8GB") == 8 * 10**9
    assert resources.parse_size("4096") == 4096
    assert resources.parse_size(" 2 T ") == 2 * 2**40
    for bad in ("", "G", "-1G", "8X", "1e3", "0", "nanG", "8 iB"):
        with pytest.raises(InputError) as e:
            resources.parse_size(bad)
        assert e.value.key == "--max-memory"


def test_estimate_components_and_scaling():
    """The components add up; the grid-bound parts grow with the cell count, the occupancy with the
    number of slabs, the verification with the samples; nothing is allocated to compute it."""
    small = scenario.from_dict(random_planar(3, seed=1, cells=(64, 64, 1)))
    big = scenario.from_dict(random_planar(3, seed=1, cells=(256, 256, 1)))
    opts = PlannerOptions()
    e1, e2 = resources.estimate(small, opts), resources.estimate(big, opts)
    parts = ("kernels", "grid_fields", "solver", "occupancy", "streamlines", "families", "verification")
    assert e1["total"] == sum(e1[k] for k in parts)
    for k in ("grid_fields", "solver", "occupancy"):
        assert 12 < e2[k] / e1[k] < 20  # 16x the cells
    more_slabs = resources.estimate(big, PlannerOptions(slab_count=128))
    assert 1.8 < more_slabs["occupancy"] / e2["occupancy"] < 2.2
    seq = resources.estimate(big, PlannerOptions(slab_count=64), method="sequential")
    assert seq["occupancy"] < e2["occupancy"]  # no host copies of the count grid
    # by default the trajectory-based planners take one slab per time step while the grid is small
    assert resources.estimate(big, opts, method="sequential")["occupancy"] > 2 * seq["occupancy"]
    f64 = resources.estimate(big, opts, precision="f64")
    assert f64["solver"] > e2["solver"]


_MEASURE = textwrap.dedent("""
    import json
    from taichi_porous import cli, resources, runtime, scenario
    from taichi_porous.bench.scenarios import random_city
    import taichi_porous.planning.sequential, taichi_porous.verify  # code is not the plan's memory
    runtime.init("cpu")
    options = cli._planner_options(64, None, 0.1)
    s = scenario.from_dict(random_city(3, seed=1, cells=(64, 64, 16), towers=6))
    est = resources.estimate(s, options, method="sequential")
    with open("/proc/self/statm") as f:
        before = int(f.read().split()[1]) * 4096  # resident now: imports + runtime
    cli.run_plan(s, "sequential", options)
    peak = resources.peak_rss_bytes()  # VmHWM: ru_maxrss would carry the pytest parent's size
    print(json.dumps({"estimate": est, "growth": peak - before}))
""")


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="needs Linux /proc for the resident size")
def test_estimate_within_factor_two_of_measured_peak(tmp_path):
    """A real 3D plan (64 x 64 x 16 cells, 3 agents) in a fresh process: the estimate made before
    planning is within a factor of 2 of the peak RSS growth the plan causes. A first identical run
    fills Taichi's offline cache: a cold cache compiles with LLVM, which peaks ~150 MiB higher once
    per installation (``resources.KERNEL_BYTES`` is the warm figure). The cache is the test's own, so
    what the rest of the suite compiled (and Taichi's LRU eviction of it) does not enter."""
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(tmp_path / "ticache"))
    for _ in ("fill the kernel cache", "measure"):
        proc = subprocess.run([sys.executable, "-c", _MEASURE], capture_output=True, text=True, timeout=300,
                              env=env)
        assert proc.returncode == 0, proc.stderr[-3000:]
    m = json.loads(proc.stdout.strip().splitlines()[-1])
    ratio = m["estimate"]["total"] / m["growth"]
    print(f"estimate {m['estimate']['total'] / 2**20:.1f} MiB, measured growth {m['growth'] / 2**20:.1f} MiB, "
          f"ratio {ratio:.2f}")
    assert 0.5 <= ratio <= 2.0, m


def test_absurd_grid_refused_before_allocation(tmp_path):
    """500^3 cells under a 1 GiB budget: InputError on domain.cells with a one-line message that
    says how many cells fit; raised from arithmetic alone (nothing allocated)."""
    doc = planar([agent("a", (-1.5, 0.0), (1.5, 0.0))])
    doc["domain"] = {"min": [-2.0, -2.0, 0.0], "max": [2.0, 2.0, 2.0], "cells": [500, 500, 500]}
    doc["agents"][0]["start"][2] = doc["agents"][0]["goal"][2] = 1.0
    src = write_scenario(tmp_path, doc)
    s = scenario.load(src)
    with open("/proc/self/statm") as f:
        before = int(f.read().split()[1])
    with pytest.raises(InputError) as e:
        resources.check(s, PlannerOptions(), resources.parse_size("1G"))
    with open("/proc/self/statm") as f:
        assert (int(f.read().split()[1]) - before) * 4096 < 64 * 2**20
    err = e.value
    assert err.key == "domain.cells" and err.value == [500, 500, 500] and Path(err.file) == src
    msg = str(err)
    assert "\n" not in msg and "memory budget of 1 GiB" in msg and "--max-memory" in msg
    fit = int(re.search(r"at most (\d+) cells", msg).group(1))
    assert 0 < fit < 500**3
    # the suggested size does fit
    n = math.floor(fit ** (1 / 3))
    doc["domain"]["cells"] = [n, n, n]
    resources.check(scenario.from_dict(doc, src), PlannerOptions(), resources.parse_size("1G"))


def test_huge_horizon_refused_on_time_step(tmp_path):
    """Many samples (horizon / time_step) for many agents: the verifier's part alone exceeds the
    budget, so the error names time_step, not the grid."""
    agents = [agent(f"a{i}", (-1.5, -1.5 + 0.3 * i), (1.5, -1.5 + 0.3 * i), deadline=90000.0) for i in range(10)]
    doc = planar(agents, cells=16)
    doc["time_step"] = 0.1
    s = scenario.from_dict(doc, tmp_path / "long.toml")
    with pytest.raises(InputError) as e:
        resources.check(s, PlannerOptions(), resources.parse_size("2G"))
    assert e.value.key == "time_step"


def _cli_has_max_memory() -> bool:
    return any(p.name == "max_memory" for p in cli.plan.params)


@pytest.mark.skipif(not _cli_has_max_memory(), reason="cli plan has no --max-memory yet (resources.check not wired)")
def test_cli_refuses_absurd_grid_exit_2(tmp_path):
    doc = planar([agent("a", (-1.5, 0.0), (1.5, 0.0))])
    doc["domain"] = {"min": [-2.0, -2.0, 0.0], "max": [2.0, 2.0, 2.0], "cells": [500, 500, 500]}
    doc["agents"][0]["start"][2] = doc["agents"][0]["goal"][2] = 1.0
    src = write_scenario(tmp_path, doc)
    proc = subprocess.run([*PLAN, str(src), "--out", str(tmp_path / "p.json"), "--max-memory", "1G"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    errors = error_lines(proc.stderr)
    assert len(errors) == 1 and "domain.cells" in errors[0] and "at most" in errors[0]
    assert not (tmp_path / "p.json").exists()


def test_an_agent_without_a_plan_stays_grounded_and_the_others_fly(tmp_path):
    """Decentralized: an agent on the ground that finds no plan does not take off; every agent
    knows it (shared information), so the others are planned without it, and what they fly passes
    the verifier's pairwise and obstacle checks. The plan is still infeasible (exit 3) and names it."""
    walls = CASES["goal_walled_in"]["obstacles"]
    doc = {**CASES["goal_walled_in"], "agents": [*CASES["goal_walled_in"]["agents"],
                                                 agent("free", (-1.5, -1.2), (1.5, -1.2))]}
    src = write_scenario(tmp_path, doc, "grounded.toml")
    out = tmp_path / "grounded.json"
    assert walls and invoke("plan", src, "--out", out, "--quiet").exit_code == 3
    plan = assert_valid_plan(out, scenario.load(src))
    by_id = {a["id"]: a for a in plan["agents"]}
    assert [f["agent"] for f in plan["failures"]] == ["shut"]
    assert all(p is None for p in by_id["shut"]["positions"])
    assert by_id["free"]["arrived_at"] is not None
    report = verify.verify(scenario.load(src), plan)
    checks = {c.name: c for c in report.checks}
    assert all(checks[n].ok for n in ("separation", "clearance", "speed_max", "speed_min", "turn_rate"))


def test_an_agent_covered_at_the_start_stays_grounded_with_or_without_updates(tmp_path):
    """The second agent starts 0.3 m behind the first, neither able to hover (v_min > 0): it lies
    inside the first's prediction set at t = 0, so it cannot go. It stays on the ground (a later
    take-off would leave its start_time) and the first flies, with or without updates."""
    doc = planar([agent("first", (-1.5, 0.0), (1.5, 0.8)), agent("second", (-1.8, 0.0), (1.5, -0.8))])
    src = write_scenario(tmp_path, doc, "queue.toml")
    for extra in ([], ["--update-interval", "2"]):
        out = tmp_path / f"queue{len(extra)}.json"
        r = invoke("plan", src, "--out", out, "--quiet", *extra)
        assert r.exit_code == 3, r.output
        plan = json.loads(out.read_text())
        assert [f["agent"] for f in plan["failures"]] == ["second"], plan["failures"]
        assert "covered" in plan["failures"][0]["reason"] and "t=0" in plan["failures"][0]["reason"]
        by_id = {a["id"]: a for a in plan["agents"]}
        assert by_id["first"]["arrived_at"] is not None
        assert all(p is None for p in by_id["second"]["positions"])


def test_slab_seconds_sets_the_slab_length_and_the_plan_still_verifies(tmp_path):
    """`plan --slab-seconds S`: slabs of S (a whole number of time steps dividing the update
    interval) over the horizon, in the plan's metrics; the plan is verified like any other."""
    doc = planar([agent("a", (-1.5, 0.5), (1.5, 0.3)), agent("b", (-1.5, -0.5), (1.5, -0.3))], cells=32)
    src = write_scenario(tmp_path, doc)
    for slab in (0.5, 2.0):
        out = tmp_path / f"plan{slab}.json"
        r = invoke("plan", src, "--out", out, "--quiet", "--update-interval", 2, "--slab-seconds", slab)
        assert r.exit_code == 0, (r.output, r.exception)
        assert json.loads(out.read_text())["metrics"]["slab_seconds"] == pytest.approx(slab)
        assert invoke("verify", src, out).exit_code == 0
