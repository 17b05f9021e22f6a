"""Poisson solver: second-order accuracy, agreement with an independent scipy assembly, grid-
independent multigrid convergence, the maximum principle, planar grids, errors."""
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from taichi_porous.bench import reference as ref
from taichi_porous.errors import SolverError
from taichi_porous.grid import Grid
from taichi_porous.kernels import multigrid, poisson

METHODS = ("mgpcg", "mg", "sor", "jacobi")


# first in the file: its 128^3 grid sizes the shared 3D workspace, so it is compiled once
@pytest.mark.parametrize("method", ["mgpcg", "mg"])
def test_multigrid_iterations_are_grid_independent(method):
    counts = []
    for n in (128, 64, 32):
        grid, kappa, dirichlet = ref.obstacle_problem(n, contrast=1e4)
        res = poisson.solver_for(grid).solve(kappa, dirichlet, method=method, tol=1e-6)
        assert res.relres <= 1e-6
        counts.append(res.iterations)
    assert max(counts) <= 15, counts
    assert max(counts) - min(counts) <= 3, counts


def _manufactured(n: int, planar: bool, scale: float = 3.0):
    """kappa = exp(a.x) and u = sum_m exp(l_m.x) with l_m.(l_m + a) = 0, so that
    div(kappa grad u) = kappa (lap u + a.grad u) = 0 exactly. Dirichlet data: the exact u in the
    outermost layer of cells (the API's general form, solve_fixed); anisotropic spacing."""
    dim = 2 if planar else 3
    extent = np.array([1.0, 0.7, 0.45])
    shape = (n, n, 1) if planar else (n, n, n)
    spacing = tuple(extent[:dim] / n) + ((1.0,) if planar else ())
    grid = Grid((0.0, 0.0, 0.0), spacing, shape)
    x = grid.centers()[..., :dim]
    a = scale * np.array([0.8, -0.6, 0.5])[:dim]
    u = np.zeros(shape)
    for axis in range(dim):  # l = -a/2 + |a|/2 e_axis lies on the sphere l.(l + a) = 0
        lam = -a / 2 + np.linalg.norm(a) / 2 * np.eye(dim)[axis]
        assert abs(lam @ (lam + a)) < 1e-12
        u += np.exp(x @ lam)
    kappa = np.exp(x @ a)
    fixed = np.zeros(shape, bool)
    for axis in range(dim):
        sl = [slice(None)] * 3
        sl[axis] = 0
        fixed[tuple(sl)] = True
        sl[axis] = -1
        fixed[tuple(sl)] = True
    return grid, kappa, fixed, u


@pytest.mark.parametrize("planar,sizes", [(True, (16, 32, 64)), (False, (16, 32, 64))])
def test_second_order_with_anisotropic_spacing(planar, sizes):
    errors = []
    for n in sizes:
        grid, kappa, fixed, exact = _manufactured(n, planar)
        assert len(set(grid.spacing[: grid.ndim])) == grid.ndim  # hx != hy (!= hz)
        res = poisson.solver_for(grid).solve_fixed(kappa, fixed, exact, tol=1e-11)
        assert res.relres <= 1e-11
        errors.append(np.abs(res.u - exact)[~fixed].max())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(ratios >= 3.5), (errors, ratios)


@pytest.fixture(scope="module")
def contrast24():
    # larger Dirichlet balls than the benchmark's keep Jacobi's iteration count testable
    grid, kappa, dirichlet = ref.obstacle_problem(24, contrast=1e4, ball_radius=0.15)
    assert kappa.min() == pytest.approx(1e-4)
    system = ref.assemble_dirichlet(grid, kappa, dirichlet)
    return grid, kappa, dirichlet, system, ref.spsolve(system)


@pytest.mark.parametrize("method", METHODS)
def test_every_solver_agrees_with_spsolve(contrast24, method):
    grid, kappa, dirichlet, system, u_ref = contrast24
    res = poisson.solver_for(grid).solve(kappa, dirichlet, method=method, tol=1e-8, max_iter=60000)
    assert res.method == method and res.relres <= 1e-8
    assert system.relres(res.u) == pytest.approx(res.relres, rel=1e-3, abs=1e-11)  # same operator
    assert np.linalg.norm(res.u - u_ref) / np.linalg.norm(u_ref) <= 1e-5
    assert len(res.residual_history) == res.iterations + 1
    assert res.residual_history[0] == pytest.approx(1.0)  # x0 = 0: the residual is b
    assert res.u.dtype == np.float64 and res.u.shape == grid.shape
    np.testing.assert_array_equal(res.u[dirichlet == 1], 1.0)
    np.testing.assert_array_equal(res.u[dirichlet == 2], 0.0)


