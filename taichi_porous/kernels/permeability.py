"""Risk and solid -> cell permeability, and the harmonic face average (DESIGN section 4, "Field").

``kappa = kappa_solid`` in solid cells; elsewhere ``kappa = kappa_min + (1 - kappa_min) (1 - risk)^p``
with ``risk`` in [0, 1]: free, riskless air has kappa 1, the riskiest air kappa_min. Permeability is
relative (dimensionless). A face between two cells gets the harmonic mean of their permeabilities
(paper eq. 5): it is what two half cells in series conduct, so one near-solid cell blocks its face.
"""

import numpy as np
import taichi as ti

from .. import runtime


@ti.func
def harmonic(a, b):
    """Face permeability between cells of permeability a and b: 2ab / (a + b) (0 if both are 0)."""
    s = a + b
    return 2 * a * b / s if s > 0 else 0 * s


@ti.func
def _cell_kappa(risk: ti.template(), solid: ti.template(), I, real: ti.template(), has_risk: ti.template(),
                square: ti.template(), kappa_solid, kappa_min, power):
    """kappa of cell I in the runtime precision (``square``: power 2, a product instead of a pow)."""
    k = ti.cast(1.0, real)
    if ti.static(has_risk):
        free = 1.0 - ti.cast(risk[I], real)
        q = free * free if ti.static(square) else ti.pow(free, ti.cast(power, real))
        k = ti.cast(kappa_min, real) + (1.0 - ti.cast(kappa_min, real)) * q
    if solid[I] != 0:
        k = ti.cast(kappa_solid, real)
    return k


@ti.kernel
def _permeability(risk: ti.types.ndarray(ndim=3), solid: ti.types.ndarray(dtype=ti.u8, ndim=3),
                  out: ti.types.ndarray(ndim=3), real: ti.template(), has_risk: ti.template(), square: ti.template(),
                  kappa_solid: ti.f64, kappa_min: ti.f64, power: ti.f64):
    for I in ti.grouped(out):
        out[I] = _cell_kappa(risk, solid, I, real, has_risk, square, kappa_solid, kappa_min, power)


@ti.kernel
def _block_permeability(risk: ti.types.ndarray(ndim=3), solid: ti.types.ndarray(dtype=ti.u8, ndim=3),
                        out: ti.types.ndarray(ndim=3), f: ti.template(), real: ti.template(),
                        has_risk: ti.template(), square: ti.template(), kappa_solid: ti.f64, kappa_min: ti.f64,
                        power: ti.f64):
    log_solid = ti.log(ti.cast(kappa_solid, real))
    for B in ti.grouped(out):  # one thread per block: the mean of its cells' log kappa
        acc = ti.cast(0.0, real)
        for D in ti.static(ti.grouped(ti.ndrange(f[0], f[1], f[2]))):  # unrolled: factors are few
            I = B * ti.Vector(f) + D
            if solid[I] != 0:
                acc += log_solid
            elif ti.static(has_risk):
                if risk[I] > 0:  # free air without risk: log 1 = 0
                    acc += ti.log(_cell_kappa(risk, solid, I, real, has_risk, square, kappa_solid, kappa_min, power))
        out[B] = ti.exp(acc / ti.cast(f[0] * f[1] * f[2], real))


def permeability(risk: np.ndarray | None, solid: np.ndarray, kappa_solid: float = 1e-4,
                 kappa_min: float = 1e-3, power: float = 2.0, factors=(1, 1, 1)) -> np.ndarray:
    """Cell permeability (nx, ny, nz) in the runtime's float type.

    risk: float (nx, ny, nz) in [0, 1], or None for no risk (kappa 1 in free cells);
    solid: bool (nx, ny, nz), True in solid cells (obstacles already dilated by the clearance).
    factors: cells per block along each axis (each divides its axis): with any above 1 the result
    is (nx / fx, ny / fy, nz / fz), each block's geometric mean (the usual upscaling of a
    heterogeneous medium: a block half solid conducts ~1 % of a free one), in one pass.
    """
    runtime.ensure()
    solid = np.asarray(solid)
    if solid.ndim != 3 or solid.dtype != np.bool_:
        raise ValueError(f"solid: expected a bool array of 3 dimensions, got {solid.dtype} {solid.shape}")
    if not (0.0 < kappa_solid and 0.0 < kappa_min <= 1.0 and power > 0.0):
        raise ValueError(f"need kappa_solid > 0, 0 < kappa_min <= 1, power > 0; got "
                         f"{kappa_solid}, {kappa_min}, {power}")
    factors = tuple(int(f) for f in factors)
    if len(factors) != 3 or any(f < 1 or n % f for n, f in zip(solid.shape, factors)):
        raise ValueError(f"factors {factors}: expected 3 positive divisors of the shape {solid.shape}")
    blocks = factors != (1, 1, 1)
    out = np.empty(tuple(n // f for n, f in zip(solid.shape, factors)), runtime.np_real())
    solid8 = np.ascontiguousarray(solid).view(np.uint8)
    has_risk = risk is not None
    if has_risk:
        risk = np.ascontiguousarray(risk)
        if risk.shape != solid.shape or risk.dtype.kind != "f":
            raise ValueError(f"risk: expected a float array of shape {solid.shape}, got {risk.dtype} {risk.shape}")
        if risk.size and not (risk.min() >= 0.0 and risk.max() <= 1.0):  # NaN fails either (min and max keep it)
            raise ValueError("risk: expected finite values in [0, 1]")
    else:
        risk = np.zeros((1, 1, 1), out.dtype)
    if blocks:
        _block_permeability(risk, solid8, out, factors, runtime.real_dtype(), has_risk,
                            power == 2.0, kappa_solid, kappa_min, power)
    else:
        _permeability(risk, solid8, out, runtime.real_dtype(), has_risk, power == 2.0, kappa_solid, kappa_min, power)
    return out
