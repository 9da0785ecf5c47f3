"""The exchange of a coupled run, as functions of particle sets (no disk, no MPI, no KRATOS).

At an exchange time ``t_k`` (docs/coupling.md):

- **sink**: the runout's columns inside Ω3D leave the runout (:func:`split_columns`) and become 3D
  points by Algorithm 2 (:func:`columns_to_new_points`: new, unique point ids);
- **source**: the 3D points outside Ω3D leave KRATOS (:func:`split_points`) and become columns by the
  inverse conversion on a fixed lattice (:func:`points_to_new_columns`: new, unique column ids, the
  at-rest stress of the runout set by the caller).

Mass and horizontal momentum are handed over exactly in both directions (the conversions conserve them
to round-off, :func:`totals` measures it); the vertical momentum of the points that return is not
representable in a column and is reported as the exchange's own momentum error.
"""
from __future__ import annotations

import numpy as np

from ..particles.particleset import ParticleSet
from ..particles.schema import COLUMNS, POINTS3D

#: bits of a column id below which the initial column's index lies (the solver's split tree above it)
ID_BITS = 32


def totals(parts: ParticleSet) -> dict:
    """Count, mass [kg], volume [m3] and momentum [kg m/s] (x, y, z; z = 0 for columns) of a set."""
    n = len(parts)
    if not n:
        return {"count": 0, "mass": 0.0, "volume": 0.0, "momentum": [0.0, 0.0, 0.0]}
    m = parts["mass"]
    mom = m @ parts["velocity"]
    mom = [float(mom[0]), float(mom[1]), float(mom[2]) if len(mom) > 2 else 0.0]
    return {"count": n, "mass": float(m.sum()), "volume": float(parts["volume"].sum()), "momentum": mom}


def take(parts: ParticleSet, mask) -> tuple[ParticleSet, ParticleSet]:
    """``(selected, rest)`` of a set by a boolean mask (copies)."""
    mask = np.asarray(mask, bool)
    sel = ParticleSet(parts.schema, {k: np.array(a[mask]) for k, a in parts.items()}, dict(parts.attrs))
    rest = ParticleSet(parts.schema, {k: np.array(a[~mask]) for k, a in parts.items()}, dict(parts.attrs))
    return sel, rest


def split_columns(cols: ParticleSet, region) -> tuple[ParticleSet, ParticleSet]:
    """``(inside, outside)``: the runout's columns inside Ω3D (the sink) and the others."""
    return take(cols, region.contains(cols["position"]))


def split_points(points: ParticleSet, region) -> tuple[ParticleSet, ParticleSet]:
    """``(inside, outside)``: KRATOS's points inside Ω3D (they stay) and those that left it (the source)."""
    return take(points, region.contains(points["position"][:, :2]))


def above_grid(points: ParticleSet, terrain, height: float) -> np.ndarray:
    """Points whose top (centre + half their size ``V^(1/3)``) is above a grid of ``height`` over the
    ground: the deck cannot hold them (they left, or are leaving, through the grid's top)."""
    from ..kratos.plan import terrain_ground
    if not len(points):
        return np.zeros(0, bool)
    p = points["position"]
    top = p[:, 2] - terrain_ground(terrain, p[:, 0], p[:, 1]) + 0.5 * np.cbrt(points["volume"])
    return top > height


def columns_to_new_points(cols: ParticleSet, terrain, opts, id0: int) -> ParticleSet:
    """Algorithm 2 on the columns that entered Ω3D; the points get the ids ``id0, id0 + 1, ...`` and
    ``column`` = the column's id."""
    from ..convert.columns_to_points import convert_columns
    pts = convert_columns(cols, terrain, opts, id0=int(id0))
    return pts


def points_to_new_columns(points: ParticleSet, spacing: float, origin, id0: int) -> ParticleSet:
    """The inverse conversion of the points that left Ω3D onto the lattice of side ``spacing`` anchored at
    ``origin`` (the terrain's corner: the same lattice at every exchange). Each column gets a new id
    ``(id0 + i)`` in the low :data:`ID_BITS` bits (a fresh root of the solver's split tree); the volume is
    the points' reference volume (the runout's density), the footprint is left to the solver (a square of
    the column's area), the stress to the caller (``Solver.at_rest_stress``)."""
    from ..convert.inverse import points_to_columns
    if not len(points):
        return ParticleSet(COLUMNS, {"id": np.zeros(0, np.int64)})
    cols = points_to_columns(points, spacing, origin=origin)
    cols["id"][:] = np.arange(id0, id0 + len(cols), dtype=np.int64)
    return cols


def next_column_id(*sets) -> int:
    """The first initial-column index above every id of the sets (low :data:`ID_BITS` bits)."""
    top = -1
    for s in sets:
        if s is not None and len(s):
            top = max(top, int((s["id"] & ((1 << ID_BITS) - 1)).max()))
    return top + 1


def empty_points() -> ParticleSet:
    return ParticleSet(POINTS3D, {"id": np.zeros(0, np.int64)})


def points_from_end_state(end: np.ndarray, before: ParticleSet) -> ParticleSet:
    """The 3D points after a KRATOS interval: ``run/end_state.npy`` (id, position, velocity, mass,
    reference volume, stress, material) joined by id with the points the interval started from (their
    ``column``); acceleration zero (KRATOS is restarted from the points' state). The stress is the
    material model's state (``state_stress``: a fluid's elastic pressure of its volume ratio, without the
    viscous and bulk-viscous rate terms, which the next deck's first step recomputes), where the end state
    has it."""
    n = len(end)
    col = np.full(n, -1, np.int64)
    if n and len(before):
        order = np.argsort(before["id"])
        k = np.searchsorted(before["id"], end["id"], sorter=order)
        k = np.clip(k, 0, len(before) - 1)
        hit = before["id"][order[k]] == end["id"]
        col[hit] = before["column"][order[k[hit]]]
    arr = {"id": np.asarray(end["id"], np.int64), "position": np.asarray(end["position"], np.float64),
           "volume": np.asarray(end["volume"], np.float64), "mass": np.asarray(end["mass"], np.float64),
           "velocity": np.asarray(end["velocity"], np.float64), "acceleration": np.zeros((n, 3)),
           "stress": np.asarray(end["state_stress" if "state_stress" in end.dtype.names else "stress"], np.float64),
           "material": np.asarray(end["material"], np.int32),
           "column": col}
    if "compaction" in end.dtype.names:      # a granular point's compaction goes on in the next deck
        arr["compaction"] = np.asarray(end["compaction"], np.float64)
    pts = ParticleSet(POINTS3D, arr, dict(before.attrs))
    order = np.argsort(pts["id"], kind="stable")
    return ParticleSet(POINTS3D, {k: a[order] for k, a in pts.items()}, pts.attrs)


def concat(a: ParticleSet, b: ParticleSet) -> ParticleSet:
    """The union of two sets of one schema, sorted by id (attributes of the first non-empty one)."""
    if not len(a):
        return b
    if not len(b):
        return a
    arrays = {k: np.concatenate([a[k], b[k]]) for k in a.schema.names}
    order = np.argsort(arrays["id"], kind="stable")
    return ParticleSet(a.schema, {k: v[order] for k, v in arrays.items()}, dict(a.attrs))
