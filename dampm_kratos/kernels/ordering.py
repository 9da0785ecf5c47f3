"""Order particles by grid cell: a stable counting sort (compiled) and its numpy reference.

The linear P2G adds runs of consecutive particles of one cell in registers
(:func:`dampm_kratos.kernels.mpm_compiled.p2g_o1`), so the solver reorders each rank's particles by
cell every few steps. Cell ``(j, i) = (floor((y - y0)/dy), floor((x - x0)/dx))``, key ``j nx + i``.
"""
from __future__ import annotations

import math

import numpy as np

from .interp import numba


def cell_order_reference(pos, x0, y0, dx, dy, nx):
    """Permutation that sorts the particles by cell key, stable (equal keys keep their order).

    Parameters
    ----------
    pos : ndarray, shape (n, 2), finite
    x0, y0, dx, dy : float
        Grid origin and spacing [m].
    nx : int
        Nodes (or cells) per row of the key.

    Returns
    -------
    ndarray of int64, shape (n,)
    """
    ci = np.floor((pos[:, 0] - x0) / dx).astype(np.int64)
    cj = np.floor((pos[:, 1] - y0) / dy).astype(np.int64)
    return np.argsort(cj * nx + ci, kind="stable")


if numba is not None:
    @numba.njit(cache=True, nogil=True)
    def _cell_order(pos, x0, y0, dx, dy, nx):
        n = pos.shape[0]
        key = np.empty(n, dtype=np.int64)
        kmin = np.iinfo(np.int64).max
        kmax = np.iinfo(np.int64).min
        for p in range(n):
            k = int(math.floor((pos[p, 1] - y0) / dy)) * nx + int(math.floor((pos[p, 0] - x0) / dx))
            key[p] = k
            kmin = min(kmin, k)
            kmax = max(kmax, k)
        order = np.empty(n, dtype=np.int64)
        if n == 0:
            return order
        start = np.zeros(kmax - kmin + 2, dtype=np.int64)
        for p in range(n):
            start[key[p] - kmin + 1] += 1
        for c in range(1, len(start)):
            start[c] += start[c - 1]
        for p in range(n):
            c = key[p] - kmin
            order[start[c]] = p
            start[c] += 1
        return order


def cell_order(pos, x0, y0, dx, dy, nx):
    """Compiled :func:`cell_order_reference` (a counting sort over the range of keys present)."""
    if numba is None:
        return cell_order_reference(pos, x0, y0, dx, dy, nx)
    return _cell_order(pos, float(x0), float(y0), float(dx), float(dy), int(nx))
