"""The ``dampm kratos-deck`` and ``dampm kratos-run`` subcommands (parsers and handlers).

:func:`add_subcommands` is called by :func:`dampm_kratos.cli.build_parser`; the handlers only parse
flags into :class:`~dampm_kratos.kratos.deck.DeckOptions` and call the library.
"""
from __future__ import annotations

import json
import sys
import textwrap

from ..errors import InputError
from .options import GROUND_DEPTHS, GROUND_SHEARS

DECK_HELP = textwrap.dedent("""\
    A KRATOS MPM deck for the 3D impact phase, for either KRATOS generation (--kratos 10:
    MPMApplication 10.4.x, the default; --kratos 9: ParticleMechanicsApplication 9.4.x). Every 3D material point becomes one small
    hexahedral body element (a cube of its volume) with one material point at its centroid, whose
    velocity, mass, volume and start stress the deck's processes set at start-up. The background grid
    follows the terrain and is aligned in plan with the barrier (node planes on its faces and at its
    crest height, on the 3D region's edges); its layers resolve the incoming flow depth (4 layers by
    default). Boundaries: the ground as contact along the terrain's normal with the basal friction of
    the runout's rheology (--ground friction; noslip fixes every component; slip has no friction), the
    barrier's faces as contact along their normals (--barrier-contact slip) or fixed (noslip), the
    grid's lateral faces open or free-slip walls (--sides; never a wall where the flow enters). The
    material follows the deck's own rate-form models (weakly compressible fluid for water, Herschel-
    Bulkley fluid for mud, Drucker-Prager for granular flows), which hold for any duration; --law or
    --material-model kratos use KRATOS's constitutive laws instead.

    The deck is self-contained: it runs with nothing but KRATOS installed (cd DECK && python
    MainKratos.py); its processes are a copy of this package's (dampm_processes/, KRATOS + numpy only).

    --barrier is a line or polygon file (GeoJSON, Shapefile; attributes height, thickness, slope or
    vertex Z as crest elevation, as AvaFrame's dam files), or an L-shape:
      L:x=X,y=Y,height=H,leg1=L1,leg2=L2,thickness=T[,angle=DEG][,slope=DEG]
    (corner at X, Y; leg 1 along DEG counter-clockwise from east, leg 2 at DEG + 90), or 'none'.

    The force on the barrier is what the contact applies (exact), per segment (each leg of an L, each
    edge of a polygon); the reported peak is filtered over three acoustic periods of the wave speed.

    Output (deterministic): ProjectParameters.json, materials.json, body.mdpa, grid.mdpa, state/,
    MainKratos.py, dampm_processes/, barrier.vtu (ParaView), manifest.json (inputs with sha256,
    versions, KRATOS generation and names, totals, the barrier requested and as modelled, estimates,
    warnings, sha256 of every file). Details: docs/kratos.md.

    examples:
      dampm kratos-deck points.h5 --dtm dtm.tif --barrier wall.geojson --barrier-height 5 -o deck/
      dampm kratos-deck points.h5 --dtm dtm.tif --barrier wall.geojson --barrier-height 5 --kratos 9 -o deck9/
      dampm kratos-deck points.h5 --dtm avaKot.asc --crs EPSG:31287 --barrier DAM/dam.shp \\
          --barrier-thickness 4 --rheology coulomb --mu 0.4 --kratos-vtk -o deck/
      dampm kratos-deck points.h5 --dtm dtm.tif --barrier L:x=300,y=500,height=20,leg1=100,leg2=100,thickness=3 \\
          --rheology bingham --tau-y 500 --viscosity 50 --sides walls -o deck/

    exit codes: 0 done, 2 bad input (the message names the file, the field and a fix).
    """)

