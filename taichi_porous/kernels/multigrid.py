"""Geometric multigrid hierarchy for ``A e = r``, the cell-centred ``-div(kappa grad .)`` operator.

Storage. Every quantity of every level lives in one flat Taichi field (one per quantity), level
``l`` at ``Layout.offset``, its cells padded by one ghost layer on each side of every axis (x, y
only when planar). Kernels take a level's geometry as a runtime vector, so one compiled kernel
serves all levels; ghosts hold zero and their face conductances are zero, so stencils need no
boundary branches (no-flux walls).

Operator (flux form). ``c_a[cell]`` is the conductance of the face between ``cell`` and its +a
neighbour (``kappa_face * area / distance``, times one constant); it is zero at walls and at every
face of a Dirichlet cell: a free cell's faces to Dirichlet cells are summed into its ``sink``
instead, so ``(A e)_c = sum_faces G (e_c - e_nb) + sink_c e_c`` and Dirichlet cells (``mask`` != 0)
are decoupled, their correction 0.

Coarsening. Each axis with more than one cell is halved, rounded up. A coarse face conductance
is half the sum of the fine conductances it covers (the fine face kappas averaged over the coarse
face, rediscretised at twice the spacing); a coarse sink is the sum of its children's, so the
coarse grid conducts into the Dirichlet set exactly what the fine grid does (with a few Dirichlet
cells the slowest error is almost constant, and this is what damps it); a coarse cell is Dirichlet
when all its children are. Interpolation is (tri)linear between cell centres, restriction its
transpose. The smoother is red-black Gauss-Seidel/SOR, red-then-black before the coarse
correction and black-then-red after it, and the coarsest level gets symmetric lexicographic
Gauss-Seidel sweeps, so the V-cycle is a symmetric operator and can precondition CG.

Loops. On CPUs a thread walks a row of the last grid axis (contiguous in memory, no index
division per cell); on GPUs one thread per cell.
"""
from dataclasses import dataclass

import taichi as ti

from .. import runtime
from ..grid import Grid

GEOM = ti.types.vector(7, ti.i32)  # (offset, nx, ny, nz, stride_x, stride_y, stride_z)
COARSEST_MAX_CELLS_PER_AXIS = 4


def _row_loops() -> bool:
    """True on CPU backends, where a thread handles a contiguous row (read at compile time)."""
    return ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)


@dataclass(frozen=True)
class Layout:
    """One level: ``shape`` cells, stored from flat index ``offset`` over ``size`` padded slots."""

    shape: tuple[int, int, int]
    offset: int
    strides: tuple[int, int, int]
    size: int

    @staticmethod
    def of(shape, offset: int, planar: bool) -> "Layout":
        nx, ny, nz = (int(n) for n in shape)
        if planar:
            strides, size = (ny + 2, 1, 0), (nx + 2) * (ny + 2)
        else:
            strides, size = ((ny + 2) * (nz + 2), nz + 2, 1), (nx + 2) * (ny + 2) * (nz + 2)
        return Layout((nx, ny, nz), int(offset), strides, size)

    @property
    def geom(self):
        return GEOM(self.offset, *self.shape, *self.strides)

    @property
    def cells(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]


def layouts(grid: Grid) -> list[Layout]:
    """Levels from ``grid`` down to the first with at most COARSEST_MAX_CELLS_PER_AXIS per axis."""
    out = [Layout.of(grid.shape, 0, grid.planar)]
    g = grid
    while max(g.shape) > COARSEST_MAX_CELLS_PER_AXIS:
        g = g.coarsened()
        out.append(Layout.of(g.shape, out[-1].offset + out[-1].size, grid.planar))
    return out


# ---------------------------------------------------------------------------------------------
# Loop drivers: ``body(I, c, g, a, b, q)`` for every cell (or every cell of one colour) of the
# level ``g``; I = (i, j, k), c = flat index, a and b = template passthroughs, q = any value.


@ti.func
def flat_index(g, i, j, k):
    return g[0] + (i + 1) * g[4] + (j + 1) * g[5] + (k + 1) * g[6]


