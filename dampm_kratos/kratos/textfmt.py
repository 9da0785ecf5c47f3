"""Fast, deterministic text output of number tables for .mdpa files.

A deck of 10⁶ particles has 8·10⁶ body nodes (about 400 MB of text); ``np.savetxt`` would take about a
minute. The compiled kernels here format rows of ``id v1 v2 ...`` in fixed-point notation with a fixed
number of decimals (round half away from zero, no exponent, no padding, ``-`` only for non-zero
values), so that the same numbers always give the same bytes. They fill a small reusable buffer chunk by
chunk, which is written to the file (and fed to a hash) before the next chunk: a buffer the size of the
whole file would spend as long in page faults as in formatting.

Body cubes have their own kernels: the 6 distinct coordinates of a cube are formatted once for its 8
corner lines, and consecutive ids come from a decimal counter instead of divisions.

:func:`format_float_rows_reference` and :func:`format_int_rows_reference` (plain Python) are the
specification the tests compare against.
"""
from __future__ import annotations

import io

import numpy as np

from ..kernels.jit import numba

CHUNK_BYTES = 1 << 24  # about 16 MB of text per chunk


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


@numba.njit(cache=True, nogil=True, inline="always")
def _put_int(buf, pos, q, tmp):
    # q >= 0 in decimal at buf[pos:]; returns the new position
    m = 0
    while True:
        tmp[m] = 48 + q % 10
        q //= 10
        m += 1
        if q == 0:
            break
    for w in range(m):
        buf[pos + w] = tmp[m - 1 - w]
    return pos + m

@numba.njit(cache=True, nogil=True, inline="always")
def _put_fixed(buf, pos, v, scale, decimals, tmp):
    # ' ' + fixed-point v (round half away from zero, no '-0'); returns the new position
    q = np.int64(abs(v) * scale + 0.5)
    buf[pos] = 32
    pos += 1
    if v < 0 and q != 0:
        buf[pos] = 45
        pos += 1
    m = 0
    while True:
        tmp[m] = 48 + q % 10
        q //= 10
        m += 1
        if q == 0 and m > decimals:
            break
    for w in range(m):
        if w == m - decimals:
            buf[pos] = 46
            pos += 1
        buf[pos] = tmp[m - 1 - w]
        pos += 1
    return pos

@numba.njit(cache=True, nogil=True)
def _counter_start(first):
    # a decimal counter (ASCII, right-aligned in 20 bytes) holding first - 1
    cnt = np.full(20, 48, np.uint8)
    q = first - 1
    length = 1
    i = 19
    while True:
        cnt[i] = 48 + q % 10
        q //= 10
        if q == 0:
            break
        i -= 1
        length += 1
    return cnt, length

@numba.njit(cache=True, nogil=True, inline="always")
def _counter_next(cnt, length):
    # increment the counter; returns its new length
    i = cnt.shape[0] - 1
    while cnt[i] == 57:
        cnt[i] = 48
        i -= 1
    if i < cnt.shape[0] - length:
        cnt[i] = 49
        return length + 1
    cnt[i] += 1
    return length

@numba.njit(cache=True, nogil=True, inline="always")
def _put_counter(buf, pos, cnt, length):
    off = cnt.shape[0] - length
    for w in range(length):
        buf[pos + w] = cnt[off + w]
    return pos + length

@numba.njit(cache=True, nogil=True)
def _float_rows_chunk(ids, values, decimals, r0, r1, buf):
    k = values.shape[1]
    scale = 10.0 ** decimals
    tmp = np.empty(32, np.uint8)
    pos = 0
    for r in range(r0, r1):
        pos = _put_int(buf, pos, ids[r], tmp)
        for c in range(k):
            pos = _put_fixed(buf, pos, values[r, c], scale, decimals, tmp)
        buf[pos] = 10
        pos += 1
    return pos

@numba.njit(cache=True, nogil=True)
def _int_rows_chunk(table, r0, r1, buf):
    k = table.shape[1]
    tmp = np.empty(32, np.uint8)
    pos = 0
    for r in range(r0, r1):
        for c in range(k):
            pos = _put_int(buf, pos, table[r, c], tmp)
            buf[pos] = 32 if c < k - 1 else 10
            pos += 1
    return pos

