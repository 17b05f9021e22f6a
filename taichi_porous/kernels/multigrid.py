"""Geometric multigrid hierarchy for ``A e = r``, the cell-centred ``-div(kappa grad .)`` operator.

Storage. Every quantity of every level lives in one flat Taichi field (one per quantity), level
``l`` at ``Layout.offset``, its cells padded by one ghost layer on each side of every axis (x, y
only when planar). Kernels read a level's geometry at run time (from a small field), so one
compiled kernel serves every level of every grid that fits the capacity; ghosts hold zero and
their face conductances are zero, so stencils need no boundary branches (no-flux walls).

Operator (flux form). ``c_a[cell]`` is the conductance of the face between ``cell`` and its +a
neighbour (``kappa_face * area / distance``, times one constant); it is zero at walls and at every
face of a Dirichlet cell: a free cell's faces to Dirichlet cells are summed into its ``sink``
instead, so ``(A e)_c = sum_faces G (e_c - e_nb) + sink_c e_c`` and Dirichlet cells (``mask`` != 0)
are decoupled, their correction 0. A Dirichlet cell's own sink is 1 and its right-hand side 0, so
relaxation keeps its correction at 0 without reading the mask.

Coarsening. Each axis with more than one cell is halved, rounded up, except on flat cells, where
only the short axes are halved until the cells are near cubes (``coarsened_axes``). A coarse face
conductance is the sum of the fine conductances it covers, halved when its axis is (the fine
face kappas averaged over the coarse face, rediscretised at the coarse spacing); a coarse sink is the sum of its children's, so the
coarse grid conducts into the Dirichlet set exactly what the fine grid does (with a few Dirichlet
cells the slowest error is almost constant, and this is what damps it); a coarse cell is Dirichlet
when all its children are.

Cycle. Transfers are piecewise constant (restriction sums the children's residuals, prolongation
injects, ``R = P^T``): unlike (tri)linear interpolation they never smear a correction across a
kappa jump of 1e4, which made linear-interpolation cycles diverge on obstacle problems. They make
the V-cycle's rate degrade with depth, so the default is the W-cycle (``gamma = 2``), which in 3D
costs barely more (each coarser level has 1/8 of the cells) and converges independently of the
grid size; levels under ``w_min_cells`` are visited once (V), which saves kernel launches and does
not change the iteration counts. The smoother is red-black Gauss-Seidel (``nu`` sweeps red-then-
black before the coarse correction, black-then-red after it), of cells, or on 3D levels of flat
cells (``flat_cells``: x and y at least 1.5x z) of whole rows of the last axis (z, contiguous;
zebra line relaxation: each row's tridiagonal system solved exactly, red and black by the (i, j)
parity). City cells are flat (h_z = h_x / 2 at 64 x 64 x 16 over 1 km x 1 km x 120 m: the vertical
conductances 4x the horizontal), and a point smoother hardly damps errors smooth along z and rough
across it; solving the rows does: MGPCG there needs 5 iterations instead of 8-9 at about the same
cost each, since the rows' LU factors depend on the conductances alone (``setup`` computes them
once per problem) and a sweep is left a multiply-add per cell and direction. On cubes rows take as
many iterations at 1.1x the cost, so cubic levels keep the point smoother. Which levels relax by
rows is a compile-time switch of the kernels (``rows_mode``): a flat city compiles them with rows,
a cubic grid without, and only a mixed hierarchy reads each level's flag at run time.
The coarsest level (at most 4 cells per axis) gets symmetric lexicographic Gauss-Seidel sweeps
from zero. So the cycle is a symmetric operator and can precondition CG. A V-cycle is also positive definite whatever the coarse
operators; a W-cycle's second visit iterates the coarse cycle, and where the rediscretised coarse
operators over-correct past 2 (high contrasts around solid), that iteration is indefinite: the
Poisson solver then falls back to V-cycles (plain multigrid diverges there).

Loops. On CPUs a thread walks a row of the last grid axis (contiguous in memory, no index
division per cell); on GPUs one thread per cell. On CPUs the levels under ``fuse_max_cells`` run
their whole part of a cycle in one single-threaded launch: a W-cycle visits them often, and each
launch costs more host time than their cells take (a 128 x 128 x 32 cycle: 238 launches -> 34);
with one or two threads a hierarchy of at most ``fuse_whole_max_cells`` cells runs whole so. The
Poisson solver's whole MGPCG iterations run in one launch too, the cycle split between two workers
(``split_cycle_body``, ``phases.Phases``): the levels' cells in two halves along x, which one
colour's sweep, a transfer or a vector step may update in any order.
"""
from dataclasses import dataclass

import numpy as np
import taichi as ti

from .. import runtime
from ..grid import Grid
from .phases import PARTS

