"""Small synthetic 3D cases (tests, benchmarks, examples): a block of material points moving toward a
wall on a flat or inclined plane.

:func:`block_case` returns the points (a :class:`~dampm_kratos.particles.ParticleSet` of kind
``points3d``), the terrain (:meth:`Terrain.from_function`) and a straight wall across the flow
(:func:`~dampm_kratos.kratos.barrier.l_shape` is not needed: a one-segment line barrier).
"""
from __future__ import annotations

import math

import numpy as np

from ..io.terrain import Terrain
from ..particles.particleset import ParticleSet


def block_case(*, n=(8, 8, 4), spacing=0.25, speed=3.0, slope_deg=0.0, density=1000.0, dtm_cell=1.0,
               dtm_size=(40, 20), block_x=4.0, wall_x=10.0, wall_height=3.0, wall_thickness=1.0, wall_length=None,
               x0=500000.0, y0=5000000.0, z0=1000.0, crs="EPSG:32632", material=0):
    """A block of ``n = (nx, ny, nz)`` points of ``spacing`` on a plane dipping ``slope_deg`` toward +x.

    The block's upstream face is at ``block_x`` m from the DTM's west edge, it is centred across the
    DTM, and it moves at ``speed`` m/s along +x (parallel to the plane). The wall is a line across the
    DTM at ``wall_x``, ``wall_length`` long (default: the DTM's width less 1 m), centred.

    Returns
    -------
    points : ParticleSet (points3d), map coordinates
    terrain : Terrain
    wall : Barrier
    """
    import shapely
    from .barrier import Barrier, BarrierPart
    a = math.radians(slope_deg)
    W, H = dtm_size
    terrain = Terrain.from_function(lambda X, Y: z0 - (X - x0) * math.tan(a) + 0.0 * Y,
                                    nx=int(W / dtm_cell), ny=int(H / dtm_cell), dx=dtm_cell,
                                    x0=x0 + 0.5 * dtm_cell, y0=y0 + 0.5 * dtm_cell, crs=crs)
    nx, ny, nz = n
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    x = x0 + block_x + (i.ravel() + 0.5) * spacing
    y = y0 + 0.5 * H + (j.ravel() - 0.5 * (ny - 1)) * spacing
    zt = z0 - (x - x0) * math.tan(a)
    z = zt + (k.ravel() + 0.5) * spacing
    m = len(x)
    vol = np.full(m, spacing ** 3)
    vel = np.zeros((m, 3))
    vel[:, 0] = speed * math.cos(a)
    vel[:, 2] = -speed * math.sin(a)
    parts = ParticleSet("points3d", {
        "id": np.arange(m, dtype=np.int64), "position": np.column_stack([x, y, z]), "volume": vol,
        "mass": density * vol, "velocity": vel, "material": np.full(m, material, np.int32),
        "column": (i.ravel() * ny + j.ravel()).astype(np.int64)})
    parts.attrs["crs"] = terrain.crs.to_wkt()
    L = H - 1.0 if wall_length is None else wall_length
    line = shapely.LineString([(x0 + wall_x, y0 + 0.5 * (H - L)), (x0 + wall_x, y0 + 0.5 * (H + L))])
    wall = Barrier([BarrierPart(line, wall_height, wall_thickness)], "synthetic wall", "file", terrain.crs,
                   {"x": wall_x, "height": wall_height, "thickness": wall_thickness})
    return parts, terrain, wall
