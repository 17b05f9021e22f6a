"""``taichi-porous bench plan``: a random 3D city (128 x 128 x 32 cells over 1 km, towers), N
agents departing over the first minute, decentralized planning; ``bench scale``: the same on
128 x 128 x 16 cells over 2 km, departures over two minutes, with information updates. Wall time per phase and peak memory, each N
in a fresh spawned process (so peaks do not mix and Taichi is initialised once per process), and
the growth exponent of wall time in N (least squares in log-log)."""
from __future__ import annotations

import json
import multiprocessing as mp
import queue
import sys
import time

import numpy as np

from ..resources import peak_rss_bytes


# Departures spread over a window, starts closer than 80 m at least 10 s apart, and a UAV leaves
# the airspace on arrival (it lands at its vertiport): at t = 0 no agent starts inside the slab-0
# prediction set of another (v_max x slab + radius, ~50 m here), which no plan could avoid.
_TRAFFIC = {"start_spacing": 80.0, "after_arrival": "remove"}
# Above "reference" agents a city keeps its departure rate (the window grows with N: 1000 UAVs
# cannot leave one square kilometre within a minute, 80 m apart) and the slab length its reference
# fleet gets (a longer horizon in the default 64 slabs would coarsen every prediction set).
PLAN_CITY = {"cells": (128, 128, 32), "size": (1000.0, 1000.0, 120.0), "departure_window": 60.0, **_TRAFFIC,
             "reference": (100, 3.0)}  # agents, slab s
# with updates the planner's default slabs (2 s here: prediction.slab_target) at every N
SCALE_CITY = {"cells": (128, 128, 16), "size": (2000.0, 2000.0, 120.0), "towers": 48, "departure_window": 120.0,
              **_TRAFFIC, "reference": (300, None)}


def city_for(agents: int, city: dict) -> tuple[dict, float | None]:
    """(``random_city`` arguments for ``agents`` in ``city``, slab length (s) or None for the
    planner's default): the city's ``slab_seconds``, else above its reference fleet the reference's."""
    args = dict(city)
    ref = args.pop("reference", None)
    slab = args.pop("slab_seconds", None)
    if ref is None or agents <= ref[0]:
        return args, slab
    return {**args, "departure_window": args["departure_window"] * agents / ref[0]}, slab or ref[1]


def case(agents: int, seed: int = 0, city: dict | None = None, update_interval=None, field_coarsen: int = 1,
         round_update: str | None = None, rounds: int = 3):
    """(scenario, planner options, departure window (s)) of ``agents`` UAVs in ``city`` (default
    ``PLAN_CITY``): the case a row of ``run`` plans."""
    from .. import scenario
    from ..cli import _planner_options, _slab_count
    from .scenarios import random_city

    args, slab_seconds = city_for(agents, PLAN_CITY if city is None else city)
    s = scenario.from_dict(random_city(agents, seed, **args))
    options = _planner_options(32, update_interval, 0.1, field_coarsen=field_coarsen,
                               slab_count=_slab_count(s, slab_seconds), round_update=round_update, rounds=rounds)
    return s, options, args["departure_window"]


