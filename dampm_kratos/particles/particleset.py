"""The particle-set container: one array per schema field, all of one length."""
from __future__ import annotations

import numpy as np

from .schema import SCHEMAS, Schema


def columnwise_extremes(a) -> list:
    """``[min of each column] + [max of each column]`` of a 2D array, as floats.

    Column by column: ``a.min(axis=0)`` of an ``(n, 2)`` array reduces one row at a time and takes about
    20 times as long (0.15 s against 8 ms at 4·10⁶ rows).
    """
    cols = range(a.shape[1])
    return [float(a[:, k].min()) for k in cols] + [float(a[:, k].max()) for k in cols]


class ParticleSet:
    """Particles of one schema, with metadata.

    Parameters
    ----------
    schema : Schema or str
        The schema (or its kind name, ``'columns'`` or ``'points3d'``).
    arrays : dict of str to ndarray
        One array per field, shape ``(n,) + field.shape``; missing fields are zero-filled.
    attrs : dict, optional
        Metadata (CRS, configuration, conservation report...).

    Raises
    ------
    ValueError
        If an array has the wrong trailing shape, an unknown name, or a length that differs from the others.
    """

    __slots__ = ("schema", "_arrays", "attrs")

    def __init__(self, schema, arrays: dict, attrs: dict | None = None):
        self.schema: Schema = SCHEMAS[schema] if isinstance(schema, str) else schema
        for old, new in self.schema.renamed:          # a file written before the field was renamed
            if old in arrays and new not in arrays:
                arrays = {(new if k == old else k): v for k, v in arrays.items()}
        unknown = set(arrays) - set(self.schema.names)
        if unknown:
            raise ValueError(f"fields {sorted(unknown)} are not in the {self.schema.kind} schema {self.schema.names}")
        lengths = {name: len(a) for name, a in arrays.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"particle arrays differ in length: {lengths}")
        n = next(iter(lengths.values())) if lengths else 0
        self._arrays = {}
        for f in self.schema:
            if f.name in arrays:
                a = np.asarray(arrays[f.name])
                if a.shape[1:] != f.shape:
                    raise ValueError(f"field '{f.name}' must have shape (n,)+{f.shape}, got {a.shape}")
                if a.dtype != np.dtype(f.dtype):
                    a = a.astype(f.dtype)
            else:
                a = np.zeros((n,) + f.shape, dtype=f.dtype)
            self._arrays[f.name] = a
        self.attrs = dict(attrs or {})

    @classmethod
    def of_checked(cls, schema: Schema, arrays: dict, attrs: dict | None = None) -> "ParticleSet":
        """A set of arrays known to fit ``schema`` (every field, one length, the schema's dtypes and shapes:
        a :class:`~dampm_kratos.particles.store.ParticleStore`'s views), taken without checks or copies."""
        self = object.__new__(cls)
        self.schema, self._arrays, self.attrs = schema, arrays, dict(attrs or {})
        return self

    # --- access -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._arrays["id"])

    @property
    def count(self) -> int:
        return len(self)

    def __getitem__(self, name: str) -> np.ndarray:
        return self._arrays[name]

    def __setitem__(self, name: str, value):
        f = self.schema[name]
        a = np.asarray(value, dtype=f.dtype)
        if a.shape != (len(self),) + f.shape:
            raise ValueError(f"field '{name}' must have shape {(len(self),) + f.shape}, got {a.shape}")
        self._arrays[name] = a

    def items(self):
        return self._arrays.items()

    @property
    def kind(self) -> str:
        return self.schema.kind

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self._arrays.values())

    # --- totals ---------------------------------------------------------------------------------
    def totals(self) -> dict:
        """Total mass [kg], volume [m³], momentum [kg m/s] and mass-weighted centroid [m].

        Sums are compensated (``math.fsum``-like via pairwise numpy summation in float64).
        """
        m = self["mass"]
        mass = float(np.sum(m))
        pos = self["position"]
        vel = self["velocity"]
        mom = (m @ vel).tolist() if len(self) else [0.0] * vel.shape[1]
        cen = ((m @ pos) / mass).tolist() if mass > 0 else [float("nan")] * pos.shape[1]
        return {"count": len(self), "total_mass": mass, "total_volume": float(np.sum(self["volume"])),
                "momentum": mom, "centroid": cen}

    def bbox(self) -> list:
        pos = self["position"]
        if not len(self):
            return []
        return columnwise_extremes(pos)

    # --- set operations ---------------------------------------------------------------------------
    def subset(self, index) -> "ParticleSet":
        """Particles selected by a boolean mask or an index array (copies)."""
        return ParticleSet(self.schema, {k: a[index] for k, a in self._arrays.items()}, self.attrs)

    @classmethod
    def concatenate(cls, sets) -> "ParticleSet":
        sets = list(sets)
        schema = sets[0].schema
        if any(s.schema.kind != schema.kind for s in sets):
            raise ValueError("cannot concatenate particle sets of different schemas")
        return cls(schema, {f.name: np.concatenate([s[f.name] for s in sets]) for f in schema}, sets[0].attrs)

    def __repr__(self):
        return f"ParticleSet({self.kind}, n={len(self)})"
