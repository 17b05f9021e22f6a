"""Mesh and grid-map import (io/mesh.py, io/gridmap.py) and scenario obstacles (obstacles.py)."""
from pathlib import Path

import numpy as np
import pytest

from taichi_porous import obstacles, runtime, scenario
from taichi_porous.errors import InputError
from taichi_porous.grid import Grid
from taichi_porous.io.gridmap import blocked_boxes, load_blocked
from taichi_porous.io.mesh import load_triangles, to_world
from taichi_porous.kernels import rasterize as R

runtime.init()

DATA = Path(__file__).resolve().parents[1] / "taichi_porous" / "scenarios" / "data"
BERLIN = DATA / "berlin-lod2-tile-3850_5816.obj"
BOSTON = DATA / "Boston_0_256.map"

# one quad (a polygonal face: must be triangulated, not dropped) and one triangle, y up
SMALL_OBJ = """v 0 0 0
v 2 0 0
v 2 0 -3
v 0 0 -3
v 0 5 0
f 1 2 3 4
f 1 2 5
"""


# ------------------------------------------------------------------------------------------ meshes
def test_rotations_are_proper_and_put_the_named_axis_up():
    for up, axis in (("x", 0), ("y", 1), ("z", 2)):
        m = to_world(np.eye(3), up)  # rows: images of the mesh axes
        assert np.isclose(np.linalg.det(m), 1.0)
        assert np.allclose(m[axis], [0, 0, 1])
    assert np.allclose(to_world([1.0, 2.0, 3.0], "y"), [1.0, -3.0, 2.0])
    assert np.allclose(to_world([1.0, 2.0, 3.0], "x", 2.0, (10, 20, 30)), [14.0, 26.0, 32.0])


def test_polygon_faces_are_triangulated_and_transformed(tmp_path):
    p = tmp_path / "small.obj"
    p.write_text(SMALL_OBJ)
    t = load_triangles(p, up="y", scale=2.0, offset=(100.0, 0.0, 1.0))
    assert t.shape == (3, 3, 3) and t.dtype == np.float64
    pts = t.reshape(-1, 3)
    # quad (0..2, 0, 0..-3) y-up -> world x 0..2, y 0..3 (north), z 0; scaled x2, offset
    assert np.allclose(pts.min(0), [100.0, 0.0, 1.0]) and np.allclose(pts.max(0), [104.0, 6.0, 11.0])
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()
    assert np.isclose(area, 4 * (6.0 + 5.0))  # quad 2x3 and triangle 2x5/2, scaled by 2 (area x4)


@pytest.mark.parametrize("ext", ["ply", "stl", "obj"])
def test_formats_read_every_triangle(tmp_path, ext):
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(1.0, 2.0, 3.0)
    box.compute_triangle_normals()  # STL needs them
    p = tmp_path / f"box.{ext}"
    assert o3d.io.write_triangle_mesh(str(p), box)
    t = load_triangles(p, up="z", offset=(5.0, 0.0, 0.0))
    assert t.shape == (12, 3, 3)
    assert np.allclose(t.reshape(-1, 3).min(0), [5, 0, 0]) and np.allclose(t.reshape(-1, 3).max(0), [6, 2, 3])


@pytest.mark.parametrize("content", [None, b"", b"hello, not a mesh\n" * 3, b"v 0 0 0\nv 1 0 0\n"],
                         ids=["missing", "empty", "garbage", "no-faces"])
def test_bad_mesh_files_raise_input_error_with_key(tmp_path, content):
    p = tmp_path / "bad.obj"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(InputError) as e:
        load_triangles(p, key="obstacles[3].path")
    assert e.value.key == "obstacles[3].path" and e.value.file == str(p)
    with pytest.raises(InputError):
        load_triangles(tmp_path, key="k")  # a folder


def test_berlin_tile_keeps_its_polygons():
    t = load_triangles(BERLIN, up="y")
    assert t.shape[0] >= 9000
    lo, hi = t.reshape(-1, 3).min(0), t.reshape(-1, 3).max(0)
    assert np.allclose(lo, 0.0, atol=1e-3)
    assert 530 < hi[0] < 540 and 410 < hi[1] < 420 and 25 < hi[2] < 40  # metres; z is height


@pytest.fixture(scope="module")
def berlin():
    t = load_triangles(BERLIN, up="y")
    lo, hi = t.reshape(-1, 3).min(0), t.reshape(-1, 3).max(0)
    grid = Grid.from_bounds(lo, hi + [0, 0, 4.0], cells=(128, 128, 16))
    return t, grid, R.triangles_solid(grid, t, 0.0)


