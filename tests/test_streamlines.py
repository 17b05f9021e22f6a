"""Darcy velocity, sampling, seeding and RK4 streamlines: invariants and independent references."""
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from taichi_porous import runtime
from taichi_porous.grid import Grid

runtime.ensure()
from taichi_porous.kernels import streamlines as sl  # noqa: E402
from taichi_porous.kernels.poisson import solver_for  # noqa: E402

KAPPA_SOLID = 1e-4


def _grid(planar: bool) -> Grid:
    # Anisotropic spacing on purpose (hx != hy != hz).
    if planar:
        return Grid.from_bounds((0.0, 0.0, 2.0), (3.0, 1.5, 2.0), cells=(48, 30, 1))
    return Grid.from_bounds((0.0, 0.0, 0.0), (3.0, 1.5, 1.0), cells=(36, 24, 12))


def _ends(grid: Grid):
    z = grid.z_plane if grid.planar else 0.5
    return np.array([0.5, 0.75, z]), np.array([2.5, 0.75, z])


def _ball(grid: Grid, center, radius) -> np.ndarray:
    d = grid.centers() - center
    if grid.planar:
        d[..., 2] = 0.0
    return np.linalg.norm(d, axis=-1) <= radius


def _box(grid: Grid) -> np.ndarray:
    c = grid.centers()
    return (np.abs(c[..., 0] - 1.5) <= 0.2) & (np.abs(c[..., 1] - 0.75) <= 0.45)


def _field(grid: Grid, solid: np.ndarray, tol: float = 1e-8):
    """Solved Darcy field: (kappa, dirichlet, u, velocity, start, goal, ball radius)."""
    start, goal = _ends(grid)
    r = 1.6 * max(grid.spacing[: grid.ndim])
    dirichlet = np.zeros(grid.shape, np.int8)
    dirichlet[_ball(grid, start, r)] = 1
    dirichlet[_ball(grid, goal, r)] = 2
    kappa = np.where(solid, KAPPA_SOLID, 1.0).astype(runtime.np_real())
    u = solver_for(grid).solve(kappa, dirichlet, tol=tol).u
    return kappa, dirichlet, u, sl.darcy_velocity(grid, kappa, u), start, goal, r


def _direct_potential(grid: Grid, kappa: np.ndarray, dirichlet: np.ndarray) -> np.ndarray:
    """Independent reference: sparse LU of the harmonic-face finite-volume system (float64)."""
    n = grid.cells
    idx = np.arange(n).reshape(grid.shape)
    k = kappa.astype(np.float64)
    rows, cols, vals = [], [], []
    for a in range(grid.ndim):
        lo = np.take(idx, range(grid.shape[a] - 1), axis=a).ravel()
        hi = np.take(idx, range(1, grid.shape[a]), axis=a).ravel()
        ka, kb = k.ravel()[lo], k.ravel()[hi]
        w = 2 * ka * kb / (ka + kb) / grid.spacing[a] ** 2
        rows += [lo, hi, lo, hi]
        cols += [lo, hi, hi, lo]
        vals += [w, w, -w, -w]
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    fixed = dirichlet.ravel() != 0
    value = (dirichlet.ravel() == 1).astype(float)
    free = ~fixed
    u = value.copy()
    u[free] = spla.spsolve(A[free][:, free].tocsc(), -A[free][:, fixed] @ value[fixed])
    return u.reshape(grid.shape)


def _trace(grid: Grid, solid: np.ndarray, seeds: int = 200):
    kappa, _, _, vel, start, goal, r = _field(grid, solid)
    tracer = sl.tracer_for(grid, 2000)
    pts = sl.seed_points(start, r + grid.half_diagonal, seeds, grid.planar, tracer.sampler(vel))
    step = 0.25 * min(grid.spacing[: grid.ndim])
    return tracer.trace(vel, solid, pts, goal, r, step, 20.0), step


def _solid_hits(grid: Grid, solid: np.ndarray, lines: sl.Streamlines) -> int:
    p = lines.points.reshape(-1, 3)
    p = p[np.isfinite(p[:, 0])]
    return int(solid[tuple(grid.cell_of(p).T)].sum())


