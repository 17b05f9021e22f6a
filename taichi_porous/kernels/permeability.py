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


@ti.kernel
def _permeability(risk: ti.types.ndarray(ndim=3), solid: ti.types.ndarray(dtype=ti.u8, ndim=3),
                  out: ti.types.ndarray(ndim=3), real: ti.template(), has_risk: ti.template(), kappa_solid: ti.f64,
                  kappa_min: ti.f64, power: ti.f64):
    for I in ti.grouped(out):
        k = ti.f64(1.0)
        if ti.static(has_risk):
            k = kappa_min + (1.0 - kappa_min) * ti.pow(1.0 - ti.cast(risk[I], ti.f64), power)
        if solid[I] != 0:
            k = kappa_solid
        out[I] = ti.cast(k, real)


def permeability(risk: np.ndarray | None, solid: np.ndarray, kappa_solid: float = 1e-4,
                 kappa_min: float = 1e-3, power: float = 2.0) -> np.ndarray:
    """Cell permeability (nx, ny, nz) in the runtime's float type.

    risk: float (nx, ny, nz) in [0, 1], or None for no risk (kappa 1 in free cells);
    solid: bool (nx, ny, nz), True in solid cells (obstacles already dilated by the clearance).
    """
    runtime.ensure()
    solid = np.asarray(solid)
    if solid.ndim != 3 or solid.dtype != np.bool_:
        raise ValueError(f"solid: expected a bool array of 3 dimensions, got {solid.dtype} {solid.shape}")
    if not (0.0 < kappa_solid and 0.0 < kappa_min <= 1.0 and power > 0.0):
        raise ValueError(f"need kappa_solid > 0, 0 < kappa_min <= 1, power > 0; got "
                         f"{kappa_solid}, {kappa_min}, {power}")
    out = np.empty(solid.shape, runtime.np_real())
    solid8 = np.ascontiguousarray(solid).view(np.uint8)
    if risk is None:
        dummy = np.zeros((1, 1, 1), out.dtype)
        _permeability(dummy, solid8, out, runtime.real_dtype(), False, kappa_solid, kappa_min, power)
        return out
    risk = np.ascontiguousarray(risk)
    if risk.shape != solid.shape or risk.dtype.kind != "f":
        raise ValueError(f"risk: expected a float array of shape {solid.shape}, got {risk.dtype} {risk.shape}")
    if not (np.isfinite(risk).all() and risk.min() >= 0.0 and risk.max() <= 1.0):
        raise ValueError("risk: expected finite values in [0, 1]")
    _permeability(risk, solid8, out, runtime.real_dtype(), True, kappa_solid, kappa_min, power)
    return out