GEOM = ti.types.vector(8, ti.i32)  # (offset, nx, ny, nz, stride_x, stride_y, stride_z, rows)
COARSEST_MAX_CELLS_PER_AXIS = 4
FUSE_MAX_CELLS_CPU = 16384  # see Hierarchy.__init__
FUSE_WHOLE_MAX_CELLS_CPU = 65536  # see Hierarchy.__init__
SEMI_COARSENING_RATIO = 3.0  # see coarsened_axes
# child offsets within a coarse cell, per dimension
_OFFSETS = {2: tuple((i, j, 0) for i in (0, 1) for j in (0, 1)),
            3: tuple((i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1))}


LINE_RELAXATION = True  # 3D: relax whole rows of the last axis on flat levels (see Layout.rows)
# a level's rows are relaxed whole when its cells are at least this much wider than tall: at 2:1
# that took 5 MGPCG iterations instead of 8-9; on cubes as many as the point smoother, 10 % slower
LINE_MIN_ASPECT = 1.5
ROW_LOOPS = None  # None: rows on CPU backends, cells elsewhere; True/False forces (tests)


def _row_loops() -> bool:
    """True where a thread handles a contiguous row (read when a kernel compiles)."""
    if ROW_LOOPS is not None:
        return bool(ROW_LOOPS)
    return runtime.ensure().cpu


@dataclass(frozen=True)
class Layout:
    """One level: ``shape`` cells, stored from flat index ``offset`` over ``size`` padded slots;
    ``rows``: smoothed by whole rows of the last axis (line relaxation) instead of by cells."""

    shape: tuple[int, int, int]
    offset: int
    strides: tuple[int, int, int]
    size: int
    rows: bool = False

    @staticmethod
    def of(shape, offset: int, planar: bool, rows: bool = False) -> "Layout":
        nx, ny, nz = (int(n) for n in shape)
        if planar:
            strides, size = (ny + 2, 1, 0), (nx + 2) * (ny + 2)
        else:
            strides, size = ((ny + 2) * (nz + 2), nz + 2, 1), (nx + 2) * (ny + 2) * (nz + 2)
        return Layout((nx, ny, nz), int(offset), strides, size, bool(rows) and not planar)

    @property
    def cells(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]


def coarsened_axes(grid: Grid) -> tuple[int, ...]:
    """The axes the next level halves: those of more than one cell whose spacing is at most
    SEMI_COARSENING_RATIO x the finest such spacing. On flat cells (h_z << h_x) a point smoother
    only smooths along the strong (short) direction, and halving every axis then made the cycle
    diverge (h_x / h_z = 4; 2.9 still converges, tested); halving the short axes first until the
    cells are near cubes keeps it convergent (semi-coarsening). Below the ratio every axis is
    halved: on a 2:1 city grid semi-coarsening took 4 MGPCG iterations instead of 9 (point smoother) but no less
    time (its extra level is half the fine grid)."""
    active = [a for a in range(3) if grid.shape[a] > 1]
    h_min = min(grid.spacing[a] for a in active)
    return tuple(a for a in active if grid.spacing[a] <= SEMI_COARSENING_RATIO * h_min)


def flat_cells(grid: Grid) -> bool:
    """Whether ``grid``'s cells are at least LINE_MIN_ASPECT times wider (x and y) than tall, with
    rows of more than one cell: where z couples strongly and a point smoother hardly damps errors
    smooth along z, so its levels relax whole rows (with ``LINE_RELAXATION``)."""
    hx, hy, hz = grid.spacing
    return (LINE_RELAXATION and not grid.planar and grid.shape[2] > 1
            and min(hx if grid.shape[0] > 1 else np.inf, hy if grid.shape[1] > 1 else np.inf) >= LINE_MIN_ASPECT * hz)


def layouts(grid: Grid) -> list[Layout]:
    """Levels from ``grid`` down to the first with at most COARSEST_MAX_CELLS_PER_AXIS per axis,
    stored one after the other from flat index 0."""
    out = [Layout.of(grid.shape, 0, grid.planar, flat_cells(grid))]
    g = grid
    while max(g.shape) > COARSEST_MAX_CELLS_PER_AXIS:
        g = g.coarsened(coarsened_axes(g))
        out.append(Layout.of(g.shape, out[-1].offset + out[-1].size, grid.planar, flat_cells(g)))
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
    if ti.static(color < 0):
        for_cells_in(g, 0, g[1], dim, body, a, b, q)
    else:
        for_color_in(g, 0, g[1], color, dim, body, a, b, q)


@ti.func
def for_cells_in(g, i0, i1, dim: ti.template(), body: ti.template(), a: ti.template(), b: ti.template(), q):
    """``for_cells`` over every cell with i0 <= i < i1."""
    if ti.static(_row_loops() and dim == 3):
        for i, j in ti.ndrange((i0, i1), g[2]):
            base = flat_index(g, i, j, 0)
            for k in range(g[3]):
                body(ti.Vector([i, j, k]), base + k, g, a, b, q)
    elif ti.static(_row_loops()):
        for i in range(i0, i1):
            base = flat_index(g, i, 0, 0)
            for j in range(g[2]):
                body(ti.Vector([i, j, 0]), base + j, g, a, b, q)
    else:
        for i, j, k in ti.ndrange((i0, i1), g[2], g[3]):
            body(ti.Vector([i, j, k]), flat_index(g, i, j, k), g, a, b, q)


