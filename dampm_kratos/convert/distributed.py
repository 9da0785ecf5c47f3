"""Distributed conversion: columns split across ranks as column-to-point chunks, one output file.

1. every rank reads the column heights (and positions, for the region) — a few bytes per column;
2. the selected columns are cut into contiguous chunks holding about the same number of 3D points
   (prefix sums of ``M_p``, :func:`chunk_bounds`), so the work is balanced by output, not input;
3. rank 0 creates the HDF5 file with contiguous datasets allocated at creation (their file offsets are
   broadcast); global ids are the prefix sum of the points before each rank's chunk;
4. each rank converts its chunk block by block (:func:`block_bounds`, ``BLOCK_POINTS`` points into
   reused buffers) and writes every block straight into the datasets at its file offsets (no gather
   through rank 0, memory bounded by the block, not by the output);
5. the conservation sums are reduced over the ranks, rank 0 adds the report attribute and renames the
   file into place (atomic). The bytes of the datasets do not depend on the number of ranks or blocks.
"""
from __future__ import annotations

import os

import numpy as np

from ..particles.schema import POINTS3D

#: points per block of the streamed conversion: a rank converts a block into reused buffers (about
#: 156 B per point, 10 MB) and writes it at its file offset before the next one
BLOCK_POINTS = 1 << 16


def chunk_bounds(counts: np.ndarray, nranks: int) -> np.ndarray:
    """Split columns into ``nranks`` contiguous chunks of about equal point counts.

    Parameters
    ----------
    counts : ndarray of int64, shape (n,)
        Points per column.

    Returns
    -------
    ndarray of int64, shape (nranks + 1,)
        Column index bounds; chunk r is ``[b[r], b[r+1])``.
    """
    cum = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
    total = cum[-1]
    targets = total * np.arange(1, nranks) / nranks
    inner = np.searchsorted(cum, targets, side="left")
    return np.concatenate([[0], inner, [len(counts)]]).astype(np.int64)


def create_points_file(path, total: int, attrs: dict, uniform: dict):
    """Create the output HDF5 (rank 0) with every dataset allocated; return {field: (offset, dtype, shape)}.

    Fields in ``uniform`` (name → value) are stored as fill values and get no offset.
    """
    import h5py
    layout = {}
    with h5py.File(path, "w") as h5:
        for k, v in attrs.items():
            h5.attrs[k] = v
        g = h5.create_group("particles")
        for f in POINTS3D:
            shape = (total,) + f.shape
            if f.name in uniform:
                d = g.create_dataset(f.name, shape=shape, dtype=f.dtype, fillvalue=uniform[f.name])
            else:
                dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
                dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
                dcpl.set_fill_time(h5py.h5d.FILL_TIME_NEVER)
                space = h5py.h5s.create_simple(shape if total else (0,) + f.shape)
                dsid = h5py.h5d.create(g.id, f.name.encode(), h5py.h5t.py_create(np.dtype(f.dtype)), space, dcpl=dcpl)
                d = h5py.Dataset(dsid)
                off = d.id.get_offset()
                layout[f.name] = (int(off) if off is not None else None, f.dtype, f.shape)
            d.attrs["unit"] = f.unit
            d.attrs["components"] = ",".join(f.components)
            d.attrs["doc"] = f.doc
    return layout


def block_bounds(counts: np.ndarray, target: int) -> np.ndarray:
    """Cut consecutive columns into blocks of about ``target`` points (at least one column each).

    Returns
    -------
    ndarray of int64, shape (nblocks + 1,)
        Column index bounds; an empty ``counts`` gives ``[0]``.
    """
    n = len(counts)
    cum = np.cumsum(counts, dtype=np.int64)
    b = [0]
    while b[-1] < n:
        done = int(cum[b[-1] - 1]) if b[-1] else 0
        j = int(np.searchsorted(cum, done + target, side="right"))
        b.append(min(max(j, b[-1] + 1), n))
    return np.asarray(b, dtype=np.int64)


def write_rows(path, layout: dict, start: int, arrays: dict, fd=None):
    """Write rows ``start .. start+len`` of every allocated dataset at its file offset (any rank).

    ``fd``: an open descriptor of ``path`` (written to, left open); by default the file is opened here.
    """
    own = fd is None
    if own:
        fd = os.open(path, os.O_WRONLY)
    try:
        for name, (off, dtype, shape) in layout.items():
            if off is None:
                continue
            a = np.ascontiguousarray(arrays[name], dtype=dtype)
            row = np.dtype(dtype).itemsize * int(np.prod(shape, dtype=np.int64))
            mv = memoryview(a).cast("B")
            pos = off + start * row
            done = 0
            while done < len(mv):
                done += os.pwrite(fd, mv[done:done + (1 << 30)], pos + done)
    finally:
        if own:
            os.close(fd)
