"""Risk/solid -> permeability, and the harmonic face mean."""
import numpy as np
import pytest
import taichi as ti

from taichi_porous import runtime
from taichi_porous.kernels import permeability as perm

from conftest import block_mean


def test_formula_against_numpy():
    rng = np.random.default_rng(0)
    risk = rng.random((7, 5, 3))
    solid = rng.random((7, 5, 3)) < 0.3
    kappa = perm.permeability(risk, solid, kappa_solid=2e-4, kappa_min=5e-3, power=1.5)
    expected = np.where(solid, 2e-4, 5e-3 + (1 - 5e-3) * (1 - risk) ** 1.5)
    assert kappa.dtype == runtime.np_real() and kappa.shape == risk.shape
    np.testing.assert_allclose(kappa, expected, rtol=1e-6)


def test_defaults_range_and_monotonicity():
    risk = np.linspace(0.0, 1.0, 11).reshape(11, 1, 1)
    kappa = perm.permeability(risk, np.zeros(risk.shape, bool))
    assert kappa[0, 0, 0] == pytest.approx(1.0) and kappa[-1, 0, 0] == pytest.approx(1e-3)
    assert np.all(np.diff(kappa.ravel()) < 0)  # more risk, less permeable
    solid = np.ones((2, 2, 1), bool)
    np.testing.assert_allclose(perm.permeability(None, solid), 1e-4)
    free = perm.permeability(None, ~solid)
    np.testing.assert_array_equal(free, 1.0)


@pytest.mark.parametrize("bad", [np.full((2, 2, 1), 1.5), np.full((2, 2, 1), np.nan), np.zeros((3, 2, 1))])
def test_rejects_bad_risk(bad):
    with pytest.raises(ValueError, match="risk"):
        perm.permeability(bad, np.zeros((2, 2, 1), bool))


def test_rejects_bad_solid_and_parameters():
    with pytest.raises(ValueError, match="solid"):
        perm.permeability(None, np.zeros((2, 2, 1), np.int8))
    with pytest.raises(ValueError, match="kappa_min"):
        perm.permeability(None, np.zeros((2, 2, 1), bool), kappa_min=0.0)


def test_harmonic_face_mean():
    runtime.ensure()
    a = np.array([1.0, 1e-4, 0.0, 2.0, 3.0])
    b = np.array([1.0, 1.0, 0.0, 2.0, 0.0])
    out = np.zeros(5)

    @ti.kernel
    def run(a: ti.types.ndarray(dtype=ti.f64, ndim=1), b: ti.types.ndarray(dtype=ti.f64, ndim=1),
            out: ti.types.ndarray(dtype=ti.f64, ndim=1)):
        for i in range(a.shape[0]):
            out[i] = perm.harmonic(a[i], b[i])

    run(a, b, out)
    # equal cells keep their value, one near-solid cell blocks the face, 0/0 is 0 (no NaN)
    np.testing.assert_allclose(out, [1.0, 2e-4 / 1.0001, 0.0, 2.0, 0.0], rtol=1e-12)
    assert out[1] < 2 * a[1]  # bounded by twice the smaller


@pytest.mark.parametrize("shape,factors,power", [((8, 6, 1), (2, 2, 1), 2.0), ((8, 6, 4), (2, 3, 2), 1.5),
                                                 ((8, 6, 4), (4, 1, 4), 2.0)])
@pytest.mark.parametrize("with_risk", [True, False])
def test_blocks_are_the_geometric_mean_of_their_cells(shape, factors, power, with_risk):
    """The fused block permeability equals numpy's formula, log-averaged over each block, in 2D and 3D."""
    rng = np.random.default_rng(1)
    solid = rng.random(shape) < 0.25
    risk = np.where(rng.random(shape) < 0.5, 0.0, rng.random(shape)).astype(np.float32) if with_risk else None
    fine = np.where(solid, 2e-4, 5e-3 + (1 - 5e-3) * (1 - (risk if with_risk else 0.0)) ** power)
    expected = np.exp(block_mean(np.log(fine), factors))
    kappa = perm.permeability(risk, solid, kappa_solid=2e-4, kappa_min=5e-3, power=power, factors=factors)
    assert kappa.shape == tuple(n // f for n, f in zip(shape, factors)) and kappa.dtype == runtime.np_real()
    np.testing.assert_allclose(kappa, expected, rtol=2e-6)


def test_rejects_blocks_that_do_not_divide_the_grid():
    with pytest.raises(ValueError, match="factors"):
        perm.permeability(None, np.zeros((6, 4, 1), bool), factors=(4, 2, 1))
