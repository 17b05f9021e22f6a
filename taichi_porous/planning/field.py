"""One agent's Darcy field and its candidate streamlines (DESIGN section 4, "Field").

The medium: permeability from the static solid (already dilated by the clearance) and an optional
risk field in [0, 1]; Dirichlet ``u = 1`` on a ball around the start (source) and ``u = 0`` on a ball
around the goal (sink); streamlines of ``v = -kappa grad u`` seeded on the start ball, flux-weighted.
This module is a thin planner-side composition of kernels; it knows nothing of other agents.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SolverError
from ..grid import Grid
from ..kernels import permeability as perm
from ..kernels import poisson, streamlines


@dataclass(frozen=True)
class FieldOptions:
    solver: str = "mgpcg"
    # relative residual of a planning field. 1e-4 gives the same families on the bench city in 2/3
    # of the iterations, but every agent recomputes the others' families, and parallel sums make
    # the solve's last digits vary with the thread count: a tight tolerance keeps that variation
    # (and so the chance that a near-tie between candidates resolves differently) negligible
    tol: float = 1e-6
    seeds: int = 64
    ball_cells: float = 1.5  # Dirichlet ball radius in cells of the finest axis
    kappa_solid: float = 1e-4
    kappa_min: float = 1e-3
    risk_power: float = 2.0
    surrogate: object = None  # a surrogate.Basis on this grid: MGPCG starts from its reduced solution
    # solve on blocks of coarsen cells per axis (``field_grid``): ~coarsen^3 fewer unknowns; the
    # streamlines still stop at the scenario grid's solid, and paths are checked on it
    coarsen: int = 1


@dataclass(frozen=True)
class Field:
    """grid: the field grid (``field_grid``); u, kappa: on it; dirichlet: int8 on it, 1 start
    ball, 2 goal ball; lines: the streamlines traced in the Darcy velocity
    (``streamlines.darcy_velocity(grid, kappa, u)``)."""

    grid: Grid
    u: np.ndarray
    kappa: np.ndarray
    dirichlet: np.ndarray
    solve: poisson.SolveResult
    lines: streamlines.Streamlines
    ball_radius: float


def field_grid(grid: Grid, options: FieldOptions) -> tuple[Grid, tuple[int, int, int]]:
    """(grid the Darcy problem is solved on, cells of ``grid`` per field cell along each axis):
    ``grid`` itself, or with ``options.coarsen`` > 1 its blocks (``Grid.blocks``)."""
    if options.coarsen <= 1:
        return grid, (1, 1, 1)
    return grid.blocks(options.coarsen)


def ball_radius(grid: Grid, options: FieldOptions) -> float:
    return options.ball_cells * min(grid.spacing[: grid.ndim])


def dirichlet_mask(grid: Grid, start, goal, radius: float) -> np.ndarray:
    """int8 (nx, ny, nz): 1 in cells whose centre is within ``radius`` of the start (always at least
    the start's own cell), 2 likewise around the goal. Only a bounding box of cells is visited."""
    mask = np.zeros(grid.shape, np.int8)
    h = np.asarray(grid.spacing)
    for value, p in ((1, start), (2, goal)):
        p = np.asarray(p, float)
        if grid.planar:
            p = np.array([p[0], p[1], grid.z_plane])
        lo = np.maximum(np.floor((p - radius - grid.lo) / h).astype(int), 0)
        hi = np.minimum(np.ceil((p + radius - grid.lo) / h).astype(int) + 1, grid.shape)
        axes = [grid.origin[a] + (np.arange(lo[a], hi[a]) + 0.5) * h[a] for a in range(3)]
        cx, cy, cz = np.meshgrid(*axes, indexing="ij")
        d2 = (cx - p[0]) ** 2 + (cy - p[1]) ** 2 + (0 if grid.planar else (cz - p[2]) ** 2)
        box = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        box[d2 <= radius**2] = value
        mask[tuple(grid.cell_of(p))] = value
    return mask


def problem(grid: Grid, solid: np.ndarray, start, goal, risk=None, options: FieldOptions = FieldOptions()):
    """(kappa, dirichlet int8) of one agent's Darcy problem on ``field_grid(grid, options)``; solid
    and risk are on ``grid``. A field cell's permeability is the geometric mean of its cells'
    (the usual upscaling of a heterogeneous medium: a block half solid conducts ~1 % of a free one)."""
    fgrid, factors = field_grid(grid, options)
    kappa = perm.permeability(risk, solid, kappa_solid=options.kappa_solid, kappa_min=options.kappa_min,
                              power=options.risk_power, factors=factors)
    return kappa, dirichlet_mask(fgrid, start, goal, ball_radius(fgrid, options))


def potential(grid: Grid, solid: np.ndarray, start, goal, risk=None, options: FieldOptions = FieldOptions(),
              tol: float | None = None, kappa=None, dirichlet=None, x0=None) -> poisson.SolveResult:
    """Solve one agent's problem (``problem`` unless kappa and dirichlet are given) to ``tol``
    (default ``options.tol``) from ``x0`` (nx, ny, nz), else from the surrogate's reduced solution
    when ``options.surrogate``, else from zero."""
    if kappa is None:
        kappa, dirichlet = problem(grid, solid, start, goal, risk, options)
    tol = options.tol if tol is None else tol
    solver = poisson.solver_for(field_grid(grid, options)[0])
    if x0 is None and options.surrogate is not None:
        from .. import surrogate

        x0 = surrogate.guess(solver, options.surrogate, kappa, dirichlet)
    try:
        return solver.solve(kappa, dirichlet, method=options.solver, tol=tol, x0=x0)
    except SolverError:
        if x0 is None:
            raise
        # a warm start is another problem's potential: from zero the iteration owes it nothing
        return solver.solve(kappa, dirichlet, method=options.solver, tol=tol, x0=None)


def solve_field(grid: Grid, solid: np.ndarray, start, goal, *, max_length: float, risk=None,
                options: FieldOptions = FieldOptions(), x0=None) -> Field:
    """Solve one source-sink Darcy problem and trace ``options.seeds`` streamlines.

    solid: bool (nx, ny, nz); risk: float (nx, ny, nz) in [0, 1] or None; max_length: streamline
    length cap (m), e.g. ``v_max * (T - t0)``; x0: initial guess of the potential (see ``potential``)
    on the field grid. The streamlines stop at ``solid`` whatever the field grid.
    """
    fgrid, _ = field_grid(grid, options)
    r = ball_radius(fgrid, options)
    kappa, dirichlet = problem(grid, solid, start, goal, risk, options)
    result = potential(grid, solid, start, goal, options=options, kappa=kappa, dirichlet=dirichlet, x0=x0)
    step = 0.5 * min(fgrid.spacing[: fgrid.ndim])
    # the length cap stops a streamline first; the point budget is rounded up to 2 values per
    # octave, so that agents of different deadlines share a few cached tracers (a new one per
    # agent allocated its buffers and uploaded the solid again)
    needed = int(np.ceil(max_length / step)) + 8
    max_points = int(np.ceil(2.0 ** (np.ceil(2.0 * np.log2(needed)) / 2.0)))
    start_pt = np.asarray(start, float)
    goal_pt = np.asarray(goal, float)
    if grid.planar:
        start_pt = np.array([start_pt[0], start_pt[1], grid.z_plane])
        goal_pt = np.array([goal_pt[0], goal_pt[1], grid.z_plane])
    tracer = streamlines.tracer_for(fgrid, max_points)
    tracer.load_darcy(kappa, result.u)  # the velocity goes straight into the tracer
    seeds = streamlines.seed_points(start_pt, r, options.seeds, grid.planar, velocity_sampler=tracer.sampler())
    lines = tracer.trace(None, solid, seeds, goal_pt, r, step, max_length)
    return Field(fgrid, result.u, kappa, dirichlet, result, lines, r)
