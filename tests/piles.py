"""A spreading pile of columns on a slope with a bump: the small solver state that several tests step."""
from __future__ import annotations

import numpy as np

from dampm_kratos.dampm.rheology import Physics
from dampm_kratos.dampm.solver import Solver
from dampm_kratos.io.terrain import Terrain
from dampm_kratos.kernels import interp, mpm
from dampm_kratos.particles.particleset import ParticleSet


def spreading_pile(order, thickness=mpm.THICKNESS_GRID, *, perturb=False):
    """A Voellmy pile of 24 x 24 columns on a 120 x 80-node slope, curvature friction on, split length one cell.

    ``perturb``: thicknesses varied by 1 % of the terrain's bilinear height at each column (so that the
    compiled interpolation is part of the state)."""
    ter = Terrain.from_function(lambda x, y: -0.5 * x + 3.0 * np.exp(-((x - 60) ** 2 + (y - 40) ** 2) / 200.0),
                                nx=120, ny=80, dx=1.0)
    X, Y = np.meshgrid(np.arange(14.0, 26.0, 0.5), np.arange(34.0, 46.0, 0.5))
    pos = np.column_stack([X.ravel(), Y.ravel()])
    r2 = (pos[:, 0] - 20.0) ** 2 + (pos[:, 1] - 40.0) ** 2
    h = np.maximum(2.0 * (1.0 - r2 / 36.0), 0.05)
    if perturb:
        h *= 1.0 + 0.01 * interp.bilinear(ter.z, pos[:, 0], pos[:, 1], x0=ter.x0, y0=ter.y0, dx=ter.dx, dy=ter.dy)
    area = np.full(len(pos), 0.25)
    parts = ParticleSet("columns", {"position": pos, "area": area, "thickness": h, "volume": h * area,
                                    "mass": 1000.0 * h * area, "id": np.arange(len(pos))})
    return Solver(ter, parts, Physics(order=order, model=mpm.VOELLMY, mu=0.2, xi=500.0, k_earth=1.0,
                                      curvature_friction=True, thickness=thickness, split_length=1.0))