# ------------------------------------------------------------------------------------ Darcy velocity
@pytest.mark.parametrize("planar", [False, True])
def test_velocity_of_linear_potential_is_exact_inside(planar):
    grid = _grid(planar)
    a = np.array([0.7, -1.3, 0.0 if planar else 2.1])
    u = grid.centers() @ a
    kappa = np.full(grid.shape, 0.5, runtime.np_real())
    v = sl.darcy_velocity(grid, kappa, u)
    inner = v[1:-1, 1:-1, 1:-1] if not planar else v[1:-1, 1:-1]
    np.testing.assert_allclose(inner.reshape(-1, 3), np.broadcast_to(-0.5 * a, (inner[..., 0].size, 3)),
                               rtol=1e-5, atol=1e-6)
    # A wall cell averages the interior face with the zero wall flux.
    np.testing.assert_allclose(v[0, 5, 0, 0], -0.25 * a[0], rtol=1e-5)
    if planar:
        assert np.all(v[..., 2] == 0.0)


@pytest.mark.parametrize("planar", [False, True])
def test_fused_darcy_load_traces_what_the_velocity_array_traces(planar):
    """load_darcy (one kernel, no velocity array) loads darcy_velocity's field bit for bit, so a
    trace from it equals a trace from the array."""
    grid = _grid(planar)
    kappa, _, u, vel, start, goal, r = _field(grid, _box(grid))
    tracer = sl.tracer_for(grid, 2000)
    _, expected = tracer.padded_velocity(vel)
    vmax = tracer.load_darcy(kappa, u)
    loaded = tracer._vel.to_numpy().reshape(*sl._padded(grid.shape, grid.planar), 3)
    assert np.array_equal(loaded[:, :, 0] if planar else loaded, expected)
    assert vmax == pytest.approx(float(np.linalg.norm(vel, axis=-1).max()), rel=1e-6)
    seeds = sl.seed_points(start, r + grid.half_diagonal, 40, grid.planar, tracer.sampler())
    step = 0.25 * min(grid.spacing[: grid.ndim])
    fused = tracer.trace(None, _box(grid), seeds, goal, r, step, 20.0)
    plain = tracer.trace(vel, _box(grid), seeds, goal, r, step, 20.0)
    assert np.array_equal(fused.count, plain.count) and np.array_equal(fused.status, plain.status)
    assert np.array_equal(fused.points, plain.points, equal_nan=True)
    with pytest.raises(ValueError, match="load_darcy"):
        tracer.trace(None, _box(grid), seeds, goal, r, step, 20.0)  # the array upload replaced it


@pytest.mark.parametrize("planar", [False, True])
def test_face_fluxes_are_divergence_free_off_dirichlet_cells(planar):
    grid = _grid(planar)
    solid = _box(grid)
    kappa, dirichlet, u_mg, _, _, _, _ = _field(grid, solid)
    u = _direct_potential(grid, kappa, dirichlet)
    # The package's solver uses the same discretisation (a different face mean would differ by far
    # more); its convergence is tested with it, so the bound here is loose.
    assert np.abs(u_mg - u).max() < 1e-2
    fluxes = sl.face_fluxes(grid, kappa, u)
    h = grid.spacing
    area = [h[1] * h[2], h[0] * h[2], h[0] * h[1]]
    net = np.zeros(grid.shape)  # outflow (m^2 * 1/m) of every cell
    for a in range(grid.ndim):
        f = fluxes[a] * area[a]
        sl_hi = [slice(None)] * 3
        sl_lo = [slice(None)] * 3
        sl_hi[a], sl_lo[a] = slice(1, None), slice(None, -1)
        net += f[tuple(sl_hi)] - f[tuple(sl_lo)]
    for a in range(3):  # walls carry nothing
        assert np.all(np.take(fluxes[a], [0, -1], axis=a) == 0.0)
    scale = max(np.abs(fluxes[a] * area[a]).max() for a in range(grid.ndim))
    free = dirichlet == 0
    assert np.abs(net[free]).max() < 1e-5 * scale
    source, sink = net[dirichlet == 1].sum(), net[dirichlet == 2].sum()
    assert source > 0.1 * scale
    assert abs(source + sink) < 1e-4 * source  # what leaves the start ball enters the goal ball


