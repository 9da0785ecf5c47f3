"""The compiled (numba) kernels of :mod:`.columns` (imported only when they are used)."""
from __future__ import annotations

from .jit import numba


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
