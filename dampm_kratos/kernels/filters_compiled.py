"""Compiled (numba) versions of the raster filters of :mod:`.filters`, imported only when they are used.

The same arithmetic in the same order as the numpy versions, so the same results bit for bit (no fast-math:
no reassociation, no contraction into fused multiply-adds; tests/test_kernels.py): the Gaussian's per-axis
sums ``w0 x_i + Σ_{j = r..1} w_j (x_{i-j} + x_{i+j})`` with ``'symmetric'`` reflection at the edges, and the
nearest-valid-node index's two sweeps along the lines and lower envelope of parabolas across them, with the
numpy version's tie rules. Why compiled: on avaAlr's 915 x 417 nodes the numpy versions cost 0.05-0.08 s
(the nearest index) and 0.02 s (one smoothing) of a short run's start; these take milliseconds.
"""
from __future__ import annotations

import math

import numpy as np

from .jit import numba

_exact = numba.njit(cache=True, nogil=True)


@numba.njit(cache=True, nogil=True, inline="always")
def _reflect(k, n):
    """Index ``k`` of a line of ``n`` values extended by ``'symmetric'`` reflection (``d c b a | a b c d | d c b a``,
    repeated: period ``2 n``), as ``numpy.pad(..., mode='symmetric')`` extends it."""
    k = k % (2 * n)
    return k if k < n else 2 * n - 1 - k


@_exact
def smooth_axis(a, w, axis, out):
    """``out`` = ``a`` (2D, float64) correlated along ``axis`` (0: down the columns, 1: along the rows) with the
    symmetric kernel of half ``w[0..r]``, reflected at the edges: each value ``w[0] x_i`` plus, for ``j = r``
    down to 1, ``(x_{i-j} + x_{i+j}) w[j]`` (:func:`.filters.gaussian_smooth`'s order)."""
    ny, nx = a.shape
    r = w.shape[0] - 1
    w0 = w[0]
    if axis == 0:
        for i in range(ny):
            for k in range(nx):
                out[i, k] = a[i, k] * w0
            for j in range(r, 0, -1):
                lo = _reflect(i - j, ny)
                hi = _reflect(i + j, ny)
                wj = w[j]
                for k in range(nx):
                    out[i, k] = out[i, k] + (a[lo, k] + a[hi, k]) * wj
    else:
        ext = np.empty(nx + 2 * r)          # one row extended by the reflection, so that the taps are slices
        for i in range(ny):
            for k in range(nx + 2 * r):
                ext[k] = a[i, _reflect(k - r, nx)]
            for k in range(nx):
                out[i, k] = ext[k + r] * w0
            for j in range(r, 0, -1):
                wj = w[j]
                for k in range(nx):
                    out[i, k] = out[i, k] + (ext[k + r - j] + ext[k + r + j]) * wj
    return out


@_exact
def nearest_along_rows(valid, near, dist):
    """Per column of ``valid`` (ny, nx): the row of each node's nearest valid node in its column (equally near
    above and below: the lower row index) into ``near`` and its distance in rows into ``dist`` (``inf`` where
    the column holds none) — :func:`.filters._nearest_along_rows`."""
    ny, nx = valid.shape
    far = 2 * ny + 1
    before = np.full(nx, -far, np.int64)         # per column: the last valid row above (row-major sweeps)
    for r in range(ny):
        for i in range(nx):
            if valid[r, i]:
                before[i] = r
            near[r, i] = before[i]
    after = np.full(nx, 2 * far, np.int64)       # per column: the first valid row below
    for r in range(ny - 1, -1, -1):
        for i in range(nx):
            if valid[r, i]:
                after[i] = r
            db = r - near[r, i]
            da = after[i] - r
            if da < db:
                near[r, i] = after[i]
            d = min(da, db)
            dist[r, i] = np.inf if d > ny else float(d)


@_exact
def lower_envelope(F, s2, best, near, rows):
    """For every row ``j`` and column ``i`` of ``F`` (ny, nx; finite in the same columns of every row, at least
    one): the column ``c`` minimising ``s2 (i - c)² + F[j, c]`` into ``best`` — the lower envelope of
    parabolas of Felzenszwalb and Huttenlocher (2012), row by row, with :func:`.filters._lower_envelope`'s
    arithmetic and tie rules — and ``near[j, c]`` into ``rows[j, i]`` (the row of the nearest valid node,
    with ``near`` from :func:`nearest_along_rows`)."""
    ny, nx = F.shape
    m = 0
    for c in range(nx):
        if math.isfinite(F[0, c]):
            m += 1
    cols = np.empty(m, np.int64)
    m = 0
    for c in range(nx):
        if math.isfinite(F[0, c]):
            cols[m] = c
            m += 1
    V = np.empty(m, np.int64)
    Z = np.empty(m)
    Fp = np.empty(m)
    c0 = cols[0]
    for j in range(ny):
        top = 0
        V[0] = c0
        Z[0] = -np.inf
        Fp[0] = F[j, c0] + s2 * float(c0) ** 2
        for t in range(1, m):
            q = cols[t]
            fq = F[j, q] + s2 * q * q
            while True:
                s = (fq - Fp[top]) / (2.0 * s2 * (q - V[top]))
                if s <= Z[top] and top > 0:
                    top -= 1
                else:
                    break
            top += 1
            V[top] = q
            Z[top] = s
            Fp[top] = fq
        at = 0
        for i in range(nx):
            while at < top and Z[at + 1] < i:
                at += 1
            best[j, i] = V[at]
            rows[j, i] = near[j, V[at]]
