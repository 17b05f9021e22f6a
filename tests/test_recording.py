"""Rerun recordings of a plan: a valid .rrd (checked by the ``rerun rrd verify`` of rerun-sdk), with
the documented entities and one row per time sample or slab, and small enough for 10 agents on a
128 x 128 x 16 grid."""
import itertools
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc

from taichi_porous import scenario as scenario_mod
from taichi_porous.errors import InputError
from taichi_porous.io import plan as plan_io
from taichi_porous.io.plan import AgentPlan, Plan
from taichi_porous.viz import recording
from taichi_porous.viz.recording import AgentInspection, Inspection, merge_cells

RERUN = Path(sys.executable).parent / "rerun"


def make_scenario(n_agents=3, lo=(0.0, 0.0, 0.0), hi=(20.0, 20.0, 8.0), cells=(20, 20, 8), separation=1.0,
                  horizon=10.0, step=0.1, events=()):
    """Agents on parallel lines along x (rows in y), a box and a sphere in the middle."""
    ys = np.linspace(lo[1] + 2, hi[1] - 2, n_agents)
    z = 0.5 * (lo[2] + hi[2])
    agents = [{"id": f"a{k}", "start": [lo[0] + 1.0, float(y), z], "goal": [hi[0] - 1.0, float(y), z],
               "arrival_time": horizon, "v_min": 0.5, "v_max": 5.0, "omega_max": 1.0} for k, y in enumerate(ys)]
    doc = {"version": 1, "name": "rec", "separation": separation, "time_step": step,
           "domain": {"min": list(lo), "max": list(hi), "cells": list(cells)}, "agents": agents,
           "obstacles": [{"kind": "box", "min": [9.0, 9.0, lo[2]], "max": [11.0, 11.0, hi[2]]},
                         {"kind": "sphere", "center": [15.0, 15.0, z], "radius": 1.0}],
           "events": list(events)}
    return scenario_mod.from_dict(doc)


def make_plan(s, late_start=None, removed=None):
    """Straight-line flights at constant speed; ``late_start`` is absent for the first second,
    ``removed`` leaves the airspace halfway."""
    t = np.round(np.arange(int(round(s.horizon / s.time_step)) + 1) * s.time_step, 9)
    agents = []
    for a in s.agents:
        w = np.clip(t / (0.8 * s.horizon), 0, 1)[:, None]
        p = (1 - w) * np.asarray(a.start) + w * np.asarray(a.goal)
        if a.id == late_start:
            p[t < 1.0] = np.nan
        if a.id == removed:
            p[t > 0.5 * s.horizon] = np.nan
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        agents.append(AgentPlan(a.id, p, 0.8 * s.horizon, float(np.nansum(seg))))
    return Plan(s.name, "test", "solved", t, tuple(agents), (), {"total_length": 1.0}, {})


def make_inspection(s, plan, slabs=8, radius_cells=2):
    """Prediction sets: cells within ``radius_cells`` of the path samples of each slab (a
    capsule-like set per slab), pressure slice = normalised distance to the goal, streamlines =
    the path and two offset copies, padded with NaN."""
    grid = s.grid
    edges = np.linspace(0, s.horizon, slabs + 1)
    solid = np.zeros(grid.shape, bool)
    solid[8:12, 8:12, :] = True
    ags = []
    centers = grid.centers()
    for a in plan.agents:
        p = a.positions
        rows = []
        slab_of = np.clip(np.searchsorted(edges, plan.time, side="right") - 1, 0, slabs - 1)
        for k in range(slabs):
            pts = p[(slab_of == k) & np.isfinite(p[:, 0])]
            if not len(pts):
                continue
            d = np.linalg.norm(centers[..., None, :] - pts[None, None, None], axis=-1).min(axis=-1)
            cells = np.argwhere(d <= radius_cells * max(grid.spacing))
            rows.append(np.column_stack([np.full(len(cells), k), cells]))
        spec = s.agent(a.id)
        kz = grid.cell_of(np.asarray(spec.start))[2]
        u = np.linalg.norm(centers[:, :, kz, :2] - np.asarray(spec.goal[:2]), axis=-1)
        u /= u.max()
        u[0, 0] = np.nan
        ok = np.isfinite(p[:, 0])
        line = p[ok]
        stream = np.full((3, len(line) + 5, 3), np.nan)
        for m, dy in enumerate((-0.5, 0.0, 0.5)):
            stream[m, :len(line) - m] = (line + [0, dy, 0])[: len(line) - m]
        ags.append(AgentInspection(a.id, u, float(centers[0, 0, kz, 2]), stream,
                                   np.concatenate(rows).astype(np.int32)))
    return Inspection(grid, solid, edges, tuple(ags))


