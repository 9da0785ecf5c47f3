"""Particle storage with spare capacity for the solver: removal and arrival in O(moved), not O(n).

A step removes the material that left the DTM and, on several ranks, sends and receives the particles
that crossed a strip boundary; with plain arrays each of these copies every particle of the rank. The
store keeps one array per schema field with spare rows: a removal fills its holes with the last rows
(the order of the particles changes; every result that is compared across runs is sorted by id), and
arrivals are written into the spare rows, growing the arrays geometrically when they are full.
"""
from __future__ import annotations

import numpy as np

from .particleset import ParticleSet

#: capacity kept above the count after growing (fraction)
SPARE = 0.25


class ParticleStore:
    """The particles of one rank, of one schema.

    Parameters
    ----------
    particles : ParticleSet
        Initial particles; the store takes over its arrays (and changes them in place).
    extra : dict of str to dtype, optional
        Per-particle work arrays outside the schema (the solver's G2P flags) that follow every removal
        and arrival; arrivals get zeros.
    """

    def __init__(self, particles: ParticleSet, extra: dict | None = None):
        self.schema = particles.schema
        self.attrs = dict(particles.attrs)
        self.n = len(particles)
        # the particle set's arrays are adopted, not copied (no spare rows until the first arrival): on
        # one rank nothing ever arrives, and the memory of a run is that of its particles
        self._a = {f.name: np.ascontiguousarray(particles[f.name]) for f in self.schema}
        self._x = {k: np.zeros(self.n, dtype=dt) for k, dt in (extra or {}).items()}
        self._view = None

    def __len__(self):
        return self.n

    @property
    def capacity(self) -> int:
        return len(self._a["id"])

    def view(self) -> ParticleSet:
        """The particles as a :class:`ParticleSet` of views (valid until the next removal or arrival)."""
        if self._view is None:
            self._view = ParticleSet.of_checked(self.schema, {k: a[: self.n] for k, a in self._a.items()}, self.attrs)
        return self._view

    def extra(self, name: str) -> np.ndarray:
        """View of a work array, shape (n,)."""
        return self._x[name][: self.n]

    def layout(self) -> dict:
        """``{field: (dtype, trailing shape)}`` of the schema's arrays (what a migration packs)."""
        return {k: (a.dtype, a.shape[1:]) for k, a in self._a.items()}

    def take(self, index) -> dict:
        """Copies of the rows ``index`` of every schema field."""
        return {k: a[index] for k, a in self._a.items()}

    def remove(self, index, distinct_sorted=False):
        """Delete the rows ``index`` (indices below ``n``); their places are filled from the end.

        ``distinct_sorted``: the caller guarantees increasing distinct indices (``np.flatnonzero``).
        """
        index = np.asarray(index, dtype=np.int64)
        if not distinct_sorted:
            index = np.unique(index)
        k = len(index)
        if not k:
            return
        n_new = self.n - k
        holes = index[index < n_new]
        tail_keep = np.ones(k, dtype=bool)
        tail_keep[index[index >= n_new] - n_new] = False
        tail = n_new + np.flatnonzero(tail_keep)           # as many as there are holes
        for a in (*self._a.values(), *self._x.values()):
            a[holes] = a[tail]
        self.n = n_new
        self._view = None

    def append(self, arrays: dict):
        """Add particles (one array per schema field, equal lengths)."""
        k = len(arrays["id"])
        if not k:
            return
        missing = set(self._a) - set(arrays)
        if missing:
            raise ValueError(f"arriving particles lack the fields {sorted(missing)}")
        if self.n + k > self.capacity:
            self._grow(int((self.n + k) * (1 + SPARE)))
        for name, a in self._a.items():
            a[self.n: self.n + k] = arrays[name]
        for a in self._x.values():
            a[self.n: self.n + k] = 0
        self.n += k
        self._view = None

    def duplicate(self, index):
        """Append copies of the rows ``index`` (indices below ``n``) of every field and work array, in that
        order (the second halves of split columns, which the caller then changes in place)."""
        k = len(index)
        if not k:
            return
        if self.n + k > self.capacity:
            self._grow(int((self.n + k) * (1 + SPARE)))
        n = self.n
        for d in (self._a, self._x):
            for a in d.values():
                a[:n].take(index, axis=0, out=a[n: n + k])
        self.n += k
        self._view = None

    def _grow(self, cap):
        for d in (self._a, self._x):
            for name, a in d.items():
                b = np.empty((cap,) + a.shape[1:], dtype=a.dtype)
                b[: self.n] = a[: self.n]
                d[name] = b
