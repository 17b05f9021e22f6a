"""Conservative solid masks (kernels/rasterize.py) against brute-force numpy geometry."""
import numpy as np
import pytest

from taichi_porous import runtime
from taichi_porous.grid import Grid
from taichi_porous.kernels import rasterize as R

runtime.init()

GRID3 = Grid((-1.3, 0.4, -0.7), (0.3, 0.5, 0.7), (14, 11, 9))  # anisotropic, off-origin
GRID2 = Grid.from_bounds((-2.0, -1.0, 0.25), (3.1, 2.9, 0.25), cells=(17, 13, 1))
RADII = (0.0, 0.37, 1.1)


def cell_boxes(grid):
    """(nx, ny, nz, 3) low and high corners of every cell (planar: a rectangle at z_plane)."""
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in grid.shape], indexing="ij"), -1)
    lo = grid.lo + idx * np.asarray(grid.spacing)
    hi = lo + np.asarray(grid.spacing)
    if grid.planar:
        lo[..., 2] = hi[..., 2] = grid.z_plane
    return lo, hi


def tol(grid):
    return 1e-3 * max(grid.spacing[: grid.ndim])


def d_box(grid, bmin, bmax):
    lo, hi = cell_boxes(grid)
    g = np.maximum(0, np.maximum(bmin - hi, lo - bmax))
    if grid.planar:
        g[..., 2] = 0
    return np.linalg.norm(g, axis=-1)


def d_cyl(grid, c, rad, z0, z1):
    lo, hi = cell_boxes(grid)
    q = np.clip(c, lo[..., :2], hi[..., :2])
    dxy = np.maximum(0, np.linalg.norm(q - c, axis=-1) - rad)
    gz = 0 if grid.planar else np.maximum(0, np.maximum(z0 - hi[..., 2], lo[..., 2] - z1))
    return np.hypot(dxy, gz)


def d_sph(grid, c, rad):
    lo, hi = cell_boxes(grid)
    return np.maximum(0, np.linalg.norm(np.clip(c, lo, hi) - c, axis=-1) - rad)


def assert_exact(mask, dist, radius, grid):
    """Set iff distance <= radius, up to float rounding; and never miss a cell within radius."""
    assert mask.shape == grid.shape and mask.dtype == bool
    assert mask[dist <= radius].all(), "a cell within the radius is free (not conservative)"
    assert (dist[mask] <= radius + tol(grid)).all(), "a cell beyond the radius is solid"


def random_boxes(rng, grid, n):
    c = rng.uniform(grid.lo, grid.hi, (n, 3))
    half = rng.uniform(0.05, 0.6, (n, 3)) * (grid.hi - grid.lo) / 4
    return c - half, c + half


@pytest.mark.parametrize("grid", [GRID3, GRID2], ids=["3d", "planar"])
@pytest.mark.parametrize("radius", RADII)
def test_boxes_exact_and_conservative(grid, radius):
    rng = np.random.default_rng(1)
    mins, maxs = random_boxes(rng, grid, 4)
    mask = R.boxes(grid, mins, maxs, radius)
    dist = np.min([d_box(grid, a, b) for a, b in zip(mins, maxs)], axis=0)
    assert_exact(mask, dist, radius, grid)
    # conservative at cell centres: every centre within the radius of a box is solid
    c = grid.centers()
    g = np.maximum(0, np.maximum(mins[:, None, None, None] - c, c - maxs[:, None, None, None]))
    if grid.planar:
        g[..., 2] = 0
    assert mask[(np.linalg.norm(g, axis=-1) <= radius).any(axis=0)].all()
    assert 0 < mask.sum() < mask.size


def test_planar_boxes_ignore_z_and_3d_boxes_do_not():
    far = R.boxes(GRID2, [[0, 0, 50]], [[1, 1, 60]], 0.0)
    assert far.any(), "planar: a box above the plane still covers it"
    assert not R.boxes(GRID3, [[0, 0, 50]], [[1, 1, 60]], 0.0).any()