def chunks_by_entity(path):
    out = defaultdict(list)
    for c in rrc.RrdReader(path).stream():
        out[c.entity_path].append(c)
    return out


def temporal_rows(chunks):
    return sum(c.num_rows for c in chunks if not c.is_static and "time" in c.timeline_names)


def test_merge_cells_covers_exactly_the_cells():
    rng = np.random.default_rng(3)
    mask = rng.random((9, 7, 5)) < 0.6
    mask[2:8, 1:6, 1:4] = True  # a solid block merges into few boxes
    lo, hi = merge_cells(np.argwhere(mask))
    cover = np.zeros(mask.shape, int)
    for a, b in zip(lo, hi):
        cover[a[0]:b[0], a[1]:b[1], a[2]:b[2]] += 1
    assert np.array_equal(cover, mask.astype(int))  # every cell once, nothing else
    assert len(lo) < mask.sum() / 2
    # a column that is not merged (a slab index) keeps sets apart
    cells = np.concatenate([np.column_stack([np.full(mask.sum(), k), np.argwhere(mask)]) for k in (0, 1)])
    lo4, hi4 = merge_cells(cells, axes=(1, 2, 3))
    assert np.all(hi4[:, 0] == lo4[:, 0]) and set(lo4[:, 0]) == {0, 1}
    assert len(lo4) == 2 * len(lo)


def test_nearest_distances_match_brute_force():
    s = make_scenario(n_agents=4)
    plan = make_plan(s, late_start="a1", removed="a3")
    near = recording.nearest_distances(plan)
    p = recording.positions(plan)
    for k, i in itertools.product(range(0, len(plan.time), 7), range(4)):
        others = [np.linalg.norm(p[i, k] - p[j, k]) for j in range(4)
                  if j != i and np.isfinite(p[j, k]).all() and np.isfinite(p[i, k]).all()]
        expect = min(others) if others else np.nan
        assert np.allclose(near[i, k], expect, equal_nan=True)


