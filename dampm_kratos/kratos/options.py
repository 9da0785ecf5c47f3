"""Options of a KRATOS deck (:class:`DeckOptions`), with their documented defaults and checks."""
from __future__ import annotations

import dataclasses
import math

from ..errors import InputError

GROUNDS = ("noslip", "friction", "slip")
#: where the ground contact takes a yield-stress fluid's flow depth for its viscous wall shear
GROUND_DEPTHS = ("local", "incoming")
#: where the ground's rate and yield resistance acts (--ground-shear)
GROUND_SHEARS = ("wet", "contact")
CONTACTS = ("slip", "noslip")
FACES = ("xmin", "xmax", "ymin", "ymax")
FLOW_FACES = ("upstream", "downstream", "left", "right", "lateral")
SIDE_KINDS = ("open", "wall")
MATERIAL_MODELS = ("dampm", "kratos")


def parse_sides(spec) -> dict:
    """``--sides`` as {face or flow face: 'open' | 'wall'}.

    ``open`` (every face open), ``walls`` (the lateral faces are free-slip walls, the upstream and
    downstream faces open: the default follows the flow), or a comma list of ``FACE=KIND`` with FACE one
    of xmin, xmax, ymin, ymax (the grid's own faces) or upstream, downstream, left, right, lateral (by the
    mean flow direction), KIND ``open`` or ``wall``.
    """
    if spec is None:
        return {}
    if isinstance(spec, dict):
        items = dict(spec)
    else:
        t = str(spec).strip().lower()
        if t in ("open", ""):
            return {}
        if t in ("walls", "wall"):
            return {"lateral": "wall"}
        items = {}
        for it in filter(None, (s.strip() for s in t.split(","))):
            if "=" not in it:
                raise InputError(f"--sides expects open, walls or FACE=KIND pairs, got {it!r}", field="--sides",
                                 fix="e.g. --sides walls, or --sides left=wall,right=wall,downstream=open")
            k, v = (s.strip() for s in it.split("=", 1))
            items[k] = v
    out = {}
    for k, v in items.items():
        v = {"walls": "wall"}.get(v, v)
        if k not in FACES + FLOW_FACES:
            raise InputError(f"unknown side {k!r} in --sides", field="--sides",
                             fix=f"faces: {', '.join(FACES + FLOW_FACES)}")
        if v not in SIDE_KINDS:
            raise InputError(f"unknown kind {v!r} for side {k} in --sides", field="--sides", fix="open or wall")
        out[k] = v
    return out