@pytest.mark.parametrize("grid", [GRID3, GRID2], ids=["3d", "planar"])
@pytest.mark.parametrize("radius", RADII)
def test_cylinders_exact(grid, radius):
    rng = np.random.default_rng(2)
    n = 3
    centers = rng.uniform(grid.lo[:2], grid.hi[:2], (n, 2))
    radii = rng.uniform(0.2, 1.0, n)
    z = np.sort(rng.uniform(grid.lo[2] - 1, grid.hi[2] + 1, (n, 2)), axis=1)
    z[0] = (-np.inf, np.inf)  # the default: whole height
    mask = R.cylinders(grid, centers, radii, z, radius)
    dist = np.min([d_cyl(grid, c, r, a, b) for c, r, (a, b) in zip(centers, radii, z)], axis=0)
    assert_exact(mask, dist, radius, grid)


@pytest.mark.parametrize("grid", [GRID3, GRID2], ids=["3d", "planar"])
@pytest.mark.parametrize("radius", RADII)
def test_spheres_exact(grid, radius):
    rng = np.random.default_rng(3)
    centers = rng.uniform(grid.lo, grid.hi, (3, 3))
    if grid.planar:  # one cut by the plane, one missing it unless the radius reaches
        centers[:, 2] = grid.z_plane + np.array([0.0, 0.4, 1.5])
    radii = rng.uniform(0.3, 1.2, 3)
    mask = R.spheres(grid, centers, radii, radius)
    dist = np.min([d_sph(grid, c, r) for c, r in zip(centers, radii)], axis=0)
    assert_exact(mask, dist, radius, grid)


def test_empty_inputs_and_bad_shapes():
    assert not R.boxes(GRID3, np.zeros((0, 3)), np.zeros((0, 3)), 1.0).any()
    assert not R.spheres(GRID3, np.zeros((0, 3)), np.zeros(0), 1.0).any()
    with pytest.raises(ValueError):
        R.boxes(GRID3, [[0, 0]], [[1, 1]], 0.0)
    with pytest.raises(ValueError):
        R.spheres(GRID3, [[0, 0, 0]], [1.0], -1.0)
    with pytest.raises(ValueError):
        R.dilate(np.zeros((3, 3, 3), bool), GRID3, 1.0)


def brute_dilate(mask, grid, radius):
    """Cells whose box is within radius of the box of a set cell: all pairs."""
    h = np.asarray(grid.spacing)
    src = np.argwhere(mask)
    idx = np.argwhere(np.ones(grid.shape, bool))
    gap = np.maximum(0, np.abs(idx[:, None] - src[None]) - 1) * h
    if grid.planar:
        gap[..., 2] = 0
    d = np.linalg.norm(gap, axis=-1).min(axis=1)
    return (d <= radius).reshape(grid.shape), d.reshape(grid.shape)


@pytest.mark.parametrize("grid", [GRID3, GRID2], ids=["3d", "planar"])
@pytest.mark.parametrize("radius", [0.2, 0.5, 1.3])
def test_dilate_matches_brute_force(grid, radius):
    rng = np.random.default_rng(4)
    mask = rng.random(grid.shape) < 0.02
    mask[0, 0, 0] = mask[-1, 3, -1] = True  # corners and walls
    got = R.dilate(mask, grid, radius)
    want, d = brute_dilate(mask, grid, radius)
    assert got[want].all()
    assert (d[got] <= radius + tol(grid)).all()
    assert got[mask].all()


def test_dilate_radius_zero_is_identity():
    mask = np.random.default_rng(5).random(GRID3.shape) < 0.1
    assert np.array_equal(R.dilate(mask, GRID3, 0.0), mask)


def test_dilate_equals_rasterising_with_radius():
    """Rasterising a box with radius r is contained in rasterising it with 0 then dilating by r."""
    bmin, bmax = [[-0.2, 1.1, 0.3]], [[1.4, 2.2, 2.5]]
    for r in (0.3, 0.9):
        direct = R.boxes(GRID3, bmin, bmax, r)
        assert np.all(R.dilate(R.boxes(GRID3, bmin, bmax, 0.0), GRID3, r) >= direct)


# ------------------------------------------------------------------------------------ triangle soups
FACES = {  # corner bit a set = max on axis a; outward quads per side
    "bottom": (0, 2, 3, 1), "top": (4, 5, 7, 6), "south": (0, 1, 5, 4),
    "north": (2, 6, 7, 3), "west": (0, 4, 6, 2), "east": (1, 3, 7, 5),
}


