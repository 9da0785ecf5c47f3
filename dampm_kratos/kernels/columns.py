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


def column_state_reference(height, area, density, k_earth, g, mass, volume, stress):
    """Mass, volume and initial depth-integrated stress of columns from their height and area.

    ``volume = h A``, ``mass = rho h A``, ``sigma_xx = sigma_yy = -1/2 K rho g h^2`` [N/m] (lithostatic,
    depth-integrated; compression negative), ``sigma_xy = 0``.
    """
    volume[:] = height * area
    mass[:] = density * volume
    stress[:, 0] = -0.5 * k_earth * density * g * height * height
    stress[:, 1] = stress[:, 0]
    stress[:, 2] = 0.0


if numba is not None:
    @numba.njit(cache=True, nogil=True)
    def _lattice_positions(mask, xmin, ymax, s, out):
        rows, cols = mask.shape
        p = 0
        for r in range(rows):
            y = ymax - (r + 0.5) * s
            for c in range(cols):
                if mask[r, c]:
                    out[p, 0] = xmin + (c + 0.5) * s
                    out[p, 1] = y
                    p += 1
        return out

    @numba.njit(cache=True, nogil=True)
    def _column_state(height, area, density, k_earth, g, mass, volume, stress):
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


def lattice_positions(mask, xmin, ymax, s, out):
    """Compiled :func:`lattice_positions_reference`."""
    if numba is None:
        return lattice_positions_reference(mask, xmin, ymax, s, out)
    return _lattice_positions(np.ascontiguousarray(mask), float(xmin), float(ymax), float(s), out)


def column_state(height, area, density, k_earth, g, mass, volume, stress):
    """Compiled :func:`column_state_reference`."""
    if numba is None:
        return column_state_reference(height, area, density, k_earth, g, mass, volume, stress)
    _column_state(height, area, float(density), float(k_earth), float(g), mass, volume, stress)
