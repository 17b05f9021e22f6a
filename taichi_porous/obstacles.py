"""A scenario's static obstacles -> a conservative solid mask, and triangles to draw them.

``solid_mask`` rasterises every obstacle dilated by ``obstacle_clearance + extra_radius``: a cell is
solid when its box comes within that radius of an obstacle (kernels/rasterize.py), so a UAV centre
in a free cell keeps at least the clearance. Primitives of one kind go to the kernels in one call;
meshes of all files are filled together (they may close each other). Grid maps become boxes:
their origin defaults to the domain's min x, y and their height to the whole domain height.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .grid import Grid
from .io.gridmap import blocked_boxes, load_blocked
from .io.mesh import load_triangles
from .kernels import rasterize
from .scenario import Box, Cylinder, GridMapObstacle, MeshObstacle, Scenario, Sphere


@dataclass(frozen=True)
class ObstacleMesh:
    """One obstacle as triangles for drawing: key ``obstacles[i]``, kind, triangles (T, 3, 3) m."""

    key: str
    kind: str
    triangles: np.ndarray


def _mesh_triangles(scenario: Scenario, i: int, ob: MeshObstacle) -> np.ndarray:
    """World triangles of a mesh obstacle; InputError if it misses the domain entirely."""
    key = f"obstacles[{i}].path"
    tris = load_triangles(ob.path, ob.up, ob.scale, ob.offset, key=key)
    d = scenario.domain
    axes = 2 if d.planar else 3
    lo, hi = tris.reshape(-1, 3).min(axis=0), tris.reshape(-1, 3).max(axis=0)
    if np.any(lo[:axes] > np.asarray(d.max)[:axes]) or np.any(hi[:axes] < np.asarray(d.min)[:axes]):
        raise InputError(scenario.path or "<scenario>", key, str(ob.path),
                         f"a mesh that overlaps the domain [{list(d.min)}, {list(d.max)}] (its world bounds "
                         f"are [{np.round(lo, 3).tolist()}, {np.round(hi, 3).tolist()}]; check up, scale, offset)")
    return tris


def _grid_map_boxes(scenario: Scenario, i: int, ob: GridMapObstacle) -> tuple[np.ndarray, np.ndarray]:
    d = scenario.domain
    blocked = load_blocked(ob.path, key=f"obstacles[{i}].path")
    origin = ob.origin if ob.origin is not None else d.min[:2]
    z_hi = d.min[2] + ob.height if ob.height is not None else d.max[2]
    return blocked_boxes(blocked, ob.cell_size, origin, d.min[2], z_hi)


def solid_mask(scenario: Scenario, grid: Grid | None = None, extra_radius: float = 0.0) -> np.ndarray:
    """(nx, ny, nz) bool: cells within obstacle_clearance + extra_radius (m) of any obstacle."""
    grid = grid if grid is not None else scenario.grid
    r = float(scenario.obstacle_clearance) + float(extra_radius)
    if r < 0:
        raise ValueError(f"obstacle_clearance + extra_radius = {r}: expected >= 0")
    box_lo, box_hi, cyl, sph, tris = [], [], [], [], []
    for i, ob in enumerate(scenario.obstacles):
        if isinstance(ob, Box):
            box_lo.append(np.asarray(ob.min, float)[None])
            box_hi.append(np.asarray(ob.max, float)[None])
        elif isinstance(ob, GridMapObstacle):
            lo, hi = _grid_map_boxes(scenario, i, ob)
            box_lo.append(lo)
            box_hi.append(hi)
        elif isinstance(ob, Cylinder):
            cyl.append((ob.center, ob.radius, ob.z if ob.z is not None else (-np.inf, np.inf)))
        elif isinstance(ob, Sphere):
            sph.append((ob.center, ob.radius))
        elif isinstance(ob, MeshObstacle):
            tris.append(_mesh_triangles(scenario, i, ob))
        else:  # a new kind in scenario.py must be handled here
            raise TypeError(f"obstacle kind {type(ob).__name__} has no rasteriser")
    mask = np.zeros(grid.shape, bool)
    if box_lo:
        mask |= rasterize.boxes(grid, np.concatenate(box_lo), np.concatenate(box_hi), r)
    if cyl:
        mask |= rasterize.cylinders(grid, [c[0] for c in cyl], [c[1] for c in cyl], [c[2] for c in cyl], r)
    if sph:
        mask |= rasterize.spheres(grid, [s[0] for s in sph], [s[1] for s in sph], r)
    if tris:
        mask |= rasterize.triangles_solid(grid, np.concatenate(tris), r)
    return mask


# ----------------------------------------------------------------------------- drawing (triangles)
_BOX_FACES = np.array([[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
                       [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]])
_CORNERS = np.array([[(c >> a) & 1 for a in range(3)] for c in range(8)], float)  # bit a: max on axis a


def box_triangles(mins, maxs) -> np.ndarray:
    """(B, 3) min and max corners -> (12 B, 3, 3) triangles, outward normals."""
    mins, maxs = np.atleast_2d(mins).astype(float), np.atleast_2d(maxs).astype(float)
    corners = mins[:, None] + _CORNERS[None] * (maxs - mins)[:, None]  # (B, 8, 3)
    return corners[:, _BOX_FACES].reshape(-1, 3, 3)


def cylinder_triangles(center, radius: float, z0: float, z1: float, segments: int = 32) -> np.ndarray:
    """A vertical cylinder as a closed prism of ``segments`` sides: (4 segments, 3, 3)."""
    a = np.linspace(0.0, 2 * np.pi, segments + 1)
    ring = np.column_stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)])
    p, q = ring[:-1], ring[1:]
    lo = lambda xy: np.column_stack([xy, np.full(len(xy), z0)])  # noqa: E731
    hi = lambda xy: np.column_stack([xy, np.full(len(xy), z1)])  # noqa: E731
    cb = np.tile([center[0], center[1], z0], (segments, 1))
    ct = np.tile([center[0], center[1], z1], (segments, 1))
    side1 = np.stack([lo(p), lo(q), hi(q)], axis=1)
    side2 = np.stack([lo(p), hi(q), hi(p)], axis=1)
    bottom = np.stack([cb, lo(q), lo(p)], axis=1)
    top = np.stack([ct, hi(p), hi(q)], axis=1)
    return np.concatenate([side1, side2, bottom, top])


def sphere_triangles(center, radius: float, rings: int = 12, segments: int = 24) -> np.ndarray:
    """A UV sphere: (2 rings segments, 3, 3) triangles (the pole ones degenerate, harmless)."""
    th = np.linspace(0.0, np.pi, rings + 1)[:, None]
    ph = np.linspace(0.0, 2 * np.pi, segments + 1)[None, :]
    v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th) + 0 * ph], axis=-1)
    v = np.asarray(center, float) + radius * v  # (rings+1, segments+1, 3)
    a, b, c, d = v[:-1, :-1], v[1:, :-1], v[1:, 1:], v[:-1, 1:]
    t1 = np.stack([a, b, c], axis=-2).reshape(-1, 3, 3)
    t2 = np.stack([a, c, d], axis=-2).reshape(-1, 3, 3)
    return np.concatenate([t1, t2])


def obstacle_meshes(scenario: Scenario) -> tuple[ObstacleMesh, ...]:
    """Every obstacle as triangles (m, world frame), for visualisation. A planar scenario's boxes,
    cylinders and grid maps are drawn flat at its plane when their z is degenerate or absent."""
    d = scenario.domain
    out = []
    for i, ob in enumerate(scenario.obstacles):
        key = f"obstacles[{i}]"
        if isinstance(ob, Box):
            t = box_triangles(ob.min, ob.max)
        elif isinstance(ob, GridMapObstacle):
            t = box_triangles(*_grid_map_boxes(scenario, i, ob))
        elif isinstance(ob, Cylinder):
            z0, z1 = ob.z if ob.z is not None else (d.min[2], d.max[2])
            t = cylinder_triangles(ob.center, ob.radius, z0, z1)
        elif isinstance(ob, Sphere):
            t = sphere_triangles(ob.center, ob.radius)
        elif isinstance(ob, MeshObstacle):
            t = _mesh_triangles(scenario, i, ob)
        else:
            raise TypeError(f"obstacle kind {type(ob).__name__} has no mesh")
        out.append(ObstacleMesh(key, ob.kind, np.asarray(t, float)))
    return tuple(out)
