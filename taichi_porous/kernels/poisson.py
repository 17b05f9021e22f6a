"""Darcy potential: ``-div(kappa grad u) = 0`` on the cell-centred grid (DESIGN section 4, "Field").

Discretisation (paper eq. 5). Cell-centred finite volumes: the face between two cells conducts the
harmonic mean of their permeabilities times ``area / distance`` (per-axis spacing); walls carry no
flux; Dirichlet cells hold fixed values (``dirichlet`` code 1: u = 1, start ball; 2: u = 0, goal
ball). The unknowns are the free cells: ``A u_f = b`` with ``b`` the Dirichlet neighbours' flux.

Solvers (``method``): weighted Jacobi, red-black SOR, geometric multigrid V-cycles ("mg") and CG
preconditioned by one V-cycle ("mgpcg", the default). All stop when the relative residual
``||b - A u|| / ||b||`` is at most ``tol`` or after ``max_iter`` iterations (then ``relres`` says
how far they got); NaN or divergence raises ``SolverError`` with the residual history.

Precision. The iterate, the residual and the CG vectors are float64 whatever the runtime precision;
the multigrid hierarchy (the preconditioner and the coefficients) uses the runtime float type.
A float32 iterate cannot be rounded to better than about ``1e-7 * ||A|| ||u||``, which for a few
Dirichlet cells (small ``||b||``) on a large grid is a relative residual above 1e-6; a float32
V-cycle correcting a float64 iterate reaches any tolerance down to about 1e-12.

Fields are allocated once per grid (``solver_for`` caches one solver per Grid) and reused.
After ``solve`` the Taichi fields ``PoissonSolver.u`` (float64) and ``PoissonSolver.kappa`` (runtime
float), both (nx, ny, nz), hold the solution and the permeability for kernels that read them.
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
from .multigrid import GEOM, Hierarchy, for_cells, sum_cells
from .permeability import harmonic

METHODS = ("mgpcg", "mg", "sor", "jacobi")
DIVERGED = 1e4  # a relative residual this many times above max(initial, 1) counts as divergence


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
class PoissonSolver:
    """Solves ``-div(kappa grad u) = 0`` on ``grid`` with Dirichlet cells; fields made once.

    Tunables (attributes): ``jacobi_omega`` (0.9), ``sor_omega`` (None: 2 / (1 + sin(pi / n_max))),
    and the multigrid's ``mg.nu`` (sweeps before and after the coarse correction), ``mg.omega``,
    ``mg.coarse_sweeps``.
    """

    def __init__(self, grid: Grid) -> None:
        runtime.ensure()
        self.grid = grid
        self.mg = Hierarchy(grid)
        self.dim = self.mg.dim
        self.real = self.mg.real
        self.geom = self.mg.levels[0].geom
        size = self.mg.levels[0].size
        # iterate, CG direction (and Jacobi's second iterate), residual, A p, right-hand side
        self.x, self.p, self.res, self.q, self.b = (ti.field(ti.f64, size) for _ in range(5))
        self.u = ti.field(ti.f64, grid.shape)  # solution out, Dirichlet values and x0 in
        self.kappa = ti.field(self.real, grid.shape)
        self._fixed = ti.field(ti.i8, grid.shape)
        h = np.asarray(grid.spacing, float)[: self.dim]
        # flux-form face weight area / distance per axis, scaled by h_min^2 / volume (any constant
        # scale leaves the solution and the relative residual unchanged)
        w = (h.min() / h) ** 2
        self._weights = ti.Vector(list(w) + [0.0] * (3 - self.dim), dt=ti.f64)
        self.jacobi_omega = 0.9
        self.sor_omega = None

    # -- cell bodies (see multigrid.for_cells) ------------------------------------------------

    @ti.func
    def _load_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), w) -> ti.f64:
        """Level-0 conductances, sink, mask, b and x of cell I; returns b^2."""
        free = self._fixed[I] == 0
        k = ti.cast(self.kappa[I], ti.f64)
        faces = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
        sink = ti.f64(0.0)
        b = ti.f64(0.0)
        for a in ti.static(range(self.dim)):
            for side in ti.static((-1, 1)):
                J = I + side * ti.Vector.unit(3, a, ti.i32)
                if 0 <= J[a] < g[1 + a]:
                    G = w[a] * harmonic(k, ti.cast(self.kappa[J], ti.f64))
                    if free and self._fixed[J] != 0:
                        sink += G
                        b += G * self.u[J]
                    elif ti.static(side == 1) and free:
                        faces[a] = G
        self.mg.c0[c] = ti.cast(faces[0], self.real)
        self.mg.c1[c] = ti.cast(faces[1], self.real)
        if ti.static(self.dim == 3):
            self.mg.c2[c] = ti.cast(faces[2], self.real)
        self.mg.sink[c] = ti.cast(sink, self.real)
        self.mg.mask[c] = self._fixed[I]
        self.b[c] = b
        self.x[c] = self.u[I]
        return b * b

    @ti.func
    def _residual_cell(self, I, c, g, out: ti.template(), to_mg: ti.template(), q) -> ti.f64:
        r = ti.f64(0.0)
        if self.mg.mask[c] == 0:
            s, d = self.mg.apply(self.x, c, g)
            r = self.b[c] + s
        out[c] = r
        if ti.static(to_mg):
            self.mg.r[c] = r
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
            self.x[c] += omega * (self.b[c] + s) / d

    @ti.func
    def _correct_cell(self, I, c, g, unused_a: ti.template(), unused_b: ti.template(), q):
        self.x[c] += self.mg.e[c]  # e is 0 in Dirichlet cells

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
        self.x[c] += alpha * self.p[c]
        r = self.res[c] - alpha * self.q[c]
        self.res[c] = r
        self.mg.r[c] = r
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

    @ti.func
    def _extract_cell(self, I, c, g, src: ti.template(), unused_b: ti.template(), q):
        self.u[I] = src[c]

    # -- kernels ------------------------------------------------------------------------------

    @ti.kernel
    def _load(self, g: GEOM, w: ti.types.vector(3, ti.f64)) -> ti.f64:
        return sum_cells(g, self.dim, self._load_cell, None, None, w)

    @ti.kernel
    def _residual(self, g: GEOM, out: ti.template(), to_mg: ti.template()) -> ti.f64:
        return sum_cells(g, self.dim, self._residual_cell, out, to_mg, 0)

    @ti.kernel
    def _jacobi(self, g: GEOM, src: ti.template(), dst: ti.template(), omega: ti.f64) -> ti.f64:
        return sum_cells(g, self.dim, self._jacobi_cell, src, dst, omega)

    @ti.kernel
    def _sor(self, g: GEOM, color: ti.template(), omega: ti.f64):
        for_cells(g, color, self.dim, self._sor_cell, None, None, omega)

    @ti.kernel
    def _correct(self, g: GEOM):
        for_cells(g, -1, self.dim, self._correct_cell, None, None, 0)

    @ti.kernel
    def _matvec(self, g: GEOM) -> ti.f64:
        return sum_cells(g, self.dim, self._matvec_cell, None, None, 0)

    @ti.kernel
    def _cg_update(self, g: GEOM, alpha: ti.f64) -> ti.f64:
        return sum_cells(g, self.dim, self._cg_update_cell, None, None, alpha)

    @ti.kernel
    def _dot(self, g: GEOM) -> ti.f64:
        return sum_cells(g, self.dim, self._dot_cell, None, None, 0)

    @ti.kernel
    def _direction(self, g: GEOM, beta: ti.f64):
        for_cells(g, -1, self.dim, self._direction_cell, None, None, beta)

    @ti.kernel
    def _extract(self, g: GEOM, src: ti.template()):
        for_cells(g, -1, self.dim, self._extract_cell, src, None, 0)

    # -- host ---------------------------------------------------------------------------------

    def solve(self, kappa: np.ndarray, dirichlet: np.ndarray, method: str = "mgpcg", tol: float = 1e-6,
              max_iter: int | None = None, x0: np.ndarray | None = None) -> SolveResult:
        """kappa: float (nx, ny, nz) > 0 cell permeability; dirichlet: int8 (nx, ny, nz), 0 unknown,
        1 u = 1 (start ball), 2 u = 0 (goal ball); x0: optional float (nx, ny, nz) initial guess
        (its Dirichlet cells are ignored)."""
        d = np.asarray(dirichlet)
        if d.shape != self.grid.shape or d.dtype.kind not in "iu":
            raise ValueError(f"dirichlet: expected an integer array of shape {self.grid.shape}, "
                             f"got {d.dtype} {d.shape}")
        if d.size and (d.min() < 0 or d.max() > 2):
            raise ValueError("dirichlet: expected codes 0 (unknown), 1 (u = 1) and 2 (u = 0)")
        return self.solve_fixed(kappa, d != 0, (d == 1).astype(np.float64), method, tol, max_iter, x0)

    def solve_fixed(self, kappa: np.ndarray, fixed: np.ndarray, values: np.ndarray, method: str = "mgpcg",
                    tol: float = 1e-6, max_iter: int | None = None, x0: np.ndarray | None = None) -> SolveResult:
        """Like ``solve`` with general Dirichlet data: fixed bool (nx, ny, nz) marks the Dirichlet
        cells, values float (nx, ny, nz) gives u there (ignored elsewhere)."""
        runtime.ensure()
        t0 = time.perf_counter()
        shape = self.grid.shape
        kappa = np.asarray(kappa)
        fixed = np.asarray(fixed, bool)
        if method not in METHODS:
            raise ValueError(f"method {method!r}: expected one of {', '.join(METHODS)}")
        if not tol > 0:
            raise ValueError(f"tol: expected > 0, got {tol}")
        for name, arr in (("kappa", kappa), ("fixed", fixed), ("values", np.asarray(values))) + (
                (("x0", np.asarray(x0)),) if x0 is not None else ()):
            if arr.shape != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
        if kappa.dtype.kind != "f" or not np.isfinite(kappa).all() or kappa.min() <= 0:
            raise ValueError("kappa: expected finite floats > 0")
        if not fixed.any():
            raise ValueError("no Dirichlet cells: the pure Neumann problem has no unique solution")
        guess = 0.0 if x0 is None else np.asarray(x0, np.float64)
        start = np.where(fixed, np.asarray(values, np.float64), guess)
        if not np.isfinite(start).all():
            raise ValueError("values and x0 must be finite")
        self.kappa.from_numpy(np.ascontiguousarray(kappa, dtype=runtime.np_real()))
        self._fixed.from_numpy(fixed.astype(np.int8))
        self.u.from_numpy(start)
        bnorm = math.sqrt(self._load(self.geom, self._weights))
        if bnorm == 0.0:  # all Dirichlet neighbours are 0: so is every free cell
            u = np.where(fixed, start, 0.0)
            self.u.from_numpy(u)
            return SolveResult(u, method, 0, 0.0, (0.0,), time.perf_counter() - t0)
        if max_iter is None:
            n = max(shape)
            max_iter = {"mgpcg": 100, "mg": 100, "sor": 100 * n + 1000, "jacobi": 20 * n * n + 2000}[method]
        run = {"mgpcg": self._run_mgpcg, "mg": self._run_mg, "sor": self._run_sor,
               "jacobi": self._run_jacobi}[method]
        history: list[float] = []
        field = run(bnorm, tol, int(max_iter), history)
        # every history entry but mgpcg's is the true residual of the iterate it reports on
        relres = history[-1]
        if method == "mgpcg":
            relres = math.sqrt(self._residual(self.geom, self.q, False)) / bnorm
        self._extract(self.geom, field)
        u = self.u.to_numpy()
        return SolveResult(u, method, len(history) - 1, relres, tuple(history), time.perf_counter() - t0)

    def _record(self, history: list, rel: float, method: str) -> None:
        history.append(rel)
        if not math.isfinite(rel) or rel > DIVERGED * max(history[0], 1.0):
            raise SolverError(f"{method} diverged: relative residual {rel:.3e} after "
                              f"{len(history) - 1} iterations", history)

    def _run_jacobi(self, bnorm, tol, max_iter, history):
        src, dst = self.x, self.p
        while True:  # each call returns the residual of src and writes the next iterate to dst
            self._record(history, math.sqrt(self._jacobi(self.geom, src, dst, self.jacobi_omega)) / bnorm, "jacobi")
            if history[-1] <= tol or len(history) > max_iter:
                return src
            src, dst = dst, src

    def _run_sor(self, bnorm, tol, max_iter, history):
        omega = self.sor_omega
        if omega is None:
            omega = 2.0 / (1.0 + math.sin(math.pi / max(self.grid.shape)))
        self._record(history, math.sqrt(self._residual(self.geom, self.q, False)) / bnorm, "sor")
        while history[-1] > tol and len(history) <= max_iter:
            self._sor(self.geom, 0, omega)
            self._sor(self.geom, 1, omega)
            self._record(history, math.sqrt(self._residual(self.geom, self.q, False)) / bnorm, "sor")
        return self.x

    def _run_mg(self, bnorm, tol, max_iter, history):
        self.mg.setup()
        self._record(history, math.sqrt(self._residual(self.geom, self.mg.r, False)) / bnorm, "mg")
        while history[-1] > tol and len(history) <= max_iter:
            self.mg.vcycle()
            self._correct(self.geom)
            self._record(history, math.sqrt(self._residual(self.geom, self.mg.r, False)) / bnorm, "mg")
        return self.x

    def _run_mgpcg(self, bnorm, tol, max_iter, history):
        self.mg.setup()
        self._record(history, math.sqrt(self._residual(self.geom, self.res, True)) / bnorm, "mgpcg")
        if history[-1] <= tol:
            return self.x
        self.mg.vcycle()
        rz = self._dot(self.geom)
        self._direction(self.geom, 0.0)
        while True:
            pq = self._matvec(self.geom)
            if not (pq > 0 and rz > 0):
                raise SolverError(f"mgpcg breakdown: p.Ap = {pq:.3e}, r.z = {rz:.3e}", history)
            self._record(history, math.sqrt(self._cg_update(self.geom, rz / pq)) / bnorm, "mgpcg")
            if history[-1] <= tol or len(history) > max_iter:
                return self.x
            self.mg.vcycle()
            rz_new = self._dot(self.geom)
            self._direction(self.geom, rz_new / rz)
            rz = rz_new


@functools.lru_cache(maxsize=None)
def solver_for(grid: Grid) -> PoissonSolver:
    """The process's solver for ``grid`` (fields allocated on first use, kept for the process)."""
    return PoissonSolver(grid)
