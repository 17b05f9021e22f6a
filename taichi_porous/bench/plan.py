"""``taichi-porous bench plan``: a random 3D city (128 x 128 x 32 cells, towers), N agents,
decentralized planning; wall time per phase and peak memory, each N in a fresh spawned process
(so peaks do not mix and Taichi is initialised once per process)."""
from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time

from ..resources import peak_rss_bytes


def _one(agents: int, seed: int, update_interval, arch, queue) -> None:
    from .. import runtime, scenario
    from ..cli import _planner_options, run_plan
    from .scenarios import random_city

    runtime.init(arch or "cpu")
    s = scenario.from_dict(random_city(agents, seed))
    t0 = time.perf_counter()
    plan, report, _ = run_plan(s, "decentralized", _planner_options(32, update_interval, 0.1), None)
    wall = time.perf_counter() - t0
    phases = dict(plan.metrics.get("phases", {}))
    phases["verification"] = wall - plan.metrics["wall_seconds"]
    queue.put({"agents": agents, "seed": seed, "status": plan.status,
               "arrived": sum(a.arrived_at is not None for a in plan.agents),
               "verified": report.ok, "wall_seconds": wall, "phases": phases,
               "peak_rss_mb": peak_rss_bytes() / 2**20,
               "failures": [f["reason"] for f in plan.failures][:3]})


def run(agents=(10, 100), seed: int = 0, update_interval=None, arch=None) -> dict:
    ctx = mp.get_context("spawn")
    rows = []
    for n in agents:
        q = ctx.Queue()
        p = ctx.Process(target=_one, args=(n, seed, update_interval, arch, q))
        p.start()
        rows.append(q.get())
        p.join()
    out = {"grid": [128, 128, 32], "rows": rows}
    if len(rows) >= 2:
        import numpy as np

        x = np.log([r["agents"] for r in rows])
        y = np.log([r["wall_seconds"] for r in rows])
        out["growth_exponent"] = float(np.polyfit(x, y, 1)[0])
    return out


if __name__ == "__main__":
    print(json.dumps(run([int(a) for a in (sys.argv[1] if len(sys.argv) > 1 else "10").split(",")]), indent=1))