def test_maximum_principle_and_symmetric_flux():
    grid, kappa, dirichlet = ref.obstacle_problem(32, contrast=1e4)
    tol = 1e-8
    for method in ("mgpcg", "mg"):
        u = poisson.solver_for(grid).solve(kappa, dirichlet, method=method, tol=tol).u
        assert u.min() >= -1e-6 and u.max() <= 1 + 1e-6
    # swapping start and goal mirrors the potential: u' = 1 - u (linearity, exact uniqueness)
    swapped = np.where(dirichlet == 1, 2, np.where(dirichlet == 2, 1, 0)).astype(np.int8)
    v = poisson.solver_for(grid).solve(kappa, swapped, tol=tol).u
    np.testing.assert_allclose(u + v, 1.0, atol=1e-5)


def test_planar_grid_agrees_with_spsolve():
    grid, kappa, dirichlet = ref.obstacle_problem(96, planar=True, contrast=1e4)
    assert grid.planar
    u_ref = ref.spsolve(ref.assemble_dirichlet(grid, kappa, dirichlet))
    for method in ("mgpcg", "mg"):
        res = poisson.solver_for(grid).solve(kappa, dirichlet, method=method, tol=1e-9)
        assert res.iterations <= 15
        assert np.linalg.norm(res.u - u_ref) / np.linalg.norm(u_ref) <= 1e-6


def test_odd_sizes_and_warm_start():
    grid = Grid((0.0, 0.0, 0.0), (0.1, 0.13, 0.07), (23, 17, 9))
    rng = np.random.default_rng(1)
    kappa = np.exp(rng.normal(size=grid.shape))
    dirichlet = np.zeros(grid.shape, np.int8)
    dirichlet[2:4, 3:5, 1:3] = 1
    dirichlet[-3:, -4:, -2:] = 2
    solver = poisson.solver_for(grid)
    first = solver.solve(kappa, dirichlet, tol=1e-10)
    u_ref = ref.spsolve(ref.assemble_dirichlet(grid, kappa, dirichlet))
    # the stored conductances are float32: agreement to ~1e-7 relative, not 1e-10
    assert np.linalg.norm(first.u - u_ref) / np.linalg.norm(u_ref) <= 1e-6
    warm = solver.solve(kappa, dirichlet, tol=1e-8, x0=first.u)
    assert warm.iterations == 0 and warm.residual_history[0] <= 1e-8
    assert poisson.solver_for(grid) is solver


def _flat_cells(ratio: float, rng):
    """(grid, kappa, dirichlet, spsolve's u) on 32 x 32 x 8 cells ``ratio`` times wider than tall,
    15 % of them solid (kappa 1e-4), the rest log-normal."""
    grid = Grid((0.0, 0.0, 0.0), (ratio, ratio, 1.0), (32, 32, 8))
    kappa = np.where(rng.random(grid.shape) < 0.15, 1e-4, 1.0) * np.exp(0.3 * rng.normal(size=grid.shape))
    dirichlet = np.zeros(grid.shape, np.int8)
    dirichlet[2:4, 2:4, 3:5] = 1
    dirichlet[-4:-2, -4:-2, 3:5] = 2
    kappa[dirichlet != 0] = 1.0
    return grid, kappa, dirichlet, ref.spsolve(ref.assemble_dirichlet(grid, kappa, dirichlet))


@pytest.mark.parametrize("ratio", [1.0, 2.9, 3.5, 8.0])
def test_flat_cells_converge_and_agree_with_spsolve(ratio):
    """Cells ``ratio`` times wider than tall (a city over kilometres with few layers): halving
    every axis made the cycle diverge at 4; semi-coarsening keeps MGPCG and MG convergent."""
    grid, kappa, dirichlet, u_ref = _flat_cells(ratio, np.random.default_rng(3))
    for method in ("mgpcg", "mg"):
        res = poisson.solver_for(grid).solve(kappa, dirichlet, method=method, tol=1e-7)
        assert res.iterations <= (20 if method == "mgpcg" else 40), (method, res.iterations)
        assert np.linalg.norm(res.u - u_ref) / np.linalg.norm(u_ref) <= 1e-5


