"""Independent reference for the Poisson solver: the same discretisation assembled with
scipy.sparse from numpy (no Taichi), and the benchmark's obstacle problem.

The operator is eq. 5 of the paper in flux form: the face between two cells conducts
``harmonic(kappa_a, kappa_b) * area / distance``; walls conduct nothing; Dirichlet cells are
eliminated, so ``A`` acts on the free cells and ``b`` is the flux their Dirichlet neighbours drive.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..grid import Grid


@dataclass(frozen=True)
class System:
    """A: (m, m) CSR on the free cells; b: (m,); free: flat indices (C order) of the free cells in
    the grid; fixed_values: float64 (nx, ny, nz), u in Dirichlet cells and 0 elsewhere."""

    A: sp.csr_matrix
    b: np.ndarray
    free: np.ndarray
    fixed_values: np.ndarray

    def expand(self, u_free: np.ndarray) -> np.ndarray:
        """(m,) free-cell values -> (nx, ny, nz) field with the Dirichlet values."""
        u = self.fixed_values.copy().ravel()
        u[self.free] = u_free
        return u.reshape(self.fixed_values.shape)

    def relres(self, u: np.ndarray) -> float:
        """||b - A u_f|| / ||b|| of a full (nx, ny, nz) field."""
        r = self.b - self.A @ np.asarray(u, np.float64).ravel()[self.free]
        return float(np.linalg.norm(r) / np.linalg.norm(self.b))


def assemble(grid: Grid, kappa: np.ndarray, fixed: np.ndarray, values: np.ndarray) -> System:
    """kappa: (nx, ny, nz) > 0; fixed: bool (nx, ny, nz) Dirichlet cells; values: u there."""
    shape = grid.shape
    n = int(np.prod(shape))
    kap = np.asarray(kappa, np.float64)
    fixed = np.asarray(fixed, bool)
    h = np.asarray(grid.spacing, float)
    axes = 2 if grid.planar else 3
    index = np.arange(n).reshape(shape)
    rows, cols, vals = [], [], []
    diag = np.zeros(n)
    for a in range(axes):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[a], hi[a] = slice(0, -1), slice(1, None)
        ka, kb = kap[tuple(lo)], kap[tuple(hi)]
        area = np.prod(np.delete(h[:axes], a))
        g = (2.0 * ka * kb / (ka + kb) * area / h[a]).ravel()
        i, j = index[tuple(lo)].ravel(), index[tuple(hi)].ravel()
        np.add.at(diag, i, g)
        np.add.at(diag, j, g)
        rows += [i, j]
        cols += [j, i]
        vals += [-g, -g]
    full = sp.csr_matrix((np.concatenate(vals + [diag]),
                          (np.concatenate(rows + [np.arange(n)]), np.concatenate(cols + [np.arange(n)]))),
                         shape=(n, n))
    free = np.flatnonzero(~fixed.ravel())
    dir_idx = np.flatnonzero(fixed.ravel())
    fixed_values = np.where(fixed, np.asarray(values, np.float64), 0.0)
    A = full[free][:, free].tocsr()
    b = -(full[free][:, dir_idx] @ fixed_values.ravel()[dir_idx])
    return System(A, b, free, fixed_values)


def assemble_dirichlet(grid: Grid, kappa: np.ndarray, dirichlet: np.ndarray) -> System:
    """Codes as for PoissonSolver.solve: 1 -> u = 1, 2 -> u = 0, 0 unknown."""
    d = np.asarray(dirichlet)
    return assemble(grid, kappa, d != 0, (d == 1).astype(np.float64))


def spsolve(system: System) -> np.ndarray:
    """Direct solution as a full (nx, ny, nz) field."""
    import scipy.sparse.linalg as spla

    return system.expand(spla.spsolve(system.A.tocsc(), system.b))


def obstacle_problem(n: int, planar: bool = False, contrast: float = 1e4, ball_radius: float = 0.06):
    """The benchmark's medium on the unit cube (square when planar), n cells per axis: a few boxes
    of kappa 1/contrast in kappa 1, a start ball (code 1) and a goal ball (code 2) of radius
    ``ball_radius`` (at least their centres' cells) between them.
    Returns (grid, kappa float64 (nx, ny, nz), dirichlet int8 (nx, ny, nz))."""
    shape = (n, n, 1) if planar else (n, n, n)
    grid = Grid((0.0, 0.0, 0.0), (1.0 / n, 1.0 / n, 1.0 if planar else 1.0 / n), shape)
    c = grid.centers()
    x, y, z = c[..., 0], c[..., 1], c[..., 2]
    if planar:
        z = np.full_like(x, 0.5)
    kappa = np.ones(shape)
    boxes = [((0.30, 0.05, 0.00), (0.42, 0.75, 0.80)),
             ((0.58, 0.25, 0.20), (0.70, 0.95, 1.00)),
             ((0.10, 0.45, 0.40), (0.28, 0.58, 0.65)),
             ((0.75, 0.10, 0.55), (0.92, 0.22, 0.90))]
    for lo, hi in boxes:
        inside = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2])
        kappa[inside] = 1.0 / contrast
    dirichlet = np.zeros(shape, np.int8)
    for code, p in ((1, (0.15, 0.2, 0.3)), (2, (0.85, 0.8, 0.7))):
        d2 = (x - p[0]) ** 2 + (y - p[1]) ** 2 + (0 if planar else (z - p[2]) ** 2)
        ball = d2 <= ball_radius**2
        ball[tuple(grid.cell_of(np.array([p[0], p[1], p[2] if not planar else 0.5])))] = True
        dirichlet[ball] = code
    return grid, kappa, dirichlet
