"""Malformed scenarios: one-line InputError naming file, key, value and expectation; CLI exit 2.

The corpus is ``tests/bad_inputs/*.toml``: each file is a valid scenario with one defect, and its
first line ``# expect: KEY`` names the key the error must report (an optional ``# says: TEXT``
line, text the message must contain). Files that cannot carry a comment are listed in NO_HEADER.
"""
from __future__ import annotations

import copy
import datetime
import json
import math
import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taichi_porous import scenario
from taichi_porous.errors import InputError

CORPUS = Path(__file__).parent / "bad_inputs"
FILES = sorted(CORPUS.glob("*.toml"))
NO_HEADER = {"empty.toml": "<file>", "binary.toml": "<file>"}
REPO = Path(__file__).resolve().parents[1]
# a dotted key with list indices, or a file-level pseudo key
KEY_RE = re.compile(r"<(file|syntax|root)>|[a-z_0-9]+(\[\d+\])*(\.[a-z_0-9]+(\[\d+\])*)*")


def expectation(f: Path) -> tuple[str, str | None]:
    """(key the error must name, text it must contain or None)."""
    if f.name in NO_HEADER:
        return NO_HEADER[f.name], None
    lines = f.read_bytes().decode("utf-8", "replace").splitlines()
    assert lines and lines[0].startswith("# expect: "), f"{f.name}: first line must be '# expect: KEY'"
    says = lines[1].removeprefix("# says: ") if len(lines) > 1 and lines[1].startswith("# says: ") else None
    return lines[0].removeprefix("# expect: ").strip(), says


def assert_one_line_error(message: str, file, key: str) -> None:
    assert "\n" not in message and "\r" not in message, message
    assert "Traceback" not in message
    assert message.startswith(f"{file}: {key} "), f"message does not start with file and key {key!r}: {message}"
    assert " = " in message or " is missing" in message, f"no value in: {message}"
    assert ": expected " in message, f"no expectation in: {message}"


def test_corpus_is_broad():
    assert len(FILES) >= 45
    keys = {expectation(f)[0].split(".")[0].split("[")[0] for f in FILES}
    assert {"version", "domain", "agents", "obstacles", "events", "<file>", "<syntax>"} <= keys


@pytest.mark.parametrize("f", FILES, ids=lambda f: f.stem)
def test_load_raises_one_line_input_error(f):
    key, says = expectation(f)
    with pytest.raises(InputError) as info:
        scenario.load(f)
    err = info.value
    assert err.key == key, str(err)
    assert err.file == str(f)
    assert_one_line_error(str(err), f, key)
    if says:
        assert says in str(err)


# ---------------------------------------------------------------- the CLI, end to end

# Runs `python -m taichi_porous.cli check FILE` for every file inside ONE interpreter (runpy re-runs
# the module as __main__ each time), so the corpus costs one start-up; a few files also go through
# real separate processes below.
_DRIVER = r"""
import contextlib, io, json, runpy, sys, traceback
out = []
for f in sys.argv[1:]:
    sys.argv = ["taichi-porous", "check", f]
    so, se, code, tb = io.StringIO(), io.StringIO(), 0, ""
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        try:
            runpy.run_module("taichi_porous.cli", run_name="__main__", alter_sys=True)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException:
            code, tb = -1, traceback.format_exc()
    out.append({"file": f, "code": code, "stdout": so.getvalue(), "stderr": se.getvalue(), "traceback": tb})
json.dump({"runs": out, "taichi_imported": "taichi" in sys.modules}, sys.__stdout__)
"""


