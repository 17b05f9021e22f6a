"""Multiphase level set of agent tubes -> fluid density (paper eqs. 8-11; DESIGN section 4, centralized).

Phase k is a tube of radius r_k around a centreline (a sampled polyline, or one point per time slab):
``phi_k(x) = dist(x, centreline_k) - r_k`` (m, negative inside). The smoothed Heaviside of width eps,

    H(phi) = 1 if phi < -eps;  0 if phi > eps;  (1 - phi/eps - sin(pi phi/eps) / pi) / 2 otherwise,

marks each phase, and the density is ``rho = sum_k rho_k H_k + rho_0 (1 - min(1, sum_k H_k))``. All
phases of one time slab are evaluated in one kernel launch: one thread per cell loops over the phases,
skipping a phase whose (radius + eps)-padded bounding box misses the cell.

Centrelines are (N, P, 3) world points (m); rows containing NaN are gaps: consecutive finite rows form
segments, an isolated finite row is a point. In a planar grid distances are measured in x, y only.
Inputs and outputs are numpy arrays handed straight to the kernel (no staging copies on the CPU).
"""
import numpy as np
import taichi as ti

from .. import runtime
from ..grid import Grid

_V3 = ti.types.vector(3, float)
_I3 = ti.types.vector(3, ti.i32)


@ti.func
def heaviside_of(phi, eps):
    """Smoothed Heaviside H(phi) of half-width eps > 0 (1 inside, 0 outside)."""
    h = 0.0
    if phi < -eps:
        h = 1.0
    elif phi <= eps:
        q = phi / eps
        h = 0.5 * (1.0 - q - ti.sin(ti.math.pi * q) / ti.math.pi)
    return h


@ti.func
def _centre(i, j, k, lo, h, planar: ti.template()):
    c = lo + (ti.Vector([i, j, k]) + 0.5) * h
    if ti.static(planar):
        c[2] = 0.0
    return c


@ti.func
def _distance(x, pts: ti.template(), valid: ti.template(), p, planar: ti.template()):
    """Distance from x to centreline p (segments between consecutive valid rows; isolated rows)."""
    best = ti.math.inf
    npts = pts.shape[1]
    for j in range(npts):
        if valid[p, j]:
            a = ti.Vector([pts[p, j, 0], pts[p, j, 1], pts[p, j, 2]])
            b = a
            if j + 1 < npts and valid[p, j + 1]:
                b = ti.Vector([pts[p, j + 1, 0], pts[p, j + 1, 1], pts[p, j + 1, 2]])
            if ti.static(planar):
                a[2] = 0.0
                b[2] = 0.0
            ab = b - a
            t = 0.0
            L2 = ab.norm_sqr()
            if L2 > 0:
                t = ti.min(ti.max((x - a).dot(ab) / L2, 0.0), 1.0)
            best = ti.min(best, (x - a - t * ab).norm_sqr())
    return ti.sqrt(best)


@ti.func
def _in_box(x, box: ti.template(), p, planar: ti.template()) -> ti.i32:
    inside = box[p, 0] <= x[0] <= box[p, 3] and box[p, 1] <= x[1] <= box[p, 4]
    if ti.static(not planar):
        inside = inside and box[p, 2] <= x[2] <= box[p, 5]
    return inside


@ti.kernel
def _density_kernel(pts: ti.types.ndarray(ndim=3), valid: ti.types.ndarray(ndim=2),
                    radius: ti.types.ndarray(ndim=1), rho: ti.types.ndarray(ndim=1),
                    box: ti.types.ndarray(ndim=2), lo: _V3, h: _V3, eps: float, rho_0: float,
                    planar: ti.template(), out: ti.types.ndarray(ndim=3)):
    for i, j, k in ti.ndrange(out.shape[0], out.shape[1], out.shape[2]):
        x = _centre(i, j, k, lo, h, planar)
        acc = 0.0
        total = 0.0
        for p in range(radius.shape[0]):
            if _in_box(x, box, p, planar):
                hk = heaviside_of(_distance(x, pts, valid, p, planar) - radius[p], eps)
                acc += rho[p] * hk
                total += hk
        out[i, j, k] = acc + rho_0 * (1.0 - ti.min(total, 1.0))


@ti.kernel
def _phi_kernel(pts: ti.types.ndarray(ndim=3), valid: ti.types.ndarray(ndim=2),
                radius: ti.types.ndarray(ndim=1), lo: _V3, h: _V3, planar: ti.template(),
                out: ti.types.ndarray(ndim=4)):
    for p, i, j, k in ti.ndrange(out.shape[0], out.shape[1], out.shape[2], out.shape[3]):
        out[p, i, j, k] = _distance(_centre(i, j, k, lo, h, planar), pts, valid, p, planar) - radius[p]


