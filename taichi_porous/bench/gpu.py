"""GPU next to CPU: the Darcy solve, streamline tracing and decentralized planning on each arch.

    python benchmarks/gpu.py [--n 128] [--seeds 4096] [--agents 10] [--arches cpu,cuda] [--json]

Each arch runs in its own spawned process (Taichi is initialised once per process): MGPCG on the
n^3 contrast-1e4 problem of ``bench solve`` (median of 3, compile time apart), RK4 tracing of
``bench trace`` (median of 5) and ``bench plan --agents N`` (its own fresh process, wall time per
phase). The last column of the table is each figure on the second arch over the first. An arch
that cannot start (no CUDA device) is a row that says so, not an error.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys


def _kernels(arch: str, n: int, seeds: int, out) -> None:
    from ..children import exit_with_parent

    exit_with_parent()
    try:
        from .. import runtime
        from . import solve, trace

        info = runtime.init(arch)
        s = solve.run(n=n, repeats=3, baselines=False, fused_n=None)["ours"]
        t = trace.run(seeds=seeds, runs=5, baseline_seeds=0)
        out.put({"arch": info.arch, "threads": info.threads, "solve_seconds": s["seconds"],
                 "solve_iterations": s["iterations"], "solve_compile_seconds": s["compile_seconds"],
                 "trace_steps_per_second": t["steps_per_second"], "trace_seconds": t["trace_seconds"],
                 "trace_compile_seconds": t["compile_seconds"]})
    except Exception as exc:  # noqa: BLE001 - an arch that does not run is reported
        out.put({"arch": arch, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"})


def run(arches=("cpu", "cuda"), n: int = 128, seeds: int = 4096, agents: int = 10) -> dict:
    from . import plan

    ctx = mp.get_context("spawn")
    rows = []
    for arch in arches:
        q = ctx.Queue()
        p = ctx.Process(target=_kernels, args=(arch, n, seeds, q))
        p.start()
        try:
            row = q.get(timeout=3600)
        except Exception:  # noqa: BLE001 - queue.Empty: the child died before it reported
            row = {"arch": arch, "error": f"process died (exit code {p.exitcode})"}
        p.join()
        if "error" not in row and agents:
            r = plan.run([agents], arch=arch)["rows"][0]
            row.update(plan_seconds=r["wall_seconds"], plan_status=r["status"], plan_phases=r["phases"])
        rows.append(row)
    return {"n": n, "seeds": seeds, "agents": agents, "rows": rows}


def _table(r: dict) -> str:
    keys = [("solve_seconds", f"MGPCG {r['n']}^3 s"), ("solve_iterations", "iterations"),
            ("trace_steps_per_second", "RK4 steps/s"), ("plan_seconds", f"plan {r['agents']} agents s")]
    ok = [row for row in r["rows"] if "error" not in row]
    head = ["figure"] + [row["arch"] for row in r["rows"]] + (["ratio"] if len(ok) == 2 else [])
    lines = [" | ".join(head)]
    for key, label in keys:
        cells = [label] + [f"{row[key]:.4g}" if key in row else "n/a" for row in r["rows"]]
        if len(ok) == 2 and key in ok[0] and key in ok[1]:
            cells.append(f"{ok[1][key] / ok[0][key]:.3g}")
        lines.append(" | ".join(cells))
    lines += [f"{row['arch']}: {row['error']}" for row in r["rows"] if "error" in row]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=128)
    parser.add_argument("--seeds", type=int, default=4096)
    parser.add_argument("--agents", type=int, default=10, help="0: no planning run")
    parser.add_argument("--arches", default="cpu,cuda")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    r = run(tuple(a.strip() for a in args.arches.split(",") if a.strip()), args.n, args.seeds, args.agents)
    print(json.dumps(r) if args.json else _table(r))


if __name__ == "__main__":
    sys.exit(main())
