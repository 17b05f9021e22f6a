"""Multiphase level set: signed distance against numpy brute force, Heaviside and density rules."""
import numpy as np
import pytest

from taichi_porous import runtime
from taichi_porous.grid import Grid

runtime.ensure()
from taichi_porous.kernels.levelset import LevelSetDensity  # noqa: E402

EPS = 0.08


def _grid(planar: bool) -> Grid:
    # Anisotropic spacing on purpose (hx != hy != hz).
    if planar:
        return Grid.from_bounds((-1.0, 0.0, 1.5), (2.0, 1.6, 1.5), cells=(40, 24, 1))
    return Grid.from_bounds((-1.0, 0.0, 0.0), (2.0, 1.6, 1.0), cells=(24, 16, 9))


def _brute_distance(grid: Grid, line: np.ndarray) -> np.ndarray:
    """(nx, ny, nz) distance of cell centres to one NaN-gapped polyline, by numpy broadcasting."""
    x = grid.centers().reshape(-1, 3)
    line = line.copy()
    if grid.planar:
        x[:, 2] = 0.0
        line[:, 2] = 0.0
    ok = np.all(np.isfinite(line), axis=1)
    segs = [(line[j], line[j + 1]) for j in range(len(line) - 1) if ok[j] and ok[j + 1]]
    segs += [(line[j], line[j]) for j in range(len(line)) if ok[j]]  # every vertex, isolated ones too
    a = np.array([s[0] for s in segs])
    b = np.array([s[1] for s in segs])
    ab = b - a
    L2 = np.maximum((ab * ab).sum(-1), 1e-300)
    t = np.clip(np.einsum("ksd,sd->ks", x[:, None, :] - a[None], ab) / L2, 0.0, 1.0)
    d = np.linalg.norm(x[:, None, :] - a[None] - t[..., None] * ab[None], axis=-1).min(axis=1)
    return d.reshape(grid.shape)


def _lines(grid: Grid, rng) -> np.ndarray:
    """Three random centrelines of 7 points; phase 1 has a NaN gap and an isolated point, phase 2
    is NaN-padded at the end."""
    lines = rng.uniform(grid.lo, grid.hi, size=(3, 7, 3))
    lines[1, 3] = np.nan
    lines[1, 5] = np.nan
    lines[2, 4:] = np.nan
    if grid.planar:
        lines[..., 2] = np.where(np.isnan(lines[..., 0]), np.nan, grid.z_plane)
    return lines


def _heaviside_ref(phi, eps):
    q = np.clip(phi / eps, -1.0, 1.0)
    return np.where(phi < -eps, 1.0, np.where(phi > eps, 0.0, 0.5 * (1 - q - np.sin(np.pi * q) / np.pi)))


@pytest.mark.parametrize("planar", [False, True])
def test_phi_matches_brute_force_distance(planar):
    grid = _grid(planar)
    lines = _lines(grid, np.random.default_rng(3))
    radius = np.array([0.1, 0.2, 0.05])
    phi = LevelSetDensity(grid, 4, 8).phi(lines, radius)
    assert phi.shape == (3, *grid.shape)
    for k in range(3):
        np.testing.assert_allclose(phi[k], _brute_distance(grid, lines[k]) - radius[k], atol=2e-5)


@pytest.mark.parametrize("planar", [False, True])
def test_density_is_rho_k_inside_rho_0_outside_and_smooth_between(planar):
    grid = _grid(planar)
    ls = LevelSetDensity(grid, 4, 8)
    # Two tubes far apart (no overlap), and a third phase given as a single point (one time slab).
    z = grid.z_plane if planar else 0.5
    lines = np.full((3, 8, 3), np.nan)
    lines[0, :2] = [[-0.6, 0.3, z], [-0.6, 1.3, z]]
    lines[1, :3] = [[0.5, 0.3, z], [0.9, 0.8, z], [0.5, 1.3, z]]
    lines[2, 0] = [1.6, 0.8, z]
    radius, rho_k, rho_0 = 0.2, np.array([3.0, 5.0, 7.0]), 1.0
    rho = ls.density(lines, radius, EPS, rho_k, rho_0)
    phi = ls.phi(lines, radius)
    for k in range(3):
        inside = phi[k] < -EPS
        assert inside.sum() >= 3
        np.testing.assert_allclose(rho[inside], rho_k[k], rtol=1e-6)
    far = np.all(phi > EPS, axis=0)
    np.testing.assert_allclose(rho[far], rho_0, rtol=1e-6)
    band = np.any(np.abs(phi) <= EPS, axis=0)
    assert band.any() and np.all((rho[band] >= rho_0 - 1e-6) & (rho[band] <= rho_k.max() + 1e-6))
    # The whole field follows eq. 10 with the reference Heaviside (bounding-box culling is exact).
    H = _heaviside_ref(phi.astype(np.float64), EPS)
    expect = (rho_k[:, None, None, None] * H).sum(0) + rho_0 * (1 - np.minimum(H.sum(0), 1.0))
    np.testing.assert_allclose(rho, expect, rtol=1e-5, atol=1e-5)


def test_overlapping_tubes_clip_the_background_share():
    grid = _grid(False)
    ls = LevelSetDensity(grid, 2, 1)
    pts = np.array([[0.5, 0.8, 0.5], [0.52, 0.8, 0.5]])  # (N, 3): one point per phase
    rho = ls.density(pts, 0.3, EPS, [2.0, 4.0], 10.0)
    H = _heaviside_ref(ls.phi(pts, 0.3).astype(np.float64), EPS)
    deep = np.all(H == 1.0, axis=0)
    assert deep.any()
    np.testing.assert_allclose(rho[deep], 6.0, rtol=1e-6)  # sum of phases, no negative background


def test_heaviside_shape():
    phi = np.linspace(-0.2, 0.2, 4001)
    H = LevelSetDensity.heaviside(phi, EPS)
    np.testing.assert_allclose(H, _heaviside_ref(phi, EPS), atol=1e-6)
    assert np.all(np.diff(H) <= 1e-7)  # non-increasing in phi
    np.testing.assert_allclose(H + LevelSetDensity.heaviside(-phi, EPS), 1.0, atol=1e-6)
    np.testing.assert_allclose(LevelSetDensity.heaviside([-EPS, 0.0, EPS], EPS), [1.0, 0.5, 0.0], atol=1e-6)


def test_inputs_are_checked():
    grid = _grid(True)
    ls = LevelSetDensity(grid, 2, 4)
    with pytest.raises(ValueError, match="capacity"):
        ls.density(np.zeros((3, 2, 3)), 0.1, EPS, [1, 1, 1], 0.0)
    with pytest.raises(ValueError, match="finite point"):
        ls.phi(np.full((1, 2, 3), np.nan), 0.1)
    with pytest.raises(ValueError, match="eps"):
        ls.density(np.zeros((1, 2, 3)), 0.1, 0.0, [1], 0.0)
