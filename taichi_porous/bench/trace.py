"""Streamline tracing throughput: the Taichi RK4 tracer against a scipy ``solve_ivp`` loop.

Field: a 4 m x 4 m x 1 m domain of 128 x 128 x 32 cells (3.125 cm), start and goal in opposite
corners, a box obstacle (kappa 1e-4) across the diagonal; potential from the package's Poisson solver
(MGPCG), Darcy velocity from ``streamlines.darcy_velocity``.

Taichi: ``StreamlineTracer.trace`` of ``seeds`` flux-weighted seeds (the whole call: uploads, the
kernel and the NaN-padded download), median of ``runs`` timed calls after one warm-up call;
``steps`` counts the RK4 steps actually evaluated. ``compile_seconds`` is the warm-up call minus the
median (JIT compile or offline-cache load).

Baseline: ``scipy.integrate.solve_ivp`` (RK45, ``max_step`` = the tracer's arc step, terminal goal
event) of the same unit direction field, sampled by ``scipy.interpolate.RegularGridInterpolator``
(linear) on the very nodes the Taichi sampler interpolates (``StreamlineTracer.padded_velocity``),
one seed after another over ``baseline_seeds`` seeds spread over those that reach the goal; its
steps are the accepted steps. ``ratio`` = Taichi steps/s over baseline steps/s (wall clock).

On a shared machine wall-clock rates fall with the load; ``steps_per_cpu_second`` (steps per
second of process CPU time, all threads together) and ``load_average_1min`` tell the two apart:
on idle cores the wall rate approaches ``threads * steps_per_cpu_second``.
"""
import json
import os
import time

import numpy as np

from .. import runtime

LO, HI, CELLS = (0.0, 0.0, 0.0), (4.0, 4.0, 1.0), (128, 128, 32)
START, GOAL = (0.4, 0.4, 0.5), (3.6, 3.6, 0.5)
BOX_LO, BOX_HI = (1.5, 1.2, 0.0), (2.5, 2.8, 0.8)


def _field(grid):
    from ..kernels.permeability import permeability
    from ..kernels.poisson import solver_for

    c = grid.centers()
    solid = np.all((c >= BOX_LO) & (c <= BOX_HI), axis=-1)
    r = 2.0 * max(grid.spacing)
    dirichlet = np.zeros(grid.shape, np.int8)
    dirichlet[np.linalg.norm(c - START, axis=-1) <= r] = 1
    dirichlet[np.linalg.norm(c - GOAL, axis=-1) <= r] = 2
    kappa = permeability(None, solid)
    solve = solver_for(grid).solve(kappa, dirichlet, method="mgpcg", tol=1e-6)
    return solid, kappa, solve, r


def _baseline(tracer, velocity, seeds, goal, goal_radius, step, max_length):
    from scipy.integrate import solve_ivp
    from scipy.interpolate import RegularGridInterpolator

    axes, values = tracer.padded_velocity(velocity)
    rgi = RegularGridInterpolator(axes, values.astype(np.float64), method="linear")
    lo = np.array([a[0] for a in axes])
    hi = np.array([a[-1] for a in axes])

    def rhs(_s, x):
        v = rgi(np.clip(x, lo, hi)[None])[0]
        n = np.linalg.norm(v)
        return v / n if n > 0 else v

    def arrived(_s, x):
        return np.linalg.norm(x - goal) - goal_radius

    arrived.terminal = True
    steps, t0 = 0, time.perf_counter()
    for x0 in seeds:
        sol = solve_ivp(rhs, (0.0, max_length), np.asarray(x0, float), method="RK45", max_step=step,
                        events=arrived)
        steps += len(sol.t) - 1
    return steps, time.perf_counter() - t0


def run(seeds: int = 4096, runs: int = 5, baseline_seeds: int = 16) -> dict:
    """Trace ``seeds`` streamlines ``runs`` times; returns the figures described in the module doc."""
    info = runtime.ensure()
    from ..grid import Grid
    from ..kernels import streamlines as sl

    grid = Grid.from_bounds(LO, HI, cells=CELLS)
    t0 = time.perf_counter()
    solid, kappa, solve, r = _field(grid)
    solve_seconds = time.perf_counter() - t0
    velocity = sl.darcy_velocity(grid, kappa, solve.u)
    step = 0.25 * min(grid.spacing)
    max_length = 4.0 * float(np.linalg.norm(np.subtract(GOAL, START)))
    tracer = sl.tracer_for(grid, int(max_length / step) + 2)
    pts = sl.seed_points(START, r + grid.half_diagonal, seeds, False, tracer.sampler(velocity))

    def trace():
        t, c = time.perf_counter(), time.process_time()
        out = tracer.trace(velocity, solid, pts, GOAL, r, step, max_length)
        runtime.sync()
        return out, time.perf_counter() - t, time.process_time() - c

    lines, first, _ = trace()
    timed = [trace()[1:] for _ in range(runs)]
    times = [t for t, _ in timed]
    median = float(np.median(times))
    cpu = float(np.median([c for _, c in timed]))
    total = int(lines.steps.sum())
    reached = np.flatnonzero(lines.reached)
    if baseline_seeds == 0:  # our figures only (benchmarks/gpu.py)
        return {"seeds": int(seeds), "steps": total, "steps_per_second": total / median,
                "compile_seconds": max(first - median, 0.0), "trace_seconds": median, "solve_seconds": solve_seconds}
    pick = reached[np.linspace(0, len(reached) - 1, min(baseline_seeds, len(reached))).astype(int)]
    c0 = time.process_time()
    b_steps, b_seconds = _baseline(tracer, velocity, pts[pick], np.asarray(GOAL), r, step, max_length)
    b_cpu = time.process_time() - c0
    rate, b_rate = total / median, b_steps / b_seconds
    return {
        "seeds": int(seeds),
        "steps": total,
        "steps_per_second": rate,
        "solve_ivp_steps_per_second": b_rate,
        "ratio": rate / b_rate,
        "compile_seconds": max(first - median, 0.0),
        "trace_seconds": median,
        "trace_seconds_all": times,
        "steps_per_cpu_second": total / cpu,
        "solve_ivp_steps_per_cpu_second": b_steps / b_cpu,
        "reached_fraction": float(lines.reached.mean()),
        "status_counts": {name: int(np.sum(lines.status == code)) for code, name in sl.STATUS_NAMES.items()},
        "grid": list(grid.shape),
        "step_m": step,
        "baseline": "scipy.integrate.solve_ivp RK45 (max_step = step, terminal goal event), "
                    "RegularGridInterpolator linear on the tracer's sampling nodes, one seed at a time",
        "baseline_seeds": int(len(pick)),
        "baseline_steps": int(b_steps),
        "baseline_seconds": b_seconds,
        "poisson": {"method": solve.method, "iterations": solve.iterations, "relres": solve.relres,
                    "seconds": solve_seconds},
        "arch": info.arch,
        "threads": info.threads,
        "load_average_1min": os.getloadavg()[0],  # > threads: other processes shared the cores
    }


def main() -> None:
    print(json.dumps(run(), indent=2))


if __name__ == "__main__":
    main()