def _inside_points(tris, grid, n_max=400):
    """Points strictly inside buildings, found independently by ray casting (Open3D/Embree): below
    a roof, two cells above whatever is under it, and seeing the back (inner) face of a wall in all
    four horizontal directions (a wall missing from the mesh shows the outside of the next
    building instead), at least a quarter cell away (rounding). Returns (K, 3) and roof points."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    v = tris.reshape(-1, 3).astype(np.float32)
    scene.add_triangles(v, np.arange(len(v), dtype=np.uint32).reshape(-1, 3))
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    roof = (n[:, 2] > 0.7 * 2 * area) & (area > 20.0)
    c = tris[roof].mean(axis=1)[:n_max]

    def cast(o, d):
        rays = np.concatenate([o, np.broadcast_to(d, o.shape)], axis=1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        return hit["t_hit"].numpy(), hit["primitive_normals"].numpy() @ np.asarray(d, np.float32)

    hz, hxy = grid.spacing[2], max(grid.spacing[:2])
    down, _ = cast(c - [0, 0, 0.01], [0, 0, -1])
    mid = c.copy()
    mid[:, 2] -= 0.01 + 0.5 * np.minimum(down, 1e3)
    ok = np.isfinite(down) & (down > 2 * hz)
    for d in ([1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]):
        t, facing = cast(mid, d)
        ok &= np.isfinite(t) & (t > 0.25 * hxy) & (facing > 0)
    return mid[ok], c


def test_berlin_solid_has_filled_buildings(berlin):
    tris, grid, solid = berlin
    assert 0.1 < solid.mean() < 0.5  # a city block: streets and courtyards free, buildings solid
    assert not solid[:, :, -1].any()  # the sky above the highest roof is free
    inside, roofs = _inside_points(tris, grid)
    assert len(inside) >= 50
    cells = grid.cell_of(inside)
    assert solid[cells[:, 0], cells[:, 1], cells[:, 2]].all(), "a point inside a building is free"
    # open sky right above a roof is free
    above = roofs + [0, 0, 2.5 * grid.spacing[2]]
    above = above[above[:, 2] < grid.hi[2]]
    cells = grid.cell_of(above)
    assert solid[cells[:, 0], cells[:, 1], cells[:, 2]].mean() < 0.1


# ---------------------------------------------------------------------------------------- grid maps
def write_map(path, rows, height=None, width=None):
    h = len(rows) if height is None else height
    w = len(rows[0]) if width is None else width
    path.write_text(f"type octile\nheight {h}\nwidth {w}\nmap\n" + "\n".join(rows) + "\n")
    return path


def test_boston_loads_and_blocked_fraction_matches_characters():
    b = load_blocked(BOSTON)
    assert b.shape == (256, 256) and b.dtype == bool
    body = "".join(BOSTON.read_text().splitlines()[4:])
    assert b.sum() == sum(body.count(ch) for ch in "@OTW")
    assert 0.1 < b.mean() < 0.5


def test_map_orientation_row0_is_max_y(tmp_path):
    # 3 wide, 2 high: top row (max y) blocked at x=0; bottom row (y=0) blocked at x=2
    b = load_blocked(write_map(tmp_path / "t.map", ["@..", "..T"]))
    want = np.zeros((3, 2), bool)
    want[0, 1] = want[2, 0] = True
    assert np.array_equal(b, want)
    mins, maxs = blocked_boxes(b, 2.0, (10.0, 20.0), 0.0, 5.0)
    got = sorted(map(tuple, np.concatenate([mins, maxs], axis=1)))
    assert got == [(10.0, 22.0, 0.0, 12.0, 24.0, 5.0), (14.0, 20.0, 0.0, 16.0, 22.0, 5.0)]


def test_blocked_boxes_merge_runs_and_cover_exactly(tmp_path):
    rows = ["@@@.@@", ".@@@@.", "@....@", "@@@@@@"]
    b = load_blocked(write_map(tmp_path / "m.map", rows))
    mins, maxs = blocked_boxes(b, 1.5, (-3.0, 4.0))
    assert len(mins) == 6  # runs per row: 2, 1, 2, 1
    assert np.isclose(((maxs - mins)[:, :2].prod(axis=1)).sum(), b.sum() * 1.5**2)
    # a grid aligned with the map and one cell inside each map cell sees the map exactly
    g = Grid.from_bounds((-3.0 + 0.75, 4.0 + 0.75, 0.0), (-3.0 + 8.25, 4.0 + 5.25, 0.0), cells=(5, 3, 1))
    lo, hi = mins + [0.05, 0.05, 0], maxs - [0.05, 0.05, 0]  # shrink: no touching neighbours
    m = R.boxes(g, lo, hi, 0.0)[:, :, 0]
    # cell (i, j) of g spans map cells i, i+1 / j, j+1 in x / y: solid iff one of them is blocked
    want = b[:-1, :-1] | b[1:, :-1] | b[:-1, 1:] | b[1:, 1:]
    assert np.array_equal(m, want)


@pytest.mark.parametrize("rows,height,width,what", [
    (["...", "..."], 3, 3, "rows"), ([".....", "...."], 2, 5, "characters"),
    (["..x", "..."], 2, 3, "terrain")])
def test_bad_maps_raise_input_error(tmp_path, rows, height, width, what):
    p = write_map(tmp_path / "bad.map", rows, height, width)
    with pytest.raises(InputError) as e:
        load_blocked(p, key="obstacles[0].path")
    assert e.value.key == "obstacles[0].path" and what in e.value.expected


def test_missing_map_raises_input_error(tmp_path):
    with pytest.raises(InputError):
        load_blocked(tmp_path / "nope.map")


# -------------------------------------------------------------------------------- scenario obstacles
def make_scenario(tmp_path, obstacle_tables, planar=False, clearance=0.3):
    doc = {
        "version": 1, "separation": 0.2, "obstacle_clearance": clearance,
        "domain": {"min": [0.0, 0.0, 0.0], "max": [12.0, 9.0, 0.0 if planar else 6.0],
                   "cells": [24, 18, 1 if planar else 12]},
        "agents": [{"id": "a", "start": [0.5, 0.5, 0.0], "goal": [11.0, 8.0, 0.0], "arrival_time": 30.0,
                    "v_min": 0.0, "v_max": 1.0, "omega_max": 1.0}],
        "obstacles": obstacle_tables,
    }
    return scenario.from_dict(doc, tmp_path / "s.toml", tmp_path)


def test_solid_mask_is_the_union_of_its_obstacles(tmp_path):
    write_map(tmp_path / "m.map", ["@..", "..@"])
    (tmp_path / "b.obj").write_text(SMALL_OBJ)
    tables = [{"kind": "box", "min": [1, 1, 0], "max": [2, 3, 2]},
              {"kind": "cylinder", "center": [6, 6], "radius": 0.7},
              {"kind": "sphere", "center": [9, 2, 3], "radius": 1.0},
              {"kind": "grid_map", "path": "m.map", "cell_size": 1.0, "origin": [8.0, 6.0], "height": 2.0},
              {"kind": "mesh", "path": "b.obj", "up": "y", "offset": [3.0, 4.0, 0.5]}]
    sc = make_scenario(tmp_path, tables)
    g, r = sc.grid, 0.3 + 0.2
    mask = obstacles.solid_mask(sc, extra_radius=0.2)
    want = (R.boxes(g, [[1, 1, 0], [8, 7, 0], [10, 6, 0]], [[2, 3, 2], [9, 8, 2], [11, 7, 2]], r)
            | R.cylinders(g, [[6, 6]], [0.7], [[-np.inf, np.inf]], r)
            | R.spheres(g, [[9, 2, 3]], [1.0], r)
            | R.triangles_solid(g, load_triangles(tmp_path / "b.obj", "y", 1.0, (3.0, 4.0, 0.5)), r))
    assert np.array_equal(mask, want)
    meshes = obstacles.obstacle_meshes(sc)
    assert [m.key for m in meshes] == [f"obstacles[{i}]" for i in range(5)]
    assert all(m.triangles.ndim == 3 and m.triangles.shape[1:] == (3, 3) and len(m.triangles) for m in meshes)


def test_grid_map_defaults_origin_and_height(tmp_path):
    write_map(tmp_path / "m.map", ["@..", "..."])
    sc = make_scenario(tmp_path, [{"kind": "grid_map", "path": "m.map", "cell_size": 2.0}], clearance=0.0)
    m = obstacles.solid_mask(sc)
    # blocked map cell x 0..2, y 2..4 (row 0 is the top of a 2-row map), whole height
    want = R.boxes(sc.grid, [[0, 2, 0]], [[2, 4, 6]], 0.0)
    assert np.array_equal(m, want) and m[:, :, -1].any()


def test_mesh_outside_domain_is_an_input_error(tmp_path):
    (tmp_path / "b.obj").write_text(SMALL_OBJ)
    sc = make_scenario(tmp_path, [{"kind": "box", "min": [1, 1, 0], "max": [2, 2, 1]},
                                  {"kind": "mesh", "path": "b.obj", "offset": [500.0, 0.0, 0.0]}])
    with pytest.raises(InputError) as e:
        obstacles.solid_mask(sc)
    assert e.value.key == "obstacles[1].path"


def test_planar_scenario_obstacles(tmp_path):
    sc = make_scenario(tmp_path, [{"kind": "box", "min": [1, 1, 5], "max": [2, 3, 7]},
                                  {"kind": "sphere", "center": [6, 4, 0.5], "radius": 1.0}], planar=True)
    m = obstacles.solid_mask(sc)
    assert m.shape == (24, 18, 1)
    assert np.array_equal(m, R.boxes(sc.grid, [[1, 1, 0]], [[2, 3, 0]], 0.3)
                          | R.spheres(sc.grid, [[6, 4, 0.5]], [1.0], 0.3))