def _one(agents: int, seed: int, update_interval, arch, city, engine_name, repeats, field_coarsen, round_update,
         rounds, out) -> None:
    from .. import runtime
    from ..children import exit_with_parent
    from ..cli import run_plan
    from ..engine import engine_for

    exit_with_parent()
    runtime.init(arch or "cpu")
    row = {"agents": agents, "seed": seed, "engine": engine_name}
    engine = engine_for(engine_name)
    t0 = time.perf_counter()
    try:
        s, options, row["departure_window"] = case(agents, seed, city, update_interval, field_coarsen,
                                                   round_update, rounds)
        if engine_name != "local":
            engine.start()  # Ray and its workers, timed apart from planning
            row["engine_start_seconds"] = time.perf_counter() - t0
        walls = []
        for _ in range(repeats):  # the first pays Taichi's first calls (compile or cache load), here and in workers
            t0 = time.perf_counter()
            plan, report, _ = run_plan(s, "decentralized", options, None, engine=engine)
            walls.append(time.perf_counter() - t0)
    except Exception as exc:  # reported as a row: the other N still run
        out.put({**row, "status": "error", "arrived": 0, "verified": False,
                 "wall_seconds": time.perf_counter() - t0, "phases": {}, "peak_rss_mb": peak_rss_bytes() / 2**20,
                 "failures": [f"{type(exc).__name__}: {exc}"]})
        return
    finally:
        engine.close()
    phases = dict(plan.metrics.get("phases", {}))
    phases["verification"] = walls[-1] - plan.metrics["wall_seconds"]
    if repeats > 1:
        row["first_wall_seconds"] = walls[0]
    flew = [bool(np.isfinite(a.positions[:, 0]).any()) for a in plan.agents]  # else null rows: no plan at take-off
    out.put({**row, "status": plan.status,
             "arrived": sum(a.arrived_at is not None for a in plan.agents),
             # never in the airspace, and in it without arriving (planning stopped)
             "grounded": flew.count(False),
             "unfinished": sum(f and a.arrived_at is None for f, a in zip(flew, plan.agents)),
             "verified": report.ok, "failed_checks": [c.name for c in report.checks if not c.ok],
             "wall_seconds": walls[-1], "phases": phases,
             "solves": plan.metrics["solver"]["solves"], "steering": plan.metrics.get("steering"),
             "slabs": plan.metrics["slabs"], "slab_seconds": plan.metrics["slab_seconds"],
             "peak_rss_mb": peak_rss_bytes() / 2**20,  # this process only
             # the engine's workers' peaks added up (an upper bound of their joint peak; 0 locally)
             "workers_peak_rss_mb": plan.metrics.get("engine", {}).get("workers_peak_rss_sum_mb", 0.0),
             "failures": [f["reason"] for f in plan.failures][:3]})


def run(agents=(10, 100), seed: int = 0, update_interval=None, arch=None, city=None, engines=("local",),
        repeats: int = 1, field_coarsen: int = 1, round_update: str | None = None, rounds: int = 3) -> dict:
    """One row per (N, engine), each in a fresh spawned process that plans ``repeats`` times and
    reports the last (with ``first_wall_seconds`` when repeats > 1); with two engines, the ratio of
    each N's wall time to the first engine's."""
    city = dict(PLAN_CITY if city is None else city)
    ctx = mp.get_context("spawn")
    rows = []
    for n in agents:
        for name in engines:
            q = ctx.Queue()
            p = ctx.Process(target=_one, args=(n, seed, update_interval, arch, city, name, repeats, field_coarsen,
                                               round_update, rounds, q))
            p.start()
            while True:  # a child that dies (killed, out of memory) must not leave us waiting
                try:
                    rows.append(q.get(timeout=1.0))
                    row = rows[-1]  # a line per row as it comes (a 1000-agent row takes many minutes)
                    print(f"bench: {n} agents ({name}): {row['status']}, {row['arrived']} arrived, "
                          f"{row['wall_seconds']:.1f} s, peak {row['peak_rss_mb']:.0f} MB", file=sys.stderr, flush=True)
                    break
                except queue.Empty:
                    if not p.is_alive():
                        raise RuntimeError(f"bench process for {n} agents died (exit code {p.exitcode})") from None
            p.join()
    out = {"grid": list(city["cells"]), "size_m": list(city["size"]), "update_interval": update_interval,
           "repeats": repeats, "field_coarsen": field_coarsen, "round_update": round_update,
           "rounds": rounds, "rows": rows}
    base = [r for r in rows if r["engine"] == engines[0] and r["status"] != "error"]  # an error row times nothing
    if len(base) >= 2:
        x = np.log([r["agents"] for r in base])
        y = np.log([r["wall_seconds"] for r in base])
        out["growth_exponent"] = float(np.polyfit(x, y, 1)[0])
    if len(engines) > 1:
        wall = {(r["agents"], r["engine"]): r["wall_seconds"] for r in rows}
        out["wall_ratio"] = {f"{name}/{engines[0]}": {str(n): wall[n, name] / wall[n, engines[0]] for n in agents}
                             for name in engines[1:]}
    return out


if __name__ == "__main__":
    print(json.dumps(run([int(a) for a in (sys.argv[1] if len(sys.argv) > 1 else "10").split(",")]), indent=1))