def _cli_env():
    return {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


@pytest.fixture(scope="module")
def cli_runs():
    proc = subprocess.run([sys.executable, "-c", _DRIVER, *map(str, FILES)], capture_output=True, text=True,
                          cwd=REPO, env=_cli_env(), timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


def test_cli_check_exits_2_with_one_line(cli_runs):
    bad = []
    for run in cli_runs["runs"]:
        key, _ = expectation(Path(run["file"]))
        lines = run["stderr"].splitlines()
        ok = (run["code"] == 2 and not run["traceback"] and len(lines) == 1 and "Traceback" not in run["stderr"]
              and lines[0].startswith("error: ") and key in lines[0] and run["file"] in lines[0])
        if not ok:
            bad.append(f"{Path(run['file']).name}: exit {run['code']}, stderr {run['stderr']!r} {run['traceback']}")
    assert not bad, "\n".join(bad[:10])


def test_cli_check_does_not_import_taichi(cli_runs):
    assert not cli_runs["taichi_imported"], "`taichi-porous check` imported taichi (slow start-up)"


@pytest.mark.parametrize("name", ["empty.toml", "binary.toml", "syntax_error.toml", "mesh_escaping_path.toml"])
def test_cli_check_separate_process(name):
    f = CORPUS / name
    proc = subprocess.run([sys.executable, "-m", "taichi_porous.cli", "check", str(f)], capture_output=True,
                          text=True, cwd=REPO, env=_cli_env(), timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.splitlines()) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith("error: ") and str(f) in proc.stderr


# ---------------------------------------------------------------- file-level and path cases


def _write(folder: Path, mesh_path: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    f = folder / "s.toml"
    f.write_text(f"""version = 1
separation = 1.0
[domain]
min = [0.0, 0.0, 0.0]
max = [10.0, 10.0, 5.0]
cells = [10, 10, 5]
[[agents]]
id = "a"
start = [1.0, 1.0, 1.0]
goal = [9.0, 9.0, 1.0]
arrival_time = 20.0
v_min = 0.0
v_max = 2.0
omega_max = 1.0
[[obstacles]]
kind = "mesh"
path = "{mesh_path}"
""")
    return f


def test_symlink_out_of_folder_is_refused(tmp_path):
    outside = tmp_path / "outside.obj"
    outside.write_text((CORPUS / "data" / "cube.obj").read_text())
    f = _write(tmp_path / "scn", "link.obj")
    (tmp_path / "scn" / "link.obj").symlink_to(outside)
    with pytest.raises(InputError) as info:
        scenario.load(f)
    assert info.value.key == "obstacles[0].path" and "inside the scenario folder" in str(info.value)
    (tmp_path / "scn" / "sub").symlink_to(tmp_path, target_is_directory=True)  # a folder link out, too
    with pytest.raises(InputError, match="inside the scenario folder"):
        scenario.load(_write(tmp_path / "scn", "sub/outside.obj"))


def test_symlink_within_folder_and_data_dir(tmp_path):
    (tmp_path / "scn").mkdir()
    (tmp_path / "scn" / "real.obj").write_text((CORPUS / "data" / "cube.obj").read_text())
    (tmp_path / "scn" / "alias.obj").symlink_to(tmp_path / "scn" / "real.obj")
    s = scenario.load(_write(tmp_path / "scn", "alias.obj"))
    assert s.obstacles[0].path == (tmp_path / "scn" / "real.obj").resolve()
    # data_dir replaces the scenario's folder as the root that paths must stay inside
    f = _write(tmp_path / "elsewhere", "real.obj")
    with pytest.raises(InputError, match="existing file"):
        scenario.load(f)
    assert scenario.load(f, data_dir=tmp_path / "scn").obstacles[0].path.name == "real.obj"


@pytest.mark.parametrize("make", ["missing", "directory", "too_big", "nul_path"])
def test_unreadable_files(tmp_path, monkeypatch, make):
    f = tmp_path / "s.toml"
    key = "<file>"
    if make == "directory":
        f.mkdir()
    elif make == "too_big":
        f.write_text("version = 1\n" + "# padding\n" * 20)
        monkeypatch.setattr(scenario, "MAX_FILE_BYTES", 100)
    elif make == "nul_path":
        f = _write(tmp_path, "a\\u0000b.obj")  # TOML escape: a NUL inside the path string
        key = "obstacles[0].path"
    with pytest.raises(InputError) as info:
        scenario.load(f)
    assert info.value.key == key
    assert_one_line_error(str(info.value), f, key)


def test_input_error_pickles_and_stays_one_line():
    err = InputError("a\nb.toml", "agents[0].v_max", "x" * 500, "a number\n> 0")
    assert "\n" not in str(err) and len(str(err)) < 200
    back = pickle.loads(pickle.dumps(err))
    assert (back.file, back.key, back.value, back.expected, str(back)) == (err.file, err.key, err.value,
                                                                            err.expected, str(err))


# ---------------------------------------------------------------- random mutations of a valid scenario

BASE = {
    "version": 1, "name": "mutant", "separation": 2.0, "obstacle_clearance": 1.0, "time_step": 0.5,
    "after_arrival": "hold", "goal_tolerance": 0.5, "geo_origin": [52.52, 13.4, 34.0],
    "domain": {"min": [0.0, 0.0, 0.0], "max": [100.0, 100.0, 40.0], "cells": [20, 20, 8]},
    "agents": [
        {"id": "a1", "start": [10.0, 50.0, 20.0], "goal": [90.0, 50.0, 20.0], "arrival_time": 30.0,
         "start_time": 0.0, "v_min": 2.0, "v_max": 8.0, "omega_max": 0.8, "climb_max": 2.0, "priority": 1,
         "goal_candidates": [[90.0, 50.0, 20.0], [90.0, 10.0, 20.0]]},
        {"id": "a2", "start": [50.0, 10.0, 10.0], "goal": [50.0, 90.0, 30.0], "arrival_time": 40.0,
         "v_min": 0.0, "v_max": 6.0, "omega_max": 1.0},
    ],
    "obstacles": [
        {"kind": "box", "min": [40.0, 40.0, 0.0], "max": [60.0, 60.0, 10.0]},
        {"kind": "cylinder", "center": [30.0, 70.0], "radius": 5.0, "z": [0.0, 30.0]},
        {"kind": "sphere", "center": [70.0, 30.0, 20.0], "radius": 5.0},
        {"kind": "mesh", "path": "data/cube.obj", "up": "y", "offset": [10.0, 10.0, 0.0], "scale": 5.0},
        {"kind": "grid_map", "path": "data/tiny.map", "cell_size": 25.0, "origin": [0.0, 0.0], "height": 30.0},
    ],
    "events": [{"kind": "emergency_landing", "agent": "a2", "at": 5.0, "within": 7.0}],
}


def _paths(node, prefix=()):
    """Every path (tuple of keys / indices) to a value inside node, root excluded."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield prefix + (k,)
        yield from _paths(v, prefix + (k,))


def _get(node, path):
    for k in path:
        node = node[k]
    return node


PATHS = list(_paths(BASE))
TABLES = [()] + [p for p in PATHS if isinstance(_get(BASE, p), dict)]  # where a key can be added
WRONG = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, -1, -1.0, 0, 0.0, 1e308, -1e308, 10**400, 2**63, True,
                     "", " ", "x", "box", "a1", "\x00", [], [1.0], [1.0, 2.0], [1.0, 2.0, 3.0, 4.0],
                     [math.nan] * 3, [10**400] * 3, {}, {"kind": "box"}, [{}], datetime.date(2020, 1, 1)]),
    st.floats(), st.integers(-(10**20), 10**20), st.text(max_size=4),
    st.lists(st.floats(-200, 200), max_size=4),
)
MUTATION = st.one_of(
    st.tuples(st.just("drop"), st.sampled_from(PATHS), st.none()),
    st.tuples(st.just("replace"), st.sampled_from(PATHS), WRONG),
    st.tuples(st.just("add"), st.sampled_from(TABLES), st.tuples(st.from_regex(r"[a-z_]{1,8}", fullmatch=True), WRONG)),
)


def _mutate(doc, op, path, arg):
    try:
        node = _get(doc, path if op == "add" else path[:-1])
    except (KeyError, IndexError, TypeError):
        return  # an earlier mutation removed the way there
    if op == "add" and isinstance(node, dict):
        node[arg[0]] = arg[1]
    elif op in ("drop", "replace") and isinstance(node, (dict, list)):
        k = path[-1]
        if (isinstance(node, dict) and k in node) or (isinstance(node, list) and isinstance(k, int) and k < len(node)):
            if op == "drop":
                del node[k]
            else:
                node[k] = arg


def test_base_of_mutations_is_valid():
    s = scenario.from_dict(copy.deepcopy(BASE), CORPUS / "mutant.toml", CORPUS)
    assert len(s.agents) == 2 and len(s.obstacles) == 5 and len(s.events) == 1


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(MUTATION, min_size=1, max_size=3))
def test_random_mutations_load_or_fail_cleanly(mutations):
    doc = copy.deepcopy(BASE)
    for m in mutations:
        _mutate(doc, *m)
    try:
        s = scenario.from_dict(doc, CORPUS / "mutant.toml", CORPUS)
    except InputError as e:
        assert KEY_RE.fullmatch(e.key), e.key
        assert_one_line_error(str(e), CORPUS / "mutant.toml", e.key)
        return
    # whatever loads is consistent
    g = s.grid
    for a in s.agents:
        assert g.contains([a.start, a.goal]).all() and a.arrival_time > a.start_time and a.v_max >= a.v_min
        assert all(math.isfinite(v) for v in (*a.start, *a.goal, a.v_max, a.omega_max))
    assert g.cells <= scenario.MAX_CELLS and len({a.id for a in s.agents}) == len(s.agents)
