"""Basal resistance laws at a grid node: model ids and the implicit speed update (pure scalar functions).

Shared by the numpy references (:mod:`dampm_kratos.kernels.mpm`) and the compiled kernels
(:mod:`dampm_kratos.kernels.mpm_compiled`), which compile :func:`resist` inline.
"""
from __future__ import annotations

import math

# rheology model ids (see dampm_kratos/dampm/rheology.py)
FRICTIONLESS, COULOMB, VOELLMY, BINGHAM, HERSCHEL_BULKLEY = 0, 1, 2, 3, 4
#: nodal thickness below which a node is treated as dry (no resistance terms divided by h) [m]
H_DRY = 1e-6


def resist(V, dt, a0, model, xi, eta, n_hb, rho, hn, g):
    """Speed after an implicit step of basal resistance from trial speed ``V`` (never below 0)."""
    R = V - dt * a0
    if R <= 0.0:
        return 0.0
    if model == VOELLMY:
        c = dt * g / (xi * hn)
        return 2.0 * R / (1.0 + math.sqrt(1.0 + 4.0 * c * R))
    if model == BINGHAM:
        return R / (1.0 + dt * 3.0 * eta / (rho * hn * hn))
    if model == HERSCHEL_BULKLEY:
        # V + dt * k ((2n+1) V / (n hn))^n / (rho hn) = R, Newton from V = R (monotone, concave for n<1)
        c = dt * eta * ((2.0 * n_hb + 1.0) / (n_hb * hn)) ** n_hb / (rho * hn)
        U = R
        for _ in range(30):
            fU = U + c * U ** n_hb - R
            dU = 1.0 + c * n_hb * U ** (n_hb - 1.0) if U > 0 else 1e30
            Un = U - fU / dU
            if Un <= 0.0:
                Un = 0.5 * U
            if abs(Un - U) <= 1e-14 * (1.0 + R):
                U = Un
                break
            U = Un
        return U
    return R
