"""Triangle meshes (OBJ, PLY, STL) -> world-frame triangle soups (m).

Read with ``open3d.io.read_triangle_model`` (Assimp), which triangulates polygonal faces, and with
``open3d.io.read_triangle_mesh`` (Open3D's own readers), keeping whichever yields more triangles:
the native OBJ reader silently drops polygonal faces (it keeps 442 of the 9,308 triangles of the
shipped Berlin LoD2 tile), while this build's Assimp reads no PLY. Every sub-mesh is kept;
materials are ignored.

Axes. ``up`` names the mesh axis that points up; the mesh is turned by a proper rotation (no
mirroring) so that axis becomes world z:

* ``up="z"``: (x, y, z) -> (x, y, z)
* ``up="y"``: (x, y, z) -> (x, -z, y)   (OBJ / glTF convention: -z forward becomes +y north)
* ``up="x"``: (x, y, z) -> (y, z, x)    (a cyclic permutation)

then ``world = rotated * scale + offset``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

UP_AXES = ("x", "y", "z")

# rows: world x, y, z as combinations of the mesh x, y, z (each a rotation: det = +1)
_ROTATIONS = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "x": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
}


def to_world(vertices, up: str = "z", scale: float = 1.0, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(..., 3) mesh-frame points -> (..., 3) world points (m), as documented above."""
    if up not in _ROTATIONS:
        raise ValueError(f"up {up!r}: expected one of {', '.join(UP_AXES)}")
    v = np.asarray(vertices, dtype=np.float64)
    return v @ _ROTATIONS[up].T * float(scale) + np.asarray(offset, dtype=np.float64)


def _triangles(path: Path, key: str, meshes) -> list[np.ndarray]:
    """(T_i, 3, 3) vertex triples of each open3d TriangleMesh that has triangles."""
    out = []
    for mesh in meshes:
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.triangles, dtype=np.int64)
        if len(f) and len(v):
            if f.min() < 0 or f.max() >= len(v):
                raise InputError(path, key, str(path), "a mesh whose faces index its vertices")
            out.append(v[f])
    return out


def load_triangles(path, up: str = "z", scale: float = 1.0, offset=(0.0, 0.0, 0.0), *,
                   key: str = "path") -> np.ndarray:
    """All triangles of a mesh file in the world frame: (T, 3, 3) float64 (m).

    Raises InputError(path, key, ...) when the file is missing, unreadable, empty, not a mesh,
    has no triangles or has non-finite vertices; ``key`` is the scenario key that named the file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, key, str(path), "an existing mesh file")
    try:
        size = path.stat().st_size
        with path.open("rb"):
            pass
    except OSError as e:
        raise InputError(path, key, str(path), f"a readable mesh file ({e.__class__.__name__})") from None
    if size == 0:
        raise InputError(path, key, "<empty>", "a mesh file (OBJ, PLY or STL); the file is empty")

    import open3d as o3d  # heavy import (about 1 s): only when a mesh is really read

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        model = [info.mesh for info in o3d.io.read_triangle_model(str(path)).meshes]
        native = [o3d.io.read_triangle_mesh(str(path))]
    tris = max(_triangles(path, key, model), _triangles(path, key, native), key=lambda ts: sum(map(len, ts)))
    if not tris:
        raise InputError(path, key, str(path), "a mesh with at least one triangle (none could be read)")
    tris = np.concatenate(tris)
    if not np.all(np.isfinite(tris)):
        raise InputError(path, key, str(path), "a mesh with finite vertex coordinates")
    try:
        return to_world(tris, up, scale, offset)
    except ValueError as e:
        raise InputError(path, key, up, f"up one of {', '.join(UP_AXES)}") from e
