"""Kernels that fill the state of depth-averaged columns (Algorithm 1), as pure functions of arrays.

Each compiled kernel has a numpy reference with the same signature (``*_reference``), which the
tests compare against. Kernels write into preallocated output arrays so that a 4·10^6-particle set is
filled in one pass per kernel without temporaries.
"""
from __future__ import annotations

import numpy as np

from .interp import numba

GRAVITY = 9.81  #: standard gravity used by the generator and the solver [m/s²]


def lattice_positions_reference(mask, xmin, ymax, s, out):
    """Centres of the cells of a lattice mask, in row-major order.

    Parameters
    ----------
    mask : ndarray of uint8, shape (rows, cols)
        Cells to emit; row 0 is the northernmost (raster order).
    xmin, ymax : float, m
        West and north edges of the lattice.
    s : float, m
        Cell size.
    out : ndarray, shape (n, 2)
        Output, ``n = mask.sum()``.
    """
    r, c = np.nonzero(mask)
    out[:, 0] = xmin + (c + 0.5) * s
    out[:, 1] = ymax - (r + 0.5) * s
    return out


def lattice_columns_reference(mask, xmin, ymax, s, field, gx0, gy0, gdx, gdy, interpolate, pos, area, height):
    """Positions, areas ``s²`` and (optionally) bilinear heights of the interior cells of a lattice.

    Parameters
    ----------
    mask : ndarray of uint8, shape (rows, cols)
        Interior cells (row 0 at the north).
    xmin, ymax, s : float, m
        Lattice west and north edges and cell size.
    field : ndarray, shape (ny, nx), m
        Nodal thickness on the release grid ``(gx0 + i gdx, gy0 + j gdy)``.
    interpolate : bool
        Fill ``height`` by bilinear interpolation of ``field``; else leave it untouched.
    pos, area, height : ndarray, shapes (n, 2), (n,), (n,)
        Outputs, ``n = mask.sum()``, in row-major cell order.
    """
    from .interp import bilinear_reference
    lattice_positions_reference(mask, xmin, ymax, s, pos)
    area[:] = s * s
    if interpolate:
        bilinear_reference(field, pos[:, 0], pos[:, 1], x0=gx0, y0=gy0, dx=gdx, dy=gdy, out=height)


def column_state_reference(height, area, density, k_earth, g, mass, volume, stress, ids, id0, material, material_id):
    """Mass, volume, initial depth-integrated stress, ids and material of columns.

    ``volume = h A``, ``mass = rho h A``, ``sigma_xx = sigma_yy = -1/2 K rho g h^2`` [N/m] (lithostatic,
    depth-integrated; compression negative), ``sigma_xy = 0``, ``id = id0 + index``.
    """
    volume[:] = height * area
    mass[:] = density * volume
    stress[:, 0] = -0.5 * k_earth * density * g * height * height
    stress[:, 1] = stress[:, 0]
    stress[:, 2] = 0.0
    ids[:] = id0 + np.arange(len(ids))
    material[:] = material_id


if numba is not None:
    @numba.njit(cache=True, nogil=True)
    def _lattice_columns(mask, xmin, ymax, s, field, gx0, gy0, gdx, gdy, interpolate, pos, area, height):
        rows, cols = mask.shape
        ny, nx = field.shape
        ix = 1.0 / gdx
        iy = 1.0 / gdy
        a = s * s
        p = 0
        for r in range(rows):
            y = ymax - (r + 0.5) * s
            fy = min(max((y - gy0) * iy, 0.0), ny - 1.0)
            j = min(int(fy), ny - 2)
            ty = fy - j
            for c in range(cols):
                if mask[r, c]:
                    x = xmin + (c + 0.5) * s
                    pos[p, 0] = x
                    pos[p, 1] = y
                    area[p] = a
                    if interpolate:
                        fx = min(max((x - gx0) * ix, 0.0), nx - 1.0)
                        i = min(int(fx), nx - 2)
                        tx = fx - i
                        height[p] = ((1 - tx) * (1 - ty) * field[j, i] + tx * (1 - ty) * field[j, i + 1]
                                     + (1 - tx) * ty * field[j + 1, i] + tx * ty * field[j + 1, i + 1])
                    p += 1

    @numba.njit(cache=True, nogil=True)
    def _column_state(height, area, density, k_earth, g, mass, volume, stress, ids, id0, material, material_id):
        c = -0.5 * k_earth * density * g
        for p in range(height.shape[0]):
            h = height[p]
            v = h * area[p]
            volume[p] = v
            mass[p] = density * v
            sxx = c * h * h
            stress[p, 0] = sxx
            stress[p, 1] = sxx
            stress[p, 2] = 0.0
            ids[p] = id0 + p
            material[p] = material_id


def lattice_columns(mask, xmin, ymax, s, field, gx0, gy0, gdx, gdy, interpolate, pos, area, height):
    """Compiled :func:`lattice_columns_reference` (one pass over the lattice)."""
    if numba is None:
        return lattice_columns_reference(mask, xmin, ymax, s, field, gx0, gy0, gdx, gdy, interpolate, pos, area, height)
    _lattice_columns(np.ascontiguousarray(mask), float(xmin), float(ymax), float(s),
                     np.ascontiguousarray(field, dtype=np.float64), float(gx0), float(gy0), float(gdx), float(gdy),
                     bool(interpolate), pos, area, height)


def column_state(height, area, density, k_earth, g, mass, volume, stress, ids, id0=0, material=None, material_id=0):
    """Compiled :func:`column_state_reference` (one pass)."""
    if numba is None:
        return column_state_reference(height, area, density, k_earth, g, mass, volume, stress, ids, id0, material,
                                      material_id)
    _column_state(height, area, float(density), float(k_earth), float(g), mass, volume, stress, ids, int(id0),
                  material, int(material_id))