def test_line_relaxation_beats_the_point_smoother_on_flat_cells(monkeypatch):
    """Levels of flat cells smooth whole z rows (zebra line Gauss-Seidel): on cells 2, 4 and 8
    times wider than tall, with solid, MGPCG needs fewer iterations than with the point smoother,
    and both agree with an independent assembly. At 8:1 semi-coarsening makes the coarse levels
    cubes, smoothed by cells: one hierarchy mixes both. Cubes keep the point smoother."""
    rng = np.random.default_rng(5)
    problems = [(ratio, *_flat_cells(ratio, rng)) for ratio in (1.0, 2.0, 4.0, 8.0)]
    iterations = {}
    for line in (True, False):
        monkeypatch.setattr(multigrid, "LINE_RELAXATION", line)
        for ratio, grid, kappa, dirichlet, u_ref in problems:
            solver = poisson.PoissonSolver(grid)  # its levels read LINE_RELAXATION
            rows = [lay.rows for lay in solver.levels]
            assert rows[0] == (line and ratio > 1.0)
            if line and ratio == 8.0:
                assert rows[-2:] == [False, False] and rows[:3] == [True, True, True], rows
            res = solver.solve(kappa, dirichlet, method="mgpcg", tol=1e-7)
            assert res.relres <= 1e-7
            assert np.linalg.norm(res.u - u_ref) / np.linalg.norm(u_ref) <= 1e-6
            iterations[line, ratio] = res.iterations
    for ratio in (2.0, 4.0, 8.0):
        assert iterations[True, ratio] < iterations[False, ratio], iterations


@pytest.mark.parametrize("planar", [False, True])
def test_fused_small_levels_match_launches_per_level(planar):
    """The one-launch cycle of the small levels (W visits included), and of the whole hierarchy,
    does what the launches per level do: the same iterations and the same solution up to float32
    rounding; so do whole MGPCG iterations in one launch, split between the threads."""
    grid, kappa, dirichlet = ref.obstacle_problem(96 if planar else 40, planar=planar)
    solver = poisson.solver_for(grid)
    mg = poisson._workspace(grid.ndim, solver.cells).mg
    assert sum(lay.cells < multigrid.FUSE_MAX_CELLS_CPU for lay in solver.levels) >= 3
    assert solver.levels[0].cells <= multigrid.FUSE_WHOLE_MAX_CELLS_CPU
    default = (mg.fuse_max_cells, mg.fuse_whole_max_cells)
    results = []
    for fuse in ((multigrid.FUSE_MAX_CELLS_CPU, multigrid.FUSE_WHOLE_MAX_CELLS_CPU),
                 (multigrid.FUSE_MAX_CELLS_CPU, 0), (0, 0)):
        mg.fuse_max_cells, mg.fuse_whole_max_cells = fuse
        try:
            results.append(solver.solve(kappa, dirichlet, method="mgpcg", tol=1e-8))
        finally:
            mg.fuse_max_cells, mg.fuse_whole_max_cells = default
    *fused, per_level = results
    for f in fused:
        assert f.iterations == per_level.iterations
        assert np.abs(f.u - per_level.u).max() <= 1e-6
    # whole MGPCG iterations in one launch (the default here) against a launch per vector step
    # around the same one-launch cycle: the same operations, their sums in another order
    assert solver.fused_iterations()
    solver.mg_fused_pcg = False
    try:
        assert not solver.fused_iterations()
        stepped = solver.solve(kappa, dirichlet, method="mgpcg", tol=1e-8)
    finally:
        solver.mg_fused_pcg = True
    one_launch = results[0]
    assert one_launch.iterations == stepped.iterations
    np.testing.assert_allclose(one_launch.residual_history, stepped.residual_history, rtol=1e-5, atol=1e-14)
    assert np.abs(one_launch.u - stepped.u).max() <= 1e-10


_ONE_THREAD_SOLVE = textwrap.dedent("""
    import sys
    import numpy as np
    from taichi_porous import runtime
    runtime.init(arch="cpu", threads=1)
    from taichi_porous.bench import reference as ref
    from taichi_porous.kernels import poisson
    for n, planar in ((40, False), (96, True)):
        grid, kappa, dirichlet = ref.obstacle_problem(n, planar=planar)
        solver = poisson.solver_for(grid)
        assert solver.fused_iterations()
        res = solver.solve(kappa, dirichlet, method="mgpcg", tol=1e-8)
        np.save(f"{sys.argv[1]}/{n}.npy", res.u)
""")