# ------------------------------------------------------------------------------------------ sampling
@pytest.mark.parametrize("planar", [False, True])
def test_sampling_reproduces_linear_fields_and_stops_wall_normal_flow(planar):
    grid = _grid(planar)
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 3))
    if planar:
        A[2] = 0.0
    vel = (grid.centers() @ A.T + [0.3, -0.2, 0.0 if planar else 0.1]).astype(np.float32)
    tracer = sl.tracer_for(grid, 16)
    c0, c1 = grid.centers()[0, 0, 0], grid.centers()[-1, -1, -1]
    p = rng.uniform(c0, c1, size=(500, 3))
    if planar:
        p[:, 2] = grid.z_plane
    exact = p @ A.T + [0.3, -0.2, 0.0 if planar else 0.1]
    np.testing.assert_allclose(tracer.sample(vel, p), exact, rtol=1e-4, atol=1e-4)
    # On the x walls the normal component vanishes; the tangential ones are clamped.
    q = np.array([[grid.lo[0], 0.75, c0[2]], [grid.hi[0], 0.75, c0[2]]])
    inner = q.copy()
    inner[:, 0] = [c0[0], c1[0]]
    vq, vi = tracer.sample(vel, q), tracer.sample(vel, inner)
    np.testing.assert_allclose(vq[:, 0], 0.0, atol=1e-6)
    np.testing.assert_allclose(vq[:, 1:], vi[:, 1:], rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------------------------------- seeding
def test_seed_points_geometry_and_determinism():
    c = np.array([1.0, 2.0, 3.0])
    s3 = sl.seed_points(c, 0.5, 300, planar=False)
    np.testing.assert_allclose(np.linalg.norm(s3 - c, axis=1), 0.5, rtol=1e-12)
    assert np.linalg.norm((s3 - c).mean(axis=0)) < 0.01  # even: no preferred direction
    s2 = sl.seed_points(c, 0.5, 64, planar=True)
    assert np.all(s2[:, 2] == 3.0)
    np.testing.assert_allclose(np.linalg.norm(s2 - c, axis=1), 0.5, rtol=1e-12)
    flux = sl.seed_points(c, 0.5, 64, True, lambda p: np.tile([1.0, 0.0, 0.0], (len(p), 1)))
    again = sl.seed_points(c, 0.5, 64, True, lambda p: np.tile([1.0, 0.0, 0.0], (len(p), 1)))
    assert np.array_equal(flux, again)


def test_seed_points_follow_the_outward_flux():
    c = np.zeros(3)
    # Circle, v = (1, 0, 0): outward flux cos(theta) on |theta| < pi/2, CDF (1 + sin theta) / 2.
    m = 50
    s = sl.seed_points(c, 1.0, m, True, lambda p: np.tile([1.0, 0.0, 0.0], (len(p), 1)))
    theta = np.sort(np.arctan2(s[:, 1], s[:, 0]))
    expect = np.arcsin(2.0 * (np.arange(m) + 0.5) / m - 1.0)
    np.testing.assert_allclose(theta, expect, atol=2e-3)
    # Sphere, v = (0, 0, 1): flux density z on the upper half (area uniform in z): CDF z^2.
    s = sl.seed_points(c, 1.0, 400, False, lambda p: np.tile([0.0, 0.0, 1.0], (len(p), 1)))
    assert s[:, 2].min() > 0.0
    z = np.sort(s[:, 2])
    np.testing.assert_allclose(z, np.sqrt((np.arange(400) + 0.5) / 400), atol=0.01)


# ------------------------------------------------------------------------------------------- tracing
@pytest.mark.parametrize("planar", [False, True])
def test_uniform_medium_streamlines_reach_the_goal(planar):
    grid = _grid(planar)
    solid = np.zeros(grid.shape, bool)
    lines, step = _trace(grid, solid)
    assert lines.reached.mean() >= 0.99
    assert not np.any(lines.status == sl.LEFT_DOMAIN)  # no-flux walls keep every streamline inside
    _, goal = _ends(grid)
    r = 1.6 * max(grid.spacing[: grid.ndim])
    last = lines.points[np.arange(len(lines.count)), lines.count - 1]
    d = last - goal
    if planar:
        d[:, 2] = 0.0
        assert np.all(lines.points[np.isfinite(lines.points[..., 2])][:, 2] == np.float32(grid.z_plane))
    ok = lines.reached
    assert np.all(np.linalg.norm(d[ok], axis=1) <= r * (1 + 1e-5))
    # Polyline length agrees with the stored points; straight-ish paths are at least the gap.
    seg = np.linalg.norm(np.diff(lines.points, axis=1), axis=-1)
    np.testing.assert_allclose(np.nansum(seg, axis=1), lines.length, rtol=1e-4)
    start, goal = _ends(grid)
    assert lines.length[ok].min() >= np.linalg.norm(goal - start) - 2 * r - 2 * grid.half_diagonal
    assert np.all(np.isnan(lines.points[0, lines.count[0]:]))


@pytest.mark.parametrize("planar", [False, True])
def test_streamlines_avoid_a_box_obstacle(planar):
    grid = _grid(planar)
    solid = _box(grid)
    lines, _ = _trace(grid, solid)
    assert _solid_hits(grid, solid, lines) == 0
    assert lines.reached.mean() >= 0.8
    # The straight segment start-goal crosses the box, so every reaching path went around it.
    p = lines.points[lines.reached]
    off = np.nanmax(np.abs(p[..., 1] - 0.75), axis=1)
    assert np.all(off >= 0.45)


def test_rk4_is_fourth_order_on_a_rotation():
    # v = (-(y - 1), x - 1): streamlines are circles, and bilinear sampling reproduces v exactly.
    grid = Grid.from_bounds((-1.0, -1.0, 0.0), (3.0, 3.0, 0.0), cells=(32, 32, 1))
    c = grid.centers()
    vel = np.stack([-(c[..., 1] - 1.0), c[..., 0] - 1.0, 0 * c[..., 0]], axis=-1).astype(np.float32)
    tracer = sl.tracer_for(grid, 64)
    errors = []
    for step in (0.4, 0.2):
        n = int(round(3.2 / step))
        lines = tracer.trace(vel, np.zeros(grid.shape, bool), [[2.0, 1.0, 0.0]], [9.0, 9.0, 0.0], 0.0,
                             step, n * step - 0.5 * step)
        assert lines.status[0] == sl.TOO_LONG and lines.count[0] == n + 1
        exact = np.array([1.0 + np.cos(n * step), 1.0 + np.sin(n * step)])
        errors.append(np.linalg.norm(lines.points[0, n, :2] - exact))
    assert 10.0 < errors[0] / errors[1] < 24.0


def test_statuses_of_constructed_cases():
    grid = _grid(False)
    free = np.zeros(grid.shape, bool)
    tracer = sl.tracer_for(grid, 2000)
    east = np.zeros((*grid.shape, 3), np.float32)
    east[..., 0] = 1.0
    goal, far = [2.5, 0.75, 0.5], [90.0, 90.0, 90.0]
    seeds = np.array([[0.5, 0.75, 0.5],  # reaches the goal
                      [-0.1, 0.75, 0.5],  # starts outside: LEFT_DOMAIN
                      [0.5, 0.2, 0.3]])  # runs into the east wall: flow stagnates there
    lines = tracer.trace(east, free, seeds, goal, 0.1, 0.02, 10.0)
    assert list(lines.status) == [sl.REACHED, sl.LEFT_DOMAIN, sl.STALLED]
    assert lines.count[1] == 0 and np.isclose(lines.points[2, lines.count[2] - 1, 0], grid.hi[0], atol=0.02)
    # TOO_LONG by length and by the point budget.
    lines = tracer.trace(east, free, seeds[:1], far, 0.1, 0.02, 0.51)
    assert lines.status[0] == sl.TOO_LONG and 0.51 < lines.length[0] <= 0.51 + 0.02 + 1e-6
    short = sl.tracer_for(grid, 10).trace(east, free, seeds[:1], far, 0.1, 0.02, 10.0)
    assert short.status[0] == sl.TOO_LONG and short.count[0] == 10
    # HIT_SOLID: a wall of solid across the flow, and a seed inside solid.
    wall = np.zeros(grid.shape, bool)
    wall[20:22] = True
    lines = tracer.trace(east, wall, [[0.5, 0.75, 0.5], [1.7, 0.75, 0.5]], far, 0.1, 0.02, 10.0)
    assert list(lines.status) == [sl.HIT_SOLID, sl.HIT_SOLID] and lines.count[1] == 0
    assert _solid_hits(grid, wall, lines) == 0
    assert lines.points[0, lines.count[0] - 1, 0] <= grid.lo[0] + 20 * grid.spacing[0]
    # STALLED: no flow at all.
    lines = tracer.trace(np.zeros_like(east), free, seeds[:1], goal, 0.1, 0.02, 10.0)
    assert lines.status[0] == sl.STALLED and lines.count[0] == 1


def test_streamlines_stop_at_a_solid_finer_than_the_field():
    """A field on blocks of 2 x 2 cells traced against the fine solid: a streamline heading east
    stops in front of a fine wall that covers only half of a coarse cell, not at that cell."""
    fine = Grid.from_bounds((0.0, 0.0, 0.0), (3.0, 1.5, 0.0), cells=(24, 12, 1))
    coarse, factors = fine.blocks(2)
    assert coarse.shape == (12, 6, 1) and factors == (2, 2, 1)
    solid = np.zeros(fine.shape, bool)
    solid[13] = True  # x in [1.625, 1.75): the east half of coarse column 6, [1.5, 1.75)
    east = np.zeros((*coarse.shape, 3), np.float32)
    east[..., 0] = 1.0
    step = 0.02
    lines = sl.tracer_for(coarse, 400).trace(east, solid, [[0.5, 0.75, 0.0]], [2.9, 0.75, 0.0], 0.05, step, 10.0)
    last = lines.points[0, lines.count[0] - 1]
    assert lines.status[0] == sl.HIT_SOLID and 1.625 - step <= last[0] < 1.625
    with pytest.raises(ValueError, match="solid"):
        sl.tracer_for(coarse, 400).trace(east, solid[:-1], [[0.5, 0.75, 0.0]], [2.9, 0.75, 0.0], 0.05, step, 10.0)


def test_tracer_validates_inputs():
    grid = _grid(True)
    tracer = sl.tracer_for(grid, 100)
    vel = np.zeros((*grid.shape, 3), np.float32)
    with pytest.raises(ValueError, match="velocity"):
        tracer.trace(vel[:-1], np.zeros(grid.shape, bool), [[1, 1, 2]], [2, 1, 2], 0.1, 0.01, 1.0)
    with pytest.raises(ValueError, match="step"):
        tracer.trace(vel, np.zeros(grid.shape, bool), [[1, 1, 2]], [2, 1, 2], 0.1, 0.0, 1.0)
    assert sl.tracer_for(grid, 100) is tracer


@pytest.mark.parametrize("planar", [False, True])
def test_padded_nodes_reproduce_the_sampler_with_scipy(planar):
    from scipy.interpolate import RegularGridInterpolator

    grid = _grid(planar)
    rng = np.random.default_rng(5)
    vel = rng.normal(size=(*grid.shape, 3)).astype(np.float32)
    if planar:
        vel[..., 2] = 0.0
    tracer = sl.tracer_for(grid, 16)
    axes, values = tracer.padded_velocity(vel)
    p = rng.uniform(grid.lo, grid.hi, size=(400, 3))  # wall half-cells included
    if planar:
        p[:, 2] = grid.z_plane
    ref = RegularGridInterpolator(axes, values.astype(np.float64))(p[:, : grid.ndim])
    got = tracer.sample(vel, p)
    np.testing.assert_allclose(got[:, : grid.ndim], ref[:, : grid.ndim], rtol=1e-4, atol=1e-5)


def test_a_read_only_solid_is_uploaded_once_and_a_new_one_replaces_it():
    """The tracer keeps a read-only solid loaded between traces (a planner's map), and a writeable or
    another array is uploaded again: the trace always stops at the solid it is given."""
    grid = Grid.from_bounds((0.0, 0.0, 0.0), (3.0, 1.5, 0.0), cells=(24, 12, 1))
    east = np.zeros((*grid.shape, 3), np.float32)
    east[..., 0] = 1.0
    tracer = sl.tracer_for(grid, 400)

    def stop_x(solid):
        lines = tracer.trace(east, solid, [[0.5, 0.75, 0.0]], [2.9, 0.75, 0.0], 0.05, 0.02, 10.0)
        return lines.status[0], float(lines.points[0, lines.count[0] - 1, 0])

    walls = []
    for column in (13, 18):
        w = np.zeros(grid.shape, bool)
        w[column] = True
        w.flags.writeable = False
        walls.append(w)
    assert stop_x(walls[0])[0] == sl.HIT_SOLID and stop_x(walls[0])[1] < 1.625
    assert stop_x(walls[1])[1] > 2.0  # another read-only array replaces the loaded one
    assert stop_x(walls[0])[1] < 1.625
    free = np.zeros(grid.shape, bool)
    assert stop_x(free)[0] == sl.REACHED
    free[13] = True  # a writeable array is uploaded on every trace: changes in place count
    assert stop_x(free)[1] < 1.625
