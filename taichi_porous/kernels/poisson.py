"""Darcy potential: ``-div(kappa grad u) = 0`` on the cell-centred grid (DESIGN section 4, "Field").

Discretisation (paper eq. 5). Cell-centred finite volumes: the face between two cells conducts the
harmonic mean of their permeabilities times ``area / distance`` (per-axis spacing); walls carry no
flux; Dirichlet cells hold fixed values (``dirichlet`` code 1: u = 1, start ball; 2: u = 0, goal
ball). The unknowns are the free cells: ``A u_f = b`` with ``b`` the Dirichlet neighbours' flux.

Solvers (``method``): weighted Jacobi, red-black SOR, geometric multigrid cycles ("mg", see
multigrid.py: W-cycles by default) and CG preconditioned by one cycle ("mgpcg", the default; when
a W-cycle is indefinite and CG breaks down it goes on with V-cycles, reported as "mgpcg-v"). All
stop when the relative residual ``||b - A u|| / ||b||`` is at most ``tol`` or after ``max_iter``
iterations (then ``relres`` says how far they got); NaN or divergence raises ``SolverError`` with
the residual history.

Precision. The iterate, the residual and the CG vectors are float64 whatever the runtime precision;
the multigrid hierarchy (the preconditioner and the stored coefficients) uses the runtime float
type. A float32 iterate cannot be rounded to better than about ``1e-7 * ||A|| ||u||``, which with a
few Dirichlet cells (a small ``||b||``) on a large grid is a relative residual above 1e-6; float32
multigrid correcting a float64 iterate reaches any tolerance down to about 1e-12.

Storage. The fields live in one workspace per dimension (2 or 3), sized for the largest grid seen
so far and shared by all grids, so the kernels compile once per workspace, not once per grid;
``solver_for(grid)`` caches the light per-grid solver. Host data crosses as numpy arrays.
"""
import functools
import math
import time
from dataclasses import dataclass

import numpy as np
import taichi as ti

from .. import runtime
from ..errors import SolverError
from ..grid import Grid
from .multigrid import Hierarchy, flat_index, for_cells, for_cells_in, layouts, sum_cells, sum_cells_in
from .phases import PARTS, Phases
from .permeability import harmonic

METHODS = ("mgpcg", "mg", "sor", "jacobi")
DIVERGED = 1e4  # a relative residual this many times above max(initial, 1) counts as divergence
JACOBI_BATCH = 8  # Jacobi iterations per kernel launch (even)
PCG_STEPS = 128  # MGPCG iterations per launch of the fused solve, at most (_Workspace._pcg_fused)
PCG_PHASES = 8192  # phases per launch of the fused solve (phases.Phases)
SPLIT_MIN_CELLS = 2048  # the fused solve splits the sweeps of levels this large between two workers
MIN_CAPACITY = 1 << 18  # padded cells of a first workspace


@dataclass(frozen=True)
class SolveResult:
    """u: float64 (nx, ny, nz) potential (Dirichlet cells included); relres: final true relative
    residual; residual_history: relres before the first and after every iteration; seconds: wall
    time of the call (uploads, setup and download included)."""

    u: np.ndarray
    method: str
    iterations: int
    relres: float
    residual_history: tuple
    seconds: float


