"""Domain decomposition of the *active* region of the DTM grid into strips, and the MPM exchanges.

The active region is the box of grid nodes under the particles plus a margin; it is recomputed every
step from global reductions of the particle extent, so the cost of a step follows the flow, not the
DTM. It is cut into strips along its longer axis, one per rank, at cell boundaries chosen so that each
strip holds about the same number of particles (:func:`strip_bounds`); strips are recut every few
steps as the flow moves (rebalancing).

Ownership: along the strip axis, rank ``r`` owns the grid cells and nodes ``[b_r, b_{r+1})`` and the
particles whose cell index lies there. Its local grid adds ``HALO`` nodes on each side. The three MPM
exchanges, by name:

- :meth:`Decomposition.halo_sum` after particle-to-grid: the accumulations on halo nodes are sent to
  the neighbour that owns them and added there;
- :meth:`Decomposition.ghost_fill` before grid-to-particle: owners send the updated values of their
  nodes into the neighbours' halo nodes;
- :meth:`Decomposition.migrate` after the position update: particles that left the strip go to the
  rank that owns their new cell (G2P flags them as it moves them; the solver packs only those).

Global reductions (:meth:`allreduce`) are correct on ranks that hold no particles. Physics code sees
only this interface; :class:`SerialDecomposition` is the one-rank implementation whose exchanges do
nothing.
"""
from __future__ import annotations

import functools
import math

import numpy as np

#: types of the values a step reduces, known to be scalars without asking numpy (the one-rank reduction)
_SCALARS = (float, int, np.float64, np.int64)

#: halo width in nodes on each side of a strip: the 3 x 3 stencil of quadratic B-splines needs 2; one more lets
#: a particle stray a cell past its strip before it must migrate (the solver's SLACK), so that the strips
#: exchange particles every few steps, not every step (benchmarks/RESULTS.md, "the runs of 2026-12-25")
HALO = 3


def strip_bounds(cells: np.ndarray, lo: int, hi: int, nranks: int, min_width: int) -> np.ndarray:
    """Cut the cell range ``[lo, hi)`` into ``nranks`` strips of about equal particle counts.

    Parameters
    ----------
    cells : ndarray of int, shape (m,)
        Particle count per cell index ``lo .. hi-1`` along the strip axis (a histogram).
    lo, hi : int
        Cell range of the active box.
    nranks : int
    min_width : int
        Smallest strip width in cells (halos must reach only the next strip).

    Returns
    -------
    ndarray of int, shape (nranks + 1,)
        Strip boundaries ``b_0 = lo < b_1 < ... < b_n = hi`` (plain numpy, testable without MPI).
    """
    width = hi - lo
    if nranks == 1:
        return np.array([lo, hi])
    if width < nranks * min_width:
        # a very narrow active box: give the excess ranks empty-but-valid strips at the far end
        hi = lo + nranks * min_width
        width = hi - lo
        cells = np.concatenate([cells, np.zeros(width - len(cells), cells.dtype)])
    cum = np.concatenate([[0], np.cumsum(cells)])
    total = cum[-1]
    b = [lo]
    for r in range(1, nranks):
        target = total * r / nranks
        k = int(np.searchsorted(cum, target, side="left"))
        k = max(k, b[-1] - lo + min_width)                 # at least min_width after the previous cut
        k = min(k, width - (nranks - r) * min_width)       # leave room for the remaining strips
        b.append(lo + k)
    b.append(hi)
    return np.asarray(b, dtype=np.int64)


