"""Strip balancing: which rank owns which strip of the active box, and the particles that move with it.

The solver asks, each step, for the strips of the active box (:meth:`StripBalancer.rebalance`: cut along
the longer axis by the global particle histogram, recut when the fullest strip holds more than
:data:`IMBALANCE` times the mean, the particles that left their strip migrated), for its rank's grid box
(:meth:`StripBalancer.local_box`), its ownership limits and strip axis, and for the step's one sum
reduction with the histogram G2P counted (:meth:`StripBalancer.reduce_sums`). On one rank all of it is
trivial (one strip, nothing migrates, no histogram); the solver never asks how many ranks there are.
"""
from __future__ import annotations

import numpy as np

from .decomposition import HALO, strip_bounds

#: smallest strip width in cells (halos reach only the next strip)
MIN_STRIP = 2 * HALO + 1
#: steps between choices of the strip axis (the balance is checked every step)
REBALANCE_EVERY = 10
#: the strips are recut when the fullest holds more than this times the mean count
IMBALANCE = 1.03


class TooManyRanks(Exception):
    """The DTM is too narrow for one strip of at least :data:`MIN_STRIP` nodes per rank."""


class StripBalancer:
    """The strips of one solver's particles over the ranks of ``dec`` (see the module docstring).

    Parameters
    ----------
    dec : Decomposition
    nx, ny : int
        Nodes of the DTM grid.
    x0, y0, dx, dy : float, m
        Its first node and spacing (the kernels' cell rounding: ``floor((x - x0) / dx)``).
    """

    def __init__(self, dec, *, nx, ny, x0, y0, dx, dy):
        self.dec = dec
        self.nx, self.ny = int(nx), int(ny)
        self.origin, self.spacing = (x0, y0), (dx, dy)
        self.axis_step = None        # step of the last choice of the strip axis
        self.reset()

    def reset(self):
        """A new particle set (a start, a restart): no histogram, nobody known to be leaving."""
        self.hist, self.hist_axis = None, None  # global particles per cell along the strip axis
        self.leaving = 0         # particles flagged as beyond their strip's slack, over all ranks

    # --- the strips --------------------------------------------------------------------------------
    @property
    def axis(self) -> int:
        """The strip axis (0: strips along x, 1: along y)."""
        return self.dec.axis

    def own_limits(self):
        """This rank's ownership limits along the strip axis (open at the outer ends)."""
        return self.dec.own_limits()

    def new_histogram(self) -> np.ndarray:
        """Zeros for G2P's count of the particles per cell along the strip axis (one bin on one rank, where
        the strips need no histogram)."""
        n = (self.nx if self.dec.axis == 0 else self.ny) if self.dec.size > 1 else 1
        return np.zeros(n, dtype=np.int64)

    def axis_cells(self, xy, axis=None) -> np.ndarray:
        """Global cell index along the strip axis (or ``axis``) of positions ``xy`` (the kernels' rounding)."""
        axis = self.dec.axis if axis is None else axis
        return np.floor((xy[:, axis] - self.origin[axis]) * (1.0 / self.spacing[axis])).astype(np.int64)

    def rebalance(self, act, step, store, cells_of):
        """Strip bounds along the longer axis, balanced by particle count; migrate.

        The global histogram of particles per cell along the strip axis comes with the previous step's
        reductions (G2P counts it). Every step, the strips are recut when the fullest holds more than
        ``IMBALANCE`` times the mean (and the best cut differs); then every particle goes to the owner
        of its cell. Else only the outer bounds follow the active box, and the particles migrate only when
        the last G2P flagged one, on some rank, as having gone more than its slack beyond its strip;
        then every particle outside its strip goes to the owner of its cell. The axis is reconsidered
        every ``REBALANCE_EVERY`` steps. Every decision uses global values only, so all ranks take the same
        branch (the exchanges are collective).

        Parameters
        ----------
        act : (j0, j1, i0, i1)
            The active node box (half-open).
        step : int
            The solver's step count.
        store : ParticleStore
            This rank's particles (migration takes from and appends to it).
        cells_of : callable(axis, index) -> ndarray of int64
            The particles' cells along ``axis`` (from the last G2P where it wrote them).
        """
        dec = self.dec
        j0, j1, i0, i1 = act
        if dec.size == 1:
            dec.set_bounds(0, np.array([i0, i1]))
            return
        first = self.axis_step is None
        if first or step - self.axis_step >= REBALANCE_EVERY:
            axis = 0 if (i1 - i0) >= (j1 - j0) else 1
            self.axis_step = step
        else:
            axis = dec.axis
        lo, hi = (i0, i1) if axis == 0 else (j0, j1)
        n_ax = self.nx if axis == 0 else self.ny
        need = dec.size * MIN_STRIP
        if hi - lo < need:
            if n_ax < need:
                raise TooManyRanks(f"the DTM is {n_ax} nodes across, too narrow for {dec.size} ranks "
                                   f"(each strip needs {MIN_STRIP} nodes)")
            hi = min(n_ax, lo + need)
            lo = hi - need
        cells = None
        hist = self.hist if self.hist_axis == axis else None
        if hist is None:
            cells = cells_of(axis, slice(None))
            hist = dec.allreduce(np.bincount(np.clip(cells, 0, n_ax - 1), minlength=n_ax).astype(np.int64), "sum")
        h = hist[lo:hi]
        cur = dec.bounds.copy()
        cur[0], cur[-1] = lo, hi
        valid = not first and axis == dec.axis and bool(np.all(np.diff(cur) >= MIN_STRIP))
        if valid and self.imbalance(h, cur - lo) > IMBALANCE:
            new = strip_bounds(h, lo, hi, dec.size, MIN_STRIP)
            valid = np.array_equal(new, cur)
        if valid:
            dec.set_bounds(axis, cur)
            if self.leaving:   # some particle went beyond the slack
                self.migrate_outside(axis, store, cells_of, cells)
            return
        dec.set_bounds(axis, strip_bounds(h, lo, hi, dec.size, MIN_STRIP))
        self.migrate_outside(axis, store, cells_of, cells)

    def migrate_outside(self, axis, store, cells_of, cells=None):
        """Every particle whose cell lies outside this rank's strip goes to its owner (collective)."""
        if cells is None:
            cells = cells_of(axis, slice(None))
        own_lo, own_hi = self.dec.own_limits()
        # outside [own_lo, own_hi) in one comparison: below own_lo wraps to a large unsigned offset (the
        # outer limits are ±2**62, so the offsets fit)
        out = np.flatnonzero((cells - own_lo).view(np.uint64) >= np.uint64(own_hi - own_lo))
        self.migrate(store, out, self.dec.owner_of(cells[out]))

    @staticmethod
    def imbalance(hist, cuts):
        """Largest strip count over the mean for the cuts ``cuts`` (offsets into ``hist``)."""
        c = np.concatenate([[0], np.cumsum(hist)])
        idx = np.minimum(np.maximum(cuts, 0), len(hist))
        counts = c[idx[1:]] - c[idx[:-1]]
        mean = counts.sum() / len(counts)
        return float(counts.max() / mean) if mean > 0 else 1.0

    def migrate(self, store, out, dest):
        """Send the particles ``out`` of ``store`` to the ranks ``dest`` (never this one) and take in the
        arrivals (collective). The arrivals' cells are not known until the next G2P (which is the next use
        of them)."""
        send = [None] * self.dec.size
        for r in range(self.dec.size):
            idx = out[dest == r]
            if len(idx):
                send[r] = store.take(idx)
        got = self.dec.migrate(send, store.layout())
        store.remove(out, distinct_sorted=True)
        for d in got:
            store.append(d)
        self.leaving = 0

    def local_box(self, act):
        """This rank's grid box ``(j0, i0, ny, nx)`` in global node indices: the active box, cut to the
        rank's strip and its halo along the strip axis."""
        j0, j1, i0, i1 = act
        if self.dec.size > 1:
            lo, hi = self.dec.own_range()
            if self.dec.axis == 0:
                i0, i1 = max(lo - HALO, 0), min(hi + HALO, self.nx)
            else:
                j0, j1 = max(lo - HALO, 0), min(hi + HALO, self.ny)
        return j0, i0, j1 - j0, i1 - i0

    # --- the step's reductions -----------------------------------------------------------------------
    def reduce_sums(self, fields: dict, hist) -> dict:
        """The step's one sum reduction: the named values ``fields`` and, on several ranks, G2P's histogram
        (kept for the next rebalance; counts are exact in float64). Returns the reduced ``fields`` and the
        ranks' count of particles beyond their slack as ``leaving`` (recorded here)."""
        if self.dec.size > 1:
            sums = self.dec.allreduce_fields({**fields, "_hist": np.asarray(hist, dtype=np.float64)}, "sum")
            self.hist, self.hist_axis = sums.pop("_hist").astype(np.int64), self.dec.axis
        else:
            sums = self.dec.allreduce_fields(fields, "sum")
        self.leaving = int(sums["leaving"])
        return sums
