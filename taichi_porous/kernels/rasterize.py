"""Conservative solid masks on a Grid: primitives, triangle soups, dilation.

Semantics. A cell is its closed axis-aligned box ``[origin + idx * h, origin + (idx + 1) * h]``. A
mask is *conservative* for an obstacle and a radius r when every cell whose box comes within r of
the obstacle is set, so a point of an unset cell is provably farther than r from the obstacle:

* ``boxes`` / ``cylinders`` / ``spheres`` set a cell iff the exact distance between its box and the
  primitive is <= r (plus a slack of ``SLACK`` cell sizes that absorbs float rounding, so the test
  errs on the solid side).
* ``dilate`` sets a cell iff its box is within r of the box of a set cell (r <= 0: the mask itself).
  The squared box-to-box distance is a sum of per-axis terms ``(max(0, |di| - 1) * h)^2``, so the
  exact answer comes from three 1D min-plus passes (two when planar), O(cells * r / h).
* ``triangles_solid`` fills the interior of a triangle soup that need not be watertight (LoD2
  buildings have no floor): cells a triangle touches (exact separating-axis triangle/box test) are
  the surface; the exterior is what a flood from the grid's x/y sides and top reaches through
  non-surface cells by face steps that never go up; everything else is solid; then ``dilate``.
  Never stepping up is what keeps an open-bottom building filled: its inside is reachable only
  through the hole in its base. The price: a pocket open only downwards counts as solid
  (conservative). The flood runs on a grid padded beyond the domain (aligned with its cells, pads
  capped at a quarter of each axis) so that a building cut by the domain edge, or taller than the
  domain, is still closed; what lies beyond the pads is projected onto the padded grid's faces as a
  lid, so the flood never starts inside a cut building (a covered space open only towards such a
  face then counts as solid: conservative again).

Planar grids (nz == 1) ignore z: boxes and cylinders cover the plane whatever their z, triangles are
projected onto the plane (a mesh gives its footprint), spheres are cut by the plane: a cell is set
iff the 3D distance between its rectangle at ``z_plane`` and the sphere is <= r.

Coordinates are made relative to the grid origin on the host (float64) before the kernels see them
in the runtime precision, so georeferenced meshes lose nothing to float32. Work is spread over
(primitive, cell column) pairs, so one huge box and ten thousand small triangles both parallelise.
Kernels take ndarrays with runtime shapes: they compile once per process (per kind, per 2D/3D).
"""
import functools
import math

import numpy as np
import taichi as ti

from .. import runtime
from ..grid import Grid

SLACK = 1e-4  # conservative slack, in cell sizes, added to every distance test and box half-size
_BIG = 1e30
_BATCH = 1 << 28  # (primitive, column) work items per launch: keeps offsets in int32

BOX, CYLINDER, SPHERE, TRIANGLE = 0, 1, 2, 3

_V3 = ti.types.vector(3, float)
_ND1 = ti.types.ndarray(ndim=1)
_ND2 = ti.types.ndarray(ndim=2)
_ND3 = ti.types.ndarray(ndim=3)


# ------------------------------------------------------------------------------ geometry (ti.func)
@ti.func
def _box_box(lo, hi, prm, planar: ti.template()):
    """Distance between the cell box [lo, hi] and the box prm[0:3]..prm[3:6]."""
    g = ti.Vector([0.0, 0.0, 0.0])
    for a in ti.static(range(2 if planar else 3)):
        g[a] = ti.max(0.0, prm[a] - hi[a], lo[a] - prm[3 + a])
    return g.norm()


@ti.func
def _box_cylinder(lo, hi, prm, planar: ti.template()):
    """Distance between the cell box and the vertical cylinder (cx, cy, radius, z0, z1)."""
    qx = ti.min(ti.max(prm[0], lo[0]), hi[0])
    qy = ti.min(ti.max(prm[1], lo[1]), hi[1])
    dxy = ti.max(0.0, ti.sqrt((prm[0] - qx) ** 2 + (prm[1] - qy) ** 2) - prm[2])
    gz = 0.0
    if ti.static(not planar):
        gz = ti.max(0.0, prm[3] - hi[2], lo[2] - prm[4])
    return ti.sqrt(dxy * dxy + gz * gz)


