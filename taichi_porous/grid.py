"""Cell-centred Cartesian grid over the planning domain.

Cell (i, j, k) has its centre at ``origin + (i + 1/2, j + 1/2, k + 1/2) * spacing`` (metres).
A planar problem has ``shape[2] == 1``; its ``spacing[2]`` is nominal (1 m) and every z is
``origin[2] + spacing[2] / 2`` in index space but the domain's z in world space (``z_plane``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """origin: (3,) domain min corner (m); spacing: (3,) cell size (m); shape: (3,) cell counts."""

    origin: tuple[float, float, float]
    spacing: tuple[float, float, float]
    shape: tuple[int, int, int]

    @staticmethod
    def from_bounds(lo, hi, cells=None, cell_size=None) -> "Grid":
        lo = np.asarray(lo, float)
        hi = np.asarray(hi, float)
        planar = hi[2] == lo[2]
        extent = hi - lo
        if cells is None:
            cs = np.broadcast_to(np.asarray(cell_size, float), (3,))
            cells = [max(1, int(round(extent[a] / cs[a]))) for a in range(3)]
        cells = [int(c) for c in cells]
        if planar:
            cells[2] = 1
        spacing = [extent[a] / cells[a] for a in range(2)] + [1.0 if planar else extent[2] / cells[2]]
        origin = [lo[0], lo[1], lo[2] - 0.5 if planar else lo[2]]
        return Grid(tuple(float(v) for v in origin), tuple(float(v) for v in spacing), tuple(cells))

    @property
    def planar(self) -> bool:
        return self.shape[2] == 1

    @property
    def ndim(self) -> int:
        return 2 if self.planar else 3

    @property
    def cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def z_plane(self) -> float:
        """World z of a planar problem."""
        return self.origin[2] + 0.5 * self.spacing[2]

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.origin)

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.origin) + np.asarray(self.spacing) * np.asarray(self.shape)

    @property
    def half_diagonal(self) -> float:
        """Half the diagonal of one cell (m): the farthest a point in a cell is from its centre."""
        h = np.asarray(self.spacing, float)
        if self.planar:
            h = h[:2]
        return float(0.5 * np.linalg.norm(h))

    def axis_centers(self, axis: int) -> np.ndarray:
        return self.origin[axis] + (np.arange(self.shape[axis]) + 0.5) * self.spacing[axis]

    def centers(self) -> np.ndarray:
        """(nx, ny, nz, 3) cell centres (m)."""
        xs, ys, zs = (self.axis_centers(a) for a in range(3))
        return np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1)

    def cell_of(self, points) -> np.ndarray:
        """(..., 3) points -> (..., 3) int cell indices, clipped to the grid."""
        p = np.asarray(points, float)
        idx = np.floor((p - self.lo) / np.asarray(self.spacing)).astype(np.int64)
        if self.planar:
            idx[..., 2] = 0
        return np.clip(idx, 0, np.asarray(self.shape) - 1)

    def contains(self, points, tol: float = 1e-9) -> np.ndarray:
        p = np.asarray(points, float)
        lo, hi = self.lo, self.hi
        inside = np.all((p[..., :2] >= lo[:2] - tol) & (p[..., :2] <= hi[:2] + tol), axis=-1)
        if not self.planar:
            inside &= (p[..., 2] >= lo[2] - tol) & (p[..., 2] <= hi[2] + tol)
        return inside

    def same_cells(self, other: "Grid") -> bool:
        """The same cells: equal shape, spacing and origin up to float rounding."""
        return (tuple(self.shape) == tuple(other.shape) and np.allclose(self.spacing, other.spacing)
                and np.allclose(self.origin, other.origin))

    def blocks(self, factor: int) -> tuple["Grid", tuple[int, int, int]]:
        """(coarse grid, factors): the same domain in blocks of ``factor`` cells along each axis
        that ``factor`` divides into at least two blocks (the other axes keep their cells)."""
        f = tuple(int(factor) if n > 1 and n % factor == 0 and n // factor >= 2 else 1 for n in self.shape)
        shape = tuple(n // k for n, k in zip(self.shape, f))
        spacing = tuple(h * k for h, k in zip(self.spacing, f))
        return Grid(self.origin, spacing, shape), f

    def coarsened(self, axes=None) -> "Grid":
        """Grid with ``axes`` (default: every axis of more than one cell) halved (rounded up) and
        their spacing doubled; axes of one cell stay."""
        axes = range(3) if axes is None else axes
        halve = [a in axes and self.shape[a] > 1 for a in range(3)]
        shape = tuple((n + 1) // 2 if hv else n for n, hv in zip(self.shape, halve))
        spacing = tuple(h * 2 if hv else h for h, hv in zip(self.spacing, halve))
        return Grid(self.origin, spacing, shape)

