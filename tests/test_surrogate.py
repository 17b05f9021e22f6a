"""Reduced-order warm start (paper section 5.3): the POD basis, the Galerkin guess, and that a
warm-started solve reaches the same solution in fewer iterations on unseen members of a family."""
import numpy as np
from click.testing import CliRunner

from taichi_porous import cli, scenario, surrogate
from taichi_porous.bench.scenarios import random_city
from taichi_porous.kernels.poisson import solver_for
from taichi_porous.planning.field import problem
from taichi_porous.planning.single import Context, PlannerOptions

CELLS = (32, 32, 8)


def _fleet(seed: int):
    # one city with 8 vertiports, fleets of 4 flying between them
    return scenario.from_dict(random_city(4, seed, cells=CELLS, map_seed=0, pads=8))


def test_basis_is_orthonormal_and_the_guess_saves_iterations_on_unseen_fleets():
    snaps, labels = [], []
    for seed in (1, 2, 3, 4, 5):
        grid, u, lab = surrogate.snapshots(_fleet(seed))
        snaps.append(u)
        labels += lab
    basis = surrogate.build(np.concatenate(snaps), grid, labels, max_modes=32)
    flat = basis.modes.reshape(len(basis.modes), -1).astype(np.float64)
    assert 2 <= len(basis.modes) <= 20
    assert np.allclose(flat @ flat.T, np.eye(len(flat)), atol=1e-4)
    rows = surrogate.check(basis, _fleet(11))
    cold = sum(r["cold_iterations"] for r in rows)
    warm = sum(r["warm_iterations"] for r in rows)
    assert warm <= 0.7 * cold, rows  # the target: >= 30 % of the iterations saved
    assert max(r["guess_error"] for r in rows) < 1e-2


def test_warm_start_reaches_the_same_solution():
    s = _fleet(7)
    grid, u, labels = surrogate.snapshots(s)
    basis = surrogate.build(u[:3], grid, labels[:3])
    ctx = Context.build(s, PlannerOptions(), "sequential")
    a = s.agents[3]
    kappa, dirichlet = problem(ctx.grid, ctx.solid, ctx.planar_point(a.start), ctx.planar_point(a.goal))
    solver = solver_for(ctx.grid)
    x0 = surrogate.guess(solver, basis, kappa, dirichlet)
    assert np.all(x0[dirichlet == 1] == 1.0) and np.all(x0[dirichlet == 2] == 0.0)
    cold = solver.solve(kappa, dirichlet, tol=1e-8)
    warm = solver.solve(kappa, dirichlet, tol=1e-8, x0=x0)
    assert np.linalg.norm(warm.u - cold.u) / np.linalg.norm(cold.u) <= 1e-6


def test_cli_build_check_and_a_basis_on_another_grid(tmp_path):
    basis = tmp_path / "basis.npz"
    r = CliRunner().invoke(cli.main, ["surrogate", "build", "scenarios/paper-fig6.toml", "--out", str(basis)])
    assert r.exit_code == 0, r.output
    assert basis.exists() and len(surrogate.load(basis).sources) == 3
    r = CliRunner().invoke(cli.main, ["surrogate", "check", str(basis), "scenarios/paper-fig11.toml", "--json"])
    assert r.exit_code == 0, r.output
    import json
    out = json.loads(r.output)
    assert out["problems"] == 2 and all(row["warm_iterations"] >= 0 for row in out["rows"])
    r = CliRunner().invoke(cli.main, ["plan", "scenarios/city3d.toml", "--surrogate", str(basis), "--out",
                                      str(tmp_path / "p.json"), "--quiet"])
    assert r.exit_code == 2
    assert "basis.npz: shape = [128, 128, 1]: expected a basis on the scenario's grid" in r.output
    assert not (tmp_path / "p.json").exists()
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    r = CliRunner().invoke(cli.main, ["plan", "scenarios/paper-fig6.toml", "--surrogate", str(bad), "--out",
                                      str(tmp_path / "p.json"), "--quiet"])
    assert r.exit_code == 2 and "bad.npz: <file>" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(cli.main, ["plan", "scenarios/paper-fig6.toml", "--surrogate", str(basis),
                                      "--field-coarsen", "2", "--out", str(tmp_path / "p.json"), "--quiet"])
    assert r.exit_code == 2 and "--field-coarsen = 2: expected 1 with --surrogate" in r.output, r.output
    assert not (tmp_path / "p.json").exists()