def box_mesh(lo, hi, drop=()):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[hi[a] if (c >> a) & 1 else lo[a] for a in range(3)] for c in range(8)])
    tris = []
    for name, (a, b, c, d) in FACES.items():
        if name not in drop:
            tris += [corners[[a, b, c]], corners[[a, c, d]]]
    return np.array(tris)


GRID_T = Grid((0.0, 0.0, 0.0), (0.5, 0.4, 0.6), (24, 22, 12))
LO, HI = (2.05, 1.93, 0.0), (8.3, 6.1, 4.45)


@pytest.mark.parametrize("drop", [(), ("bottom",)], ids=["closed", "open-bottom"])
@pytest.mark.parametrize("base", [0.0, 1.37], ids=["on-floor", "raised"])
def test_box_mesh_interior_filled(drop, base):
    lo = (LO[0], LO[1], base)
    got = R.triangles_solid(GRID_T, box_mesh(lo, HI, drop), 0.0)
    want = R.boxes(GRID_T, [lo], [HI], 0.0)  # every cell meeting the closed solid box
    assert np.array_equal(got, want)


def test_box_mesh_dilated_is_bracketed():
    mesh = box_mesh(LO, HI, ("bottom",))
    diag = float(np.linalg.norm(GRID_T.spacing))
    for r in (0.45, 1.2):
        got = R.triangles_solid(GRID_T, mesh, r)
        assert np.all(got >= R.boxes(GRID_T, [LO], [HI], r)), "not conservative"
        assert np.all(got <= R.boxes(GRID_T, [LO], [HI], r + diag)), "more than a cell too fat"


def test_courtyard_open_to_the_sky_stays_free():
    """Roofless walls: only the cells the walls touch are solid; the inside fills from above."""
    got = R.triangles_solid(GRID_T, box_mesh(LO, HI, ("bottom", "top")), 0.0)
    lo, hi = cell_boxes(GRID_T)
    on_wall = np.zeros(GRID_T.shape, bool)
    for a in (0, 1):
        for w in (LO[a], HI[a]):
            on_wall |= (lo[..., a] <= w) & (w <= hi[..., a])
    want = R.boxes(GRID_T, [LO], [HI], 0.0) & on_wall
    assert np.array_equal(got, want)


@pytest.mark.parametrize("beyond", [1.1, 3.3, 40.0])
@pytest.mark.parametrize("where", ["east", "west", "top", "planar-east"])
def test_building_cut_by_domain_edge_or_top_is_still_filled(where, beyond):
    """A building leaving the domain sideways or through the top (within the padded working grid
    or beyond it: then a lid closes it) must not be entered from the domain's own boundary."""
    lo, hi = [LO[0], LO[1], 0.0], [HI[0], HI[1], HI[2]]
    grid = GRID_T
    if where.endswith("east"):
        hi[0] = GRID_T.hi[0] + beyond
    elif where == "west":
        lo[0] = GRID_T.lo[0] - beyond
    else:
        hi[2] = GRID_T.hi[2] + beyond
    if where.startswith("planar"):
        grid = Grid.from_bounds(GRID_T.lo, (*GRID_T.hi[:2], 0.0), cells=(24, 22, 1))
    mesh = box_mesh(lo, hi, ("bottom",) if grid is GRID_T else ("bottom", "top"))
    assert np.array_equal(R.triangles_solid(grid, mesh, 0.0), R.boxes(grid, [lo], [hi], 0.0))


def test_planar_mesh_gives_its_footprint():
    g = Grid.from_bounds((0, 0, 3.0), (12, 8.8, 3.0), cells=(24, 22, 1))
    got = R.triangles_solid(g, box_mesh(LO, HI, ("bottom", "top")), 0.0)
    assert np.array_equal(got, R.boxes(g, [LO], [HI], 0.0))


def test_mesh_outside_domain_is_empty_and_obstacles_outside_reach_in():
    far = box_mesh((100, 100, 0), (101, 101, 1))
    assert not R.triangles_solid(GRID_T, far, 2.0).any()
    lo, hi = (GRID_T.hi[0] + 0.3, 2, 0), (GRID_T.hi[0] + 2, 4, 3)  # just beyond +x
    got = R.triangles_solid(GRID_T, box_mesh(lo, hi), 0.6)
    assert np.all(got >= R.boxes(GRID_T, [lo], [hi], 0.6))
    assert got[-1].any() and not got[:-2].any()
