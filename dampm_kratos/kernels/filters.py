"""Raster filters of the terrain and release grids, numpy only: a Gaussian smoothing and the nearest-valid-node
index of every node (exact Euclidean, anisotropic cells).

They replace ``scipy.ndimage.gaussian_filter`` and ``distance_transform_edt(..., return_indices=True)``,
whose package import (scipy's array-API layer and ``numpy.f2py`` with it) cost ~0.1 s of every short run
(benchmarks/RESULTS.md, "Whole processes"). :func:`gaussian_smooth` sums in scipy's order and gives its
values bit for bit (``mode='reflect'``, tested); :func:`nearest_valid_index` gives an exactly nearest node
(the distances equal scipy's, tested), with its own tie rule where two valid nodes are equally near.

Both have a compiled twin (``filters_compiled.py``, the same arithmetic in the same order: the same values
bit for bit, tested), taken when the process runs compiled kernels already (:func:`.interp.use_compiled`:
``dampm run``, the converter); ``dampm particles`` keeps the numpy paths rather than load numba for them.
Cost of the nearest index (this 2-core VM): avaAlr's 915 x 417 nodes 0.05-0.06 s in numpy, ~5 ms compiled
(scipy 0.02 s after its 0.23 s import); a 3000 x 3000 grid with a nodata border 0.75-1.5 s in numpy (scipy
0.36 s).
"""
from __future__ import annotations

import numpy as np


def _compiled():
    """The compiled filters (:mod:`.filters_compiled`, through the ahead-of-time build where there is one),
    or None where this process runs no compiled kernels (:func:`.interp.use_compiled`)."""
    from .interp import use_compiled
    if not use_compiled():
        return None
    from .aot import module
    return module("filters_compiled")


def gaussian_kernel(sigma: float, truncate: float) -> np.ndarray:
    """Normalised weights ``w[0..r]`` of a Gaussian of standard deviation ``sigma`` [cells] cut at
    ``r = int(truncate sigma + 0.5)`` cells (the half of a symmetric kernel, as scipy.ndimage builds it)."""
    r = int(truncate * float(sigma) + 0.5)
    x = np.arange(-r, r + 1)
    phi = np.exp(-0.5 / (float(sigma) * float(sigma)) * x ** 2)
    phi = phi / phi.sum()
    return phi[r:]


def gaussian_smooth(a: np.ndarray, sigma, truncate: float = 3.0) -> np.ndarray:
    """``a`` smoothed by a separable Gaussian of standard deviation ``sigma`` [cells] per axis (a number or
    one per axis), reflected at the edges (``d c b a | a b c d | d c b a``), cut at ``truncate`` standard
    deviations; axes of ``sigma <= 1e-15`` are left as they are. Returns a new float64 array of ``a``'s shape.

    Axis by axis in order, each output value as ``w0 x_i + Σ_{j = r..1} w_j (x_{i-j} + x_{i+j})``: scipy's
    ``ndimage.correlate1d`` order for a symmetric kernel, so the values equal ``gaussian_filter(a, sigma,
    mode='reflect', truncate=truncate)`` bit for bit (tests/test_kernels.py)."""
    out = np.array(a, dtype=np.float64, copy=True)
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (out.ndim,))
    fast = _compiled() if out.ndim == 2 else None
    for axis, s in enumerate(sig):
        if s <= 1e-15:
            continue
        w = gaussian_kernel(s, truncate)
        r = len(w) - 1
        if r == 0:
            continue
        if fast is not None:
            out = fast.smooth_axis(out, np.ascontiguousarray(w, dtype=np.float64), axis, np.empty_like(out))
            continue
        n = out.shape[axis]
        moved = np.moveaxis(out, axis, 0)
        pad = [(r, r)] + [(0, 0)] * (out.ndim - 1)
        ext = np.pad(moved, pad, mode="symmetric")
        acc = moved * w[0]
        for j in range(r, 0, -1):
            acc += (ext[r - j:r - j + n] + ext[r + j:r + j + n]) * w[j]
        out = np.ascontiguousarray(np.moveaxis(acc, 0, axis))
    return out


def _nearest_along_rows(valid: np.ndarray):
    """For each node, the row of the nearest valid node in its column and its distance in rows (``inf``
    where the column holds none); equally near above and below: the lower row index."""
    ny = valid.shape[0]
    rows = np.arange(ny, dtype=np.int32)[:, None]
    far = np.int32(2 * ny + 1)                       # farther than any node of the column
    before = np.where(valid, rows, -far)
    np.maximum.accumulate(before, axis=0, out=before)
    after = np.where(valid[::-1], rows[::-1], 2 * far)
    np.minimum.accumulate(after, axis=0, out=after)
    after = after[::-1]
    db = rows - before
    da = after - rows
    take_after = da < db
    near = np.where(take_after, after, before)
    dist = np.minimum(da, db).astype(np.float64)
    dist[dist > ny] = np.inf
    return near, dist


