"""Sections of the later stages of a case: ``[convert]`` (Algorithm 2), ``[kratos]`` (the deck and its
run) and ``[couple]`` (the coupled runout and 3D phases of issue 11).

They share the key system of every other section (units, ranges, choices, unknown keys refused,
``--set``), so one case file describes the whole chain that ``dampm chain CASE.toml --out DIR`` runs.
Each key maps onto one option of the stage command, without changing its meaning:

- ``[convert]`` onto ``dampm convert``'s flags (:class:`~dampm_kratos.convert.columns_to_points.ConvertOptions`);
- ``[kratos]`` onto ``dampm kratos-deck``'s flags (:class:`~dampm_kratos.kratos.options.DeckOptions`,
  whose field each key names in its description) and ``dampm kratos-run``'s
  (:func:`~dampm_kratos.kratos.runner.run_deck`). A key left unset (``—`` in docs/case-files.md) takes the
  deck's own default, documented in docs/kratos.md (most are computed from the points: cell size, wave
  speed, time step, grid height).

Angles are given in the case's units (``"30 deg"``, a bare number is radians as everywhere in case files);
the deck's options take degrees, converted where the stage is called.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from ..errors import InputError
from .schema import Section, key

PLACEMENTS = ("paper", "midlayer")
VERTICAL_VELOCITIES = ("zero", "terrain")
PROFILES = ("uniform", "bagnold")
GROUNDS = ("friction", "noslip", "slip")
GROUND_DEPTHS = ("local", "incoming")
GROUND_SHEARS = ("wet", "contact")
CONTACTS = ("slip", "noslip")
MATERIAL_MODELS = ("dampm", "kratos")
DECK_RHEOLOGIES = ("water", "frictionless", "coulomb", "voellmy", "bingham", "herschel_bulkley")
GENERATIONS = (9, 10)


def check_box(box, *, name, file=None):
    """A plan box ``[xmin, ymin, xmax, ymax]`` with ``min < max`` (a polygon file is checked where it is read)."""
    if isinstance(box, list) and not (box[0] < box[2] and box[1] < box[3]):
        raise InputError(f"{box} must be [xmin, ymin, xmax, ymax] with xmin < xmax and ymin < ymax", file=file,
                         field=name, fix=f"write it as [{min(box[0], box[2]):g}, {min(box[1], box[3]):g}, "
                                         f"{max(box[0], box[2]):g}, {max(box[1], box[3]):g}]")


@dataclasses.dataclass
class ConvertSection(Section):
    """Algorithm 2: the runout's columns (or a particle file's) to 3D points (`dampm convert`)."""

    spacing_z: float = key(doc="vertical spacing r of the 3D points: M_p = max(1, floor(h_p / r)) per column (--spacing-z)", dim="length", lo=0.0, lo_open=True)
    region: list | Path | None = key(None, doc="Ω3D: convert only the columns inside this box [xmin, ymin, xmax, ymax] (map coordinates) or polygon file; the others are reported (--region)", kind="box_or_path", dim="length")
    placement: str = key("paper", doc="paper: eq. (2), from the terrain to the free surface; midlayer: slice centroids (--placement)", kind="str", choices=PLACEMENTS)
    vertical_velocity: str = key("zero", doc="zero (the paper's) or terrain: w = u . grad Z (--vertical-velocity)", kind="str", choices=VERTICAL_VELOCITIES)
    profile: str = key("uniform", doc="vertical velocity profile, both keep the column's momentum exactly (--profile)", kind="str", choices=PROFILES)
    k0: float = key(0.5, doc="lateral earth pressure at rest of the geostatic stress (--k0)", lo=0.0)
    drop_nonfinite: bool = key(False, doc="leave out columns with NaN/Inf, their mass reported (--drop-nonfinite)", kind="bool")
    source: Path | None = key(None, doc="the columns to convert when the case has no runout: a checkpoint, run folder or particle file (dampm chain; default: the runout's final checkpoint, else the particles the case makes)", kind="path")
    dtm: Path | None = key(None, doc="terrain of the columns (--dtm; default: the one recorded with them)", kind="path")
    formats: list = key(["h5"], doc="h5 (always), csv, json (--format)", kind="strs")

    def validate(self, *, name, file=None):
        check_box(self.region, name=f"{name}.region", file=file)
        for f in self.formats:
            if f not in ("h5", "csv", "json"):
                raise InputError(f"unknown format '{f}'", file=file, field=f"{name}.formats", fix="choose from h5, csv, json")


@dataclasses.dataclass
class KratosSection(Section):
    """The KRATOS MPM deck of the 3D impact (`dampm kratos-deck`) and its run (`dampm kratos-run`)."""

    barrier: str = key("none", doc="barrier: a line/polygon file (relative to the case file), an L-shape spec 'L:x=..,y=..,height=..,leg1=..,leg2=..,thickness=..', or 'none' (--barrier)", kind="str")
    barrier_height: float | None = key(None, doc="barrier height above the ground, overrides the file's attributes / Z (--barrier-height; DeckOptions.barrier_height)", dim="length", lo=0.0, lo_open=True)
    barrier_thickness: float | None = key(None, doc="barrier thickness, crest width (--barrier-thickness)", dim="length", lo=0.0, lo_open=True)
    barrier_slope: float | None = key(None, doc="barrier side slope, 90 deg: vertical walls (--barrier-slope, degrees in the deck)", dim="angle", lo=0.0, lo_open=True, hi=1.5707963267948966)
    barrier_contact: str = key("slip", doc="barrier faces: contact along their normals (slip) or every component fixed (noslip) (--barrier-contact)", kind="str", choices=CONTACTS)
    barrier_friction: float = key(0.0, doc="Coulomb friction of slip contact on the barrier (--barrier-friction)", lo=0.0, hi=10.0)
    remove_inside: bool = key(False, doc="drop points inside the barrier, reported, instead of refusing (--remove-inside)", kind="bool")
    dtm: Path | None = key(None, doc="terrain of the deck (--dtm; default: the runout's: terrain.path, or the terrain.tif a generated terrain was written to)", kind="path")
    crs: str | None = key(None, doc="CRS of a DTM without one (--crs; default: the points')", kind="str")
    points: Path | None = key(None, doc="3D point file when the case has no [convert] (dampm chain; default: the conversion's output)", kind="path")
    cell: float | None = key(None, doc="plan cell size (--cell; default: 2 x the median point size)", dim="length", lo=0.0, lo_open=True)
    cell_z: float | None = key(None, doc="largest layer height (--cell-z; default: cell)", dim="length", lo=0.0, lo_open=True)
    layers_in_flow: int = key(4, doc="node layers over the incoming flow depth (--layers-in-flow; 0: uniform layers of cell_z)", kind="int", lo=0, hi=64)
    layer_growth: float = key(1.25, doc="growth factor of the layers above them (--layer-growth)", lo=1.0, hi=2.0)
    grid_angle: float | None = key(None, doc="plan rotation of the grid (--grid-angle; default: aligned with the barrier)", dim="angle")
    margin: float | None = key(None, doc="added around the points and the barrier (--margin; default: 3 cells)", dim="length", lo=0.0)
    region: list | None = key(None, doc="the 3D region, the grid's plan extent [xmin, ymin, xmax, ymax] (--region; default: points + barrier + margin)", kind="floats", dim="length", length=4)
    grid_height: float | None = key(None, doc="grid height above the ground (--grid-height; default: the run-up estimate)", dim="length", lo=0.0, lo_open=True)
    runup_factor: float = key(1.5, doc="safety factor of the run-up estimate (--runup-factor)", lo=0.0, lo_open=True)
    sides: str = key("open", doc="grid faces: open, walls (the lateral faces by the flow direction), or FACE=KIND,... (--sides)", kind="str")
    ground: str = key("friction", doc="bottom: contact with the rheology's basal friction, every component fixed, or contact without friction (--ground)", kind="str", choices=GROUNDS)
    ground_depth: str = key("local", doc="flow depth of a mud's viscous wall shear on the friction ground: over each node, every step, or the incoming flow's for the whole ground (--ground-depth)", kind="str", choices=GROUND_DEPTHS)
    ground_shear: str = key("wet", doc="where the friction ground's drag, yield stress and viscous wall shear act: every ground node under material, or only where it moves into the ground (--ground-shear)", kind="str", choices=GROUND_SHEARS)
    ground_smoothing: float = key(0.0, doc="standard deviation of a Gaussian smoothing the DTM under the grid; the points keep their height above the ground (--ground-smoothing; 0: the DTM as it is)", dim="length", lo=0.0)
    rheology: str | None = key(None, doc="material of the deck (--rheology; default: the run's, recorded with the points, else water)", kind="str", choices=DECK_RHEOLOGIES)
    mu: float | None = key(None, doc="Coulomb friction coefficient (--mu)", lo=0.0)
    xi: float | None = key(None, doc="Voellmy turbulence coefficient (--xi)", dim="acceleration", lo=0.0, lo_open=True)
    tau_y: float | None = key(None, doc="yield stress (--tau-y)", dim="pressure", lo=0.0)
    viscosity: float | None = key(None, doc="dynamic viscosity (--viscosity)", dim="viscosity", lo=0.0)
    wave_speed: float | None = key(None, doc="wave speed of the weakly compressible material (--wave-speed; default max(10 v_ref, 10 m/s))", dim="speed", lo=0.0, lo_open=True)
    material_model: str = key("dampm", doc="the deck's rate-form material models or KRATOS's constitutive laws (--material-model)", kind="str", choices=MATERIAL_MODELS)
    internal_friction: float | None = key(None, doc="granular internal friction angle (--internal-friction; default atan mu)", dim="angle", lo=0.0, lo_open=True, hi=1.5707963267948966)
    cohesion: float = key(0.0, doc="cohesion of granular material (--cohesion)", dim="pressure", lo=0.0)
    compaction_pressure: float | None = key(None, doc="granular compaction cap: mean pressure at which the material starts to compact (--compaction-pressure; with compacted_density)", dim="pressure", lo=0.0, lo_open=True)
    compacted_density: float | None = key(None, doc="granular compaction cap: the density it compacts towards (--compacted-density; with compaction_pressure)", dim="density", lo=0.0, lo_open=True)
    bulk_viscosity: float = key(0.5, doc="artificial bulk viscosity of the material models, damps acoustic ringing (--bulk-viscosity; 0 none)", lo=0.0)
    smagorinsky: float = key(0.15, doc="Smagorinsky constant of the fluids' subgrid eddy viscosity (--smagorinsky; 0 none)", lo=0.0)
    law: str | None = key(None, doc="a constitutive law of the installed KRATOS for every material (--law)", kind="str")
    parameters: dict = key({}, doc="law parameters NAME = number (--param NAME=VALUE)", kind="table")
    materials: Path | None = key(None, doc="per material id: a JSON file {\"0\": {\"law\": ..., \"parameters\": {...}}} (--materials)", kind="path")
    check_laws: bool = key(True, doc="check the laws and parameters with the installed KRATOS (off: --no-kratos-check)", kind="bool")
    end_time: float = key(5.0, doc="simulated time of the 3D phase (--end-time)", dim="time", lo=0.0, lo_open=True)
    time_step: float | None = key(None, doc="time step (--time-step; default: the CFL limit of the wave speed)", dim="time", lo=0.0, lo_open=True)
    cfl: float = key(0.3, doc="Courant number of the default time step (--cfl)", lo=0.0, lo_open=True, hi=1.0)
    output_interval: float | None = key(None, doc="ParaView output interval (--output-interval; default end_time / 20)", dim="time", lo=0.0, lo_open=True)
    gravity: float = key(9.81, doc="gravity (--gravity)", dim="acceleration", lo=0.0, lo_open=True)
    filter_window: float | None = key(None, doc="window of the reported force (--filter-window; default and minimum: three acoustic periods)", dim="time", lo=0.0, lo_open=True)
    generation: int = key(10, doc="KRATOS generation of the deck: 10 (MPMApplication 10.4) or 9 (ParticleMechanicsApplication 9.4) (--kratos; DeckOptions.kratos)", kind="int", choices=GENERATIONS)
    vtk: bool = key(False, doc="also KRATOS's own VTK output of the points (--kratos-vtk)", kind="bool")
    energy: bool = key(False, doc="also KRATOS's energy output, KRATOS 10 only (--kratos-energy)", kind="bool")
    run: bool = key(True, doc="dampm chain: run the deck in KRATOS after writing it (dampm kratos-run)", kind="bool")
    python: Path | None = key(None, doc="the Python that runs the deck, with its KRATOS generation (kratos-run --kratos-python; default: this one)", kind="path")
    threads: int | None = key(None, doc="OpenMP threads of KRATOS (kratos-run --threads; default: OMP_NUM_THREADS, else 1)", kind="int", lo=1)
    timeout: float | None = key(None, doc="kill the KRATOS run after this wall time (kratos-run --timeout)", dim="time", lo=0.0, lo_open=True)
    plot: bool = key(True, doc="write run/force.png (off: kratos-run --no-plot)", kind="bool")

    def validate(self, *, name, file=None):
        check_box(self.region, name=f"{name}.region", file=file)
        for k, v in self.parameters.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(f"law parameter {k} must be a number, got {v!r}", file=file,
                                 field=f"{name}.parameters.{k}", fix=f"e.g. {k} = 2e7")
        if self.energy and self.generation == 9:
            raise InputError("KRATOS 9 has no energy output process", file=file, field=f"{name}.energy",
                             fix=f"set {name}.energy = false, or {name}.generation = 10")

    def barrier_spec(self, base: Path | None):
        """The ``--barrier`` value: 'none' as None, an L-shape as it is, a file relative to ``base``."""
        b = self.barrier.strip()
        if b.lower() == "none":
            return None
        if b.upper().startswith("L:"):
            return b
        p = Path(b).expanduser()
        return str((base / p).resolve() if base is not None and not p.is_absolute() else p)


@dataclasses.dataclass
class CoupleSection(Section):
    """Two-way coupling of the runout and the 3D phase over time (`dampm couple`, docs/coupling.md)."""

    region: list | Path = key(doc="Ω3D, the 3D region: a box [xmin, ymin, xmax, ymax] (map coordinates) or a polygon file; columns in it become 3D points at every exchange, 3D points outside it return to the runout", kind="box_or_path", dim="length")
    interval: float = key(doc="exchange interval Δt_c between the depth-averaged and the 3D model (at least KRATOS's time step, at most time.end)", dim="time", lo=0.0, lo_open=True)
    start: float | None = key(None, doc="time of the first exchange (default: the first runout step after which a column is inside Ω3D; later: the columns wait in the runout until then)", dim="time", lo=0.0)
    margin: float | None = key(None, doc="the KRATOS grid extends this far beyond Ω3D, so that points leaving Ω3D during an interval are still in the grid at the exchange (default: max(3 cells, 1.5 x the fastest speed at the first exchange x interval); kratos.region replaces it)", dim="length", lo=0.0)
    column_spacing: float | None = key(None, doc="lattice spacing of the inverse conversion, 3D points back to columns (default: the runout's column spacing, sqrt of the median initial column area)", dim="length", lo=0.0, lo_open=True)
    balance_tolerance: float = key(1e-9, doc="relative mass balance (runout + KRATOS + outflows = initial mass) required at every exchange; beyond it the run stops with a ConservationError", lo=0.0, lo_open=True)

    def validate(self, *, name, file=None):
        check_box(self.region, name=f"{name}.region", file=file)


#: the sections of the later stages, in the order ``dampm chain`` runs them
CHAIN_SECTIONS = {"convert": ConvertSection, "kratos": KratosSection, "couple": CoupleSection}


#: the stages of a chain, in the order they run
STAGES = ("particles", "run", "convert", "kratos", "couple")


@dataclasses.dataclass
class ChainCase:
    """A whole case file: every stage it holds, validated (see the module docstring).

    Attributes
    ----------
    particles : ParticlesCase or None
        The particles of a case without a runout (no ``[time]``): ``dampm particles``.
    run : RunCase or None
        The runout (a case with ``[time]``): ``dampm run``.
    convert, kratos, couple : Section or None
    source : Path or None
    base : Path
        The folder relative paths are taken from.
    overrides : list of str
    """

    particles: object
    run: object
    convert: ConvertSection | None
    kratos: KratosSection | None
    couple: CoupleSection | None
    source: Path | None
    base: Path
    overrides: list

    @classmethod
    def from_dict(cls, data: dict, *, file=None, base=None, overrides=()):
        from .cases import ParticlesCase
        from .run import RunCase
        from .schema import apply_overrides, case_prologue
        raw = apply_overrides(dict(data), overrides)   # to see which sections there are (--set may add one)
        run = particles = None
        if "time" in raw:
            run = RunCase.from_dict(data, file=file, base=base, overrides=overrides)
        elif "terrain" in raw:
            particles = ParticlesCase.from_dict(data, file=file, base=base, overrides=overrides)
        mine, base = case_prologue(data, CHAIN_SECTIONS, file=file, base=base, overrides=overrides)
        sec = {name: s.from_dict(mine[name], name=name, file=file, base=base) if name in mine else None
               for name, s in CHAIN_SECTIONS.items()}
        case = cls(particles, run, **sec, source=Path(file).resolve() if file else None, base=base,
                   overrides=list(overrides))
        case._check_inputs(file)
        return case

    @classmethod
    def load(cls, path, overrides=()):
        from .schema import read_toml
        return cls.from_dict(read_toml(path), file=path, overrides=overrides)

    def stages(self) -> list[str]:
        """The stages this case holds, in order (:data:`STAGES`)."""
        have = {"particles": self.particles is not None, "run": self.run is not None,
                "convert": self.convert is not None, "kratos": self.kratos is not None,
                "couple": self.couple is not None}
        return [s for s in STAGES if have[s]]

    @property
    def terrain(self):
        """The ``[terrain]`` section of the case (None for a case of later stages only)."""
        first = self.run or self.particles
        return first.terrain if first is not None else None

    def _check_inputs(self, file):
        """Every stage has its input: from the stage before it, or a key naming a file."""
        if not self.stages():
            raise InputError("the case holds no stage", file=file, field="time",
                             fix="add [terrain], [release], [particles] (dampm particles), [time] for a runout, "
                                 "[convert] and [kratos] for the 3D phase")
        if self.convert is not None and self.run is None and self.particles is None and self.convert.source is None:
            raise InputError("[convert] has no columns to convert: the case has no runout and no particles",
                             file=file, field="convert.source",
                             fix="add convert.source = \"run/\" (a run folder, checkpoint or particle file), or the "
                                 "runout's sections ([terrain], [release], [particles], [time])")
        if self.kratos is not None and self.convert is None and self.kratos.points is None:
            raise InputError("[kratos] has no 3D points: the case has no [convert] section", file=file,
                             field="kratos.points", fix="add [convert] with spacing_z = ..., or kratos.points = "
                                                        "\"points3d.h5\"")
        t = self.terrain
        if self.kratos is not None and self.kratos.dtm is None and (t is None or (t.path is None and self.run is None)):
            raise InputError("the deck needs its terrain as a file", file=file, field="kratos.dtm",
                             fix="add kratos.dtm = \"dtm.tif\" (a runout writes a generated terrain to terrain.tif "
                                 "in its folder and the deck takes it from there)")
