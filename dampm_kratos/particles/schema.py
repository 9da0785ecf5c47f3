"""The particle schema: every per-particle field, its dtype, components and unit, declared once.

The same schema drives the in-memory :class:`~dampm_kratos.particles.ParticleSet`, the HDF5 layout,
the CSV/JSON/ParaView writers, checkpoints, MPI migration buffers and the 3D converter.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Field:
    """One per-particle quantity.

    Attributes
    ----------
    name : str
    dtype : numpy dtype string
    components : tuple of str
        Component names; an empty tuple for a scalar.
    unit : str
    doc : str
    optional : bool
        A field added after files of its schema were written: a file without it reads as zeros (the
        field's documented neutral value), a file with it as stored.
    """

    name: str
    dtype: str
    components: tuple = ()
    unit: str = ""
    doc: str = ""
    optional: bool = False

    @property
    def shape(self) -> tuple:
        """Trailing shape of the array: ``()`` for scalars, ``(k,)`` for k components."""
        return (len(self.components),) if self.components else ()

    @property
    def itemsize(self) -> int:
        return np.dtype(self.dtype).itemsize * max(1, len(self.components))

    def column_names(self) -> list[str]:
        """Flat column names for tables (CSV): ``velocity_x``, ``velocity_y``..."""
        return [f"{self.name}_{c}" for c in self.components] if self.components else [self.name]


@dataclasses.dataclass(frozen=True)
class Schema:
    """An ordered set of fields for one kind of particle."""

    kind: str
    fields: tuple
    doc: str = ""
    #: ``(old, new)`` names of fields that were renamed: files written before hold the old name
    renamed: tuple = ()

    def __iter__(self):
        return iter(self.fields)

    def __getitem__(self, name) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(name)

    def __contains__(self, name):
        return any(f.name == name for f in self.fields)

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.fields]

    @property
    def bytes_per_particle(self) -> int:
        return sum(f.itemsize for f in self.fields)


#: Depth-averaged particles: material columns standing on the terrain (paper, Section 2).
COLUMNS = Schema("columns", (
    Field("id", "int64", (), "", "global particle id, unique in a set"),
    Field("position", "float64", ("x", "y"), "m", "map coordinates of the column axis, in the terrain's CRS"),
    Field("area", "float64", (), "m2", "plan-view footprint of the column"),
    Field("thickness", "float64", (), "m", "vertical thickness h of the column (not slope-normal)"),
    Field("volume", "float64", (), "m3", "volume of the column"),
    Field("mass", "float64", (), "kg", "mass of the column, constant during a run"),
    Field("velocity", "float64", ("x", "y"), "m/s", "depth-averaged horizontal velocity"),
    Field("stress", "float64", ("xx", "yy", "xy"), "N/m", "depth-integrated stress (compression negative)"),
    Field("material", "int32", (), "", "material id"),
    Field("footprint", "float32", ("r1x", "r1y", "r2x", "r2y"), "m",
          "half-axes r1, r2 of the column's plan footprint, the parallelogram position ± r1 ± r2, deformed with "
          "the flow (float32: a shape, not a conserved quantity; zeros: a square of the column's area, set by the solver)"),
), "depth-averaged material columns", renamed=(("height", "thickness"),))

#: Fully 3D material points (paper, Section 3).
POINTS3D = Schema("points3d", (
    Field("id", "int64", (), "", "global particle id, unique in a set"),
    Field("position", "float64", ("x", "y", "z"), "m", "position; x, y in the terrain's CRS, z the elevation"),
    Field("volume", "float64", (), "m3", "volume of the material point"),
    Field("mass", "float64", (), "kg", "mass of the material point"),
    Field("velocity", "float64", ("x", "y", "z"), "m/s", "velocity"),
    Field("acceleration", "float64", ("x", "y", "z"), "m/s2", "acceleration"),
    Field("stress", "float64", ("xx", "yy", "zz", "xy", "yz", "xz"), "Pa", "Cauchy stress (compression negative)"),
    Field("material", "int32", (), "", "material id"),
    Field("column", "int64", (), "", "id of the column the point came from"),
    Field("compaction", "float64", (), "", "permanent volumetric compaction ln(rho_p / rho_0) of a granular point "
          "under a compaction cap (kratos.compacted_density; 0: uncompacted), carried from one KRATOS deck to the next",
          optional=True),
), "fully 3D material points")

SCHEMAS = {s.kind: s for s in (COLUMNS, POINTS3D)}
