"""Reduced-order warm start of the Darcy solves (paper section 5.3; DESIGN "Surrogate").

Basis. Snapshots are solved potentials ``u_j`` of one grid (every agent of a family of scenarios,
its field from the map alone). POD: the mean ``m`` and the ``k`` leading left singular vectors
``Phi`` of ``[u_j - m]`` (kept while they carry more than ``1 - energy`` of the variance, at most
``max_modes``).

Guess. For a new problem ``A u = b`` (its own kappa and Dirichlet cells) the guess is
``u0 = m' + Phi' z``: ``m'`` is the mean with the problem's Dirichlet values, ``Phi'`` the modes
with its Dirichlet cells zeroed, and ``z`` solves the Galerkin system ``Phi'^T A Phi' z = Phi'^T
(b - A m')``. A is symmetric positive definite on the free cells, so ``u0`` is the best point of
that affine space in the energy norm. MGPCG starts from it; its result is the same solution to
the same tolerance, reached in fewer iterations when the family resembles the problem. The
guess costs ``k`` operator products (one launch each) and a ``k x k`` solve.
"""
from __future__ import annotations

import io
import time
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .grid import Grid


@dataclass(frozen=True, eq=False)
class Basis:
    """POD basis of one grid's potentials. shape (3,) cells, spacing (3,) m, origin (3,) m;
    mean (nx, ny, nz) float32; modes (k, nx, ny, nz) float32, orthonormal over the cells;
    singular_values (k,); energy: the fraction of the snapshots' variance the modes carry;
    sources: what the snapshots came from (one label per snapshot)."""

    shape: tuple
    spacing: tuple
    origin: tuple
    mean: np.ndarray
    modes: np.ndarray
    singular_values: np.ndarray
    energy: float
    sources: tuple

    def fits(self, grid) -> bool:
        return Grid(self.origin, self.spacing, self.shape).same_cells(grid)

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(buf, shape=np.asarray(self.shape), spacing=np.asarray(self.spacing),
                            origin=np.asarray(self.origin), mean=self.mean, modes=self.modes,
                            singular_values=self.singular_values, energy=np.float64(self.energy),
                            sources=np.asarray(self.sources, dtype=str))
        return buf.getvalue()


def build(snapshots: np.ndarray, grid, sources=(), max_modes: int = 32, energy: float = 1.0 - 1e-6) -> Basis:
    """POD of snapshots (m, nx, ny, nz) solved on ``grid``; see the module doc."""
    u = np.asarray(snapshots, np.float64)
    if u.ndim != 4 or u.shape[1:] != tuple(grid.shape) or len(u) < 2:
        raise ValueError(f"snapshots: expected (m >= 2, {tuple(grid.shape)}), got {u.shape}")
    mean = u.mean(axis=0)
    x = (u - mean).reshape(len(u), -1)
    # the method of snapshots: eigenvectors of the m x m Gram matrix give the left singular vectors
    lam, v = np.linalg.eigh(x @ x.T)
    lam, v = np.clip(lam[::-1], 0.0, None), v[:, ::-1]
    total = lam.sum()
    if total <= 0:
        k = 0
    else:
        carried = np.cumsum(lam) / total
        k = int(min(max_modes, np.searchsorted(carried, energy) + 1, np.sum(lam > 1e-12 * lam[0])))
    sigma = np.sqrt(lam[:k])
    modes = (v[:, :k].T @ x) / sigma[:, None] if k else np.zeros((0, x.shape[1]))
    return Basis(tuple(int(n) for n in grid.shape), tuple(map(float, grid.spacing)), tuple(map(float, grid.origin)),
                 mean.astype(np.float32), modes.reshape(k, *grid.shape).astype(np.float32), sigma,
                 float(lam[:k].sum() / total) if total > 0 else 1.0, tuple(str(s) for s in sources))