@ti.func
def for_cells(g, color: ti.template(), dim: ti.template(), body: ti.template(), a: ti.template(),
              b: ti.template(), q):
    """color: -1 every cell, 0 red ((i+j+k) even), 1 black."""
    if ti.static(_row_loops() and dim == 3):
        for i, j in ti.ndrange(g[1], g[2]):
            base = flat_index(g, i, j, 0)
            if ti.static(color < 0):
                for k in range(g[3]):
                    body(ti.Vector([i, j, k]), base + k, g, a, b, q)
            else:
                k0 = (i + j + color) % 2
                for t in range((g[3] - k0 + 1) // 2):
                    body(ti.Vector([i, j, k0 + 2 * t]), base + k0 + 2 * t, g, a, b, q)
    elif ti.static(_row_loops()):
        for i in range(g[1]):
            base = flat_index(g, i, 0, 0)
            if ti.static(color < 0):
                for j in range(g[2]):
                    body(ti.Vector([i, j, 0]), base + j, g, a, b, q)
            else:
                j0 = (i + color) % 2
                for t in range((g[2] - j0 + 1) // 2):
                    body(ti.Vector([i, j0 + 2 * t, 0]), base + j0 + 2 * t, g, a, b, q)
    else:
        for i, j, k in ti.ndrange(g[1], g[2], g[3]):
            if ti.static(color < 0) or (i + j + k) % 2 == color:
                body(ti.Vector([i, j, k]), flat_index(g, i, j, k), g, a, b, q)


@ti.func
def sum_cells(g, dim: ti.template(), body: ti.template(), a: ti.template(), b: ti.template(), q):
    """Sum of ``body(...)`` (float64) over every cell of level ``g``."""
    acc = ti.f64(0.0)
    if ti.static(_row_loops() and dim == 3):
        for i, j in ti.ndrange(g[1], g[2]):
            base = flat_index(g, i, j, 0)
            for k in range(g[3]):
                acc += body(ti.Vector([i, j, k]), base + k, g, a, b, q)
    elif ti.static(_row_loops()):
        for i in range(g[1]):
            base = flat_index(g, i, 0, 0)
            for j in range(g[2]):
                acc += body(ti.Vector([i, j, 0]), base + j, g, a, b, q)
    else:
        for i, j, k in ti.ndrange(g[1], g[2], g[3]):
            acc += body(ti.Vector([i, j, k]), flat_index(g, i, j, k), g, a, b, q)
    return acc


@ti.data_oriented
class Hierarchy:
    """Fields and kernels of all levels. ``c0, c1, c2, mask`` of level 0 and ``r`` of level 0 are
    written by the owner (the Poisson solver); ``setup()`` builds the coarse levels, ``vcycle()``
    overwrites ``e`` of level 0 with one V-cycle's approximation of ``A^-1 r``."""

    def __init__(self, grid: Grid, nu: int = 2, gamma: int = 2, omega: float = 1.0, coarse_sweeps: int = 40) -> None:
        runtime.ensure()
        self.grid = grid
        self.dim = grid.ndim
        self.real = runtime.real_dtype()
        self.levels = layouts(grid)
        self.nu, self.omega, self.coarse_sweeps = int(nu), float(omega), int(coarse_sweeps)
        self.gamma = int(gamma)

        total = self.levels[-1].offset + self.levels[-1].size
        self.e = ti.field(self.real, total)  # correction
        self.r = ti.field(self.real, total)  # right-hand side (residual being corrected)
        self.c0 = ti.field(self.real, total)
        self.c1 = ti.field(self.real, total)
        self.c2 = ti.field(self.real, total) if self.dim == 3 else None
        self.sink = ti.field(self.real, total)  # conductance into Dirichlet neighbours
        self.mask = ti.field(ti.i8, total)  # != 0: Dirichlet cell

    # -- stencil -------------------------------------------------------------------------------

    @ti.func
    def apply(self, u: ti.template(), c, g):
        """(-(A u)_c, A_cc) at flat index c of level g, for any field u laid out like level g (the
        first in u's dtype)."""
        uc = u[c]
        gp0, gm0 = self.c0[c], self.c0[c - g[4]]
        gp1, gm1 = self.c1[c], self.c1[c - g[5]]
        s = gp0 * (u[c + g[4]] - uc) + gm0 * (u[c - g[4]] - uc) \
            + gp1 * (u[c + g[5]] - uc) + gm1 * (u[c - g[5]] - uc)
        d = gp0 + gm0 + gp1 + gm1 + self.sink[c]
        if ti.static(self.dim == 3):
            gp2, gm2 = self.c2[c], self.c2[c - g[6]]
            s += gp2 * (u[c + g[6]] - uc) + gm2 * (u[c - g[6]] - uc)
            d += gp2 + gm2
        return s - self.sink[c] * uc, d

    @ti.func
    def diag(self, c, g):
        """A_cc at flat index c of level g."""
        d = self.c0[c] + self.c0[c - g[4]] + self.c1[c] + self.c1[c - g[5]] + self.sink[c]
        if ti.static(self.dim == 3):
            d += self.c2[c] + self.c2[c - g[6]]
        return d

    # -- smoothing ----------------------------------------------------------------------------

    @ti.func
    def _relax(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), omega):
        if self.mask[c] == 0:
            s, d = self.apply(self.e, c, g)
            self.e[c] += omega * (self.r[c] + s) / d

    @ti.func
    def _relax_from_zero(self, I, c, g, color: ti.template(), unused_b: ti.template(), omega):
        # the first half sweep from e = 0 writes every cell: `color` relaxed, the other zeroed
        v = ti.cast(0, self.real)
        if (I[0] + I[1] + I[2]) % 2 == color and self.mask[c] == 0:
            v = omega * self.r[c] / self.diag(c, g)
        self.e[c] = v

    @ti.kernel
    def _smooth(self, g: GEOM, color: ti.template(), first: ti.template(), omega: ti.f64):
        w = ti.cast(omega, self.real)
        if ti.static(first):
            for_cells(g, -1, self.dim, self._relax_from_zero, color, None, w)
        else:
            for_cells(g, color, self.dim, self._relax, None, None, w)

    def sweep(self, level: int, order: str = "rb", first: bool = False) -> None:
        """One red-black sweep of level ``level`` in ``order`` ("rb" or "br"); ``first``: e = 0 before."""
        g = self.levels[level].geom
        colors = (0, 1) if order == "rb" else (1, 0)
        self._smooth(g, colors[0], first, self.omega)
        self._smooth(g, colors[1], False, self.omega)

    # -- transfers ----------------------------------------------------------------------------

    @ti.func
    def _children_range(self, I, gf):
        """Per axis: first child index and child count (1 or 2) of coarse cell I in level gf."""
        lo = ti.Vector([0, 0, 0])
        cnt = ti.Vector([1, 1, 1])
        for a in ti.static(range(3)):
            if gf[1 + a] > 1:
                lo[a] = 2 * I[a]
                cnt[a] = ti.min(2, gf[1 + a] - 2 * I[a])
            else:
                lo[a] = I[a]
        return lo, cnt

    @ti.func
    def _coarsen_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), gf):
        lo, cnt = self._children_range(I, gf)
        m = 1
        sk = ti.cast(0, self.real)
        g0 = ti.cast(0, self.real)
        g1 = ti.cast(0, self.real)
        g2 = ti.cast(0, self.real)
        for di, dj, dk in ti.ndrange(cnt[0], cnt[1], cnt[2]):
            f = flat_index(gf, lo[0] + di, lo[1] + dj, lo[2] + dk)
            m = ti.min(m, ti.cast(self.mask[f] != 0, ti.i32))
            sk += self.sink[f]
            # the fine faces on the coarse cell's +a face: children with the last index along a
            if di == cnt[0] - 1 and cnt[0] == 2:
                g0 += self.c0[f]
            if dj == cnt[1] - 1 and cnt[1] == 2:
                g1 += self.c1[f]
            if ti.static(self.dim == 3):
                if dk == cnt[2] - 1 and cnt[2] == 2:
                    g2 += self.c2[f]
        self.mask[c] = ti.cast(m, ti.i8)
        self.sink[c] = sk
        # a coarse cell with a single child along a is the last one: its +a face is the wall
        self.c0[c] = 0.5 * g0
        self.c1[c] = 0.5 * g1
        if ti.static(self.dim == 3):
            self.c2[c] = 0.5 * g2

    @ti.kernel
    def _coarsen(self, gf: GEOM, gc: GEOM):
        for_cells(gc, -1, self.dim, self._coarsen_cell, None, None, gf)

    @ti.func
    def _restrict_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), gf):
        # r_coarse = P^T (r - A e)_fine: the sum of the children's residuals
        lo, cnt = self._children_range(I, gf)
        acc = ti.cast(0, self.real)
        if self.mask[c] == 0:
            for di, dj, dk in ti.ndrange(cnt[0], cnt[1], cnt[2]):
                f = flat_index(gf, lo[0] + di, lo[1] + dj, lo[2] + dk)
                if self.mask[f] == 0:
                    s, d = self.apply(self.e, f, gf)
                    acc += self.r[f] + s
        self.r[c] = acc

    @ti.kernel
    def _restrict(self, gf: GEOM, gc: GEOM):
        for_cells(gc, -1, self.dim, self._restrict_cell, None, None, gf)

    @ti.func
    def _prolong_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), gc):
        if self.mask[c] == 0:
            J = ti.Vector([I[0], I[1], I[2]])
            for a in ti.static(range(3)):
                if g[1 + a] > 1:
                    J[a] = I[a] // 2
            self.e[c] += self.e[flat_index(gc, J[0], J[1], J[2])]

    @ti.kernel
    def _prolong(self, gf: GEOM, gc: GEOM):
        for_cells(gf, -1, self.dim, self._prolong_cell, None, None, gc)

    @ti.kernel
    def _coarse_solve(self, g: GEOM, sweeps: ti.i32):
        # a handful of cells: one thread, symmetric Gauss-Seidel (forward then backward) from 0
        ti.loop_config(serialize=True)
        for _ in range(1):
            for i, j, k in ti.ndrange(g[1], g[2], g[3]):
                self.e[flat_index(g, i, j, k)] = 0
            for _sweep in range(sweeps):
                for t in range(2 * g[1] * g[2] * g[3]):
                    n = t if t < g[1] * g[2] * g[3] else 2 * g[1] * g[2] * g[3] - 1 - t
                    c = flat_index(g, n // (g[2] * g[3]), (n // g[3]) % g[2], n % g[3])
                    if self.mask[c] == 0:
                        s, d = self.apply(self.e, c, g)
                        if d > 0:
                            self.e[c] += (self.r[c] + s) / d

    # -- host ---------------------------------------------------------------------------------

    def setup(self) -> None:
        """Coarse conductances and masks from level 0's (call after level 0 changed)."""
        for fine, coarse in zip(self.levels[:-1], self.levels[1:]):
            self._coarsen(fine.geom, coarse.geom)

    def vcycle(self) -> None:
        """e(level 0) <- V(nu, nu) approximation of A^-1 r(level 0)."""
        self.cycle(0, True)

    def cycle(self, l: int, from_zero: bool) -> None:
        lv = self.levels
        if l == len(lv) - 1:
            self._coarse_solve(lv[-1].geom, self.coarse_sweeps)
            return
        for s in range(self.nu):
            self.sweep(l, "rb", first=(from_zero and s == 0))
        self._restrict(lv[l].geom, lv[l + 1].geom)
        for visit in range(self.gamma if l + 2 < len(lv) else 1):
            self.cycle(l + 1, visit == 0)
        self._prolong(lv[l].geom, lv[l + 1].geom)
        for _ in range(self.nu):
            self.sweep(l, "br")

    def bytes_per_sweep(self, level: int = 0) -> int:
        """Bytes one full red-black sweep must move at least: e read and written, r, the
        conductances and the mask read once each (each half sweep touches every cache line, so
        the true traffic is up to twice this)."""
        n = self.levels[level].cells
        fb = 8 if self.real == ti.f64 else 4
        return n * (fb * (3 + self.dim) + 1)