@ti.func
def _box_sphere(lo, hi, prm, planar: ti.template()):
    """Distance between the cell box (its rectangle at the plane's z when planar) and the sphere."""
    c = ti.Vector([prm[0], prm[1], prm[2]])
    q = ti.min(ti.max(c, lo), hi)
    if ti.static(planar):
        q[2] = 0.5 * (lo[2] + hi[2])
    return ti.max(0.0, (c - q).norm() - prm[3])


@ti.func
def _sep(p0, p1, p2, rad):
    """True when the projections p0..p2 of a triangle miss the box projection [-rad, rad]."""
    return ti.min(p0, p1, p2) > rad or ti.max(p0, p1, p2) < -rad


@ti.func
def _tri_box(lo, hi, prm, eps, planar: ti.template()):
    """Separating-axis test (Akenine-Moeller): does the triangle prm (3 vertices) meet the box?
    The box is widened by eps per axis; degenerate triangles give zero axes, which never separate
    (so the test errs on the overlapping side)."""
    c = 0.5 * (lo + hi)
    hs = 0.5 * (hi - lo) + eps
    v0 = ti.Vector([prm[0], prm[1], prm[2]]) - c
    v1 = ti.Vector([prm[3], prm[4], prm[5]]) - c
    v2 = ti.Vector([prm[6], prm[7], prm[8]]) - c
    sep = False
    for a in ti.static(range(2 if planar else 3)):  # box face normals
        if _sep(v0[a], v1[a], v2[a], hs[a]):
            sep = True
    edges = (v1 - v0, v2 - v1, v0 - v2)
    if ti.static(planar):  # edge normals of the projected triangle
        for e in ti.static(edges):
            nx, ny = -e[1], e[0]
            rad = hs[0] * ti.abs(nx) + hs[1] * ti.abs(ny)
            if _sep(nx * v0[0] + ny * v0[1], nx * v1[0] + ny * v1[1], nx * v2[0] + ny * v2[1], rad):
                sep = True
    else:
        for a in ti.static(range(3)):  # box axis x triangle edge
            for e in ti.static(edges):
                axis = ti.Vector.unit(3, a, float).cross(e)
                if _sep(axis.dot(v0), axis.dot(v1), axis.dot(v2), hs.dot(ti.abs(axis))):
                    sep = True
        n = edges[0].cross(edges[1])  # triangle plane
        if ti.abs(n.dot(v0)) > hs.dot(ti.abs(n)):
            sep = True
    return not sep


# ------------------------------------------------------------------------------------------ kernels
@ti.kernel
def _stamp_kernel(kind: ti.template(), planar: ti.template(), prm: _ND2, rng: _ND2, off: _ND1,
                  n_prim: ti.i32, total: ti.i32, h: _V3, radius: float, eps: float, mask: _ND3):
    """Set mask cells hit by primitives. Work item t is one (primitive p, column (i, j)) pair of p's
    index box rng[p] = (i0, i1, j0, j1, k0, k1); off (n_prim + 1,) are the exclusive prefix sums of
    the column counts. Coordinates are relative to the grid origin (m)."""
    for t in range(total):
        lo_p, hi_p = 0, n_prim
        while hi_p - lo_p > 1:  # last p with off[p] <= t
            mid = (lo_p + hi_p) // 2
            if off[mid] <= t:
                lo_p = mid
            else:
                hi_p = mid
        p = lo_p
        local = t - off[p]
        nj = rng[p, 3] - rng[p, 2]
        i = rng[p, 0] + local // nj
        j = rng[p, 2] + local % nj
        row = ti.Vector([0.0] * 9)
        for q in ti.static(range(9 if kind == TRIANGLE else 6)):
            row[q] = prm[p, q]
        for k in range(rng[p, 4], rng[p, 5]):
            lo = ti.Vector([i, j, k], float) * h
            hi = lo + h
            hit = False
            if ti.static(kind == TRIANGLE):
                hit = _tri_box(lo, hi, row, eps, planar)
            elif ti.static(kind == BOX):
                hit = _box_box(lo, hi, row, planar) <= radius + eps
            elif ti.static(kind == CYLINDER):
                hit = _box_cylinder(lo, hi, row, planar) <= radius + eps
            else:
                hit = _box_sphere(lo, hi, row, planar) <= radius + eps
            if hit:
                mask[i, j, k] = ti.u8(1)