@ti.kernel
def _heaviside_kernel(phi: ti.types.ndarray(ndim=1), eps: float, out: ti.types.ndarray(ndim=1)):
    for c in range(phi.shape[0]):
        out[c] = heaviside_of(phi[c], eps)


@ti.data_oriented
class LevelSetDensity:
    """Level-set density of up to ``max_phases`` tubes of up to ``max_points`` centreline points on
    one grid. The bounds keep a single launch's work and argument sizes fixed and checked."""

    def __init__(self, grid: Grid, max_phases: int, max_points: int):
        runtime.ensure()
        if max_phases < 1 or max_points < 1:
            raise ValueError(f"max_phases {max_phases}, max_points {max_points}: expected >= 1")
        self.grid = grid
        self.max_phases = int(max_phases)
        self.max_points = int(max_points)
        self._lo = ti.Vector(grid.origin)
        self._h = ti.Vector(grid.spacing)

    def _centrelines(self, polylines, radius):
        """-> points (N, P, 3) real with gaps zeroed, valid (N, P) uint8, radius (N,) real."""
        real = runtime.np_real()
        pts = np.asarray(polylines, dtype=np.float64)
        if pts.ndim == 2:  # one point per phase
            pts = pts[:, None, :]
        if pts.ndim != 3 or pts.shape[2] != 3 or pts.shape[0] < 1 or pts.shape[1] < 1:
            raise ValueError(f"polylines: shape {pts.shape}, expected (N, P, 3) or (N, 3)")
        n, p, _ = pts.shape
        if n > self.max_phases or p > self.max_points:
            raise ValueError(f"polylines: {n} phases of {p} points exceed the capacity "
                             f"{self.max_phases} x {self.max_points}")
        valid = np.all(np.isfinite(pts), axis=2)
        if not valid.any(axis=1).all():
            raise ValueError("polylines: every phase needs at least one finite point")
        r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
        if not np.all(np.isfinite(r) & (r >= 0)):
            raise ValueError(f"radius {radius}: expected finite values >= 0")
        pts = np.where(valid[..., None], pts, 0.0)
        return (np.ascontiguousarray(pts, real), np.ascontiguousarray(valid, np.uint8),
                np.ascontiguousarray(r, real), valid)

    def density(self, polylines, radius, eps: float, rho_k, rho_0: float) -> np.ndarray:
        """(nx, ny, nz) density (runtime float) of phases with centrelines ``polylines`` (N, P, 3) or
        (N, 3) m, tube radius (scalar or (N,)) m, Heaviside half-width eps > 0 m, phase densities
        rho_k (N,) and background density rho_0."""
        pts, valid, r, mask = self._centrelines(polylines, radius)
        n = len(r)
        rho = np.ascontiguousarray(np.broadcast_to(np.asarray(rho_k, dtype=np.float64), (n,)), pts.dtype)
        if not (eps > 0 and np.isfinite(rho).all() and np.isfinite(rho_0)):
            raise ValueError(f"eps {eps}, rho_k, rho_0 {rho_0}: expected eps > 0 and finite densities")
        # Per-phase bounding box of the finite points, padded by radius + eps: the kernel's cull.
        big = np.where(mask[..., None], pts, np.nan)
        pad = (r + eps + 1e-6 * (1.0 + np.abs(pts).max()))[:, None]  # rounding margin
        box = np.ascontiguousarray(np.concatenate([np.nanmin(big, axis=1) - pad,
                                                   np.nanmax(big, axis=1) + pad], axis=1), pts.dtype)
        out = np.empty(self.grid.shape, pts.dtype)
        _density_kernel(pts, valid, r, rho, box, self._lo, self._h, float(eps), float(rho_0),
                        self.grid.planar, out)
        return out

    def phi(self, polylines, radius) -> np.ndarray:
        """(N, nx, ny, nz) signed distance (m) of every cell centre to every tube (negative inside)."""
        pts, valid, r, _ = self._centrelines(polylines, radius)
        out = np.empty((len(r), *self.grid.shape), pts.dtype)
        _phi_kernel(pts, valid, r, self._lo, self._h, self.grid.planar, out)
        return out

    @staticmethod
    def heaviside(phi, eps: float) -> np.ndarray:
        """Smoothed Heaviside of an array of signed distances (same shape), as the density uses it."""
        runtime.ensure()
        if not eps > 0:
            raise ValueError(f"eps {eps}: expected > 0")
        a = np.asarray(phi, dtype=runtime.np_real())
        flat = np.ascontiguousarray(a.reshape(-1))
        out = np.empty_like(flat)
        if flat.size:
            _heaviside_kernel(flat, float(eps), out)
        return out.reshape(a.shape)