@numba.njit(cache=True, nogil=True)
def _cube_nodes_chunk(centres, half, decimals, first_id, r0, r1, buf):
    scale = 10.0 ** decimals
    tmp = np.empty(32, np.uint8)
    S = 32 + decimals
    vals = np.empty(6 * S, np.uint8)
    lens = np.empty(6, np.int64)
    # value (axis*2 + upper) of each corner and axis, KRATOS hexahedron order:
    # (0,0,0) (1,0,0) (1,1,0) (0,1,0) (0,0,1) (1,0,1) (1,1,1) (0,1,1)
    pick = np.array([0, 2, 4, 1, 2, 4, 1, 3, 4, 0, 3, 4, 0, 2, 5, 1, 2, 5, 1, 3, 5, 0, 3, 5], np.int64)
    cnt, length = _counter_start(first_id + 8 * r0)
    pos = 0
    for r in range(r0, r1):
        for k in range(6):
            v = centres[r, k // 2] + (half[r] if k % 2 == 1 else -half[r])
            lens[k] = _put_fixed(vals, k * S, v, scale, decimals, tmp) - k * S
        for corner in range(8):
            length = _counter_next(cnt, length)
            pos = _put_counter(buf, pos, cnt, length)
            for axis in range(3):
                k = pick[3 * corner + axis]
                src = k * S
                m = lens[k]
                for w in range(m):
                    buf[pos + w] = vals[src + w]
                pos += m
            buf[pos] = 10
            pos += 1
    return pos

@numba.njit(cache=True, nogil=True)
def _cube_elements_chunk(props, first_id, first_node, r0, r1, buf):
    tmp = np.empty(32, np.uint8)
    ecnt, elen = _counter_start(first_id + r0)
    ncnt, nlen = _counter_start(first_node + 8 * r0)
    pos = 0
    for r in range(r0, r1):
        elen = _counter_next(ecnt, elen)
        pos = _put_counter(buf, pos, ecnt, elen)
        buf[pos] = 32
        pos = _put_int(buf, pos + 1, props[r], tmp)
        for _ in range(8):
            nlen = _counter_next(ncnt, nlen)
            buf[pos] = 32
            pos = _put_counter(buf, pos + 1, ncnt, nlen)
        buf[pos] = 10
        pos += 1
    return pos


def _chunked(fh, n, row_bytes, fill, hasher=None):
    """Fill and write rows [r0, r1) chunk by chunk; ``fill(r0, r1, buf) -> bytes used``."""
    rows = max(1, CHUNK_BYTES // max(row_bytes, 1))
    buf = np.empty(min(n, rows) * row_bytes + 64, np.uint8)
    for r0 in range(0, n, rows):
        r1 = min(n, r0 + rows)
        m = fill(r0, r1, buf)
        view = memoryview(buf)[:m]
        fh.write(view)
        if hasher is not None:
            hasher.update(view)


def _check_float(values, decimals, extra=None):
    if not np.isfinite(values).all() or (extra is not None and not np.isfinite(extra).all()):
        raise ValueError("cannot format NaN or Inf")
    big = np.abs(values).max(initial=0.0) + (np.abs(extra).max(initial=0.0) if extra is not None else 0.0)
    if big * 10.0 ** decimals >= 9.0e18:
        raise ValueError(f"a value ({big:g}) is too large for {decimals} decimals in fixed-point notation")


def write_float_rows(fh, ids, values, decimals: int = 6, hasher=None):
    """Write rows ``'<id> <v1> ... <vk>\\n'`` (non-negative integer ids, fixed-point floats) to ``fh``.

    Parameters
    ----------
    fh : binary file
    ids : ndarray of int, shape (n,)
    values : ndarray of float, shape (n, k)
    decimals : int
        Digits after the decimal point (values rounded half away from zero).
    hasher : hashlib object, optional
        Updated with the bytes written.
    """
    ids = np.ascontiguousarray(ids, dtype=np.int64)
    values = np.ascontiguousarray(np.atleast_2d(values), dtype=np.float64)
    if len(ids) and ids.min() < 0:
        raise ValueError("ids must be non-negative")
    _check_float(values, decimals)
    d = int(decimals)
    _chunked(fh, len(ids), 21 + values.shape[1] * (23 + d),
             lambda r0, r1, buf: _float_rows_chunk(ids, values, d, r0, r1, buf), hasher)


def write_int_rows(fh, table, hasher=None):
    """Write rows of non-negative integers separated by single spaces."""
    table = np.ascontiguousarray(np.atleast_2d(table), dtype=np.int64)
    if table.size and table.min() < 0:
        raise ValueError("integers must be non-negative")
    _chunked(fh, table.shape[0], table.shape[1] * 21, lambda r0, r1, buf: _int_rows_chunk(table, r0, r1, buf), hasher)


def write_cube_nodes(fh, centres, half, decimals: int = 6, first_id: int = 1, hasher=None):
    """Node rows of one cube per centre: 8 lines ``id x y z`` per cube, ids from ``first_id``.

    Corner ``(sx, sy, sz)`` is at ``centre + (2 s - 1) * half``, in KRATOS's hexahedron order (lower face
    counter-clockwise, then the upper face). Same bytes as :func:`write_float_rows` of the 8 n corners.
    """
    centres = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1, 3)
    half = np.ascontiguousarray(half, dtype=np.float64).reshape(-1)
    _check_float(centres, decimals, half)
    d, f = int(decimals), int(first_id)
    _chunked(fh, len(centres), 8 * (21 + 3 * (23 + d)),
             lambda r0, r1, buf: _cube_nodes_chunk(centres, half, d, f, r0, r1, buf), hasher)


def write_cube_elements(fh, props, first_id: int = 1, first_node: int = 1, hasher=None):
    """Element rows ``id prop n1 ... n8`` of consecutive cubes whose nodes are numbered 8 per cube."""
    props = np.ascontiguousarray(props, dtype=np.int64).reshape(-1)
    a, b = int(first_id), int(first_node)
    _chunked(fh, len(props), 10 * 21, lambda r0, r1, buf: _cube_elements_chunk(props, a, b, r0, r1, buf), hasher)


def _to_bytes(writer, *args, **kw) -> bytes:
    out = io.BytesIO()
    writer(out, *args, **kw)
    return out.getvalue()


def format_float_rows(ids, values, decimals: int = 6) -> bytes:
    """:func:`write_float_rows` into bytes."""
    return _to_bytes(write_float_rows, ids, values, decimals)


def format_int_rows(table) -> bytes:
    """:func:`write_int_rows` into bytes."""
    return _to_bytes(write_int_rows, table)


def format_cube_nodes(centres, half, decimals: int = 6, first_id: int = 1) -> bytes:
    """:func:`write_cube_nodes` into bytes."""
    return _to_bytes(write_cube_nodes, centres, half, decimals, first_id)


def format_cube_elements(props, first_id: int = 1, first_node: int = 1) -> bytes:
    """:func:`write_cube_elements` into bytes."""
    return _to_bytes(write_cube_elements, props, first_id, first_node)