RUN_HELP = textwrap.dedent("""\
    Runs a deck in KRATOS in a child process: PYTHON DECK/MainKratos.py, with PYTHON this Python or
    --kratos-python (any Python with the deck's KRATOS generation and numpy: a second environment with
    the KRATOS 9.4.5 wheels, a user's own build). Before the run: the manifest's keys and every file's
    sha256 are checked (a hand-edited deck is refused unless --allow-edited), and the Python's KRATOS
    must be the deck's generation. Progress lines, the log in DECK/run/kratos.log, OMP_NUM_THREADS
    respected (default 1). The run is written aside (DECK/run.new/) and replaces DECK/run/ only when it
    finished: a failed run leaves the previous results in run/ and its own log in DECK/run.failed/,
    with a summary.json of the force and totals up to its last step, marked incomplete. A crash is
    reported with the step, the time and the last lines of the log. Results in DECK/run/ (the same for
    both generations): summary.json (mass in and out of the grid and where it left, points crossing the
    barrier, the filtered peak force on the barrier with its window and wave speed, per segment, tension,
    impulse, run-up, mass behind the barrier, per-step cost of KRATOS and of the deck's processes),
    force.csv (the contact's force on the barrier, ground and walls every step, with the momentum
    balance's check), force.png, pressure.png (pressure over the barrier's height at the peak),
    barrier_flow.png (run-up and mass behind the barrier over time), points/points.pvd (ParaView series
    of the material points), start_state.npy.

    examples:
      dampm kratos-run deck/
      dampm kratos-run deck9/ --kratos-python ~/kratos9/bin/python
      OMP_NUM_THREADS=2 dampm kratos-run deck/ --end-time 1.5 --json
      dampm info deck/ --json

    exit codes: 0 done, 2 bad deck, bad option or KRATOS stopped (message with step, time and log lines).
    """)


def _floats(text, flag, n):
    try:
        vals = [float(v) for v in str(text).replace(" ", "").split(",")]
    except ValueError:
        raise InputError(f"{flag} expects {n} comma-separated numbers, got {text!r}", field=flag) from None
    if len(vals) != n:
        raise InputError(f"{flag} expects {n} comma-separated numbers, got {len(vals)}", field=flag)
    return vals


def _params(items):
    out = {}
    for it in items or []:
        if "=" not in it:
            raise InputError(f"--param expects NAME=VALUE, got {it!r}", field="--param",
                             fix="e.g. --param YOUNG_MODULUS=2e7")
        k, v = it.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise InputError(f"--param {k.strip()} must be a number, got {v!r}", field="--param") from None
    return out


def _say(a):
    return (lambda m: None) if a.quiet else (lambda m: print(f"[dampm] {m}", file=sys.stderr, flush=True))


def cmd_kratos_deck(a) -> int:
    from pathlib import Path
    from .deck import DeckOptions, write_deck
    from .materials import read_materials_file
    rheo = {"model": a.rheology, "mu": a.mu, "xi": a.xi, "tau_y": a.tau_y, "viscosity": a.viscosity}
    opts = DeckOptions(cell=a.cell, cell_z=a.cell_z, margin=a.margin, layers_in_flow=a.layers_in_flow,
                       layer_growth=a.layer_growth, grid_angle=a.grid_angle,
                       region=tuple(_floats(a.region, "--region", 4)) if a.region else None,
                       grid_height=a.grid_height, runup_factor=a.runup_factor, sides=a.sides, ground=a.ground,
                       ground_depth=a.ground_depth, ground_shear=a.ground_shear,
                       ground_smoothing=a.ground_smoothing,
                       barrier_contact=a.barrier_contact, barrier_friction=a.barrier_friction,
                       material_model=a.material_model, internal_friction=a.internal_friction,
                       bulk_viscosity=a.bulk_viscosity, smagorinsky=a.smagorinsky, cohesion=a.cohesion,
                       compaction_pressure=a.compaction_pressure, compacted_density=a.compacted_density,
                       filter_window=a.filter_window,
                       end_time=a.end_time, time_step=a.time_step, cfl=a.cfl, output_interval=a.output_interval,
                       gravity=a.gravity, wave_speed=a.wave_speed,
                       rheology={k: v for k, v in rheo.items() if v is not None} or None,
                       law=a.law, parameters=_params(a.param),
                       materials=read_materials_file(a.materials) if a.materials else None,
                       remove_inside=a.remove_inside, check_kratos=not a.no_kratos_check,
                       kratos=a.kratos, kratos_vtk=a.kratos_vtk, kratos_energy=a.kratos_energy)
    barrier = None if a.barrier.lower() == "none" else a.barrier
    opts.barrier_height, opts.barrier_thickness, opts.barrier_slope = a.barrier_height, a.barrier_thickness, a.barrier_slope
    man = write_deck(a.points, a.dtm, barrier, Path(a.output), opts, crs=a.crs, progress=_say(a))
    say = _say(a)
    g, t = man["grid"], man["time"]
    say(f"deck {a.output} for {man['kratos']['application']} {man['kratos']['series']}.x: {man['totals']['count']} points, grid {g['nx']} x {g['ny']} x {g['nz']} "
        f"({g['elements']} cells, {g['height']:.3g} m high, run-up estimate {g['runup']['estimate']:.3g} m), "
        f"{t['steps']} steps of {t['time_step']:.3g} s, about {man['estimates']['seconds_total_1_thread']:.3g} s "
        f"of KRATOS on one thread")
    if a.json:
        print(json.dumps(man, default=str))
    return 0