def test_fused_iterations_give_the_same_bits_on_one_thread_as_on_all(tmp_path):
    """The fused MGPCG splits each step between the threads that run it, in fixed parts whose sums
    are added in order: one thread (a worker process of the processes engine) and every thread of
    this process give the same solution bit for bit, the one thread doing every part itself."""
    out = subprocess.run([sys.executable, "-c", _ONE_THREAD_SOLVE, str(tmp_path)], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    for n, planar in ((40, False), (96, True)):
        grid, kappa, dirichlet = ref.obstacle_problem(n, planar=planar)
        u = poisson.solver_for(grid).solve(kappa, dirichlet, method="mgpcg", tol=1e-8).u
        assert np.array_equal(u, np.load(tmp_path / f"{n}.npy"))


def test_fused_iterations_continue_across_launches(monkeypatch):
    """A solve that needs more iterations than one launch does carries r.z over to the next
    launch: the same iterations and residuals as a solve in one launch."""
    grid, kappa, dirichlet = ref.obstacle_problem(40)
    solver = poisson.solver_for(grid)
    whole = solver.solve(kappa, dirichlet, method="mgpcg", tol=1e-10)
    monkeypatch.setattr(poisson, "PCG_STEPS", 2)
    pieces = solver.solve(kappa, dirichlet, method="mgpcg", tol=1e-10)
    assert whole.iterations == pieces.iterations > 4
    assert whole.residual_history == pieces.residual_history
    assert np.array_equal(whole.u, pieces.u)


def test_bench_solve_times_fused_iterations_against_stepped_ones_on_one_problem():
    from taichi_porous.bench import solve

    r = solve.run(n=12, repeats=1, baselines=False, fused_n=16, rows_problems=0)
    assert "rows" not in r
    r = r["fused"]
    assert r["cells"] == 16**3 and r["applies"] == poisson.solver_for(ref.obstacle_problem(16)[0]).fused_iterations()
    assert r["fused"]["iterations"] == r["stepped"]["iterations"] > 0
    assert r["stepped_over_fused"] == r["stepped"]["seconds"] / r["fused"]["seconds"] > 0
    assert poisson.solver_for(ref.obstacle_problem(16)[0]).mg_fused_pcg  # left as it was


def test_bench_solve_times_rows_against_cells_on_the_bench_city_fields():
    """``bench solve``'s line-relaxation figures: the same planning fields of ``bench plan``'s
    city (flat cells) with rows and with the point smoother; rows take fewer iterations, both
    reach the tolerance by the reference matrix, and the switch is left as it was."""
    from taichi_porous.bench import solve

    r = solve.run(n=12, repeats=1, baselines=False, fused_n=None, rows_problems=2)["rows"]
    assert r["grid"] == [64, 64, 16] and r["aspect"] >= multigrid.LINE_MIN_ASPECT and r["problems"] == 2
    assert r["rows"]["levels_by_rows"] > 0 and r["cells"]["levels_by_rows"] == 0
    for name in ("rows", "cells"):
        assert r[name]["max_relres"] <= solve.TOL and len(r[name]["iterations"]) == 2
    assert all(a < b for a, b in zip(r["rows"]["iterations"], r["cells"]["iterations"]))
    assert r["cells_over_rows"] == r["cells"]["median_seconds"] / r["rows"]["median_seconds"] > 0
    assert multigrid.LINE_RELAXATION


def test_one_thread_per_cell_loops(monkeypatch):
    """The loop structure GPUs get (one thread per cell), compiled and checked on the CPU."""
    monkeypatch.setattr(multigrid, "ROW_LOOPS", False)
    monkeypatch.setattr(poisson, "_WORKSPACES", {})  # a fresh workspace compiles fresh kernels
    grid, kappa, dirichlet = ref.obstacle_problem(20, ball_radius=0.15)
    u_ref = ref.spsolve(ref.assemble_dirichlet(grid, kappa, dirichlet))
    for method in ("mgpcg", "sor"):  # every kernel kind: plain, coloured, reducing, transfers
        u = poisson.PoissonSolver(grid).solve(kappa, dirichlet, method=method, tol=1e-9).u
        assert np.linalg.norm(u - u_ref) / np.linalg.norm(u_ref) <= 1e-5
    # flat cells: the line sweeps (a thread per row there too) and the mixed hierarchy's per-level switch
    for ratio in (2.0, 8.0):
        grid, kappa, dirichlet, u_ref = _flat_cells(ratio, np.random.default_rng(3))
        solver = poisson.PoissonSolver(grid)
        assert solver.levels[0].rows
        res = solver.solve(kappa, dirichlet, method="mgpcg", tol=1e-9)
        assert res.iterations <= 10 and np.linalg.norm(res.u - u_ref) / np.linalg.norm(u_ref) <= 1e-6


def test_float64_runtime_in_a_subprocess():
    """runtime.init(precision="f64") must come first in a process: the whole hierarchy is then
    float64 and the solver reaches 1e-12 and agreement to round-off."""
    script = textwrap.dedent("""
        import numpy as np
        from taichi_porous import runtime
        runtime.init(arch="cpu", precision="f64")
        from taichi_porous.bench import reference as ref
        from taichi_porous.kernels import poisson
        grid, kappa, dirichlet = ref.obstacle_problem(16, contrast=1e4, ball_radius=0.15)
        u_ref = ref.spsolve(ref.assemble_dirichlet(grid, kappa, dirichlet))
        res = poisson.solver_for(grid).solve(kappa, dirichlet, tol=1e-12)
        err = np.linalg.norm(res.u - u_ref) / np.linalg.norm(u_ref)
        assert res.relres <= 1e-12 and err <= 1e-11, (res.relres, err)
        print("ok", res.iterations)
    """)
    env = {k: v for k, v in os.environ.items() if k != "TAICHI_POROUS_PRECISION"}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]


