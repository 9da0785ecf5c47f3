"""Bilinear interpolation of nodal fields at points: the linear (tent) basis of the solver's grid.

Two implementations with one signature: :func:`bilinear_reference` (plain numpy, the specification)
and a compiled one (numba, ``interp_compiled.py``); :func:`bilinear` picks the compiled one when the
process has loaded numba (:func:`use_compiled`). Points
outside the node hull are clamped to it (constant extrapolation over the outer half pixel).
"""
from __future__ import annotations

import numpy as np

import sys


def bilinear_reference(field, x, y, *, x0, y0, dx, dy, out=None):
    """Interpolate ``field`` at ``(x, y)`` with the bilinear basis.

    Parameters
    ----------
    field : ndarray, shape (ny, nx)
        Nodal values, node ``(j, i)`` at ``(x0 + i dx, y0 + j dy)``.
    x, y : ndarray, shape (n,), m
        Query points.
    x0, y0, dx, dy : float, m
        Grid origin (node (0, 0)) and spacing.
    out : ndarray, shape (n,), optional
        Output buffer.

    Returns
    -------
    ndarray, shape (n,)
    """
    ny, nx = field.shape
    fx = np.clip((np.asarray(x, float) - x0) / dx, 0.0, nx - 1.0)
    fy = np.clip((np.asarray(y, float) - y0) / dy, 0.0, ny - 1.0)
    i = np.minimum(fx.astype(np.int64), nx - 2)
    j = np.minimum(fy.astype(np.int64), ny - 2)
    tx = fx - i
    ty = fy - j
    res = ((1 - tx) * (1 - ty) * field[j, i] + tx * (1 - ty) * field[j, i + 1]
           + (1 - tx) * ty * field[j + 1, i] + tx * ty * field[j + 1, i + 1])
    if out is not None:
        out[...] = res
        return out
    return res


def use_compiled() -> bool:
    """Whether the kernels of Algorithm 1 and the interpolation take their compiled versions: when this
    process has loaded numba or the ahead-of-time kernels already (the solver and the converter load them
    when they are imported). A command that needs no compiled kernel of its own (``dampm particles``) takes
    the numpy versions: importing and initialising numba (about 0.6 s) costs more than they save at the
    sizes it meets."""
    if "numba" in sys.modules:
        return True
    aot = sys.modules.get(__package__ + ".aot")
    return aot is not None and aot.active()


def bilinear(field, x, y, *, x0, y0, dx, dy, out=None):
    """:func:`bilinear_reference`, compiled when :func:`use_compiled` (same signature and results to round-off)."""
    if not use_compiled():
        return bilinear_reference(field, x, y, x0=x0, y0=y0, dx=dx, dy=dy, out=out)
    from .aot import module
    _bilinear_numba = module("interp_compiled")._bilinear_numba
    # strided views (pos[:, 0]) are fine: numba compiles a specialisation for them, no copy is made
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if out is None:
        out = np.empty(x.shape[0])
    return _bilinear_numba(np.ascontiguousarray(field, dtype=np.float64), x, y, float(x0), float(y0),
                           float(dx), float(dy), out)