def cmd_kratos_run(a) -> int:
    from .runner import run_deck
    s = run_deck(a.deck, a.end_time, threads=a.threads, progress=_say(a), timeout=a.timeout, plot=not a.no_plot,
                 kratos_python=a.kratos_python, allow_edited=a.allow_edited)
    _say(a)(f"done: t = {s['end_time']:.4g} s in {s['steps']} steps, {s['wall_time']:.1f} s; points "
            f"{s['points_start']} -> {s['points_end']} ({s['points_lost']} left the grid), crossing the barrier "
            f"{s['points_crossing_barrier']}, " + (f"peak force {s['peak_force']:.4g} N" if s.get("peak_force") is not None
                                                   else "no filtered peak force (the record is shorter than its window)")
            + f"; {a.deck}/run/summary.json")
    if a.json:
        print(json.dumps(s, default=str))
    return 0


def add_subcommands(sub, formatter):
    """Add ``kratos-deck`` and ``kratos-run`` to the ``dampm`` subparsers."""
    q = sub.add_parser("kratos-deck", help="KRATOS MPM deck from 3D points, a DTM and a barrier",
                       description=DECK_HELP, formatter_class=formatter)
    q.add_argument("points", metavar="PARTICLES3D", help="3D particle file (dampm convert -o OUT.h5)")
    g = q.add_argument_group("inputs")
    g.add_argument("--dtm", required=True, metavar="FILE", help="DTM (GeoTIFF or ESRI ASCII grid)")
    g.add_argument("--crs", help="CRS of a DTM without one (default: the points' CRS), e.g. EPSG:31287")
    g.add_argument("--barrier", required=True, metavar="FILE|L:...|none", help="barrier line/polygon file or L-shape spec")
    g.add_argument("--barrier-height", type=float, metavar="M", help="height above the ground (overrides attributes / Z)")
    g.add_argument("--barrier-thickness", type=float, metavar="M", help="thickness (crest width) [m]")
    g.add_argument("--barrier-slope", type=float, metavar="DEG", help="side slope [deg] (90: vertical walls)")
    g.add_argument("--barrier-contact", choices=("slip", "noslip"), default="slip",
                   help="barrier faces: contact along their normals (default), or every component fixed")
    g.add_argument("--barrier-friction", type=float, default=0.0, metavar="MU",
                   help="Coulomb friction of slip contact on the barrier (default 0)")
    g.add_argument("--remove-inside", action="store_true", help="drop points inside the barrier (reported) instead of refusing")
    g = q.add_argument_group("grid")
    g.add_argument("--cell", type=float, metavar="M", help="plan cell size (default: 2 x median point size)")
    g.add_argument("--cell-z", type=float, metavar="M", help="largest layer height (default: --cell)")
    g.add_argument("--layers-in-flow", type=int, default=4, metavar="N",
                   help="node layers over the incoming flow depth (default 4; 0: uniform layers of --cell-z)")
    g.add_argument("--layer-growth", type=float, default=1.25, help="growth factor of the layers above it (1.25)")
    g.add_argument("--grid-angle", type=float, metavar="DEG", help="plan rotation of the grid (default: aligned with the barrier)")
    g.add_argument("--margin", type=float, metavar="M", help="around the points and the barrier (default: 3 cells)")
    g.add_argument("--region", metavar="XMIN,YMIN,XMAX,YMAX", help="the 3D region (grid plan extent), map coordinates")
    g.add_argument("--grid-height", type=float, metavar="M", help="grid height above the ground (default: run-up estimate)")
    g.add_argument("--runup-factor", type=float, default=1.5, help="safety factor of the run-up estimate (default 1.5)")
    g.add_argument("--sides", default="open", metavar="open|walls|FACE=KIND,...",
                   help="grid faces: open (default), walls (the lateral faces, by the flow direction), or per face "
                        "(xmin, xmax, ymin, ymax, upstream, downstream, left, right, lateral = open|wall)")
    g.add_argument("--ground", choices=("friction", "noslip", "slip"), default="friction",
                   help="bottom: contact along the terrain normal with the rheology's basal friction (default), "
                        "every component fixed, or contact without friction")
    g.add_argument("--ground-depth", choices=GROUND_DEPTHS, default="local",
                   help="flow depth h of a Bingham / Herschel-Bulkley mud's viscous wall shear (3 eta |v| / h) on the "
                        "friction ground: the depth of the points over each ground node, every step (default, as "
                        "the runout's nodal thickness), or the incoming flow's depth for the whole ground")
    g.add_argument("--ground-shear", choices=GROUND_SHEARS, default="wet",
                   help="where the friction ground's drag, yield stress and viscous wall shear act: every ground node "
                        "under material (default, as the runout applies its basal law) or only where the material "
                        "moves into the ground this step; Coulomb friction always from the normal impulse")
    g.add_argument("--ground-smoothing", type=float, default=0.0, metavar="M",
                   help="standard deviation of a Gaussian that smooths the DTM under the grid (default 0: the DTM "
                        "as it is); the points keep their height above the ground. On a DTM as fine as the cell the "
                        "raw ground folds at every node line and fast flow takes off there (docs/kratos.md)")
    g = q.add_argument_group("material")
    g.add_argument("--rheology", choices=("water", "frictionless", "coulomb", "voellmy", "bingham", "herschel_bulkley"),
                   help="default: the run's (recorded in the points' source), else water")
    g.add_argument("--mu", type=float, help="Coulomb friction coefficient (coulomb, voellmy)")
    g.add_argument("--xi", type=float, metavar="M_S2", help="Voellmy turbulence coefficient (basal drag of the ground)")
    g.add_argument("--tau-y", type=float, metavar="PA", help="yield stress (bingham, herschel_bulkley)")
    g.add_argument("--viscosity", type=float, metavar="PA_S",
                   help="dynamic viscosity (water), or the consistency of bingham / herschel_bulkley")
    g.add_argument("--wave-speed", type=float, metavar="M_S", help="wave speed of the weakly compressible material")
    g.add_argument("--material-model", choices=("dampm", "kratos"), default="dampm",
                   help="the deck's rate-form material models (default) or KRATOS's constitutive laws")
    g.add_argument("--internal-friction", type=float, metavar="DEG", help="granular internal friction (default atan mu)")
    g.add_argument("--cohesion", type=float, default=0.0, metavar="PA", help="cohesion of granular material (0)")
    g.add_argument("--compaction-pressure", type=float, metavar="PA",
                   help="granular compaction cap: the mean pressure at which the material starts to compact "
                        "(with --compacted-density; e.g. 20000 for avalanche snow)")
    g.add_argument("--compacted-density", type=float, metavar="KG_M3",
                   help="granular compaction cap: the density it compacts towards (e.g. 450 for avalanche snow)")
    g.add_argument("--bulk-viscosity", type=float, default=0.5, metavar="CQ",
                   help="artificial bulk viscosity of the material models: damps acoustic ringing (0.5; 0 none)")
    g.add_argument("--smagorinsky", type=float, default=0.15, metavar="CS",
                   help="Smagorinsky constant of the fluids' subgrid eddy viscosity (0.15; 0 none)")
    g.add_argument("--law", metavar="NAME", help="any constitutive law of the installed KRATOS, e.g. HenckyMCPlastic3DLaw")
    g.add_argument("--param", action="append", metavar="NAME=VALUE", help="law parameter (repeatable)")
    g.add_argument("--materials", metavar="FILE.json", help='per material id: {"0": {"law": ..., "parameters": {...}}}')
    g.add_argument("--no-kratos-check", action="store_true", help="write without checking the laws with KRATOS")
    g = q.add_argument_group("time")
    g.add_argument("--end-time", type=float, default=5.0, metavar="S", help="simulated time (default 5 s)")
    g.add_argument("--time-step", type=float, metavar="S", help="default: CFL limit of the wave speed")
    g.add_argument("--cfl", type=float, default=0.3, help="Courant number of the default time step (0.3)")
    g.add_argument("--output-interval", type=float, metavar="S", help="ParaView output interval (default end/20)")
    g.add_argument("--gravity", type=float, default=9.81, metavar="M_S2")
    g.add_argument("--filter-window", type=float, metavar="S",
                   help="window of the reported force (default and minimum: three acoustic periods)")
    g = q.add_argument_group("KRATOS")
    g.add_argument("--kratos", default="10", metavar="10|9",
                   help="KRATOS generation: 10 (MPMApplication 10.4.x, default) or 9 (ParticleMechanicsApplication 9.4.x)")
    g.add_argument("--kratos-vtk", action="store_true",
                   help="also KRATOS's own VTK output of the points (run/kratos_vtk/, legacy VTK for ParaView)")
    g.add_argument("--kratos-energy", action="store_true",
                   help="also KRATOS's energy output (run/kratos_energy.dat; KRATOS 10 only)")
    g = q.add_argument_group("output")
    g.add_argument("-o", "--output", required=True, metavar="DECK/", help="deck folder")
    g.add_argument("--json", action="store_true", help="print the manifest as JSON")
    g.add_argument("-q", "--quiet", action="store_true")
    q.set_defaults(func=cmd_kratos_deck)

    q = sub.add_parser("kratos-run", help="run a KRATOS deck (child process): impact force, ParaView output",
                       description=RUN_HELP, formatter_class=formatter)
    q.add_argument("deck", metavar="DECK/")
    q.add_argument("--end-time", type=float, metavar="S", help="replaces the deck's end time")
    q.add_argument("--threads", type=int, metavar="N", help="OpenMP threads (default: OMP_NUM_THREADS, else 1)")
    q.add_argument("--timeout", type=float, metavar="S", help="kill the run after this wall time")
    q.add_argument("--no-plot", action="store_true",
                   help="no figures (force.png, pressure.png, barrier_flow.png) and no pressure_at_peak")
    q.add_argument("--kratos-python", metavar="PYTHON",
                   help="the Python that runs the deck (with the deck's KRATOS generation; default: this one)")
    q.add_argument("--allow-edited", action="store_true",
                   help="run a deck whose files differ from its manifest (hand-edited)")
    q.add_argument("--json", action="store_true", help="print the run summary as JSON")
    q.add_argument("-q", "--quiet", action="store_true")
    q.set_defaults(func=cmd_kratos_run)
