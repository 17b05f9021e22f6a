"""Poisson solve benchmark: our MGPCG against scipy CG and PyAMG on the same discretisation.

Problem: ``reference.obstacle_problem(n)``, n^3 cells, boxes of kappa 1e-4 in kappa 1, a start
ball (u = 1) and a goal ball (u = 0), tolerance 1e-6 on ``||b - A u|| / ||b||``.

- ours: ``seconds`` is the median of ``repeats`` solves after a first one; ``compile_seconds``
  is that first call's excess over the median (kernel compilation or offline-cache loading, and
  workspace allocation).
- scipy_cg: plain ``scipy.sparse.linalg.cg`` (no preconditioner) on the reference matrix,
  stopped at ``rtol`` 1e-6 or after ``cg_seconds`` of wall time, whichever comes first
  (``capped`` says which); ``relres`` is what it reached.
- pyamg: smoothed-aggregation AMG as the preconditioner of CG (``pyamg`` default options), setup
  plus solve.
- bandwidth: one finest-level red-black smoothing sweep's minimal traffic (bytes read and written
  once each, ``PoissonSolver.smoother_bytes``) over its median time, against a numpy copy of an
  array of half that size (read + write), measured in the same run.
- fused: on ``fused_n``^3 cells (the size of a planning field), MGPCG with whole iterations
  in one launch split between two workers (``PoissonSolver.mg_fused_pcg``, where the cycle is
  one launch: CPU, at most 65536 cells, one or two threads; ``applies`` says whether it does
  here) against a launch per vector step, medians of ``repeats`` solves each after a first, in
  the same run.
- rows: on the field grid of ``bench plan``'s city (64 x 64 x 16 cells 2.1 times wider than tall,
  solved on 2 x 2 x 2 blocks as the planner does with ``--field-coarsen 2``), the Darcy problems
  of the ``rows_problems`` agents of that city's seed-0 fleet of that size (its map, start ball
  to goal ball, no risk) solved by MGPCG
  from zero with line relaxation (``multigrid.LINE_RELAXATION``, each level of flat cells
  relaxing whole z rows) and with the point smoother, in the same run: per setting the
  iterations and the median time per solve over ``repeats`` passes after a first (which
  compiles that setting's kernels, ``compile_seconds``), and each solution's relres from the
  reference matrix.
All relres figures are recomputed from the reference matrix (independent of the Taichi code).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from .. import runtime
from ..kernels import multigrid, poisson
from . import reference

TOL = 1e-6


class _Stop(Exception):
    pass


def _median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runtime.sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _scipy_cg(system, seconds_cap: float) -> dict:
    import scipy.sparse.linalg as spla

    state = {"x": None, "it": 0}
    deadline = time.perf_counter() + seconds_cap

    def callback(xk):
        state["x"], state["it"] = xk, state["it"] + 1
        if time.perf_counter() > deadline:
            raise _Stop

    t0 = time.perf_counter()
    capped = False
    try:
        x, _ = spla.cg(system.A, system.b, rtol=TOL, maxiter=10**7, callback=callback)
    except _Stop:
        x, capped = state["x"], True
    seconds = time.perf_counter() - t0
    rel = float(np.linalg.norm(system.b - system.A @ x) / np.linalg.norm(system.b))
    return {"seconds": seconds, "relres": rel, "iterations": state["it"], "capped": capped}


def _pyamg(system) -> dict:
    import pyamg

    t0 = time.perf_counter()
    ml = pyamg.smoothed_aggregation_solver(system.A.tocsr())
    setup = time.perf_counter() - t0
    residuals: list = []
    x = ml.solve(system.b, tol=TOL, accel="cg", maxiter=500, residuals=residuals)
    seconds = time.perf_counter() - t0
    rel = float(np.linalg.norm(system.b - system.A @ x) / np.linalg.norm(system.b))
    return {"seconds": seconds, "relres": rel, "setup_seconds": setup, "iterations": len(residuals) - 1,
            "method": "smoothed_aggregation_solver + CG"}


def _bandwidth(solver: poisson.PoissonSolver, repeats: int) -> dict:
    solver.smoother_sweep()  # warm-up (and compile)
    sweep = _median_seconds(solver.smoother_sweep, max(repeats, 5))
    nbytes = solver.smoother_bytes
    src = np.ones(nbytes // 8, np.float32)
    dst = np.empty_like(src)
    copy = _median_seconds(lambda: np.copyto(dst, src), max(repeats, 5))
    smoother_gbs = nbytes / sweep / 1e9
    copy_gbs = 2 * src.nbytes / copy / 1e9
    return {"smoother_gbs": smoother_gbs, "copy_gbs": copy_gbs, "fraction": smoother_gbs / copy_gbs,
            "sweep_seconds": sweep, "bytes_per_sweep": nbytes}


def _fused_vs_stepped(n: int, repeats: int) -> dict:
    grid, kappa, dirichlet = reference.obstacle_problem(n)
    solver = poisson.solver_for(grid)
    out = {"n": n, "cells": grid.cells, "applies": solver.fused_iterations()}
    try:
        for name, fused in (("fused", True), ("stepped", False)):
            solver.mg_fused_pcg = fused
            solver.solve(kappa, dirichlet, method="mgpcg", tol=TOL)  # compile apart
            results = []
            seconds = _median_seconds(lambda: results.append(solver.solve(kappa, dirichlet, method="mgpcg", tol=TOL)),
                                      repeats)
            out[name] = {"seconds": seconds, "iterations": results[-1].iterations}
    finally:
        solver.mg_fused_pcg = True  # the solver is the process's one for this grid
    out["stepped_over_fused"] = out["stepped"]["seconds"] / out["fused"]["seconds"]
    return out


def _city_fields(agents: int):
    """(field grid, [(kappa, dirichlet)] per agent) of ``bench plan``'s city with ``agents`` agents
    (seed 0): its map's solid (obstacles dilated by the clearance) and each agent's start and goal,
    on the blocks of 2 x 2 x 2 cells the planner solves on with ``--field-coarsen 2``."""
    from .. import obstacles, scenario
    from ..planning import field
    from .plan import PLAN_CITY, city_for
    from .scenarios import random_city

    args, _ = city_for(agents, dict(PLAN_CITY))
    s = scenario.from_dict(random_city(agents, 0, **args))
    solid = obstacles.solid_mask(s)
    options = field.FieldOptions(coarsen=2)
    return (field.field_grid(s.grid, options)[0],
            [field.problem(s.grid, solid, a.start, a.goal, None, options) for a in s.agents])


def _rows_vs_cells(problems: int, repeats: int) -> dict:
    grid, fields = _city_fields(problems)
    systems = [reference.assemble_dirichlet(grid, *f) for f in fields]  # the same for both settings
    out = {"grid": list(grid.shape), "aspect": grid.spacing[0] / grid.spacing[2], "problems": len(fields)}
    saved = multigrid.LINE_RELAXATION
    try:
        for name, line in (("rows", True), ("cells", False)):
            multigrid.LINE_RELAXATION = line
            solver = poisson.PoissonSolver(grid)  # its levels read LINE_RELAXATION
            t0 = time.perf_counter()
            solver.solve(*fields[0], method="mgpcg", tol=TOL)
            first = time.perf_counter() - t0
            times, results = [], []
            for _ in range(repeats):
                for kappa, dirichlet in fields:
                    t0 = time.perf_counter()
                    results.append(solver.solve(kappa, dirichlet, method="mgpcg", tol=TOL))
                    runtime.sync()
                    times.append(time.perf_counter() - t0)
            relres = [system.relres(r.u) for system, r in zip(systems, results)]
            out[name] = {"levels_by_rows": sum(lay.rows for lay in solver.levels), "levels": len(solver.levels),
                         "iterations": [r.iterations for r in results[:len(fields)]],
                         "median_seconds": statistics.median(times),
                         "compile_seconds": max(first - statistics.median(times), 0.0), "max_relres": max(relres)}
    finally:
        multigrid.LINE_RELAXATION = saved
    out["cells_over_rows"] = out["cells"]["median_seconds"] / out["rows"]["median_seconds"]
    return out


def run(n: int = 128, repeats: int = 5, cg_seconds: float = 120.0, baselines: bool = True,
        fused_n: int | None = 40, rows_problems: int = 12) -> dict:
    """Benchmark on n^3 cells; returns the figures described in the module docstring (without
    scipy CG, pyamg and the bandwidth unless ``baselines``, without ``fused`` when ``fused_n``
    is None, without ``rows`` when ``rows_problems`` is 0)."""
    info = runtime.ensure()
    grid, kappa, dirichlet = reference.obstacle_problem(n)
    solver = poisson.solver_for(grid)
    t0 = time.perf_counter()
    first = solver.solve(kappa, dirichlet, method="mgpcg", tol=TOL)
    first_seconds = time.perf_counter() - t0
    results = []
    seconds = _median_seconds(lambda: results.append(solver.solve(kappa, dirichlet, method="mgpcg", tol=TOL)),
                              repeats)
    last = results[-1] if results else first
    system = reference.assemble_dirichlet(grid, kappa, dirichlet)
    ours = {"solver": "mgpcg", "seconds": seconds, "compile_seconds": max(first_seconds - seconds, 0.0),
            "iterations": last.iterations, "relres": system.relres(last.u), "relres_solver": last.relres}
    out = {"n": n, "cells": grid.cells, "arch": info.arch, "threads": info.threads, "precision": info.precision,
           "ours": ours}
    if baselines:
        out.update(scipy_cg=_scipy_cg(system, cg_seconds), pyamg=_pyamg(system), bandwidth=_bandwidth(solver, repeats))
    if fused_n:
        out["fused"] = _fused_vs_stepped(fused_n, repeats)
    if rows_problems:
        out["rows"] = _rows_vs_cells(rows_problems, repeats)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=128, help="cells per axis")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cg-seconds", type=float, default=120.0, help="wall-time cap of scipy CG")
    args = parser.parse_args(argv)
    print(json.dumps(run(args.n, args.repeats, args.cg_seconds), indent=2))


if __name__ == "__main__":
    main()