@dataclasses.dataclass
class DeckOptions:
    """Options of a deck (every one has a documented default; see docs/kratos.md).

    Attributes
    ----------
    cell : float, m
        Plan size of the grid cells (default: twice the median point size V^(1/3), 2 significant digits);
        the node lines are piecewise uniform so that node planes fall on the 3D region's edges and the
        barrier's faces (the cells are then within a few % of ``cell``).
    cell_z : float, m
        Largest layer height (default: ``cell``).
    layers_in_flow : int
        Node layers over the incoming flow depth near the ground (default 4): the layers grow from
        ``depth / layers_in_flow`` to ``cell_z`` by ``layer_growth``; 0: uniform layers of ``cell_z``.
    layer_growth : float
        Growth factor of graded layers (default 1.25).
    margin : float, m
        Added around the points and the barrier (default: 3 cells).
    region : (xmin, ymin, xmax, ymax), map m
        The 3D region (the grid's plan extent) instead of the points + barrier + margin.
    grid_angle : float, degrees, optional
        Rotation of the grid in plan (default: aligned with the barrier's longest segment, 0 without
        a barrier).
    grid_height : float, m
        Height of the grid above the ground (default: the run-up estimate).
    runup_factor : float
        Safety factor of the run-up estimate ``(h + v²/2g)``.
    sides : str or dict
        Lateral faces of the grid (:func:`parse_sides`): ``open`` (default), ``walls`` (lateral faces
        free-slip walls, upstream and downstream open), or per face.
    ground : 'friction' | 'noslip' | 'slip'
        Bottom: contact along the terrain's normal with the basal friction of the runout's rheology
        (Coulomb μ, Voellmy μ and ξ, yield stress τ_y; none for water) — the default; every component
        fixed (no slip); or contact without friction.
    ground_depth : 'local' | 'incoming'
        Flow depth ``h`` of a Bingham or Herschel–Bulkley mud's viscous wall shear on the friction ground
        (``3 η |v_t| / h``, the runout's basal law): the depth of the points over each ground node, every
        step (default, as the depth-averaged solver takes its nodal thickness), or one depth for the whole
        ground, the incoming flow's (the 90 % mass quantile of the handed-over thickness; the rule before
        2026-12-25).
    ground_shear : 'wet' | 'contact'
        Where the friction ground's resistance other than Coulomb's (Voellmy's turbulent drag, the yield
        stress, a mud's viscous wall shear) acts: at every ground node under material (default; the
        depth-averaged solver applies its basal law under the whole flow), or only at the nodes whose
        material moves into the ground this step (the rule before 2026-12-25). Coulomb friction always
        comes from the normal impulse.
    ground_smoothing : float, m
        Standard deviation of a Gaussian that smooths the DTM before the grid samples it (0: the DTM as
        it is, the default). The points keep their height above the ground and their velocity its
        tangency; the end state is in the smoothed frame (:mod:`.ground_smoothing`).
    barrier_contact : 'slip' | 'noslip'
        Barrier faces: contact along their normals (the material slides and may separate; default), or
        every component of the barrier's nodes fixed.
    barrier_friction : float
        Coulomb coefficient of slip contact on the barrier faces (default 0).
    material_model : 'dampm' | 'kratos'
        The deck's own rate-form material models (default; they hold for any duration) or KRATOS's
        constitutive laws (the mapping of docs/kratos.md; ``law``/``materials`` choose them).
    internal_friction : float, degrees, optional
        Internal friction angle of granular material (default: atan μ of the rheology).
    cohesion : float, Pa
        Cohesion of granular material (default 0).
    compaction_pressure : float, Pa, optional
        With ``compacted_density``: the compaction cap of the granular material (deck material model
        ``drucker_prager``): the mean pressure ``p_c0`` at which the material starts to compact.
    compacted_density : float, kg/m3, optional
        The density the granular material compacts towards (the cap rises without bound there;
        ``p_c(ρ) = p_c0 (ρ_max − ρ_0) / (ρ_max − ρ)``, ρ_0 the points' density). Both unset: no cap.
    bulk_viscosity : float
        Linear artificial bulk viscosity ``c_q`` of the deck material models (default 0.5): damps the
        acoustic ringing of the weakly compressible material (``q = −c_q ρ c Δ tr D`` in compression).
    smagorinsky : float
        Smagorinsky constant of the fluids' subgrid eddy viscosity (default 0.15; 0: none): the energy a
        breaking bore or a splash loses to turbulence below the grid scale.
    end_time, time_step, cfl, output_interval : s, s, -, s
    gravity : m/s2
    wave_speed : m/s
        Wave speed of the weakly compressible material (default ``max(10 v_ref, 10)``).
    filter_window : float, s, optional
        Window of the reported (filtered) force (default and minimum: three acoustic periods
        ``4 h_ref / c``).
    rheology : dict
        ``{"model": ..., "mu":..., "xi":..., "tau_y":..., "viscosity":...}`` (default: the run's,
        recorded in the points' source file; water if none is recorded).
    law, parameters : str, dict
        A KRATOS constitutive law and parameters for every material (implies ``material_model='kratos'``).
    materials : dict
        Per material id (or 'default'): ``{"law", "parameters"}`` or ``{"rheology", "mu", ...}``.
    remove_inside : bool
        Drop material points inside the barrier at the start (reported) instead of refusing.
    barrier_height, barrier_thickness, barrier_slope : float, m, m, degrees
        Override the attributes of a barrier file (or complete an L-shape spec).
    max_cells : int
        Refuse a grid of more cells (a run-up estimate from wrong speeds would otherwise fill the disk).
    check_kratos : bool
        Check the laws and parameters with the installed KRATOS (needs KRATOS).
    decimals : int
        Decimals of coordinates in the .mdpa files.
    kratos : int
        KRATOS generation of the deck: 10 (MPMApplication 10.4.x, default) or 9
        (ParticleMechanicsApplication 9.4.x); :mod:`.generations` holds the names each accepts.
    kratos_vtk : bool
        Add KRATOS's own VTK output of the material points (``run/kratos_vtk/``, legacy VTK files that
        ParaView reads), every ``output_interval``, beside this package's ParaView series.
    kratos_energy : bool
        Add KRATOS's energy output (``run/kratos_energy.dat``: potential, kinetic, strain, total energy
        every step); KRATOS 10 only.
    """

    cell: float | None = None
    cell_z: float | None = None
    layers_in_flow: int = 4
    layer_growth: float = 1.25
    margin: float | None = None
    region: tuple | None = None
    grid_angle: float | None = None
    grid_height: float | None = None
    runup_factor: float = 1.5
    sides: object = "open"
    ground: str = "friction"
    ground_depth: str = "local"
    ground_shear: str = "wet"
    ground_smoothing: float = 0.0
    barrier_contact: str = "slip"
    barrier_friction: float = 0.0
    material_model: str = "dampm"
    internal_friction: float | None = None
    cohesion: float = 0.0
    compaction_pressure: float | None = None
    compacted_density: float | None = None
    bulk_viscosity: float = 0.5
    smagorinsky: float = 0.15
    end_time: float = 5.0
    time_step: float | None = None
    cfl: float = 0.3
    output_interval: float | None = None
    gravity: float = 9.81
    wave_speed: float | None = None
    filter_window: float | None = None
    rheology: dict | None = None
    law: str | None = None
    parameters: dict = dataclasses.field(default_factory=dict)
    materials: dict | None = None
    remove_inside: bool = False
    check_kratos: bool = True
    decimals: int = 6
    barrier_height: float | None = None
    barrier_thickness: float | None = None
    barrier_slope: float | None = None
    max_cells: int = 20_000_000
    kratos: int = 10
    kratos_vtk: bool = False
    kratos_energy: bool = False

    def check(self):
        def pos(name, v, allow_none=True):
            if v is None and allow_none:
                return
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 and math.isfinite(v)):
                raise InputError(f"{name} must be a positive number, got {v!r}", field=f"--{name.replace('_', '-')}")
        for name in ("cell", "cell_z", "grid_height", "time_step", "output_interval", "wave_speed",
                     "barrier_height", "barrier_thickness", "filter_window"):
            pos(name, getattr(self, name))
        pos("end_time", self.end_time, False)
        pos("cfl", self.cfl, False)
        pos("runup_factor", self.runup_factor, False)
        pos("gravity", self.gravity, False)
        if self.margin is not None and not (self.margin >= 0):
            raise InputError(f"margin must be >= 0, got {self.margin}", field="--margin")
        self.sides_spec = parse_sides(self.sides)
        if self.ground not in GROUNDS:
            raise InputError(f"ground must be one of {', '.join(GROUNDS)}, got {self.ground!r}", field="--ground")
        if self.ground_depth not in GROUND_DEPTHS:
            raise InputError(f"ground depth must be one of {', '.join(GROUND_DEPTHS)}, got {self.ground_depth!r}",
                             field="--ground-depth")
        if self.ground_shear not in GROUND_SHEARS:
            raise InputError(f"ground shear must be one of {', '.join(GROUND_SHEARS)}, got {self.ground_shear!r}",
                             field="--ground-shear")
        if not (isinstance(self.ground_smoothing, (int, float)) and not isinstance(self.ground_smoothing, bool)
                and 0 <= self.ground_smoothing < 1e4):
            raise InputError(f"ground smoothing must be a length >= 0 m, got {self.ground_smoothing!r}",
                             field="--ground-smoothing", fix="e.g. 10 (m, a Gaussian's standard deviation), or 0 for none")
        if self.barrier_contact not in CONTACTS:
            raise InputError(f"barrier contact must be 'slip' or 'noslip', got {self.barrier_contact!r}",
                             field="--barrier-contact")
        if not (isinstance(self.barrier_friction, (int, float)) and 0 <= self.barrier_friction < 10):
            raise InputError(f"barrier friction must be a coefficient in [0, 10), got {self.barrier_friction!r}",
                             field="--barrier-friction")
        if self.material_model not in MATERIAL_MODELS:
            raise InputError(f"material model must be 'dampm' or 'kratos', got {self.material_model!r}",
                             field="--material-model")
        if not (isinstance(self.layers_in_flow, int) and 0 <= self.layers_in_flow <= 64):
            raise InputError(f"layers in the flow must be an integer 0..64, got {self.layers_in_flow!r}",
                             field="--layers-in-flow", fix="4 or more resolve the flow depth; 0 gives uniform layers")
        if not (1.0 <= self.layer_growth <= 2.0):
            raise InputError(f"layer growth must be in [1, 2], got {self.layer_growth}", field="--layer-growth")
        if self.internal_friction is not None and not (0 < self.internal_friction < 90):
            raise InputError(f"internal friction must be an angle in (0, 90) degrees, got {self.internal_friction}",
                             field="--internal-friction")
        if not (isinstance(self.cohesion, (int, float)) and 0 <= self.cohesion < 1e12):
            raise InputError(f"cohesion must be >= 0 Pa, got {self.cohesion!r}", field="--cohesion")
        if (self.compaction_pressure is None) != (self.compacted_density is None):
            given, missing = (("--compaction-pressure", "--compacted-density") if self.compacted_density is None
                              else ("--compacted-density", "--compaction-pressure"))
            raise InputError(f"the compaction cap needs both {given} and {missing}", field=missing,
                             fix=f"give {missing} too (e.g. --compaction-pressure 20000 --compacted-density 450 "
                                 "for dry avalanche snow of 200 kg/m3), or neither (no cap)")
        if self.compaction_pressure is not None:
            if not (math.isfinite(self.compaction_pressure) and self.compaction_pressure > 0):
                raise InputError(f"compaction pressure must be > 0 Pa, got {self.compaction_pressure!r}",
                                 field="--compaction-pressure")
            if not (math.isfinite(self.compacted_density) and self.compacted_density > 0):
                raise InputError(f"compacted density must be > 0 kg/m3, got {self.compacted_density!r}",
                                 field="--compacted-density")
        for name, hi in (("bulk_viscosity", 5.0), ("smagorinsky", 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= hi):
                raise InputError(f"{name.replace('_', ' ')} must be in [0, {hi:g}], got {v!r}",
                                 field=f"--{name.replace('_', '-')}")
        if self.grid_angle is not None and not math.isfinite(self.grid_angle):
            raise InputError(f"grid angle must be a number of degrees, got {self.grid_angle}", field="--grid-angle")
        if self.cfl > 1:
            raise InputError(f"cfl must be <= 1, got {self.cfl}", field="--cfl")
        from . import generations
        gen = generations.get(self.kratos, field="--kratos")
        self.kratos = gen.number
        if self.kratos_energy and gen.energy_output_process is None:
            other = [g for g in generations.GENERATIONS.values() if g.energy_output_process]
            raise InputError(f"{gen.label} has no energy output process (KRATOS's mpm_write_energy_output_process "
                             f"is in {', '.join(g.label for g in other)} only)", field="--kratos-energy",
                             fix=f"leave out --kratos-energy for a --kratos {gen.number} deck, or write the deck "
                                 f"with --kratos {other[0].number}")
        if self.region is not None and (len(self.region) != 4 or self.region[0] >= self.region[2]
                                        or self.region[1] >= self.region[3]):
            raise InputError(f"region must be xmin,ymin,xmax,ymax with min < max, got {self.region}", field="--region")

    @property
    def uses_kratos_laws(self) -> bool:
        return self.material_model == "kratos" or bool(self.law) or bool(self.materials and any(
            "law" in v or "parameters" in v for v in self.materials.values() if isinstance(v, dict))) or bool(self.parameters)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if d["region"] is not None:
            d["region"] = list(d["region"])
        return d