@ti.data_oriented
class _Workspace:
    """Fields and kernels for any grid of one dimension with at most ``capacity`` padded cells
    (all multigrid levels): the hierarchy plus float64 iterate ``x``, direction ``p`` (Jacobi's
    second iterate), residual ``res``, ``q = A p`` and right-hand side ``b``, all in level 0's
    layout."""

    def __init__(self, dim: int, capacity: int) -> None:
        self.dim = dim
        self.capacity = capacity
        builder = ti.FieldsBuilder()
        self.mg = Hierarchy(dim, capacity, builder)
        self.real = self.mg.real
        self.x, self.p, self.res, self.q, self.b = (ti.field(ti.f64) for _ in range(5))
        for f in (self.x, self.p, self.res, self.q, self.b):
            builder.dense(ti.i, capacity).place(f)
        # the fused MGPCG's relative residuals and its (r.z, p.Ap, breakdown, iterations, initial
        # and final true relative residuals) per launch
        self.pcg_history, self.pcg_state = ti.field(ti.f64), ti.field(ti.f64)
        builder.dense(ti.i, PCG_STEPS).place(self.pcg_history)
        builder.dense(ti.i, 6).place(self.pcg_state)
        self.phases = Phases(PCG_PHASES, builder)
        self._tree = builder.finalize()

    def destroy(self) -> None:
        """Free the fields (the workspace is unusable afterwards)."""
        self._tree.destroy()

    def bind(self, levels) -> None:
        if self.mg.bind(levels):
            for f in (self.x, self.p, self.res, self.q, self.b):
                f.fill(0)

    # -- host data in and out (once per solve; ndarrays: compiled once, any shape) -------------

    @ti.kernel
    def load(self, kappa: ti.types.ndarray(dtype=ti.f64, ndim=3), fixed: ti.types.ndarray(dtype=ti.i8, ndim=3),
              start: ti.types.ndarray(dtype=ti.f64, ndim=3), w: ti.types.vector(3, ti.f64)) -> ti.f64:
        """Level-0 conductances (faces to Dirichlet cells moved into the sink), mask, b and x;
        returns ||b||^2."""
        g = self.mg.geoms[0]
        bb = ti.f64(0.0)
        for i, j, k in ti.ndrange(g[1], g[2], g[3]):
            I = ti.Vector([i, j, k])
            c = flat_index(g, i, j, k)
            free = fixed[I] == 0
            faces = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
            sink = ti.f64(0.0)
            b = ti.f64(0.0)
            for a in ti.static(range(self.dim)):
                for side in ti.static((-1, 1)):
                    J = I + side * ti.Vector.unit(3, a, ti.i32)
                    if free and 0 <= J[a] < g[1 + a]:
                        # the -a face is the -a neighbour's +a face: conductances only where stored
                        if fixed[J] != 0:
                            G = w[a] * harmonic(kappa[I], kappa[J])
                            sink += G
                            b += G * start[J]
                        elif ti.static(side == 1):
                            faces[a] = w[a] * harmonic(kappa[I], kappa[J])
            self.mg.c0[c] = ti.cast(faces[0], self.real)
            self.mg.c1[c] = ti.cast(faces[1], self.real)
            if ti.static(self.dim == 3):
                self.mg.c2[c] = ti.cast(faces[2], self.real)
            self.mg.sink[c] = ti.cast(sink if free else 1.0, self.real)  # see multigrid: Dirichlet
            self.mg.mask[c] = fixed[I]
            self.b[c] = b
            self.x[c] = start[I]
            bb += b * b
        return bb

    @ti.kernel
    def extract(self, out: ti.types.ndarray(dtype=ti.f64, ndim=3)):
        g = self.mg.geoms[0]
        for i, j, k in ti.ndrange(g[1], g[2], g[3]):
            out[i, j, k] = self.x[flat_index(g, i, j, k)]

    @ti.kernel
    def _get(self, src: ti.template(), out: ti.types.ndarray(dtype=ti.f64, ndim=3)):
        g = self.mg.geoms[0]
        for i, j, k in ti.ndrange(g[1], g[2], g[3]):
            out[i, j, k] = src[flat_index(g, i, j, k)]

    @ti.kernel
    def _set_direction(self, v: ti.types.ndarray(dtype=ti.f64, ndim=3)):
        """p <- v on free cells, 0 on Dirichlet cells."""
        g = self.mg.geoms[0]
        for i, j, k in ti.ndrange(g[1], g[2], g[3]):
            c = flat_index(g, i, j, k)
            self.p[c] = v[i, j, k] if self.mg.mask[c] == 0 else 0.0

    # -- cell bodies (see multigrid.for_cells) ------------------------------------------------

    @ti.func
    def _residual_cell(self, I, c, g, out: ti.template(), to_mg: ti.template(), q) -> ti.f64:
        r = ti.f64(0.0)
        if self.mg.mask[c] == 0:
            s, d = self.mg.apply(self.x, c, g)
            r = self.b[c] + s
        out[c] = r
        if ti.static(to_mg):
            self.mg.r[c] = ti.cast(r, self.real)
        return r * r

    @ti.func
    def _jacobi_cell(self, I, c, g, src: ti.template(), dst: ti.template(), omega) -> ti.f64:
        r = ti.f64(0.0)
        v = src[c]
        if self.mg.mask[c] == 0:
            s, d = self.mg.apply(src, c, g)
            r = self.b[c] + s
            v += omega * r / d
        dst[c] = v
        return r * r

    @ti.func
    def _sor_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), omega):
        if self.mg.mask[c] == 0:
            s, d = self.mg.apply(self.x, c, g)
            self.x[c] = self.x[c] + omega * (self.b[c] + s) / d

    @ti.func
    def _sink_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), q) -> ti.f64:
        return ti.cast(self.mg.sink[c], ti.f64) if self.mg.mask[c] == 0 else 0.0

    @ti.func
    def _diag_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), q) -> ti.f64:
        return ti.cast(self.mg.diag(c, g), ti.f64) if self.mg.mask[c] == 0 else 0.0

    @ti.func
    def _correct_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), q):
        self.x[c] = self.x[c] + self.mg.e[c]  # e is 0 in Dirichlet cells

    @ti.func
    def _matvec_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), q) -> ti.f64:
        ap = ti.f64(0.0)
        if self.mg.mask[c] == 0:  # p is 0 in Dirichlet cells: this is A_ff p
            s, d = self.mg.apply(self.p, c, g)
            ap = -s
        self.q[c] = ap
        return self.p[c] * ap

    @ti.func
    def _cg_update_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), alpha) -> ti.f64:
        self.x[c] = self.x[c] + alpha * self.p[c]
        r = self.res[c] - alpha * self.q[c]
        self.res[c] = r
        self.mg.r[c] = ti.cast(r, self.real)
        return r * r

    @ti.func
    def _dot_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), q) -> ti.f64:
        return self.res[c] * self.mg.e[c]

    @ti.func
    def _direction_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), beta):
        v = ti.cast(self.mg.e[c], ti.f64)
        if beta != 0:  # never read p on the first step: it may hold anything
            v += beta * self.p[c]
        self.p[c] = v

    # -- kernels (level 0) --------------------------------------------------------------------

    @ti.kernel
    def _residual(self, out: ti.template(), to_mg: ti.template()) -> ti.f64:
        return sum_cells(self.mg.geoms[0], self.dim, self._residual_cell, out, to_mg, 0)

    @ti.kernel
    def _jacobi(self, omega: ti.f64) -> ti.types.vector(JACOBI_BATCH, ti.f64):
        # sweeps x -> p -> x ...; returns the residual norms^2 of the iterates swept from
        g = self.mg.geoms[0]
        out = ti.Vector([0.0] * JACOBI_BATCH, dt=ti.f64)
        for t in ti.static(range(JACOBI_BATCH)):
            src, dst = ti.static((self.x, self.p) if t % 2 == 0 else (self.p, self.x))
            out[t] = sum_cells(g, self.dim, self._jacobi_cell, src, dst, omega)
        return out

    @ti.kernel
    def _sor(self, color: ti.template(), omega: ti.f64):
        for_cells(self.mg.geoms[0], color, self.dim, self._sor_cell, None, None, omega)

    @ti.kernel
    def _sum_sink(self) -> ti.f64:
        return sum_cells(self.mg.geoms[0], self.dim, self._sink_cell, None, None, 0)

    @ti.kernel
    def _sum_diag(self) -> ti.f64:
        return sum_cells(self.mg.geoms[0], self.dim, self._diag_cell, None, None, 0)

    @ti.kernel
    def _correct(self):
        for_cells(self.mg.geoms[0], -1, self.dim, self._correct_cell, None, None, 0)

    @ti.kernel
    def _matvec(self) -> ti.f64:
        return sum_cells(self.mg.geoms[0], self.dim, self._matvec_cell, None, None, 0)

    @ti.kernel
    def _cg_update(self, alpha: ti.f64) -> ti.f64:
        return sum_cells(self.mg.geoms[0], self.dim, self._cg_update_cell, None, None, alpha)

    @ti.kernel
    def _dot(self) -> ti.f64:
        return sum_cells(self.mg.geoms[0], self.dim, self._dot_cell, None, None, 0)

    @ti.kernel
    def _direction(self, beta: ti.f64):
        for_cells(self.mg.geoms[0], -1, self.dim, self._direction_cell, None, None, beta)

    @ti.func
    def _phase_sum(self, wk, g, whole, body: ti.template(), a: ti.template(), b: ti.template(), q):
        """One phase of worker ``wk``: sum_cells of ``body`` over level g, in PARTS parts (or whole)."""
        part = self.phases.begin(wk)
        while part < PARTS:
            i0, i1 = self.phases.split(g[1], part, whole)
            part = self.phases.next(wk, part, sum_cells_in(g, i0, i1, self.dim, body, a, b, q))
        return self.phases.end(wk)

    @ti.kernel
    def _prepare_fused(self, bnorm: ti.f64, split_min_cells: ti.i32, rows: ti.template()) -> ti.f64:
        """``Hierarchy.setup()`` and the initial residual (into res and the hierarchy's r) in one
        launch, in phases as ``_pcg_fused``; returns the initial relative residual. (A launch of
        its own: in ``_pcg_fused`` its loops made that kernel compile in 43 s instead of 14.)"""
        for t in range(PARTS * runtime.CPU_TASK_ITEMS):
            if t % runtime.CPU_TASK_ITEMS == 0:
                wk = t // runtime.CPU_TASK_ITEMS
                g = self.mg.geoms[0]
                self.mg.setup_body(self.phases, wk, split_min_cells, rows)
                whole = g[1] * g[2] * g[3] < split_min_cells
                rr = self._phase_sum(wk, g, whole, self._residual_cell, self.res, True, 0)
                self.pcg_state[4] = ti.sqrt(rr) / bnorm
                self.phases.finish(wk)
        return self.pcg_state[4]

    @ti.kernel
    def _pcg_fused(self, fresh: ti.i32, rz0: ti.f64, h0: ti.f64, bnorm: ti.f64, tol: ti.f64, steps: ti.i32,
                   nu: ti.i32, gamma: ti.i32, w_min_cells: ti.i32, split_min_cells: ti.i32, sweeps: ti.i32,
                   omega: ti.f64, red_only: ti.template(), rows: ti.template()):
        """Up to ``steps`` MGPCG iterations in one launch: ``run_mgpcg``'s host loop, its cycle
        ``Hierarchy.split_cycle_body``, each step a phase split between the CPU threads (one worker
        per Taichi block, ``phases.Phases``). The same cell bodies in the same order; each sum is
        its two halves' (i < nx/2, i >= nx/2) in that order, so the result is the same whatever the
        thread count. ``fresh``: the first launch of a solve (after ``_prepare_fused``), with no
        previous direction; ``rz0``: the previous launch's r.z; ``h0``: the initial relative
        residual. Stops after an iteration whose relative residual is <= tol or not <= DIVERGED x
        max(h0, 1) (divergence or NaN: the host raises) or on breakdown. Writes pcg_history
        (relative residuals) and pcg_state (r.z, p.Ap, breakdown, iterations, -, final true
        relative residual; slot 4 is ``_prepare_fused``'s initial one)."""
        for t in range(PARTS * runtime.CPU_TASK_ITEMS):
            if t % runtime.CPU_TASK_ITEMS == 0:
                wk = t // runtime.CPU_TASK_ITEMS
                g = self.mg.geoms[0]
                whole = g[1] * g[2] * g[3] < split_min_cells
                limit = DIVERGED * ti.max(h0, 1.0)
                rz, pq = rz0, ti.f64(0.0)
                first, done, broke = fresh, 0, 0
                while done < steps:
                    self.mg.split_cycle_body(self.phases, wk, nu, gamma, w_min_cells, split_min_cells, sweeps,
                                             omega, red_only, rows)
                    rz_new = self._phase_sum(wk, g, whole, self._dot_cell, None, None, 0)
                    beta = ti.f64(0.0)
                    if first == 0:
                        beta = rz_new / rz
                    part = self.phases.begin(wk)
                    while part < PARTS:
                        i0, i1 = self.phases.split(g[1], part, whole)
                        for_cells_in(g, i0, i1, self.dim, self._direction_cell, None, None, beta)
                        part = self.phases.next(wk, part, 0.0)
                    self.phases.end(wk)
                    rz = rz_new
                    first = 0
                    pq = self._phase_sum(wk, g, whole, self._matvec_cell, None, None, 0)
                    if not (pq > 0 and rz > 0):
                        broke = 1
                        break
                    rel = ti.sqrt(self._phase_sum(wk, g, whole, self._cg_update_cell, None, None, rz / pq)) / bnorm
                    self.pcg_history[done] = rel  # every worker writes the same values
                    done += 1
                    if rel <= tol or not (rel <= limit):
                        break
                # CG's recursive residual drifts from the true one: the true one, for the last launch
                true_rel = ti.sqrt(self._phase_sum(wk, g, whole, self._residual_cell, self.q, False, 0)) / bnorm
                self.pcg_state[0] = rz
                self.pcg_state[1] = pq
                self.pcg_state[2] = ti.cast(broke, ti.f64)
                self.pcg_state[3] = ti.cast(done, ti.f64)
                self.pcg_state[5] = true_rel
                self.phases.finish(wk)

    # -- solvers (host loops over iterations) -------------------------------------------------

    def _record(self, history: list, rel: float, method: str) -> None:
        history.append(rel)
        if not math.isfinite(rel) or rel > DIVERGED * max(history[0], 1.0):
            raise SolverError(f"{method} diverged: relative residual {rel:.3e} after "
                              f"{len(history) - 1} iterations", history)

    def _relres(self, bnorm: float, out, to_mg: bool = False) -> float:
        return math.sqrt(self._residual(out, to_mg)) / bnorm

    def run_jacobi(self, bnorm, tol, max_iter, history, omega):
        while True:  # batches of JACOBI_BATCH iterations, then the last iterate's own residual
            for sq in self._jacobi(omega):
                self._record(history, math.sqrt(sq) / bnorm, "jacobi")
            if min(history) <= tol or len(history) > max_iter:
                break
        self._record(history, self._relres(bnorm, self.q), "jacobi")

    def sor_omega_estimate(self, shape) -> float:
        """Young's optimal SOR weight 2 / (1 + sqrt(1 - rho^2)) for the loaded operator, from an
        estimate of the Jacobi spectral radius rho. With a few Dirichlet cells the slowest mode
        is almost constant and rho >= 1 - (1' A 1) / (1' D 1) = 1 - sum(sink) / sum(diag) (a
        Rayleigh quotient); with large Dirichlet sets it is the lowest Fourier mode, rho ~
        cos(pi / n_max). The larger is taken."""
        rho = max(1.0 - self._sum_sink() / self._sum_diag(), math.cos(math.pi / max(shape)))
        return 2.0 / (1.0 + math.sqrt(max(1.0 - rho * rho, 0.0)))

    def run_sor(self, bnorm, tol, max_iter, history, omega):
        self._record(history, self._relres(bnorm, self.q), "sor")
        while history[-1] > tol and len(history) <= max_iter:
            self._sor(0, omega)
            self._sor(1, omega)
            self._record(history, self._relres(bnorm, self.q), "sor")

    def run_mg(self, bnorm, tol, max_iter, history):
        self.mg.setup()
        self._record(history, self._relres(bnorm, self.q, True), "mg")
        while history[-1] > tol and len(history) <= max_iter:
            self.mg.cycle()
            self._correct()
            self._record(history, self._relres(bnorm, self.q, True), "mg")

    def run_mgpcg(self, bnorm, tol, max_iter, history, fused=True):
        """``fused``: whole iterations in one launch (``_pcg_fused``) where the cycle is one, the
        coarse levels' setup and the initial and final residuals in it too."""
        per_launch = min(PCG_STEPS, PCG_PHASES // self.mg.split_phases_bound())
        if fused and self.mg.fused(0) and per_launch > 0:
            # the whole cycle is one launch anyway: so is the whole iteration (its four vector
            # launches and their syncs cost about what the cycle does, 64 x 64 x 16), and the
            # setup's and residuals' six launches cost about 3 ms of a 20 ms solve
            nu, gamma, w_min_cells, sweeps, omega, red_only, rows = self.mg.cycle_args()
            with runtime.without_cfg_optimization():
                start = self._prepare_fused(bnorm, SPLIT_MIN_CELLS, rows)
            self._record(history, start, "mgpcg")
            fresh, rz = 1, 0.0
            while history[-1] > tol and len(history) <= max_iter:
                with runtime.without_cfg_optimization():
                    self._pcg_fused(fresh, rz, history[0], bnorm, tol, min(per_launch, max_iter + 1 - len(history)),
                                    nu, gamma, w_min_cells, SPLIT_MIN_CELLS, sweeps, omega, red_only, rows)
                # element reads: a to_numpy costs a launch and a copy of every slot (~0.3 ms each)
                rz, pq, broke, done, _, relres = (self.pcg_state[i] for i in range(6))
                for i in range(int(done)):
                    self._record(history, float(self.pcg_history[i]), "mgpcg")
                if broke:
                    raise SolverError(f"mgpcg breakdown: p.Ap = {pq:.3e}, r.z = {rz:.3e}", history)
                if history[-1] <= tol or len(history) > max_iter:
                    return relres
                fresh = 0
            return history[-1]  # the initial residual is the true one
        self.mg.setup()
        self._record(history, self._relres(bnorm, self.res, True), "mgpcg")
        if history[-1] > tol and max_iter > 0:
            self.mg.cycle()
            rz = self._dot()
            self._direction(0.0)
            while True:
                pq = self._matvec()
                if not (pq > 0 and rz > 0):
                    raise SolverError(f"mgpcg breakdown: p.Ap = {pq:.3e}, r.z = {rz:.3e}", history)
                self._record(history, math.sqrt(self._cg_update(rz / pq)) / bnorm, "mgpcg")
                if history[-1] <= tol or len(history) > max_iter:
                    break
                self.mg.cycle()
                rz_new = self._dot()
                self._direction(rz_new / rz)
                rz = rz_new
        # CG's recursive residual drifts from the true one: report the true one
        return self._relres(bnorm, self.q)


_WORKSPACES: dict = {}


def _workspace(dim: int, cells: int) -> _Workspace:
    """The process's workspace for ``dim`` with room for ``cells`` padded cells; one too small is
    destroyed and replaced by one at least twice its size (its kernels compile anew)."""
    ws = _WORKSPACES.get(dim)
    if ws is None or ws.capacity < cells:
        capacity = max(cells, MIN_CAPACITY, 2 * ws.capacity if ws is not None else 0)
        if ws is not None:
            ws.destroy()
        ws = _WORKSPACES[dim] = _Workspace(dim, capacity)
    return ws


@ti.data_oriented
class PoissonSolver:
    """Solves ``-div(kappa grad u) = 0`` on ``grid`` with Dirichlet cells.

    Tunables (attributes): ``jacobi_omega`` (1: optimal for this two-colourable stencil),
    ``sor_omega`` (None: ``_Workspace.sor_omega_estimate``), and for multigrid ``mg_nu`` (smoothing
    sweeps before and after each coarse correction, 2), ``mg_gamma`` (1: V-cycle, 2: W-cycle, the
    default; coarse levels under ``mg_w_min_cells`` = 1024 cells are visited once), ``mg_omega``
    (smoother relaxation, 1), ``coarse_sweeps`` (40) and ``mg_fused_pcg`` (True: where the whole
    cycle runs as one launch, on CPU up to 65536 cells, MGPCG runs whole iterations in one launch
    too, split between two workers, ``_Workspace._pcg_fused``; False: a launch per vector step).
    """

    def __init__(self, grid: Grid) -> None:
        runtime.ensure()
        self.grid = grid
        self.levels = layouts(grid)
        self.cells = self.levels[-1].offset + self.levels[-1].size
        h = np.asarray(grid.spacing, float)[: grid.ndim]
        # flux-form face weight area / distance per axis, scaled by h_min^2 / volume (any constant
        # scale leaves the solution and the relative residual unchanged)
        w = (h.min() / h) ** 2
        self._weights = ti.Vector(list(w) + [0.0] * (3 - grid.ndim), dt=ti.f64)
        self.jacobi_omega = 1.0
        self.sor_omega = None
        self.mg_nu, self.mg_gamma, self.mg_omega, self.coarse_sweeps = 2, 2, 1.0, 40
        self.mg_w_min_cells = 1024
        self.mg_fused_pcg = True

    def solve(self, kappa: np.ndarray, dirichlet: np.ndarray, method: str = "mgpcg", tol: float = 1e-6,
              max_iter: int | None = None, x0: np.ndarray | None = None) -> SolveResult:
        """kappa: float (nx, ny, nz) > 0 cell permeability; dirichlet: int8 (nx, ny, nz), 0 unknown,
        1 u = 1 (start ball), 2 u = 0 (goal ball); x0: optional float (nx, ny, nz) initial guess
        (its Dirichlet cells are ignored). max_iter: default 100 for mg and mgpcg, 100 n_max + 1000
        for sor, 20 n_max^2 + 2000 for jacobi (which runs in batches of JACOBI_BATCH)."""
        d = np.asarray(dirichlet)
        if d.shape != self.grid.shape or d.dtype.kind not in "iu":
            raise ValueError(f"dirichlet: expected an integer array of shape {self.grid.shape}, "
                             f"got {d.dtype} {d.shape}")
        if d.size and (d.min() < 0 or d.max() > 2):
            raise ValueError("dirichlet: expected codes 0 (unknown), 1 (u = 1) and 2 (u = 0)")
        return self.solve_fixed(kappa, d != 0, (d == 1).astype(np.float64), method, tol, max_iter, x0)

    def solve_fixed(self, kappa: np.ndarray, fixed: np.ndarray, values: np.ndarray, method: str = "mgpcg",
                    tol: float = 1e-6, max_iter: int | None = None, x0: np.ndarray | None = None) -> SolveResult:
        """``solve`` with general Dirichlet data: fixed, bool (nx, ny, nz), marks the Dirichlet
        cells; values, float (nx, ny, nz), gives u there (ignored elsewhere)."""
        runtime.ensure()
        t0 = time.perf_counter()
        shape = self.grid.shape
        kappa = np.asarray(kappa)
        fixed = np.asarray(fixed, bool)
        if method not in METHODS:
            raise ValueError(f"method {method!r}: expected one of {', '.join(METHODS)}")
        if not tol > 0:
            raise ValueError(f"tol: expected > 0, got {tol}")
        arrays = {"kappa": kappa, "fixed": fixed, "values": np.asarray(values)}
        if x0 is not None:
            arrays["x0"] = np.asarray(x0)
        for name, arr in arrays.items():
            if arr.shape != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
        if kappa.dtype.kind != "f" or not np.isfinite(kappa).all() or kappa.min() <= 0:
            raise ValueError("kappa: expected finite floats > 0")
        if not fixed.any():
            raise ValueError("no Dirichlet cells: the pure Neumann problem has no unique solution")
        start = np.where(fixed, np.asarray(values, np.float64), 0.0 if x0 is None else np.asarray(x0, np.float64))
        if not np.isfinite(start).all():
            raise ValueError("values and x0 must be finite")
        kappa64 = np.ascontiguousarray(kappa, dtype=np.float64)

        ws, bnorm = self._load(kappa64, fixed, start)
        if bnorm == 0.0:  # every Dirichlet neighbour is 0: so is every free cell
            u = np.where(fixed, start, 0.0)
            return SolveResult(u, method, 0, 0.0, (0.0,), time.perf_counter() - t0)
        if max_iter is None:
            n = max(shape)
            max_iter = {"mgpcg": 100, "mg": 100, "sor": 100 * n + 1000, "jacobi": 20 * n * n + 2000}[method]
        history: list[float] = []
        if method == "mgpcg":
            try:
                relres = ws.run_mgpcg(bnorm, tol, int(max_iter), history, self.mg_fused_pcg)
            except SolverError:
                if self.mg_gamma == 1:
                    raise
                # The W-cycle's second coarse visit iterates a coarse cycle whose rediscretised
                # operators can over-correct past 2 on high contrasts (risk fields next to solid):
                # then the preconditioner is indefinite and CG breaks down (1 in 8 to 1 in 20
                # risk-steered city fields). A V-cycle is SPD whatever the coarse operators: CG
                # converges, in about 1.5x the iterations. The residual history restarts.
                ws, bnorm = self._load(kappa64, fixed, start)
                ws.mg.gamma = 1
                method, history = "mgpcg-v", []
                relres = ws.run_mgpcg(bnorm, tol, int(max_iter), history, self.mg_fused_pcg)
        else:
            if method == "mg":
                ws.run_mg(bnorm, tol, int(max_iter), history)
            elif method == "sor":
                omega = self.sor_omega if self.sor_omega is not None else ws.sor_omega_estimate(shape)
                ws.run_sor(bnorm, tol, int(max_iter), history, omega)
            else:
                ws.run_jacobi(bnorm, tol, int(max_iter), history, self.jacobi_omega)
            relres = history[-1]  # these histories hold true residuals of the iterates
        u = np.empty(shape, np.float64)
        ws.extract(u)
        return SolveResult(u, method, len(history) - 1, relres, tuple(history), time.perf_counter() - t0)

    def fused_iterations(self) -> bool:
        """Whether MGPCG runs whole iterations in one launch on this grid (``mg_fused_pcg`` and a
        cycle that is one launch here)."""
        ws = _workspace(self.grid.ndim, self.cells)
        ws.bind(self.levels)
        return bool(self.mg_fused_pcg and ws.mg.fused(0))

    def _load(self, kappa64: np.ndarray, fixed: np.ndarray, start: np.ndarray):
        """Bind the process's workspace to this grid and load the problem: (workspace, ||b||)."""
        ws = _workspace(self.grid.ndim, self.cells)
        ws.bind(self.levels)
        mg = ws.mg
        mg.nu, mg.gamma, mg.omega = self.mg_nu, self.mg_gamma, self.mg_omega
        mg.coarse_sweeps, mg.w_min_cells = self.coarse_sweeps, self.mg_w_min_cells
        return ws, math.sqrt(ws.load(kappa64, fixed.astype(np.int8), start, self._weights))

    def products(self, kappa: np.ndarray, dirichlet: np.ndarray, x: np.ndarray, vectors: np.ndarray):
        """The operator of ``solve(kappa, dirichlet)`` applied without solving, for reduced models:
        returns (r, av) with r (nx, ny, nz) = b - A x on the free cells (0 on Dirichlet cells; x's
        Dirichlet cells are ignored, the problem's values are used) and av (k, nx, ny, nz) = A_ff v
        for each of vectors (k, nx, ny, nz) (their Dirichlet cells taken as 0)."""
        runtime.ensure()
        d = np.asarray(dirichlet)
        vectors = np.asarray(vectors, np.float64)
        if d.shape != self.grid.shape or np.shape(x) != self.grid.shape or vectors.shape[1:] != self.grid.shape:
            raise ValueError(f"dirichlet, x, vectors: expected (.., {self.grid.shape}), got {d.shape}, "
                             f"{np.shape(x)}, {vectors.shape}")
        fixed = d != 0
        start = np.where(fixed, (d == 1).astype(np.float64), np.asarray(x, np.float64))
        ws, _bnorm = self._load(np.ascontiguousarray(kappa, dtype=np.float64), fixed, start)
        ws._residual(ws.res, False)
        r = np.empty(self.grid.shape, np.float64)
        ws._get(ws.res, r)
        av = np.empty_like(vectors)
        for i in range(len(vectors)):
            ws._set_direction(np.ascontiguousarray(vectors[i]))
            ws._matvec()
            ws._get(ws.q, av[i])
        return r, av

    # -- for benchmarks -----------------------------------------------------------------------

    def smoother_sweep(self) -> None:
        """One red-black smoothing sweep of the finest level on the problem last loaded for this
        grid (benchmarks time it; see ``smoother_bytes``)."""
        ws = _workspace(self.grid.ndim, self.cells)
        if ws.mg.levels != self.levels:
            raise RuntimeError("solve a problem on this grid first")
        ws.mg.sweep(0)

    @property
    def smoother_bytes(self) -> int:
        """Bytes a finest-level sweep reads and writes at least."""
        return _workspace(self.grid.ndim, self.cells).mg.bytes_per_sweep(0)


@functools.lru_cache(maxsize=None)
def solver_for(grid: Grid) -> PoissonSolver:
    """The process's solver for ``grid`` (grids are hashable; solvers are light, the fields live
    in the shared workspace)."""
    return PoissonSolver(grid)
