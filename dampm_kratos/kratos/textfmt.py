"""Fast, deterministic text formatting of number tables for .mdpa files.

A deck of 10⁶ particles has 8·10⁶ body nodes; ``np.savetxt`` would take about a minute for them. The
kernels here write rows of ``id v1 v2 ...`` straight into a byte buffer, in fixed-point notation with a
fixed number of decimals (no exponent, no padding, ``-`` only for non-zero values), so that the same
numbers always give the same bytes. :func:`format_float_rows_reference` is the plain-Python specification
that the tests compare against.
"""
from __future__ import annotations

import numpy as np

try:  # pragma: no cover - exercised whenever numba is installed
    import numba
except ImportError:  # pragma: no cover
    numba = None

#: largest |value| * 10**decimals that fits the int64 fixed-point conversion
_LIMIT = 9.0e18


def _fixed(v: float, decimals: int) -> str:
    """One value as the kernels write it: round half away from zero, no '-0'."""
    q = int(np.floor(abs(v) * 10.0 ** decimals + 0.5))
    if decimals:
        s = f"{q // 10 ** decimals}.{q % 10 ** decimals:0{decimals}d}"
    else:
        s = str(q)
    return ("-" if v < 0 and q else "") + s


def format_float_rows_reference(ids, values, decimals: int) -> bytes:
    """Rows ``'<id> <v1> <v2> ...\\n'`` (plain Python; the specification of :func:`format_float_rows`)."""
    out = []
    for i, row in zip(np.asarray(ids), np.atleast_2d(np.asarray(values, float))):
        out.append(" ".join([str(int(i))] + [_fixed(v, decimals) for v in row]) + "\n")
    return "".join(out).encode()


def format_int_rows_reference(table) -> bytes:
    """Rows of integers separated by one space (plain Python)."""
    return "".join(" ".join(str(int(v)) for v in row) + "\n" for row in np.asarray(table)).encode()


if numba is not None:
    _PAIRS = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode(), np.uint8).copy()

    @numba.njit(cache=True, nogil=True, inline="always")
    def _put_uint(buf, pos, q, tmp, pairs):
        # write q >= 0 at buf[pos:], two digits per division; return the new position
        n = 0
        while q >= 100:
            r = q % 100
            q //= 100
            tmp[n] = pairs[2 * r + 1]
            tmp[n + 1] = pairs[2 * r]
            n += 2
        if q >= 10:
            tmp[n] = pairs[2 * q + 1]
            tmp[n + 1] = pairs[2 * q]
            n += 2
        else:
            tmp[n] = 48 + q
            n += 1
        for w in range(n):
            buf[pos + w] = tmp[n - 1 - w]
        return pos + n

    @numba.njit(cache=True, nogil=True, inline="always")
    def _put_frac(buf, pos, q, width, pairs):
        # exactly `width` digits of q (leading zeros), q < 10**width
        w = width
        while w >= 2:
            r = q % 100
            q //= 100
            buf[pos + w - 2] = pairs[2 * r]
            buf[pos + w - 1] = pairs[2 * r + 1]
            w -= 2
        if w == 1:
            buf[pos] = 48 + q % 10
        return pos + width

    @numba.njit(cache=True, nogil=True)
    def _float_rows_numba(ids, values, decimals, pairs):
        n, k = values.shape
        scale = 10.0 ** decimals
        p10 = np.int64(1)
        for _ in range(decimals):
            p10 *= 10
        buf = np.empty(n * (21 + k * (22 + decimals)), np.uint8)
        tmp = np.empty(24, np.uint8)
        pos = 0
        for r in range(n):
            pos = _put_uint(buf, pos, ids[r], tmp, pairs)
            for c in range(k):
                v = values[r, c]
                a = abs(v) * scale + 0.5
                if not (a < 9.0e18):
                    return buf[:0], r
                qq = np.int64(np.floor(a))
                buf[pos] = 32
                pos += 1
                if v < 0 and qq != 0:
                    buf[pos] = 45
                    pos += 1
                pos = _put_uint(buf, pos, qq // p10, tmp, pairs)
                if decimals > 0:
                    buf[pos] = 46
                    pos = _put_frac(buf, pos + 1, qq % p10, decimals, pairs)
            buf[pos] = 10
            pos += 1
        return buf[:pos], -1

    @numba.njit(cache=True, nogil=True)
    def _int_rows_numba(table, pairs):
        n, k = table.shape
        buf = np.empty(n * k * 21, np.uint8)
        tmp = np.empty(24, np.uint8)
        pos = 0
        for r in range(n):
            for c in range(k):
                pos = _put_uint(buf, pos, table[r, c], tmp, pairs)
                buf[pos] = 32 if c < k - 1 else 10
                pos += 1
        return buf[:pos]


def format_float_rows(ids, values, decimals: int = 6) -> memoryview:
    """Rows ``'<id> <v1> ... <vk>\\n'`` of non-negative integer ids and fixed-point floats, as bytes.

    Parameters
    ----------
    ids : ndarray of int, shape (n,)
        Non-negative row ids.
    values : ndarray of float, shape (n, k)
    decimals : int
        Digits after the decimal point (values rounded half away from zero).

    Returns
    -------
    memoryview of the bytes (write it with ``file.write``).
    """
    ids = np.ascontiguousarray(ids, dtype=np.int64)
    values = np.ascontiguousarray(np.atleast_2d(values), dtype=np.float64)
    if len(ids) and ids.min() < 0:
        raise ValueError("ids must be non-negative")
    if not np.isfinite(values).all():
        raise ValueError("cannot format NaN or Inf")
    if numba is None:  # pragma: no cover
        return memoryview(format_float_rows_reference(ids, values, decimals))
    buf, bad = _float_rows_numba(ids, values, int(decimals), _PAIRS)
    if bad >= 0:
        raise ValueError(f"value in row {bad} is too large for {decimals} decimals in fixed-point notation")
    return memoryview(buf)


def format_int_rows(table) -> memoryview:
    """Rows of non-negative integers separated by single spaces, as bytes."""
    table = np.ascontiguousarray(np.atleast_2d(table), dtype=np.int64)
    if table.size and table.min() < 0:
        raise ValueError("integers must be non-negative")
    if numba is None:  # pragma: no cover
        return memoryview(format_int_rows_reference(table))
    return memoryview(_int_rows_numba(table, _PAIRS))
