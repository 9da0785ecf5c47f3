"""Kernels that fill the state of depth-averaged columns (Algorithm 1), as pure functions of arrays.

Each compiled kernel has a numpy reference with the same signature (``*_reference``), which the
tests compare against. Kernels write into preallocated output arrays so that a 4·10^6-particle set is
filled in one pass per kernel without temporaries.
"""
from __future__ import annotations

import numpy as np

from .interp import use_compiled

GRAVITY = 9.81  #: standard gravity used by the generator and the solver [m/s²]
#: fewer columns (lattice cells) than this are filled by the numpy paths even where numba is loaded: they are
#: the compiled kernels bit for bit, and loading a kernel from the cache (~15 ms) costs more than they do there
COMPILED_MIN = 1 << 20


def _compiled(n: int) -> bool:
    return use_compiled() and n >= COMPILED_MIN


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


#: lattice cells per block of :func:`lattice_columns_numpy`: its temporaries (0.5 MiB each) stay in the cache
#: (blocks of 256 rows of 2000 cells took 4 times as long, 0.29 s against 0.07 s at 4·10⁶ cells)
BLOCK_CELLS = 1 << 16


def lattice_columns_numpy(mask, xmin, ymax, s, field, gx0, gy0, gdx, gdy, interpolate, pos, area, height,
                          block_rows=None):
    """:func:`lattice_columns_reference` for processes without numba: the lattice is separable, so the
    bilinear weights are taken per row and per column and combined in blocks of ``block_rows`` rows (memory
    bounded by the block; default: :data:`BLOCK_CELLS` cells); the same floating-point operations, in the
    same order, as the compiled kernel.

    A block whose cells are mostly inside Ψ is computed densely (every cell of its rows, by broadcasting
    the row and column factors, then the cells of the mask kept), a sparse block at its cells only."""
    rows, cols = mask.shape
    if block_rows is None:
        block_rows = max(1, BLOCK_CELLS // max(cols, 1))
    ny, nx = field.shape
    ix, iy = 1.0 / gdx, 1.0 / gdy
    field = np.ascontiguousarray(field, dtype=np.float64)
    x = xmin + (np.arange(cols) + 0.5) * s
    fx = np.minimum(np.maximum((x - gx0) * ix, 0.0), nx - 1.0)
    i = np.minimum(fx.astype(np.int64), nx - 2)
    tx = fx - i
    area[:] = s * s
    p = 0
    for r0 in range(0, rows, block_rows):
        r1 = min(rows, r0 + block_rows)
        m = np.asarray(mask[r0:r1], dtype=bool)
        k = int(np.count_nonzero(m))
        if not k:
            continue
        y = ymax - (np.arange(r0, r1) + 0.5) * s
        out = slice(p, p + k)
        if interpolate:
            fy = np.minimum(np.maximum((y - gy0) * iy, 0.0), ny - 1.0)
            j = np.minimum(fy.astype(np.int64), ny - 2)
            ty = fy - j
        if 2 * k >= m.size:             # dense: the block's rows whole, then the mask's cells
            full = k == m.size
            if full and pos.flags.c_contiguous:     # a view of the block's rows (reshape copies otherwise)
                blk = pos[out].reshape(r1 - r0, cols, 2)
                blk[:, :, 0] = x[None, :]
                blk[:, :, 1] = y[:, None]
            else:
                pos[out, 0] = np.broadcast_to(x[None, :], m.shape)[m]
                pos[out, 1] = np.broadcast_to(y[:, None], m.shape)[m]
            if interpolate:
                t, u = tx[None, :], ty[:, None]
                f0, f1 = field[j], field[j + 1]          # the rows j and j + 1 of each lattice row
                h = ((1 - t) * (1 - u) * f0[:, i] + t * (1 - u) * f0[:, i + 1]
                     + (1 - t) * u * f1[:, i] + t * u * f1[:, i + 1])
                height[out] = h.ravel() if full else h[m]
        else:
            rr, cc = np.nonzero(m)
            pos[out, 0] = x[cc]
            pos[out, 1] = y[rr]
            if interpolate:
                jr, ic, t, u = j[rr], i[cc], tx[cc], ty[rr]
                height[out] = ((1 - t) * (1 - u) * field[jr, ic] + t * (1 - u) * field[jr, ic + 1]
                               + (1 - t) * u * field[jr + 1, ic] + t * u * field[jr + 1, ic + 1])
        p += k


def lattice_columns(mask, xmin, ymax, s, field, gx0, gy0, gdx, gdy, interpolate, pos, area, height):
    """:func:`lattice_columns_reference` in one pass over the lattice: compiled when
    :func:`~dampm_kratos.kernels.interp.use_compiled` and the lattice has at least :data:`COMPILED_MIN` cells,
    else :func:`lattice_columns_numpy` (the same numbers)."""
    if not _compiled(np.size(mask)):
        return lattice_columns_numpy(mask, xmin, ymax, s, field, gx0, gy0, gdx, gdy, interpolate, pos, area, height)
    from .aot import module
    _lattice_columns = module("columns_compiled")._lattice_columns
    _lattice_columns(np.ascontiguousarray(mask), float(xmin), float(ymax), float(s),
                     np.ascontiguousarray(field, dtype=np.float64), float(gx0), float(gy0), float(gdx), float(gdy),
                     bool(interpolate), pos, area, height)


def column_state_numpy(height, area, density, k_earth, g, mass, volume, stress, ids, id0, material, material_id):
    """:func:`column_state_reference` for processes without numba: the same operations in the same order, in
    blocks of :data:`BLOCK_CELLS` columns through one reused buffer (no temporaries of the full length)."""
    n = len(height)
    c = -0.5 * k_earth * density * g
    buf = np.empty(min(n, BLOCK_CELLS))
    for b0 in range(0, n, BLOCK_CELLS):
        b1 = min(n, b0 + BLOCK_CELLS)
        h, t = height[b0:b1], buf[:b1 - b0]
        np.multiply(h, area[b0:b1], out=volume[b0:b1])
        np.multiply(density, volume[b0:b1], out=mass[b0:b1])
        np.multiply(c, h, out=t)
        t *= h
        stress[b0:b1, 0] = t
        stress[b0:b1, 1] = t
        stress[b0:b1, 2] = 0.0
        ids[b0:b1] = np.arange(id0 + b0, id0 + b1)
    material[:] = material_id


def column_state(height, area, density, k_earth, g, mass, volume, stress, ids, id0=0, material=None, material_id=0):
    """:func:`column_state_reference`, compiled (one pass) when :func:`~dampm_kratos.kernels.interp.use_compiled`
    and there are at least :data:`COMPILED_MIN` columns, else :func:`column_state_numpy` (the same numbers)."""
    if not _compiled(len(height)):
        return column_state_numpy(height, area, density, k_earth, g, mass, volume, stress, ids, id0, material,
                                  material_id)
    from .aot import module
    _column_state = module("columns_compiled")._column_state
    _column_state(height, area, float(density), float(k_earth), float(g), mass, volume, stress, ids, int(id0),
                  material, int(material_id))