def _lower_envelope(F, s2):
    """For every row ``j`` and column ``i``: the column ``c`` minimising ``s2 (i - c)² + F[j, c]`` (``F`` finite in
    the same columns of every row, at least one) — the lower envelope of parabolas of Felzenszwalb and
    Huttenlocher (2012), built over the columns one at a time for all rows at once (flat indices: the
    stack of row ``j`` is ``V.flat[j * m : j * m + m]``)."""
    ny, nx = F.shape
    cols = np.flatnonzero(np.isfinite(F[0]))
    m = len(cols)
    base = np.arange(ny, dtype=np.int64) * m          # row starts in the stacks
    fbase = np.arange(ny, dtype=np.int64) * nx        # row starts in F
    Ff = F.ravel()
    V = np.empty(ny * m, dtype=np.int64)              # the stacks of parabolas (their columns)
    Z = np.empty(ny * m)                              # where each one starts to be the lowest
    top = base.copy()                                 # flat index of each stack's top
    V[top] = cols[0]
    Z[top] = -np.inf
    Fp = np.empty(ny * m)                             # F + s2 c² of each parabola, kept beside the stack
    Fp[top] = Ff[fbase + cols[0]] + s2 * float(cols[0]) ** 2
    for q in cols[1:]:
        q = int(q)
        fq = Ff[fbase + q] + s2 * q * q
        while True:
            p = V[top]
            s = (fq - Fp[top]) / (2.0 * s2 * (q - p))
            pop = (s <= Z[top]) & (top > base)
            if not pop.any():
                break
            top[pop] -= 1
        top += 1
        V[top] = q
        Z[top] = s
        Fp[top] = fq
    best = np.empty((ny, nx), dtype=np.int64)
    at = base.copy()
    for i in range(nx):
        while True:
            adv = np.flatnonzero(at < top)
            adv = adv[Z[at[adv] + 1] < i]
            if not len(adv):
                break
            at[adv] += 1
        best[:, i] = V[at]
    return best


def nearest_valid_index(valid: np.ndarray, sampling=(1.0, 1.0)):
    """Row and column indices of the nearest valid node of every node of a 2D grid (itself where valid).

    Parameters
    ----------
    valid : (ny, nx) bool
        The nodes that hold data; at least one.
    sampling : (dy, dx)
        Node spacing along the rows and the columns [m] (distances are ``sqrt((dy Δj)² + (dx Δi)²)``).

    Returns
    -------
    (rows, cols) : two (ny, nx) int64 arrays
        ``field[rows, cols]`` fills every node with its nearest valid node's value.

    Exact and separable: along the longer axis each node's nearest valid node in its own line (two running
    extrema), then across the lines the lower envelope of parabolas (:func:`_lower_envelope`). Where several
    valid nodes are equally near, one of them, the same on every run (scipy's ``distance_transform_edt`` may
    choose another; the distances are the same, tests/test_kernels.py).
    """
    valid = np.asarray(valid, dtype=bool)
    if valid.ndim != 2:
        raise ValueError("nearest_valid_index: a 2D grid")
    if not valid.any():
        raise ValueError("nearest_valid_index: no valid node")
    sy, sx = (float(v) for v in sampling)
    flip = valid.shape[0] < valid.shape[1]          # run the sequential sweep over the shorter axis
    if flip:
        valid, sy, sx = valid.T, sx, sy
    fast = _compiled()
    if fast is not None:
        valid = np.ascontiguousarray(valid)
        near_row = np.empty(valid.shape, np.int32)
        g = np.empty(valid.shape)
        fast.nearest_along_rows(valid, near_row, g)
    else:
        near_row, g = _nearest_along_rows(valid)
    F = (sy * g) ** 2                              # inf in the lines (columns) without a valid node
    if fast is not None:
        col = np.empty(valid.shape, np.int64)
        row = np.empty(valid.shape, np.int64)
        fast.lower_envelope(F, sx * sx, col, near_row, row)
    else:
        col = _lower_envelope(F, sx * sx)
        row = np.take_along_axis(near_row, col, axis=1).astype(np.int64)
    if flip:
        return np.ascontiguousarray(col.T), np.ascontiguousarray(row.T)
    return row, col
