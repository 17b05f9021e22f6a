"""``taichi-porous reproduce``: the paper's experiments next to the paper's own figures.

table1: centralized PDE planner vs the MILP optimum on random 2D scenarios (paper section 6.1.1);
table3: the eight-agent case with information updates every 1-4 s (paper section 8.2);
fig6:   the three strategies on the three-agent case (paper section 6).
"""
from __future__ import annotations

import time

import numpy as np

from . import scenario as scenario_mod
from .bench.scenarios import random_planar

PAPER_TABLE1 = {3: {"normalized_cost": 1.0001}, 5: {"normalized_cost": 1.0001}, 10: {"normalized_cost": 1.0005}}
PAPER_TABLE3 = {1: {"mission_time": 20, "compute_seconds": 70.2, "normalized_cost": 1.04},
                2: {"mission_time": 22, "compute_seconds": 52.1, "normalized_cost": 1.09},
                3: {"mission_time": 27, "compute_seconds": 46.9, "normalized_cost": 1.19},
                4: {"mission_time": 29, "compute_seconds": 45.0, "normalized_cost": 1.33}}


def _plan(s, method, update_interval=None, milp_time_limit: float = 60.0):
    from .cli import _planner_options, run_plan

    options = {"time_limit": milp_time_limit} if method == "milp" else _planner_options(64, update_interval, 0.1)
    t0 = time.perf_counter()
    p, report, _ = run_plan(s, method, options, None)
    return p, report, time.perf_counter() - t0


def _mission_time(p) -> float:
    arr = [a.arrived_at for a in p.agents]
    return float(max(arr)) if all(a is not None for a in arr) else float("nan")


def table1(agents=(3, 5, 10), trials: int = 25, seed: int = 0, milp_time_limit: float = 60.0, progress=None) -> dict:
    rows = []
    for n in agents:
        ratios, t_milp, t_pde, gaps, solved = [], [], [], [], 0
        for k in range(trials):
            s = scenario_mod.from_dict(random_planar(n, seed=seed * 1000 + 97 * n + k, boxes=0))
            if progress:
                progress(f"table1 N={n} trial {k + 1}/{trials}")
            pde, rep_pde, tp = _plan(s, "centralized")
            milp, rep_milp, tm = _plan(s, "milp", milp_time_limit=milp_time_limit)
            t_pde.append(tp)
            t_milp.append(tm)
            if pde.status == "solved" and milp.status == "solved":
                solved += 1
                ratios.append(pde.metrics["total_length"] / milp.metrics["total_length"])
                gap = milp.metrics.get("milp", {}).get("certified_gap")
                if gap is not None:
                    gaps.append(gap)
        rows.append({"agents": n, "trials": trials, "both_solved": solved,
                     "normalized_cost": float(np.median(ratios)) if ratios else None,
                     "normalized_cost_mean": float(np.mean(ratios)) if ratios else None,
                     "milp_certified_gap": float(np.median(gaps)) if gaps else None,
                     "milp_seconds": float(np.median(t_milp)), "pde_seconds": float(np.median(t_pde)),
                     "paper": PAPER_TABLE1.get(n, {})})
    # the smallest N from which on the PDE planner's median time stays below the MILP's
    crossover = next((r["agents"] for i, r in enumerate(rows)
                      if all(q["pde_seconds"] < q["milp_seconds"] for q in rows[i:])), None)
    return {"rows": rows, "crossover_agents": crossover, "milp_time_limit": milp_time_limit}


def table3(intervals=(1, 2, 3, 4), progress=None) -> dict:
    from importlib import resources

    s = scenario_mod.load(str(resources.files("taichi_porous") / "scenarios" / "paper-table3.toml"))
    central, _, _ = _plan(s, "centralized")
    base = central.metrics["total_length"] if central.status == "solved" else float("nan")
    rows = []
    for u in [None, *intervals]:
        if progress:
            progress(f"table3 update interval {u}")
        p, report, secs = _plan(s, "decentralized", u)
        rows.append({"update_interval": u, "status": p.status, "verified": report.ok,
                     "mission_time": _mission_time(p), "compute_seconds": secs,
                     "normalized_cost": p.metrics["total_length"] / base if p.status == "solved" else None,
                     "failure": p.failures[0]["reason"] if p.failures else None,
                     "paper": PAPER_TABLE3.get(u, {"note": "no feasible solution" if u is None else None})})
    return {"centralized_total_length": base, "rows": rows}


def fig6(progress=None) -> dict:
    from importlib import resources

    s = scenario_mod.load(str(resources.files("taichi_porous") / "scenarios" / "paper-fig6.toml"))
    rows = []
    for method, u in (("centralized", None), ("sequential", None), ("decentralized", 1.0)):
        p, report, secs = _plan(s, method, u)
        densest = None
        if p.status == "solved":
            pos = np.stack([a.positions for a in p.agents])  # (N, T, 3)
            d = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1)
            d[np.arange(len(pos)), np.arange(len(pos))] = np.inf
            densest = float(p.time[int(np.nanargmin(np.nanmin(d, axis=(0, 1))))])
        rows.append({"method": method, "update_interval": u, "status": p.status, "verified": report.ok,
                     "total_length": p.metrics["total_length"], "min_separation": p.metrics.get("min_separation"),
                     "densest_time": densest, "compute_seconds": secs})
    return {"rows": rows, "paper": {"densest_time": 10.0, "note": "paper Figs. 7-8: densest at t = 10 s"}}


def format_rows(rows: list, keys: list) -> str:
    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, dict):
            return ", ".join(f"{k}={cell(x)}" for k, x in v.items() if x is not None)
        return "-" if v is None else str(v)

    table = [keys] + [[cell(r.get(k)) for k in keys] for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(keys))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in table)