class Decomposition:
    """Interface of a decomposition (see the module docstring). Only :class:`MPIDecomposition` has a ``comm``."""

    rank = 0
    size = 1

    # --- reductions ----------------------------------------------------------------------------
    def allreduce(self, value, op: str = "sum"):
        raise NotImplementedError

    def allreduce_fields(self, fields: dict, op: str = "sum") -> dict:
        """One reduction of named values: ``{name: number or 1-d array}`` packed into one float64 message,
        reduced with ``op`` and unpacked under the same names (scalars as floats, arrays as arrays), so
        that no caller reads a reduced quantity by its position in an array."""
        names, sizes, parts = [], [], []
        for k, v in fields.items():
            a = np.atleast_1d(np.asarray(v, dtype=np.float64)).ravel()
            names.append(k)
            sizes.append(None if np.ndim(v) == 0 else a.size)
            parts.append(a)
        flat = self.allreduce(np.concatenate(parts) if parts else np.zeros(0), op)
        out, at = {}, 0
        for k, n in zip(names, sizes):
            if n is None:
                out[k] = float(flat[at])
                at += 1
            else:
                out[k] = flat[at:at + n].copy()
                at += n
        return out

    def bcast(self, obj, root: int = 0):
        raise NotImplementedError

    def bcast_idle(self, obj, root: int = 0, poll: float = 0.05):
        """:meth:`bcast` for ranks that wait a long time for the root (a KRATOS run on rank 0): they sleep
        between polls instead of spinning in the MPI library, leaving the cores to the root's work."""
        return self.bcast(obj, root)

    def gather(self, obj, root: int = 0):
        raise NotImplementedError

    def barrier(self):
        pass

    def exchange(self, send: list) -> list:
        """All-to-all of picklable objects: ``send[r]`` goes to rank r; returns what each rank sent here."""
        raise NotImplementedError

    def abort(self, code: int = 1):
        raise SystemExit(code)

    # --- geometry ------------------------------------------------------------------------------
    def set_bounds(self, axis: int, bounds: np.ndarray):
        """Adopt strip boundaries (global cell indices along ``axis``)."""
        self.axis = int(axis)
        self.bounds = np.asarray(bounds, dtype=np.int64)

    def owner_of(self, cell_index: np.ndarray) -> np.ndarray:
        """Rank owning each cell index along the strip axis."""
        r = np.searchsorted(self.bounds, cell_index, side="right") - 1
        return np.clip(r, 0, self.size - 1)

    def own_range(self):
        """``[b_r, b_{r+1})`` of this rank."""
        return int(self.bounds[self.rank]), int(self.bounds[self.rank + 1])

    def own_limits(self):
        """Ownership limits along the strip axis: ``own_range`` with the outer ends open (±2⁶²), since
        the first and last strips also own whatever lies beyond the active box."""
        lo, hi = self.own_range()
        return (lo if self.rank > 0 else -(2 ** 62)), (hi if self.rank < self.size - 1 else 2 ** 62)

    # --- the three exchanges -----------------------------------------------------------------------
    def halo_sum(self, block: np.ndarray, box):
        raise NotImplementedError

    def ghost_fill(self, block: np.ndarray, box):
        raise NotImplementedError

    def mark_exchanged(self, tiles: np.ndarray, box, tile: int):
        """Mark in ``tiles`` (one entry per ``tile x tile`` nodes of the local box ``box``) the tiles of every
        node that :meth:`halo_sum` or :meth:`ghost_fill` reads or writes, so that the grid update (which
        visits only marked tiles) updates them whatever this rank's own particles reached."""
        raise NotImplementedError

    def migrate(self, send: list, layout: dict | None = None) -> list:
        """Exchange particles: ``send[r]`` (a dict of arrays of one length, or None) goes to rank r; returns
        the dicts received, in rank order (none for a rank that sent nothing). Collective.

        ``layout`` (``{name: (dtype, trailing shape)}``, every rank the same: the particle store's
        :meth:`~dampm_kratos.particles.store.ParticleStore.layout`) lets the arrays travel as one packed
        buffer per rank pair; without it the dicts are pickled."""
        raise NotImplementedError


class SerialDecomposition(Decomposition):
    """One rank: reductions return their argument, exchanges do nothing."""

    def __init__(self):
        self.axis = 0
        self.bounds = np.array([-(2 ** 62), 2 ** 62])

    def allreduce(self, value, op="sum"):
        return value

    def allreduce_fields(self, fields, op="sum"):
        # one rank: the values themselves, as the packed reduction would give them (floats, float64 arrays)
        return {k: float(v) if type(v) in _SCALARS or np.ndim(v) == 0 else np.array(v, dtype=np.float64).ravel()
                for k, v in fields.items()}

    def bcast(self, obj, root=0):
        return obj

    def gather(self, obj, root=0):
        return [obj]

    def exchange(self, send):
        return list(send)

    def halo_sum(self, block, box):
        return None

    def ghost_fill(self, block, box):
        return None

    def mark_exchanged(self, tiles, box, tile):
        return None

    def migrate(self, send, layout=None):
        return [d for d in send if d is not None]