@ti.kernel
def _clear_kernel(mask: _ND3):
    for I in ti.grouped(mask):
        mask[I] = ti.u8(0)


@ti.kernel
def _seed_kernel(surf: _ND3, ext: _ND3, planar: ti.template()):
    """Exterior seeds: non-surface cells on the x/y sides and (3D) the top layer."""
    nx, ny, nz = ext.shape[0], ext.shape[1], ext.shape[2]
    for i, j, k in ti.ndrange(nx, ny, nz):
        edge = (i == 0) | (i == nx - 1) | (j == 0) | (j == ny - 1)
        if ti.static(not planar):
            edge |= k == nz - 1
        ext[i, j, k] = ti.u8(1) if edge and surf[i, j, k] == 0 else ti.u8(0)


@ti.kernel
def _sweep_kernel(surf: _ND3, ext: _ND3, axis: ti.template(), step: ti.template()):
    """One ordered pass along ``axis`` (step +1 or -1): a free cell next to an exterior cell behind
    it becomes exterior. Lines are independent, so threads never share a cell."""
    a = ti.static((axis + 1) % 3)
    b = ti.static((axis + 2) % 3)
    n = ext.shape[axis]
    for p, q in ti.ndrange(ext.shape[a], ext.shape[b]):
        for t in range(1, n):
            idx = ti.Vector([0, 0, 0])
            if ti.static(step > 0):
                idx[axis] = t
            else:
                idx[axis] = n - 1 - t
            idx[a] = p
            idx[b] = q
            prev = idx - step * ti.Vector.unit(3, axis, ti.i32)
            if ext[idx] == 0 and surf[idx] == 0 and ext[prev] != 0:
                ext[idx] = ti.u8(1)


@ti.kernel
def _count_kernel(ext: _ND3) -> ti.i32:
    total = 0
    for I in ti.grouped(ext):
        total += ti.cast(ext[I], ti.i32)
    return total


@ti.kernel
def _interior_kernel(surf: _ND3, ext: _ND3):
    """Solid = not exterior (surface cells are never exterior)."""
    for I in ti.grouped(surf):
        surf[I] = ti.u8(1) if ext[I] == 0 else ti.u8(0)


@ti.kernel
def _dilate_first(mask: _ND3, out: _ND3, axis: ti.template(), reach: ti.i32, h: float):
    """out = min over set cells along ``axis`` within ``reach`` of the squared gap (m^2)."""
    n = mask.shape[axis]
    e = ti.Vector.unit(3, axis, ti.i32)
    for I in ti.grouped(mask):
        best = _BIG
        for d in range(-reach, reach + 1):
            c = I[axis] + d
            if 0 <= c < n:
                if mask[I + d * e] != 0:
                    g = ti.max(0, ti.abs(d) - 1) * h
                    best = ti.min(best, g * g)
        out[I] = best


@ti.kernel
def _dilate_next(src: _ND3, out: _ND3, axis: ti.template(), reach: ti.i32, h: float):
    """out = min over d of src[I + d e_axis] + squared gap along ``axis``: one min-plus pass."""
    n = src.shape[axis]
    e = ti.Vector.unit(3, axis, ti.i32)
    for I in ti.grouped(src):
        best = _BIG
        for d in range(-reach, reach + 1):
            c = I[axis] + d
            if 0 <= c < n:
                g = ti.max(0, ti.abs(d) - 1) * h
                best = ti.min(best, src[I + d * e] + g * g)
        out[I] = best