def load(path) -> Basis:
    """Read a basis written by ``Basis.to_bytes``; bad files raise InputError (exit 2)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            parts = {k: z[k] for k in ("shape", "spacing", "origin", "mean", "modes", "singular_values", "energy",
                                       "sources")}
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(path, "<file>", str(exc).split("\n")[0], "a basis written by `taichi-porous surrogate build`")
    shape = tuple(int(n) for n in parts["shape"])
    if parts["mean"].shape != shape or parts["modes"].shape[1:] != shape:
        raise InputError(path, "modes", list(parts["modes"].shape), f"(k, {shape}) like mean")
    return Basis(shape, tuple(map(float, parts["spacing"])), tuple(map(float, parts["origin"])),
                 parts["mean"].astype(np.float32), parts["modes"].astype(np.float32),
                 parts["singular_values"].astype(np.float64), float(parts["energy"]),
                 tuple(str(s) for s in parts["sources"]))


def guess(solver, basis: Basis, kappa: np.ndarray, dirichlet: np.ndarray) -> np.ndarray:
    """The Galerkin-projected reduced solution (nx, ny, nz) float64 of ``solver.solve(kappa,
    dirichlet)`` (``solver``: a ``kernels.poisson.PoissonSolver`` on the basis's grid)."""
    d = np.asarray(dirichlet)
    fixed = d != 0
    mean = np.where(fixed, (d == 1).astype(np.float64), basis.mean.astype(np.float64))
    if len(basis.modes) == 0:
        return mean
    modes = np.where(fixed[None], 0.0, basis.modes.astype(np.float64))
    r, av = solver.products(kappa, d, mean, modes)
    k = len(modes)
    flat, aflat = modes.reshape(k, -1), av.reshape(k, -1)
    g = flat @ aflat.T
    g = 0.5 * (g + g.T)
    rhs = flat @ r.reshape(-1)
    # a mode all inside the Dirichlet set has a zero row: lstsq gives it z = 0
    z = np.linalg.lstsq(g, rhs, rcond=1e-10)[0]
    return mean + np.tensordot(z, modes, axes=1)


def snapshots(scenario, tol: float = 1e-6):
    """Every agent's potential from the map alone (start to goal), as the planners solve it first.
    Returns (grid, u (m, nx, ny, nz) float64, labels)."""
    from .planning.field import potential
    from .planning.single import Context, PlannerOptions

    ctx = Context.build(scenario, PlannerOptions(), "sequential")
    out, labels = [], []
    for a in scenario.agents:
        res = potential(ctx.grid, ctx.solid, ctx.planar_point(a.start), ctx.planar_point(a.goal), tol=tol)
        out.append(res.u)
        labels.append(f"{scenario.name}:{a.id}")
    return ctx.grid, np.asarray(out), labels


def check(basis: Basis, scenario) -> list[dict]:
    """For every agent of ``scenario``: MGPCG from zero and from the reduced guess (iterations, s,
    the guess's own seconds; kernels compiled beforehand), and the guess's relative error against
    the solution (free cells)."""
    from .kernels.poisson import solver_for
    from .planning.field import problem
    from .planning.single import Context, PlannerOptions

    ctx = Context.build(scenario, PlannerOptions(), "sequential")
    if not basis.fits(ctx.grid):
        raise InputError(scenario.name, "domain", list(ctx.grid.shape), f"the basis's grid {list(basis.shape)}")
    solver = solver_for(ctx.grid)
    rows = []
    for i, a in enumerate(scenario.agents):
        kappa, dirichlet = problem(ctx.grid, ctx.solid, ctx.planar_point(a.start), ctx.planar_point(a.goal))
        if i == 0:  # compile (or load) the kernels outside the timings
            guess(solver, basis, kappa, dirichlet)
            solver.solve(kappa, dirichlet, x0=np.zeros_like(kappa))
        cold = solver.solve(kappa, dirichlet)
        t0 = time.perf_counter()
        x0 = guess(solver, basis, kappa, dirichlet)
        guess_s = time.perf_counter() - t0
        warm = solver.solve(kappa, dirichlet, x0=x0)
        free = dirichlet == 0
        err = float(np.linalg.norm((x0 - cold.u)[free]) / max(np.linalg.norm(cold.u[free]), 1e-300))
        rows.append({"agent": a.id, "cold_iterations": cold.iterations, "cold_seconds": cold.seconds,
                     "warm_iterations": warm.iterations, "warm_seconds": warm.seconds + guess_s,
                     "guess_seconds": guess_s, "guess_relres": warm.residual_history[0], "guess_error": err})
    return rows
