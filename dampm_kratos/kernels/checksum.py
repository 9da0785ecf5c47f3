"""Fletcher-32 as HDF5 computes it (``H5_checksum_fletcher32``), compiled: the checksum the distributed
writer appends to each chunk it writes itself (:mod:`dampm_kratos.io.h5group`). The numpy reference is
:func:`dampm_kratos.io.h5group.fletcher32`; the tests compare the two and both with HDF5's own.

HDF5 folds its two 32-bit sums into 16 bits every 360 words (end-around carry). A fold keeps a sum's
value modulo 65535 and never turns a non-zero sum into 0, and the result is fixed by exactly these two
facts, so this kernel sums in 64 bits without folding (no overflow below 2^23 words, a 16 MiB chunk)
and reduces once at the end: ``0`` for an all-zero buffer, else ``(s - 1) mod 65535 + 1``. Words are
added in blocks of 64 (``s2 += 64 s1 + Σ (64 - j) w_j``, ``s1 += Σ w_j``), which vectorises: ~11 GB/s.
"""
from __future__ import annotations

import numpy as np
from .jit import numba

MAX_BYTES = 1 << 24
_B = 64


@numba.njit(cache=True, nogil=True)
def _fletcher32_words(words, tail, has_tail):
    n = words.shape[0]
    s1 = np.uint64(0)
    s2 = np.uint64(0)
    nb = n // _B
    for blk in range(nb):
        a = np.uint64(0)
        b = np.uint64(0)
        base = _B * blk
        for j in range(_B):
            x = np.uint64(words[base + j])
            w = ((x & np.uint64(0xFF)) << np.uint64(8)) | (x >> np.uint64(8))   # big-endian 16-bit word
            a += w
            b += np.uint64(_B - j) * w
        s2 += np.uint64(_B) * s1 + b
        s1 += a
    for k in range(nb * _B, n):
        x = np.uint64(words[k])
        s1 += ((x & np.uint64(0xFF)) << np.uint64(8)) | (x >> np.uint64(8))
        s2 += s1
    if has_tail:
        s1 += np.uint64(tail) << np.uint64(8)
        s2 += s1
    if s1 == 0:            # every word zero (the sums of non-negative words)
        return np.uint64(0)
    m = np.uint64(65535)
    one = np.uint64(1)
    return (((s2 - one) % m + one) << np.uint64(16)) | ((s1 - one) % m + one)


def fletcher32_bytes(data) -> int:
    """Fletcher-32 of a uint8 array of at most :data:`MAX_BYTES` bytes (HDF5's: 16-bit big-endian words)."""
    n = len(data) // 2
    words = np.ascontiguousarray(data[:2 * n]).view(np.uint16)
    return int(_fletcher32_words(words, int(data[-1]) if len(data) % 2 else 0, bool(len(data) % 2)))