@ti.kernel
def _threshold_kernel(d2: _ND3, r2: float, mask: _ND3):
    for I in ti.grouped(d2):
        mask[I] = ti.u8(1) if d2[I] <= r2 else ti.u8(0)


# ------------------------------------------------------------------------------------------ buffers
class _Buffers:
    """Device buffers of one grid shape, allocated on first use and reused: mask (u8), exterior
    (u8, flood) and two squared-distance buffers (dilation)."""

    def __init__(self, shape: tuple[int, int, int]) -> None:
        runtime.ensure()
        self.shape = shape
        self.mask = ti.ndarray(ti.u8, shape)
        self._ext = None
        self._d2 = None

    @property
    def ext(self):
        if self._ext is None:
            self._ext = ti.ndarray(ti.u8, self.shape)
        return self._ext

    @property
    def d2(self):
        if self._d2 is None:
            real = runtime.real_dtype()
            self._d2 = (ti.ndarray(real, self.shape), ti.ndarray(real, self.shape))
        return self._d2


@functools.lru_cache(maxsize=8)  # domain, padded working grid, lids
def _buffers(shape: tuple[int, int, int]) -> _Buffers:
    return _Buffers(shape)


# ---------------------------------------------------------------------------------------- host glue
def _eps(grid: Grid) -> float:
    return SLACK * float(max(grid.spacing[: grid.ndim]))