@ti.func
def for_color_in(g, i0, i1, color, dim: ti.template(), body: ti.template(), a: ti.template(), b: ti.template(), q):
    """``for_cells`` over the cells of ``color`` (0 or 1, any value) with i0 <= i < i1."""
    if ti.static(_row_loops() and dim == 3):
        for i, j in ti.ndrange((i0, i1), g[2]):
            base = flat_index(g, i, j, 0)
            k0 = (i + j + color) % 2
            for t in range((g[3] - k0 + 1) // 2):
                body(ti.Vector([i, j, k0 + 2 * t]), base + k0 + 2 * t, g, a, b, q)
    elif ti.static(_row_loops()):
        for i in range(i0, i1):
            base = flat_index(g, i, 0, 0)
            j0 = (i + color) % 2
            for t in range((g[2] - j0 + 1) // 2):
                body(ti.Vector([i, j0 + 2 * t, 0]), base + j0 + 2 * t, g, a, b, q)
    else:
        for i, j, k in ti.ndrange((i0, i1), g[2], g[3]):
            if (i + j + k) % 2 == color:
                body(ti.Vector([i, j, k]), flat_index(g, i, j, k), g, a, b, q)


@ti.func
def sum_cells(g, dim: ti.template(), body: ti.template(), a: ti.template(), b: ti.template(), q):
    """Sum of ``body(...)`` (float64) over every cell of level ``g``."""
    return sum_cells_in(g, 0, g[1], dim, body, a, b, q)


@ti.func
def sum_cells_in(g, i0, i1, dim: ti.template(), body: ti.template(), a: ti.template(), b: ti.template(), q):
    """``sum_cells`` over the cells with i0 <= i < i1."""
    acc = ti.f64(0.0)
    if ti.static(_row_loops() and dim == 3):
        for i, j in ti.ndrange((i0, i1), g[2]):
            base = flat_index(g, i, j, 0)
            for k in range(g[3]):
                acc += body(ti.Vector([i, j, k]), base + k, g, a, b, q)
    elif ti.static(_row_loops()):
        for i in range(i0, i1):
            base = flat_index(g, i, 0, 0)
            for j in range(g[2]):
                acc += body(ti.Vector([i, j, 0]), base + j, g, a, b, q)
    else:
        for i, j, k in ti.ndrange((i0, i1), g[2], g[3]):
            acc += body(ti.Vector([i, j, k]), flat_index(g, i, j, k), g, a, b, q)
    return acc


@ti.data_oriented
class Hierarchy:
    """Fields and kernels of all levels, sized for ``capacity`` padded cells (all levels together)
    and shared by every grid of one dimension that fits: kernels are compiled per Hierarchy, not
    per grid. ``bind(levels)`` selects the grid; its level 0's ``c0, c1, c2, sink, mask`` and ``r``
    are written by the owner (the Poisson solver); ``setup()`` builds the coarse levels, ``cycle()``
    overwrites level 0's ``e`` with one cycle's approximation of ``A^-1 r``. Attributes: ``nu``
    smoothing sweeps before and after the coarse correction, ``gamma`` coarse cycles per level
    (1: V, 2: W) for coarse levels of at least ``w_min_cells`` cells (smaller ones are visited once:
    their launches would cost more than their work, and convergence does not change), ``omega``
    smoother relaxation, ``coarse_sweeps`` symmetric Gauss-Seidel sweeps on the coarsest level."""

    MAX_LEVELS = 32

    def __init__(self, dim: int, capacity: int, builder: ti.FieldsBuilder) -> None:
        """Fields are placed in ``builder`` (finalised, and destroyed, by the owner)."""
        runtime.ensure()
        self.dim = int(dim)
        self.real = runtime.real_dtype()
        self.capacity = int(capacity)
        self.levels: list[Layout] = []
        self.nu, self.gamma, self.omega, self.coarse_sweeps = 2, 2, 1.0, 40
        self.w_min_cells = 1024

        def make(dtype):
            f = ti.field(dtype)
            builder.dense(ti.i, self.capacity).place(f)
            return f

        self.e = make(self.real)  # correction
        self.r = make(self.real)  # right-hand side (residual being corrected)
        self.c0 = make(self.real)
        self.c1 = make(self.real)
        self.c2 = make(self.real) if self.dim == 3 else None
        self.sink = make(self.real)  # conductance into Dirichlet neighbours
        self.mask = make(ti.i8)  # != 0: Dirichlet cell
        self.line = self.dim == 3  # levels may relax by rows (``rows_mode``)
        # the rows' LU factors (``_factor_rows``): upper off-diagonal over pivot, 1 / pivot
        self.row_upper = make(self.real) if self.line else None
        self.row_inverse = make(self.real) if self.line else None
        # level geometries live in a field: a vector kernel argument costs ~50 us per launch
        self.geoms = GEOM.field()
        builder.dense(ti.i, self.MAX_LEVELS).place(self.geoms)
        self.n_levels = ti.field(ti.i32)
        builder.place(self.n_levels)
        self.visits = ti.field(ti.i32)  # _small_cycle's recursion state
        builder.dense(ti.i, self.MAX_LEVELS).place(self.visits)
        self.split_visits = ti.field(ti.i32)  # split_cycle_body's, per worker
        builder.dense(ti.ij, (PARTS, self.MAX_LEVELS)).place(self.split_visits)
        # CPU: levels under fuse_max_cells cells run as one single-threaded launch (see cycle): each
        # launch costs ~0.1 ms of host time, what one thread needs for ~2e4 cells. On a GPU one
        # thread would walk them far slower than a launch per level costs.
        # With one or two threads a whole hierarchy of up to 65536 cells runs faster in one launch
        # (measured: a 64 x 64 x 16 solve 49-54 -> 40 ms on 2 threads; on 1 thread the levels
        # under 65536 cells of any grid fuse too, 365-389 -> 327 ms on 128 x 128 x 32); more
        # threads keep the per-level launches above FUSE_MAX_CELLS_CPU (not measured there).
        info = runtime.ensure()
        cpu = info.cpu
        self.fuse_max_cells = 0 if not cpu else (FUSE_WHOLE_MAX_CELLS_CPU + 1 if info.threads == 1 else FUSE_MAX_CELLS_CPU)
        self.fuse_whole_max_cells = FUSE_WHOLE_MAX_CELLS_CPU if cpu and info.threads <= 2 else 0

    def fields(self) -> list:
        return [f for f in (self.e, self.r, self.c0, self.c1, self.c2, self.sink, self.mask, self.row_upper, self.row_inverse)
                if f is not None]

    def bind(self, levels: list) -> bool:
        """Use the storage for ``levels`` (from ``layouts``); True if that changed the binding, in
        which case every field was zeroed (ghost cells must read 0)."""
        if levels == self.levels:
            return False
        end = levels[-1].offset + levels[-1].size
        if end > self.capacity or len(levels) > self.MAX_LEVELS:
            raise ValueError(f"{end} padded cells in {len(levels)} levels exceed this hierarchy")
        table = np.zeros((self.MAX_LEVELS, 8), np.int32)
        for l, lay in enumerate(levels):
            table[l] = (lay.offset, *lay.shape, *lay.strides, int(lay.rows))
        self.geoms.from_numpy(table)
        self.n_levels[None] = len(levels)
        for f in self.fields():
            f.fill(0)
        self.levels = list(levels)
        return True

    # -- stencil -------------------------------------------------------------------------------

    @ti.func
    def strides(self, g):
        """Flat-index offsets of the +x, +y, +z neighbours (the last axis is contiguous)."""
        sx, sy, sz = g[4], g[5], 1
        if ti.static(self.dim == 2):
            sy = 1
        return sx, sy, sz

    @ti.func
    def apply(self, u: ti.template(), c, g):
        """(-(A u)_c, A_cc) at flat index c of level g, for any field u laid out like level g (the
        first in u's dtype)."""
        sx, sy, sz = self.strides(g)
        uc = u[c]
        gp0, gm0 = self.c0[c], self.c0[c - sx]
        gp1, gm1 = self.c1[c], self.c1[c - sy]
        sk = self.sink[c]
        s = gp0 * (u[c + sx] - uc) + gm0 * (u[c - sx] - uc) \
            + gp1 * (u[c + sy] - uc) + gm1 * (u[c - sy] - uc) - sk * uc
        d = gp0 + gm0 + gp1 + gm1 + sk
        if ti.static(self.dim == 3):
            gp2, gm2 = self.c2[c], self.c2[c - sz]
            s += gp2 * (u[c + sz] - uc) + gm2 * (u[c - sz] - uc)
            d += gp2 + gm2
        return s, d

    @ti.func
    def diag(self, c, g):
        """A_cc at flat index c of level g."""
        sx, sy, sz = self.strides(g)
        d = self.c0[c] + self.c0[c - sx] + self.c1[c] + self.c1[c - sy] + self.sink[c]
        if ti.static(self.dim == 3):
            d += self.c2[c] + self.c2[c - sz]
        return d

    # -- smoothing ----------------------------------------------------------------------------

    @ti.func
    def _relax(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), omega):
        s, d = self.apply(self.e, c, g)  # a Dirichlet cell: s = -e, d = 1, r = 0
        self.e[c] = self.e[c] + omega * (self.r[c] + s) / d

    @ti.func
    def _relax_from_zero(self, I, c, g, color, unused_b: ti.template(), omega):
        # the first half sweep from e = 0 writes every cell: `color` relaxed, the other zeroed
        v = ti.cast(0, self.real)
        if (I[0] + I[1] + I[2]) % 2 == color:
            v = omega * self.r[c] / self.diag(c, g)
        self.e[c] = v

    @ti.func
    def _factor_row(self, c, g):
        # c: the row's first cell. The Thomas algorithm's elimination of the row's matrix, which
        # depends on the conductances alone, so a sweep is left two multiply-adds per cell
        upper = ti.cast(0, self.real)
        for k in range(g[3]):
            pivot = self.diag(c + k, g) - self.c2[c + k - 1] * upper  # c2 below: 0 at walls, Dirichlet faces
            inverse = 1 / pivot
            upper = self.c2[c + k] * inverse
            self.row_upper[c + k] = upper
            self.row_inverse[c + k] = inverse

    @ti.kernel
    def _factor_rows(self):
        # every level's rows in one launch (the levels are independent once coarsened)
        g0 = self.geoms[0]
        for level, i, j in ti.ndrange(self.n_levels[None], g0[1], g0[2]):
            g = self.geoms[level]
            if i < g[1] and j < g[2]:
                self._factor_row(flat_index(g, i, j, 0), g)

    @ti.func
    def _line(self, i, j, g, from_zero):
        """Solve level g's equations of the row (i, j, :) for its cells, every other row's e held
        (taken as 0 when ``from_zero``): forward and back substitution with the row's factors (the
        rows' matrices are diagonally dominant, so the elimination needs no pivoting)."""
        sx, sy, _sz = self.strides(g)
        base = flat_index(g, i, j, 0)
        partial = ti.cast(0, self.real)
        for k in range(g[3]):
            c = base + k
            f = self.r[c]
            if not from_zero:
                f += self.c0[c] * self.e[c + sx] + self.c0[c - sx] * self.e[c - sx] \
                    + self.c1[c] * self.e[c + sy] + self.c1[c - sy] * self.e[c - sy]
            partial = (f + self.c2[c - 1] * partial) * self.row_inverse[c]
            self.e[c] = partial
        for t in range(g[3] - 1):
            c = base + g[3] - 2 - t
            self.e[c] = self.e[c] + self.row_upper[c] * self.e[c + 1]

    @ti.func
    def _line_sweep(self, g, color, from_zero, i0, i1):
        """Half a zebra sweep of level g (of its rows with i0 <= i < i1): the rows with
        (i + j) % 2 == color; ``from_zero``: with every e taken as 0 before, the other rows zeroed."""
        for i, j in ti.ndrange((i0, i1), g[2]):
            if (i + j) % 2 == color:
                self._line(i, j, g, from_zero)
            elif from_zero:
                base = flat_index(g, i, j, 0)
                for k in range(g[3]):
                    self.e[base + k] = 0

    @ti.func
    def _point_sweep(self, g, color, from_zero, w, i0, i1):
        if from_zero:
            for_cells_in(g, i0, i1, self.dim, self._relax_from_zero, color, None, w)
        else:
            for_color_in(g, i0, i1, color, self.dim, self._relax, None, None, w)

    @ti.func
    def half_sweep(self, g, color, from_zero, w, rows: ti.template(), i0, i1):
        """Relax the rows or cells of ``color`` on level g with i0 <= i < i1; ``from_zero``: e = 0
        before, so this writes every cell. ``rows`` (``rows_mode``): 0 cells, 1 rows, 2 as the level
        says. Cells (rows) of one colour couple only to the other's: any split of i gives the same."""
        if ti.static(rows == 1):
            self._line_sweep(g, color, from_zero, i0, i1)
        elif ti.static(rows == 2):
            if g[7] != 0:
                self._line_sweep(g, color, from_zero, i0, i1)
            else:
                self._point_sweep(g, color, from_zero, w, i0, i1)
        else:
            self._point_sweep(g, color, from_zero, w, i0, i1)

    @ti.kernel
    def _smooth(self, level: ti.i32, color: ti.template(), first: ti.template(), omega: ti.f64,
                rows: ti.template()):
        g = self.geoms[level]
        w = ti.cast(omega, self.real)
        if ti.static(first):
            self.half_sweep(g, color, True, w, rows, 0, g[1])
        else:
            self.half_sweep(g, color, False, w, rows, 0, g[1])

    def sweep(self, level: int, order: str = "rb", first: bool = False) -> None:
        """One red-black sweep of level ``level`` in ``order`` ("rb" or "br"); ``first``: e = 0 before."""
        colors = (0, 1) if order == "rb" else (1, 0)
        self._smooth(level, colors[0], first, self.omega, self.rows_mode)
        self._smooth(level, colors[1], False, self.omega, self.rows_mode)

    # -- transfers ----------------------------------------------------------------------------

    @ti.func
    def _child(self, I, gc, gf, d: ti.template()):
        """(exists, flat index, index) of the child of coarse cell I (level gc) at offset d (0 or 1
        per axis, static) in fine level gf; an axis this coarsening does not halve (as many
        coarse cells as fine) keeps its index."""
        ok = True
        J = ti.Vector([I[0], I[1], I[2]])
        for a in ti.static(range(3)):
            if gc[1 + a] < gf[1 + a]:
                J[a] = 2 * I[a] + d[a]
                ok = ok and J[a] < gf[1 + a]
            elif ti.static(d[a] == 1):
                ok = False
        return ok, flat_index(gf, J[0], J[1], J[2]), J

    @ti.func
    def _coarsen_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), gf):
        m = 1
        sk = ti.cast(0, self.real)
        faces = ti.Vector([0.0, 0.0, 0.0], dt=self.real)
        for d in ti.static(_OFFSETS[self.dim]):
            ok, f, _J = self._child(I, g, gf, d)
            if ok:
                m = ti.min(m, ti.cast(self.mask[f] != 0, ti.i32))
                if self.mask[f] == 0:
                    sk += self.sink[f]
                # children on the +a side carry the fine faces of the coarse +a face (all children
                # do when a is not halved); a coarse cell without such a child is the last along a:
                # that face is the wall
                for a in ti.static(range(self.dim)):
                    if ti.static(d[a] == 1) or g[1 + a] == gf[1 + a]:
                        faces[a] += ti.static((self.c0, self.c1, self.c2)[a])[f]
        self.mask[c] = ti.cast(m, ti.i8)
        self.sink[c] = sk if m == 0 else 1
        # summed over the face: the area ratio; divided by the distance ratio (2 where halved)
        for a in ti.static(range(self.dim)):
            if g[1 + a] < gf[1 + a]:
                faces[a] *= 0.5
        self.c0[c] = faces[0]
        self.c1[c] = faces[1]
        if ti.static(self.dim == 3):
            self.c2[c] = faces[2]

    @ti.kernel
    def _coarsen(self, fine: ti.i32):
        gf, gc = self.geoms[fine], self.geoms[fine + 1]
        for_cells(gc, -1, self.dim, self._coarsen_cell, None, None, gf)

    @ti.func
    def _restrict_cell(self, I, c, g, red_only: ti.template(), rows: ti.template(), gf):
        # r_coarse = P^T (r - A e)_fine: the sum of the children's residuals. After a Gauss-Seidel
        # half sweep of the black cells (omega = 1) their residuals are 0 (their neighbours are
        # red and did not change), so with red_only only the red children are evaluated (the
        # children in red rows, on a level relaxed by rows).
        acc = ti.cast(0, self.real)
        if self.mask[c] == 0:
            for d in ti.static(_OFFSETS[self.dim]):
                ok, f, J = self._child(I, g, gf, d)
                if ti.static(red_only and rows == 1):
                    ok = ok and (J[0] + J[1]) % 2 == 0  # the row's colour
                elif ti.static(red_only and rows == 2):
                    parity = J[0] + J[1]
                    if gf[7] == 0:
                        parity += J[2]
                    ok = ok and parity % 2 == 0
                elif ti.static(red_only):
                    ok = ok and (J[0] + J[1] + J[2]) % 2 == 0
                if ok and self.mask[f] == 0:
                    s, diag = self.apply(self.e, f, gf)
                    acc += self.r[f] + s
        self.r[c] = acc

    @ti.kernel
    def _restrict(self, fine: ti.i32, red_only: ti.template(), rows: ti.template()):
        gf, gc = self.geoms[fine], self.geoms[fine + 1]
        for_cells(gc, -1, self.dim, self._restrict_cell, red_only, rows, gf)

    @ti.func
    def _prolong_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), gc):
        if self.mask[c] == 0:
            J = ti.Vector([I[0], I[1], I[2]])
            for a in ti.static(range(3)):
                if gc[1 + a] < g[1 + a]:
                    J[a] = I[a] >> 1
            self.e[c] = self.e[c] + self.e[flat_index(gc, J[0], J[1], J[2])]

    @ti.kernel
    def _prolong(self, fine: ti.i32):
        gf, gc = self.geoms[fine], self.geoms[fine + 1]
        for_cells(gf, -1, self.dim, self._prolong_cell, None, None, gc)

    @ti.func
    def _coarse_body(self, level, sweeps):
        """Symmetric Gauss-Seidel (forward then backward) from 0 on level ``level``, one thread."""
        g = self.geoms[level]
        for i, j, k in ti.ndrange(g[1], g[2], g[3]):
            self.e[flat_index(g, i, j, k)] = 0
        for _sweep in range(sweeps):
            for t in range(2 * g[1] * g[2] * g[3]):
                n = t if t < g[1] * g[2] * g[3] else 2 * g[1] * g[2] * g[3] - 1 - t
                c = flat_index(g, n // (g[2] * g[3]), (n // g[3]) % g[2], n % g[3])
                s, d = self.apply(self.e, c, g)
                if d > 0:
                    self.e[c] = self.e[c] + (self.r[c] + s) / d

    @ti.kernel
    def _coarse_solve(self, level: ti.i32, sweeps: ti.i32):
        # at most 4^3 cells: one thread
        ti.loop_config(serialize=True)
        for _ in range(1):
            self._coarse_body(level, sweeps)

    @ti.func
    def _pre_smooth(self, g, nu, w, from_zero, rows: ti.template()):
        for s in range(nu):
            self.half_sweep(g, 0, s == 0 and from_zero, w, rows, 0, g[1])
            self.half_sweep(g, 1, False, w, rows, 0, g[1])

    @ti.func
    def small_cycle_body(self, top, from_zero, nu, gamma, w_min_cells, sweeps, omega, red_only: ti.template(),
                         rows: ti.template()):
        """``cycle(top, from_zero)`` on the calling thread (inside a serialized loop): the same
        operations in the same order as ``cycle``'s launches, its recursion unrolled with a visit
        counter per level."""
        w = ti.cast(omega, self.real)
        bottom = self.n_levels[None] - 1
        l = top
        entering = True  # False: back at l from one visit of l + 1
        fz = from_zero != 0
        while True:
            if l == bottom:
                self._coarse_body(bottom, sweeps)
                l -= 1
                entering = False
            elif entering:
                g = self.geoms[l]
                self._pre_smooth(g, nu, w, fz, rows)
                for_cells(self.geoms[l + 1], -1, self.dim, self._restrict_cell, red_only, rows, g)
                self.visits[l] = 0
                l += 1
                fz = True
            else:
                self.visits[l] += 1
                again = l + 2 <= bottom and self.geoms[l + 1][1] * self.geoms[l + 1][2] * \
                    self.geoms[l + 1][3] >= w_min_cells
                if again and self.visits[l] < gamma:
                    l += 1  # the next visit improves the e already there
                    entering = True
                    fz = False
                else:
                    g = self.geoms[l]
                    for_cells(g, -1, self.dim, self._prolong_cell, None, None, self.geoms[l + 1])
                    for s in range(nu):
                        self.half_sweep(g, 1, False, w, rows, 0, g[1])
                        self.half_sweep(g, 0, False, w, rows, 0, g[1])
                    if l == top:
                        break
                    l -= 1

    @ti.func
    def setup_body(self, ph: ti.template(), wk, split_min_cells, rows: ti.template()):
        """``setup()`` by worker ``wk`` of a launch in phases (see ``split_cycle_body``): each
        coarsening one phase, the rows' factors of every level one more."""
        bottom = self.n_levels[None] - 1
        for l in range(bottom):
            g = self.geoms[l + 1]
            part = ph.begin(wk)
            while part < PARTS:
                i0, i1 = ph.split(g[1], part, g[1] * g[2] * g[3] < split_min_cells)
                for_cells_in(g, i0, i1, self.dim, self._coarsen_cell, None, None, self.geoms[l])
                part = ph.next(wk, part, 0.0)
            ph.end(wk)
        if ti.static(rows != 0):
            part = ph.begin(wk)
            while part < PARTS:
                for l in range(bottom + 1):
                    g = self.geoms[l]
                    i0, i1 = ph.split(g[1], part, g[1] * g[2] * g[3] < split_min_cells)
                    for i, j in ti.ndrange((i0, i1), g[2]):
                        self._factor_row(flat_index(g, i, j, 0), g)
                part = ph.next(wk, part, 0.0)
            ph.end(wk)

    @ti.func
    def split_cycle_body(self, ph: ti.template(), wk, nu, gamma, w_min_cells, split_min_cells, sweeps, omega,
                         red_only: ti.template(), rows: ti.template()):
        """``cycle(0, from_zero=True)`` by worker ``wk`` of a launch in phases (``phases.Phases``
        ``ph``): the steps of ``small_cycle_body`` in the same order, each a phase, split along x
        where the level it writes has at least ``split_min_cells`` cells (else the first part is the
        whole level); the coarsest level's solve is one part. The same result as
        ``small_cycle_body(0, 1, ...)`` whoever does which part: no step has a sum. Steps of a
        level visit (``step``): 2 nu half sweeps, the restriction, (the coarser visits), the
        prolongation, 2 nu half sweeps. One phase site for every step keeps the kernel's code (and
        its compile time) small: a first city solve on an empty cache took 26 s with a site per step,
        17 s with one (12-21, Taichi's CFG pass still on)."""
        w = ti.cast(omega, self.real)
        bottom = self.n_levels[None] - 1
        l, step = 0, 0
        fz = True  # the level's e is 0 before its first sweep
        while True:
            g = self.geoms[l]
            target = g  # the level the step writes
            if l < bottom and step == 2 * nu:
                target = self.geoms[l + 1]
            whole = target[1] * target[2] * target[3] < split_min_cells
            part = ph.begin(wk)
            while part < PARTS:
                i0, i1 = ph.split(target[1], part, whole)
                if l == bottom:
                    if part == 0:
                        self._coarse_body(bottom, sweeps)
                elif step == 2 * nu:
                    for_cells_in(target, i0, i1, self.dim, self._restrict_cell, red_only, rows, g)
                elif step == 2 * nu + 1:
                    for_cells_in(g, i0, i1, self.dim, self._prolong_cell, None, None, self.geoms[l + 1])
                else:  # red first before the restriction, black first after the prolongation
                    self.half_sweep(g, step % 2 if step < 2 * nu else 1 - step % 2, step == 0 and fz, w, rows, i0, i1)
                part = ph.next(wk, part, 0.0)
            ph.end(wk)
            back = False  # back at l - 1 from a visit of l
            if l < bottom and step == 2 * nu:
                self.split_visits[wk, l] = 0
                l, step, fz = l + 1, 0, True
            elif l == bottom or step == 4 * nu + 1:
                if l == 0:
                    break
                l -= 1
                back = True
            else:
                step += 1
            if back:
                self.split_visits[wk, l] += 1
                again = l + 2 <= bottom and self.geoms[l + 1][1] * self.geoms[l + 1][2] * \
                    self.geoms[l + 1][3] >= w_min_cells
                if again and self.split_visits[wk, l] < gamma:
                    l, step, fz = l + 1, 0, False  # the next visit improves the e already there
                else:
                    step = 2 * nu + 1

    @ti.kernel
    def _small_cycle(self, top: ti.i32, from_zero: ti.i32, nu: ti.i32, gamma: ti.i32, w_min_cells: ti.i32,
                     sweeps: ti.i32, omega: ti.f64, red_only: ti.template(), rows: ti.template()):
        """``cycle(top, from_zero)`` in one launch on one thread (``small_cycle_body``)."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            self.small_cycle_body(top, from_zero, nu, gamma, w_min_cells, sweeps, omega, red_only, rows)

    # -- host ---------------------------------------------------------------------------------

    def setup(self) -> None:
        """Coarse conductances and masks from level 0's (call after level 0 changed)."""
        for fine in range(len(self.levels) - 1):
            self._coarsen(fine)
        if self.rows_mode:
            self._factor_rows()

    def fused(self, level: int = 0) -> bool:
        """Whether ``cycle(level)`` runs as one single-threaded launch (``small_cycle_body``)."""
        lv = self.levels
        return level < len(lv) - 1 and (lv[level].cells < self.fuse_max_cells
                                        or (level == 0 and lv[0].cells <= self.fuse_whole_max_cells))

    def split_phases_bound(self) -> int:
        """At least the phases of one MGPCG iteration of ``split_cycle_body`` plus the final
        residual's (``_pcg_fused``: 4 + 1 of them outside the cycle): a level visited
        v <= gamma^l times has 4 nu + 2 phases per visit, the coarsest 1. (``setup_body`` and the
        initial residual, one phase per level and one, are a launch of their own.)"""
        phases, visits = 4 + 1, 1
        for lay in self.levels[:-1]:
            phases += visits * (4 * self.nu + 2)
            visits *= max(1, self.gamma)
        return phases + visits

    @property
    def rows_mode(self) -> int:
        """How the smoothed levels (all but the coarsest) relax, a compile-time switch of the
        kernels: 0 each by cells, 1 each by rows, 2 each as its ``Layout.rows`` says (at run time).
        A flat city grid is 1 and a cubic one 0, each with its own kernels and no branch."""
        smoothed = {lay.rows for lay in self.levels[:-1]} if self.line else set()
        return 0 if True not in smoothed else 1 if smoothed == {True} else 2

    def cycle_args(self) -> tuple:
        """(nu, gamma, w_min_cells, coarse_sweeps, omega, red_only, rows_mode): the arguments of
        ``small_cycle_body`` after (top, from_zero)."""
        return (self.nu, self.gamma, self.w_min_cells, self.coarse_sweeps, self.omega,
                self.nu > 0 and self.omega == 1.0, self.rows_mode)

    def cycle(self, level: int = 0, from_zero: bool = True) -> None:
        """e(level) <- one cycle's approximation of A^-1 r(level), starting from e = 0 or, when
        ``from_zero`` is False, improving the e already there."""
        lv = self.levels
        if level == len(lv) - 1:
            self._coarse_solve(len(lv) - 1, self.coarse_sweeps)
            return
        if self.fused(level):
            # this level and all below in one launch: their work is less than the launches' cost
            self._small_cycle(level, int(from_zero), *self.cycle_args())
            return
        for s in range(self.nu):
            self.sweep(level, "rb", first=(from_zero and s == 0))
        self._restrict(level, self.nu > 0 and self.omega == 1.0, self.rows_mode)
        # the coarsest level is solved, not iterated: one visit suffices; levels too small to
        # outweigh the kernel launches are visited once too
        again = level + 2 < len(lv) and lv[level + 1].cells >= self.w_min_cells
        for visit in range(self.gamma if again else 1):
            self.cycle(level + 1, visit == 0)
        self._prolong(level)
        for _ in range(self.nu):
            self.sweep(level, "br")

    def bytes_per_sweep(self, level: int = 0) -> int:
        """Bytes one full sweep must move at least: e read and written, r, the conductances and
        the sink (point) or the rows' two factors (line) read once each (each half sweep of a
        point smoother touches every cache line, so its true traffic is up to twice this)."""
        n = self.levels[level].cells
        fb = 8 if self.real == ti.f64 else 4
        return n * fb * (4 + self.dim + (1 if self.levels[level].rows else 0))