class MPIDecomposition(Decomposition):
    """Strips over MPI ranks (mpi4py)."""

    def __init__(self, comm):
        from mpi4py import MPI
        self._MPI = MPI
        self.comm = comm
        self.rank = comm.Get_rank()
        self.size = comm.Get_size()
        self.axis = 0
        self.bounds = np.array([-(2 ** 62)] + [0] * (self.size - 1) + [2 ** 62])

    def allreduce(self, value, op="sum"):
        MPI = self._MPI
        mop = {"sum": MPI.SUM, "max": MPI.MAX, "min": MPI.MIN}[op]
        if isinstance(value, np.ndarray):
            out = np.empty_like(value)
            self.comm.Allreduce(np.ascontiguousarray(value), out, op=mop)
            return out
        return self.comm.allreduce(value, op=mop)

    def bcast(self, obj, root=0):
        return self.comm.bcast(obj, root=root)

    def bcast_idle(self, obj, root=0, poll=0.05):
        import time
        req = self.comm.Ibarrier()
        while not req.Test():
            time.sleep(poll)
        return self.comm.bcast(obj, root=root)

    def gather(self, obj, root=0):
        return self.comm.gather(obj, root=root)

    def barrier(self):
        self.comm.Barrier()

    def exchange(self, send):
        return self.comm.alltoall(list(send))

    def abort(self, code=1):
        self.comm.Abort(code)

    # Local grid box: along the strip axis, nodes [own_lo - HALO, own_hi + HALO); ``box`` is the
    # tuple (j0, i0, ny, nx) of the local grid in global node indices.
    def _slices(self, box, lo_nodes, hi_nodes):
        j0, i0, ny, nx = box
        if self.axis == 0:   # strips along x: columns
            return (slice(None), slice(lo_nodes - i0, hi_nodes - i0))
        return (slice(lo_nodes - j0, hi_nodes - j0), slice(None))

    def halo_sum(self, block, box):
        """Add the halo-node accumulations into the owners' nodes (neighbours only).

        ``block`` is the local node block, shape (ny, nx, k): all k fields go in one message.
        """
        lo, hi = self.own_range()
        left, right = self.rank - 1, self.rank + 1
        reqs, recv = [], []
        # what I send: my halo nodes [lo-HALO, lo) to the left, [hi, hi+HALO) to the right; the left
        # neighbour's right halo covers my first HALO owned nodes, and vice versa
        if left >= 0:
            r = np.empty_like(block[self._slices(box, lo, lo + HALO)])
            reqs.append(self.comm.Isend(np.ascontiguousarray(block[self._slices(box, lo - HALO, lo)]), dest=left, tag=11))
            reqs.append(self.comm.Irecv(r, source=left, tag=12))
            recv.append((self._slices(box, lo, lo + HALO), r))
        if right < self.size:
            r = np.empty_like(block[self._slices(box, hi - HALO, hi)])
            reqs.append(self.comm.Isend(np.ascontiguousarray(block[self._slices(box, hi, hi + HALO)]), dest=right, tag=12))
            reqs.append(self.comm.Irecv(r, source=right, tag=11))
            recv.append((self._slices(box, hi - HALO, hi), r))
        self._MPI.Request.Waitall(reqs)
        for sl, r in recv:
            block[sl] += r

    def ghost_fill(self, block, box):
        """Overwrite halo nodes with the owners' values (``block`` as in :meth:`halo_sum`)."""
        lo, hi = self.own_range()
        left, right = self.rank - 1, self.rank + 1
        reqs, recv = [], []
        if left >= 0:
            r = np.empty_like(block[self._slices(box, lo - HALO, lo)])
            reqs.append(self.comm.Isend(np.ascontiguousarray(block[self._slices(box, lo, lo + HALO)]), dest=left, tag=21))
            reqs.append(self.comm.Irecv(r, source=left, tag=22))
            recv.append((self._slices(box, lo - HALO, lo), r))
        if right < self.size:
            r = np.empty_like(block[self._slices(box, hi, hi + HALO)])
            reqs.append(self.comm.Isend(np.ascontiguousarray(block[self._slices(box, hi - HALO, hi)]), dest=right, tag=22))
            reqs.append(self.comm.Irecv(r, source=right, tag=21))
            recv.append((self._slices(box, hi, hi + HALO), r))
        self._MPI.Request.Waitall(reqs)
        for sl, r in recv:
            block[sl] = r

    def mark_exchanged(self, tiles, box, tile):
        """The nodes ``[lo - HALO, lo + HALO)`` and ``[hi - HALO, hi + HALO)`` along the strip axis, where a
        neighbour exists (see :meth:`Decomposition.mark_exchanged`)."""
        j0, i0, ny, nx = box
        lo, hi = self.own_range()
        off, n = (i0, nx) if self.axis == 0 else (j0, ny)
        spans = []
        if self.rank > 0:
            spans.append((lo - HALO, lo + HALO))
        if self.rank < self.size - 1:
            spans.append((hi - HALO, hi + HALO))
        for a, b in spans:
            a, b = max(a - off, 0), min(b - off, n)
            if b <= a:
                continue
            t0, t1 = a // tile, (b - 1) // tile + 1
            if self.axis == 0:
                tiles[:, t0:t1] = 1
            else:
                tiles[t0:t1, :] = 1

    def migrate(self, send, layout=None):
        """Exchange particles (see :meth:`Decomposition.migrate`). Collective: every rank calls it in the same
        step (the solver decides from a global count).

        With ``layout``: the counts in one ``Alltoall``, then every field of every particle in one ``Alltoallv``
        (counts in particles, of an MPI datatype of one particle's bytes; fields ordered by item size, so that
        the 8-byte ones stay aligned), instead of pickling the dicts (benchmarks/RESULTS.md, "DAMPM solver: the
        runs of 2026-12-25").
        Without it the dicts are pickled."""
        if layout is not None:
            got = self._migrate_packed(send, layout)
        else:
            got = [d for d in self.comm.alltoall(send) if d is not None]
        return [d for d in got if len(next(iter(d.values())))]

    def _migrate_packed(self, send, layout):
        names, sizes, row = _packing(tuple((k, np.dtype(dt), tuple(sh)) for k, (dt, sh) in layout.items()))
        counts = np.array([0 if d is None else len(d[names[0]]) for d in send], dtype=np.int32)
        rcounts = np.empty_like(counts)
        self.comm.Alltoall(counts, rcounts)
        sbuf = np.empty(int(counts.sum()) * row, dtype=np.uint8)
        at = 0
        for d, c in zip(send, counts.tolist()):
            if not c:
                continue
            for k, nb in zip(names, sizes):
                a = np.ascontiguousarray(d[k], dtype=layout[k][0]).reshape(-1).view(np.uint8)
                if a.size != c * nb:
                    raise ValueError(f"migrate: field '{k}' has {a.size} bytes for {c} particles, "
                                     f"its layout {layout[k]} needs {c * nb}")
                sbuf[at:at + a.size] = a
                at += a.size
        rbuf = np.empty(int(rcounts.sum()) * row, dtype=np.uint8)
        # counts in particles, of a datatype of one particle's bytes: no int overflow below 2**31 particles
        rowtype = self._MPI.BYTE.Create_contiguous(row).Commit()
        try:
            self.comm.Alltoallv([sbuf, counts, rowtype], [rbuf, rcounts, rowtype])
        finally:
            rowtype.Free()
        got, at = [], 0
        for c in rcounts.tolist():
            if not c:
                continue
            d = {}
            for k, nb in zip(names, sizes):
                dt, shape = layout[k]
                d[k] = rbuf[at:at + c * nb].view(dt).reshape((c,) + tuple(shape))
                at += c * nb
            got.append(d)
        return got


@functools.lru_cache(maxsize=8)
def _packing(layout: tuple):
    """``(names, bytes per particle of each, bytes per particle)`` of a migration's packed layout
    (``((name, dtype, shape), ...)``): the fields by decreasing item size, then name."""
    fields = sorted(layout, key=lambda f: (-f[1].itemsize, f[0]))
    sizes = [f[1].itemsize * math.prod(f[2]) for f in fields]
    return [f[0] for f in fields], sizes, sum(sizes)


def make_decomposition(use_mpi: bool | None = None) -> Decomposition:
    """The MPI decomposition when running under mpiexec with more than one rank, else the serial one."""
    import os
    if use_mpi is False:
        return SerialDecomposition()
    env = any(k in os.environ for k in ("PMI_RANK", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "PMIX_RANK", "MPI_LOCALNRANKS"))
    if not env and not use_mpi:
        return SerialDecomposition()
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    if comm.Get_size() == 1:
        return SerialDecomposition()
    return MPIDecomposition(comm)