def _array(name: str, a, shape: tuple) -> np.ndarray:
    """float64 copy of ``a`` checked against ``shape`` (-1: any length) and for finiteness."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != len(shape) or any(s not in (-1, n) for s, n in zip(shape, a.shape)):
        raise ValueError(f"{name}: shape {a.shape}, expected {tuple('N' if s < 0 else s for s in shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values")
    return a


def _radius(radius) -> float:
    r = float(radius)
    if not (math.isfinite(r) and r >= 0):
        raise ValueError(f"radius {radius}: expected a finite number >= 0")
    return r


def _index_ranges(grid: Grid, lo: np.ndarray, hi: np.ndarray, pad: float) -> np.ndarray:
    """(P, 6) int32 (i0, i1, j0, j1, k0, k1): every cell whose box may come within ``pad`` of the
    world bounds [lo, hi] (P, 3) (with twice the kernels' slack), clipped to the grid."""
    o, h, n = grid.lo, np.asarray(grid.spacing), np.asarray(grid.shape)
    reach = pad + 2 * _eps(grid)
    a = np.clip(np.floor((lo - reach - o) / h), 0, n).astype(np.int64)
    b = np.clip(np.floor((hi + reach - o) / h) + 1, 0, n).astype(np.int64)
    if grid.planar:
        a[:, 2], b[:, 2] = 0, 1
    return np.stack([a[:, 0], b[:, 0], a[:, 1], b[:, 1], a[:, 2], b[:, 2]], axis=1)


def _stamp(buf: _Buffers, grid: Grid, kind: int, prm: np.ndarray, lo: np.ndarray, hi: np.ndarray,
           radius: float) -> None:
    """Set the cells of ``buf.mask`` hit by each primitive. prm (P, 6 or 9) local coordinates (m);
    lo, hi (P, 3) world bounds of the primitives."""
    rng = _index_ranges(grid, lo, hi, radius)
    cols = (rng[:, 1] - rng[:, 0]) * (rng[:, 3] - rng[:, 2]) * (rng[:, 5] > rng[:, 4])
    keep = cols > 0
    if not keep.any():
        return
    rng, cols = rng[keep], cols[keep]
    real = runtime.np_real()
    width = 9 if kind == TRIANGLE else 6
    prm = np.ascontiguousarray(prm[keep][:, :width], dtype=real)
    h = ti.Vector(grid.spacing)
    cum = np.concatenate([[0], np.cumsum(cols)])
    start = 0
    while start < len(cols):  # batches of at most _BATCH work items (one batch unless huge)
        stop = max(start + 1, int(np.searchsorted(cum, cum[start] + _BATCH, side="right")) - 1)
        off = np.ascontiguousarray(cum[start:stop + 1] - cum[start], dtype=np.int32)
        _stamp_kernel(kind, grid.planar, np.ascontiguousarray(prm[start:stop]),
                      np.ascontiguousarray(rng[start:stop], dtype=np.int32), off, stop - start,
                      int(off[-1]), h, radius, _eps(grid), buf.mask)
        start = stop


def _primitive_mask(grid: Grid, kind: int, prm: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    radius: float) -> np.ndarray:
    buf = _buffers(tuple(grid.shape))
    _clear_kernel(buf.mask)
    if len(prm):
        _stamp(buf, grid, kind, prm, lo, hi, radius)
    return buf.mask.to_numpy().astype(bool)


def boxes(grid: Grid, mins, maxs, radius: float = 0.0) -> np.ndarray:
    """Cells within ``radius`` (m) of any axis-aligned box. mins, maxs (B, 3) m -> (nx, ny, nz) bool."""
    mins, maxs = _array("mins", mins, (-1, 3)), _array("maxs", maxs, (-1, 3))
    if mins.shape != maxs.shape:
        raise ValueError(f"mins {mins.shape} and maxs {maxs.shape}: expected equal shapes")
    lo, hi = np.minimum(mins, maxs), np.maximum(mins, maxs)
    if grid.planar:  # z ignored: the box covers the plane
        lo[:, 2], hi[:, 2] = -np.inf, np.inf
    prm = np.concatenate([lo - grid.lo, hi - grid.lo], axis=1)
    if grid.planar:
        prm[:, 2], prm[:, 5] = 0.0, 0.0  # unused by the planar distance
    return _primitive_mask(grid, BOX, prm, lo, hi, _radius(radius))


def cylinders(grid: Grid, centers, radii, z_ranges, radius: float = 0.0) -> np.ndarray:
    """Cells within ``radius`` (m) of any vertical cylinder. centers (C, 2) m, radii (C,) m,
    z_ranges (C, 2) m (z_low, z_high; +-inf allowed: unbounded) -> (nx, ny, nz) bool."""
    centers = _array("centers", centers, (-1, 2))
    radii = _array("radii", radii, (len(centers),))
    z = np.asarray(z_ranges, dtype=np.float64)
    if z.shape != (len(centers), 2) or np.isnan(z).any():
        raise ValueError(f"z_ranges: shape {z.shape}, expected ({len(centers)}, 2) without NaN")
    if np.any(radii < 0):
        raise ValueError("radii: expected values >= 0")
    # an unbounded z range is clipped to just beyond the grid: same cells, finite kernel numbers
    margin = float(grid.spacing[2]) + _radius(radius)
    z = np.clip(np.sort(z, axis=1), grid.lo[2] - margin, grid.hi[2] + margin)
    lo = np.column_stack([centers - radii[:, None], z[:, 0]])
    hi = np.column_stack([centers + radii[:, None], z[:, 1]])
    o = grid.lo
    prm = np.column_stack([centers - o[:2], radii, z - o[2], np.zeros(len(centers))])
    return _primitive_mask(grid, CYLINDER, prm, lo, hi, _radius(radius))


def spheres(grid: Grid, centers, radii, radius: float = 0.0) -> np.ndarray:
    """Cells within ``radius`` (m) of any sphere (planar: of the sphere cut by the plane).
    centers (S, 3) m, radii (S,) m -> (nx, ny, nz) bool."""
    centers = _array("centers", centers, (-1, 3))
    radii = _array("radii", radii, (len(centers),))
    if np.any(radii < 0):
        raise ValueError("radii: expected values >= 0")
    lo, hi = centers - radii[:, None], centers + radii[:, None]
    # planar: the kernel puts the plane mid-way up the nominal cell, i.e. at z_plane
    prm = np.column_stack([centers - grid.lo, radii, np.zeros((len(centers), 2))])
    return _primitive_mask(grid, SPHERE, prm, lo, hi, _radius(radius))


def dilate(mask, grid: Grid, radius: float) -> np.ndarray:
    """Cells whose box lies within ``radius`` (m) of the box of a set cell (anisotropic spacing;
    planar: in x, y only). radius <= 0 returns the mask itself. mask (nx, ny, nz) -> bool."""
    mask = np.asarray(mask)
    if mask.shape != tuple(grid.shape):
        raise ValueError(f"mask: shape {mask.shape}, expected {tuple(grid.shape)}")
    r = _radius(radius)
    if r <= 0 or not mask.any():
        return mask.astype(bool)
    buf = _buffers(tuple(grid.shape))
    buf.mask.from_numpy(np.ascontiguousarray(mask, dtype=np.uint8))
    _dilate_loaded(buf, grid, r)
    return buf.mask.to_numpy().astype(bool)


def _dilate_loaded(buf: _Buffers, grid: Grid, r: float) -> None:
    """Dilate ``buf.mask`` in place by r > 0 (three separable min-plus passes, two when planar)."""
    d_a, d_b = buf.d2
    slack = _eps(grid)
    src = None
    for n, a in enumerate(range(grid.ndim)):
        h = float(grid.spacing[a])
        reach = int(math.floor((r + slack) / h)) + 1  # offsets with (|d| - 1) h <= r + slack
        dst = d_a if n % 2 == 0 else d_b
        if src is None:
            _dilate_first(buf.mask, dst, a, reach, h)
        else:
            _dilate_next(src, dst, a, reach, h)
        src = dst
    _threshold_kernel(src, (r + slack) ** 2, buf.mask)


def _flood_interior(buf: _Buffers, planar: bool) -> int:
    """buf.mask (surface) -> surface + interior, in place. Returns the number of sweep rounds."""
    ext = buf.ext
    _seed_kernel(buf.mask, ext, planar)
    # down first (courtyards and streets fill from the sky), then both ways along x and y; never up
    passes = ([] if planar else [(2, -1)]) + [(0, 1), (0, -1), (1, 1), (1, -1)]
    count, rounds = _count_kernel(ext), 0
    while True:  # monotone: stops at the first round without growth
        rounds += 1
        for axis, step in passes:
            _sweep_kernel(buf.mask, ext, axis, step)
        new = _count_kernel(ext)
        if new == count:
            break
        count = new
    _interior_kernel(buf.mask, ext)
    return rounds


def _working_grid(grid: Grid, tlo: np.ndarray, thi: np.ndarray, r: float) -> tuple[Grid, np.ndarray]:
    """The grid padded (whole cells, same lattice) to hold the triangles near the domain, so their
    buildings are closed, and the solids within r of it. Pads are capped at a quarter of the axis
    (at least the dilation reach + 1). Returns the grid and the (3,) low pads in cells."""
    h, n = np.asarray(grid.spacing), np.asarray(grid.shape)
    axes = grid.ndim
    reach = np.array([int(math.ceil(r / h[a])) + 1 if r > 0 else 0 for a in range(3)])
    need_lo = np.ceil((grid.lo - tlo) / h).clip(0) + 1 + reach
    need_hi = np.ceil((thi - grid.hi) / h).clip(0) + 1 + reach
    cap = np.maximum(reach + 1, n // 4)
    pad_lo = np.minimum(need_lo, cap).astype(np.int64)
    pad_hi = np.minimum(need_hi, cap).astype(np.int64)
    if axes == 2:
        pad_lo[2] = pad_hi[2] = 0
    else:
        pad_lo[2] = min(int(pad_lo[2]), int(reach[2]) + 1)  # below the floor: only the dilation reach
    shape = tuple(int(v) for v in n + pad_lo + pad_hi)
    origin = tuple(float(v) for v in grid.lo - pad_lo * h)
    if axes == 2:
        origin = (origin[0], origin[1], grid.origin[2])
    return Grid(origin, tuple(grid.spacing), shape), pad_lo


def triangles_solid(grid: Grid, tris, radius: float = 0.0) -> np.ndarray:
    """Solid interior of a triangle soup (world frame, m), dilated by ``radius`` (m).

    tris (T, 3, 3): T triangles of 3 vertices (x, y, z). Watertightness is not needed (see the
    module docstring: surface cells + cells no downward/sideways flood reaches). -> (nx, ny, nz) bool.
    """
    tris = _array("tris", tris, (-1, 3, 3))
    r = _radius(radius)
    ax = grid.ndim
    tlo, thi = tris.min(axis=1), tris.max(axis=1)
    # triangles near the domain (planar: in x, y) decide the working grid
    reach = r + float(np.linalg.norm(grid.spacing[:ax]))
    close = np.all((tlo[:, :ax] <= grid.hi[:ax] + reach) & (thi[:, :ax] >= grid.lo[:ax] - reach), axis=1)
    if not close.any():
        return np.zeros(grid.shape, bool)
    work, pad = _working_grid(grid, tlo[close].min(axis=0), thi[close].max(axis=0), r)
    buf = _buffers(tuple(work.shape))
    _clear_kernel(buf.mask)
    o = work.lo.copy()
    if work.planar:
        o[2] = 0.0  # z unused when planar
    _stamp(buf, work, TRIANGLE, (tris - o).reshape(-1, 9), tlo, thi, 0.0)  # clipped to the grid
    _close_faces(buf, work, tris, tlo, thi)
    _flood_interior(buf, work.planar)
    if r > 0:
        _dilate_loaded(buf, work, r)
    full = buf.mask.to_numpy()
    nx, ny, nz = grid.shape
    return full[pad[0]:pad[0] + nx, pad[1]:pad[1] + ny, pad[2]:pad[2] + nz].astype(bool)


def _close_faces(buf: _Buffers, work: Grid, tris: np.ndarray, tlo: np.ndarray, thi: np.ndarray) -> None:
    """Lids on the seeded faces of the working grid (x/y sides, 3D top). What lies beyond a face
    (buildings beyond the capped pad) is projected onto it and its cells there become surface, so
    the flood never starts inside a building that the working grid cuts. Conservative: a covered
    space open only towards such a face counts as solid."""
    faces = [(a, side) for a in range(work.ndim) for side in ((-1, 1) if a < 2 else (1,))]
    wlo, whi = work.lo, work.hi
    lids = []
    for a, side in faces:
        beyond = thi[:, a] > whi[a] if side > 0 else tlo[:, a] < wlo[a]
        if beyond.any():
            lids.append((a, side, beyond))
    if not lids:
        return
    full = buf.mask.to_numpy()
    for a, side, beyond in lids:
        # the face as a planar grid over the other world axes (u, v); a planar grid's side face is
        # a line of cells, a planar grid of one row (v: a dummy axis with every point at 0.5)
        u, v = [b for b in range(3) if b != a] if work.ndim == 3 else (1 - a, None)
        t = np.zeros((int(beyond.sum()), 3, 3))
        t[:, :, 0] = tris[beyond][:, :, u] - wlo[u]
        t[:, :, 1] = tris[beyond][:, :, v] - wlo[v] if v is not None else 0.5
        shape = (work.shape[u], work.shape[v] if v is not None else 1, 1)
        plane = Grid((0.0, 0.0, 0.0), (work.spacing[u], work.spacing[v] if v is not None else 1.0, 1.0), shape)
        lid_buf = _buffers(shape)
        _clear_kernel(lid_buf.mask)
        _stamp(lid_buf, plane, TRIANGLE, t.reshape(-1, 9), t.min(axis=1), t.max(axis=1), 0.0)
        lid = lid_buf.mask.to_numpy()[:, :, 0]
        layer = [slice(None)] * 3
        layer[a] = -1 if side > 0 else 0
        if v is None:
            lid, layer[2] = lid[:, 0], 0
        full[tuple(layer)] |= lid
    buf.mask.from_numpy(full)
