"""The compiled (numba) bilinear interpolation of :mod:`.interp` (imported only when it is used)."""
from __future__ import annotations

from .jit import numba


@numba.njit(cache=True, nogil=True, fastmath=False)
def _bilinear_numba(field, x, y, x0, y0, dx, dy, out):
    ny, nx = field.shape
    ix = 1.0 / dx
    iy = 1.0 / dy
    for p in range(x.shape[0]):
        fx = (x[p] - x0) * ix
        fy = (y[p] - y0) * iy
        fx = min(max(fx, 0.0), nx - 1.0)
        fy = min(max(fy, 0.0), ny - 1.0)
        i = min(int(fx), nx - 2)
        j = min(int(fy), ny - 2)
        tx = fx - i
        ty = fy - j
        out[p] = ((1 - tx) * (1 - ty) * field[j, i] + tx * (1 - ty) * field[j, i + 1]
                  + (1 - tx) * ty * field[j + 1, i] + tx * ty * field[j + 1, i + 1])
    return out