def test_divergence_raises_with_history():
    grid, kappa, dirichlet = ref.obstacle_problem(12, contrast=1e4)
    solver = poisson.PoissonSolver(grid)
    solver.sor_omega = 2.5  # outside (0, 2): SOR diverges
    with pytest.raises(SolverError) as info:
        solver.solve(kappa, dirichlet, method="sor", tol=1e-8)
    history = info.value.residual_history
    assert history[-1] > 1e3 * history[0]


def test_input_validation():
    grid, kappa, dirichlet = ref.obstacle_problem(8)
    solver = poisson.solver_for(grid)
    with pytest.raises(ValueError, match="method"):
        solver.solve(kappa, dirichlet, method="gauss")
    with pytest.raises(ValueError, match="kappa"):
        solver.solve(np.where(dirichlet == 0, 0.0, 1.0), dirichlet)
    with pytest.raises(ValueError, match="shape"):
        solver.solve(kappa[:-1], dirichlet[:-1])
    with pytest.raises(ValueError, match="Dirichlet"):
        solver.solve(kappa, np.zeros_like(dirichlet))
    with pytest.raises(ValueError, match="codes"):
        solver.solve(kappa, dirichlet * 2)
    only_goal = np.where(dirichlet == 1, 0, dirichlet).astype(np.int8)
    res = solver.solve(kappa, only_goal)  # b = 0: the solution is 0
    assert res.iterations == 0 and not res.u.any()


def _risk_steered_city(seed: int):
    """A risk-steered planning field of the scale bench's city (2 km, 48 towers, solved on 2 x 2 x 2
    blocks): the others' prediction sets as tubes of random risk over the towers' solid. Returns
    (field grid, kappa, dirichlet)."""
    from taichi_porous import obstacles, scenario
    from taichi_porous.bench.scenarios import random_city
    from taichi_porous.planning.field import FieldOptions, field_grid, problem

    s = scenario.from_dict(random_city(1, 0, cells=(128, 128, 16), size=(2000.0, 2000.0, 120.0), towers=48))
    g, solid = s.grid, obstacles.solid_mask(s, s.grid)
    c = g.centers()
    rng = np.random.default_rng(seed)
    frac = np.zeros(g.shape)
    for _ in range(rng.integers(20, 200)):
        a, b = rng.uniform(g.lo, g.hi), rng.uniform(g.lo, g.hi)
        t = np.clip((c - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        near = np.linalg.norm(c - a - t[..., None] * (b - a), axis=-1) < rng.uniform(20, 120)
        frac += near * rng.uniform(0.02, 0.5)
    risk = np.clip(rng.uniform(1, 8) * frac, 0, 1).astype(np.float32)
    free = np.argwhere(~solid)
    i, j = rng.integers(len(free), size=2)
    options = FieldOptions(coarsen=2)
    return (field_grid(g, options)[0], *problem(g, solid, c[tuple(free[i])], c[tuple(free[j])], risk, options))


def test_mgpcg_converges_where_the_w_cycle_preconditioner_is_indefinite():
    # Seeds whose W-cycle (found by a search over 60 seeds, 8 of them) made CG break down
    # (r.z < 0) and plain multigrid diverge: a 1000-agent bench run lost an agent's field so.
    # MGPCG must reach the tolerance anyway (by V-cycles, which are SPD) and agree with a direct
    # solve of the independent assembly.
    methods = []
    for seed in (8, 17, 26):
        grid, kappa, dirichlet = _risk_steered_city(seed)
        res = poisson.solver_for(grid).solve(kappa, dirichlet, method="mgpcg", tol=1e-8)
        methods.append(res.method)
        u_ref = ref.spsolve(ref.assemble_dirichlet(grid, kappa, dirichlet))
        assert res.relres <= 1e-8
        assert np.abs(res.u - u_ref).max() <= 1e-6, (seed, np.abs(res.u - u_ref).max())
    assert "mgpcg-v" in methods, methods  # the fallback was exercised