def test_recording_verifies_and_holds_the_entities(tmp_path):
    s = make_scenario(events=[{"kind": "emergency_landing", "agent": "a0", "at": 2.0, "within": 5.0}])
    plan = make_plan(s, late_start="a1", removed="a2")
    ins = make_inspection(s, plan)
    out = recording.record(s, plan, ins, path=tmp_path / "run.rrd")
    assert out == tmp_path / "run.rrd" and out.is_file()
    assert not list(tmp_path.glob(".*part"))  # the temporary file was renamed, not left behind

    r = subprocess.run([str(RERUN), "rrd", "verify", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr

    by = chunks_by_entity(out)
    T = len(plan.time)
    for a in plan.agents:
        base = f"/world/agents/{a.id}"
        for leaf in ("path", "endpoints", "pressure", "candidates"):
            assert all(c.is_static for c in by[f"{base}/{leaf}"]) and by[f"{base}/{leaf}"], leaf
        assert temporal_rows(by[f"{base}/position"]) == T  # one row per sample, empty where absent
        assert temporal_rows(by[f"{base}/prediction"]) == len(ins.slab_edges) - 1
        present = np.isfinite(recording.nearest_distances(plan)[plan.agents.index(a)]).sum()
        assert temporal_rows(by[f"/separation/{a.id}"]) == present
    assert temporal_rows(by["/separation/min"]) == T
    assert temporal_rows(by["/separation/required"]) == 2
    assert temporal_rows(by["/events"]) == 1
    assert {"/world/obstacles/0", "/world/obstacles/1", "/world/solid", "/world/domain", "/plan"} <= set(by)
    # the file carries a default blueprint beside the recording
    assert len(rrc.RrdReader(out).blueprints()) == 1


def test_recording_without_inspection_and_planar(tmp_path):
    s = make_scenario(lo=(0.0, 0.0, 3.0), hi=(20.0, 20.0, 3.0), cells=(40, 40, 1))
    plan = make_plan(s)
    ins = make_inspection(s, plan, slabs=4, radius_cells=3)
    for name, inspection in (("bare", None), ("planar", ins)):
        out = recording.record(s, plan, inspection, path=tmp_path / f"{name}.rrd")
        r = subprocess.run([str(RERUN), "rrd", "verify", str(out)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        by = chunks_by_entity(out)
        assert ("/world/agents/a0/prediction" in by) == (inspection is not None)
        assert temporal_rows(by["/world/agents/a0/position"]) == len(plan.time)


def test_view_reads_files_and_rejects_unknown_agents(tmp_path):
    s = make_scenario()
    toml = tmp_path / "s.toml"
    toml.write_text(
        'version = 1\nseparation = 1.0\ntime_step = 0.1\n[domain]\nmin = [0.0, 0.0, 0.0]\n'
        'max = [20.0, 20.0, 8.0]\ncells = [20, 20, 8]\n'
        + "".join(f'[[agents]]\nid = "{a.id}"\nstart = {list(a.start)}\ngoal = {list(a.goal)}\n'
                  f'arrival_time = 10.0\nv_min = 0.5\nv_max = 5.0\nomega_max = 1.0\n' for a in s.agents))
    plan = make_plan(s)
    plan_io.write(plan, tmp_path / "p.json")
    out = recording.view(tmp_path / "p.json", toml)
    assert out == tmp_path / "p.rrd" and out.stat().st_size > 0
    bad = Plan(plan.scenario, plan.method, plan.status, plan.time,
               plan.agents[:1] + (AgentPlan("ghost", plan.agents[1].positions, None, 0.0),), (), {}, {})
    plan_io.write(bad, tmp_path / "bad.json")
    with pytest.raises(InputError, match=r"bad\.json: agents\[1\]\.id = 'ghost'"):
        recording.view(tmp_path / "bad.json", toml, rrd=tmp_path / "bad.rrd")
    assert not (tmp_path / "bad.rrd").exists()


def test_ten_agents_on_128x128x16_stay_small(tmp_path):
    """Prediction sets as capsules around each agent's reachable arc per slab (radius 6 cells,
    windows as in DESIGN section 4 with v_min = v_max / 2), 64 slabs: the heaviest payload."""
    lo, hi, cells = (0.0, 0.0, 0.0), (128.0, 128.0, 16.0), (128, 128, 16)
    n = 10
    rng = np.random.default_rng(0)
    starts = np.column_stack([rng.uniform(5, 123, n), np.full(n, 5.0), rng.uniform(3, 13, n)])
    goals = np.column_stack([rng.uniform(5, 123, n), np.full(n, 123.0), rng.uniform(3, 13, n)])
    doc = {"version": 1, "separation": 2.0, "time_step": 0.1,
           "domain": {"min": list(lo), "max": list(hi), "cells": list(cells)},
           "agents": [{"id": f"uav{k:02d}", "start": starts[k].tolist(), "goal": goals[k].tolist(),
                       "arrival_time": 60.0, "v_min": 1.5, "v_max": 3.0, "omega_max": 1.0} for k in range(n)],
           "obstacles": [{"kind": "box", "min": [60.0, 60.0, 0.0], "max": [68.0, 68.0, 16.0]}]}
    s = scenario_mod.from_dict(doc)
    grid = s.grid
    t = np.round(np.arange(601) * 0.1, 9)
    edges = np.linspace(0, 60.0, 65)
    c = grid.centers().reshape(-1, 3)
    agents, ins = [], []
    for k, a in enumerate(s.agents):
        d = np.asarray(a.goal) - np.asarray(a.start)
        L = float(np.linalg.norm(d))
        w = np.clip(t * 2.0 / L, 0, 1)[:, None]
        agents.append(AgentPlan(a.id, np.asarray(a.start) + w * d, L / 2.0, L))
        s_proj = np.clip((c - a.start) @ d / L, 0, L)
        dist = np.linalg.norm(c - (np.asarray(a.start) + s_proj[:, None] * d / L), axis=1)
        near = dist <= 6.0
        lo_s = np.clip(np.maximum(1.5 * edges[:-1], L - 3.0 * (60.0 - edges[:-1])), 0, L)
        hi_s = np.clip(3.0 * edges[1:], 0, L)
        rows = [np.column_stack([np.full(m.sum(), j), np.argwhere(m.reshape(grid.shape))])
                for j in range(64) for m in [near & (s_proj >= lo_s[j]) & (s_proj <= hi_s[j])]]
        u = np.clip(1 - np.linalg.norm(grid.centers()[:, :, 0, :2] - a.goal[:2], axis=-1) / 180, 0, 1)
        stream = np.full((64, 200, 3), np.nan)
        stream[:, :150] = np.linspace(a.start, a.goal, 150)[None] + rng.normal(0, 1, (64, 1, 3))
        ins.append(AgentInspection(a.id, u, a.start[2], stream, np.concatenate(rows).astype(np.int32)))
    plan = Plan(s.name, "test", "solved", t, tuple(agents), (), {}, {})
    solid = np.zeros(grid.shape, bool)
    solid[58:70, 58:70] = True
    inspection = Inspection(grid, solid, edges, tuple(ins))
    marked = sum(len(a.prediction) for a in ins)
    out = recording.record(s, plan, inspection, path=tmp_path / "big.rrd")
    size = out.stat().st_size
    print(f"10 agents, 128x128x16, 64 slabs, {marked} marked cells: {size / 2**20:.1f} MiB")
    assert marked > 10**6  # a heavy case, not a trivial one
    assert size < 100 * 2**20
    r = subprocess.run([str(RERUN), "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
