"""The ``dampm`` command. Parses flags, loads and validates the case, calls the library, and turns
library errors into one clear message and an exit code (:data:`dampm_kratos.errors.EXIT_CODES`: 0
finished, 1 internal error, 2 bad input, 3 failed conservation check, 4 an output could not be written,
75 a run stopped by a signal with a checkpoint, 130 interrupted at once). No numerics here.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import textwrap
from pathlib import Path

from . import __version__
from .errors import WRITE_ERRNOS, ConservationError, DampmError, InputError, OutputError, exit_code_of

EXIT_INPUT = 2
EXIT_CHECK = 3
EXIT_OUTPUT = 4
EXIT_STOPPED = 75
EXIT_PIPE = 141


class _Formatter(argparse.RawDescriptionHelpFormatter):
    def __init__(self, prog):
        super().__init__(prog, max_help_position=34, width=100)


def _toml_str(s) -> str:
    return json.dumps(str(s))


def _csv_floats(text, flag, n):
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        raise InputError(f"{flag} expects {n} comma-separated numbers, got {text!r}", field=flag) from None
    if len(vals) != n:
        raise InputError(f"{flag} expects {n} comma-separated numbers, got {len(vals)}", field=flag)
    return vals


def _particles_overrides(a) -> list[str]:
    """Turn the flags of ``dampm particles`` into ``--set`` overrides (recorded in the outputs)."""
    o = []
    if a.dtm:
        o.append(f"terrain.path={_toml_str(Path(a.dtm).resolve())}")
    if a.crs:
        o.append(f"terrain.crs={_toml_str(a.crs)}")
    if a.bbox:
        o.append(f"terrain.bbox={_csv_floats(a.bbox, '--bbox', 4)}")
    if a.nodata:
        o.append(f"terrain.nodata={_toml_str(a.nodata)}")
    if a.release:
        o.append(f"release.path={_toml_str(Path(a.release).resolve())}")
    if a.thickness is not None:
        o.append(f"release.thickness={a.thickness!r}")
    if a.clip:
        o.append("release.clip=true")
    if a.reproject:
        o.append("release.reproject=true")
    if a.n is not None:
        o.append(f"particles.n={a.n}")
    if a.spacing is not None:
        o.append(f"particles.spacing={a.spacing!r}")
    if a.sampling:
        o.append(f"particles.sampling={_toml_str(a.sampling)}")
    if a.seed is not None:
        o.append(f"particles.seed={a.seed}")
    if a.velocity:
        o.append(f"particles.velocity={_csv_floats(a.velocity, '--velocity', 2)}")
    if a.density is not None:
        o.append(f"particles.density={a.density!r}")
    if a.format:
        o.append(f"outputs.formats={[f.strip() for f in a.format.split(',')]}".replace("'", '"'))
    return o


def _load_particles_case(a):
    from .config.cases import ParticlesCase
    from .config.schema import apply_overrides, read_toml
    flags = _particles_overrides(a)
    overrides = flags + list(a.set or [])
    if a.case:
        if a.n is not None and a.spacing is None:
            # --n replaces a spacing given in the case file (n and spacing exclude each other)
            overrides.insert(0, "particles.spacing=-1")
        data = read_toml(a.case)
        if "particles.spacing=-1" in overrides:
            overrides.remove("particles.spacing=-1")
            data.get("particles", {}).pop("spacing", None)
        return ParticlesCase.from_dict(data, file=a.case, overrides=overrides)
    if not a.dtm and not any(s.startswith("terrain.") for s in overrides):
        raise InputError("give a case file or the inputs as flags", field="dampm particles",
                         fix="dampm particles cases/alr_release/case.toml, or "
                             "dampm particles --dtm DTM.tif --release REL.shp --n 200000 -o out.h5")
    if not a.release and not any(s.startswith("release.") for s in overrides):
        raise InputError("no release zone given", field="--release",
                         fix="add --release REL.shp (polygons) or a mask / thickness raster")
    if a.n is None and a.spacing is None and not any(s.startswith(("particles.n=", "particles.spacing="))
                                                     for s in overrides):
        raise InputError("give the number of particles or their spacing", field="--n",
                         fix="add --n 200000 (or --spacing 0.5)")
    return ParticlesCase.from_dict(apply_overrides({}, []), base=Path.cwd(), overrides=overrides)


def cmd_particles(a) -> int:
    from .pipeline import run_particles
    case = _load_particles_case(a)
    say = (lambda m: None) if a.quiet else (lambda m: print(f"[dampm] {m}", file=sys.stderr, flush=True))
    out = Path(a.output).resolve() if a.output else None
    from .io.provenance import OutputGuard, guarded, input_files
    inputs = [p for ps in input_files(case).values() for p in ps]
    with guarded(OutputGuard(inputs)):
        _, report = run_particles(case, output=out, progress=say)
    if a.json:
        print(json.dumps(report, default=str))
    return 0


def _parallel_job(quiet: bool, *, rank0_only: bool = False):
    """The decomposition of this job, its log tag (with the rank under MPI) and a progress printer."""
    from .parallel.decomposition import make_decomposition
    dec = make_decomposition()
    tag = f"[dampm r{dec.rank}/{dec.size}]" if dec.size > 1 else "[dampm]"
    silent = quiet or (rank0_only and dec.rank != 0)
    say = (lambda m: None) if silent else (lambda m: print(f"{tag} {m}", file=sys.stderr, flush=True))
    return dec, tag, say


@contextlib.contextmanager
def _abort_together(dec, tag):
    """Under MPI, one failing rank aborts the whole job with its message instead of hanging the others,
    with the exit codes of a one-rank run (:func:`main`). An error every rank raised together (marked
    ``collective``: rank 0's bad input or full disk, broadcast) needs no abort: the ranks end with its
    exit code, and only rank 0 prints it."""
    try:
        yield
    except BaseException as exc:
        if dec.size > 1 and not isinstance(exc, SystemExit):
            if getattr(exc, "collective", False):
                if dec.rank != 0:
                    raise SystemExit(exit_code_of(exc)) from None
                raise
            kind = ("error" if isinstance(exc, DampmError) else "interrupted" if isinstance(exc, KeyboardInterrupt)
                    else f"internal error ({type(exc).__name__})")
            print(f"{tag} {kind}: {exc}", file=sys.stderr, flush=True)
            dec.abort(exit_code_of(exc))
        raise


def cmd_run(a) -> int:
    from .config.run import RunCase
    from .dampm.run import Run
    dec, tag, say = _parallel_job(a.quiet)
    warn = (lambda m: print(f"{tag} {m}", file=sys.stderr, flush=True)) if dec.rank == 0 else (lambda m: None)
    overrides = list(a.set or [])
    if a.n is not None:
        overrides.append(f"particles.n={a.n}")
    with _abort_together(dec, tag):
        case = RunCase.load(a.case, overrides)
        out = Path(a.out) if a.out else (case.outputs.dir or (Path(a.case).resolve().parent / "out"))
        summary = Run(case, out, restart=a.restart, force=a.force, overwrite=a.overwrite, progress=say,
                      decomposition=dec, argv=sys.argv, warn=warn).run()
    if a.json and dec.rank == 0:
        print(json.dumps(summary, default=str))
    return int(summary["exit_code"])


def cmd_convert(a) -> int:
    from .convert.columns_to_points import ConvertOptions
    from .convert.pipeline import run_convert
    dec, tag, say = _parallel_job(a.quiet, rank0_only=True)
    region = None
    if a.region:
        try:
            region = _csv_floats(a.region, "--region", 4)
        except InputError:
            region = Path(a.region)
    opts = ConvertOptions(a.spacing_z, placement=a.placement, vertical_velocity=a.vertical_velocity,
                          profile=a.profile, k0=a.k0)
    formats = [f.strip() for f in (a.format or "h5").split(",")]
    from .io.provenance import OutputGuard, guarded
    inputs = [Path(a.input), Path(a.dtm) if a.dtm else None, region if isinstance(region, Path) else None]
    with _abort_together(dec, tag), guarded(OutputGuard([p for p in inputs if p is not None and not p.is_dir()])):
        rep = run_convert(a.input, a.output, opts, region=region, drop_nonfinite=a.drop_nonfinite, dtm=a.dtm,
                          formats=formats, dec=dec, progress=say)
    if a.json and dec.rank == 0:
        print(json.dumps(rep, default=str))
    return 0


def cmd_chain(a) -> int:
    from .chain import Chain
    from .config.chain import ChainCase
    dec, tag, say = _parallel_job(a.quiet)
    warn = (lambda m: print(f"{tag} {m}", file=sys.stderr, flush=True)) if dec.rank == 0 else (lambda m: None)
    stages = [s.strip() for s in a.stages.split(",") if s.strip()] if a.stages else None
    with _abort_together(dec, tag):
        case = ChainCase.load(a.case, list(a.set or []))
        out = Path(a.out) if a.out else Path(a.case).resolve().parent / "out"
        if "couple" in case.stages() and (stages is None or "couple" in stages):
            return _run_couple(a, case, out, dec, say, warn)
        summary = Chain(case, out, stages=stages, restart=a.restart, overwrite=a.overwrite, force=a.force,
                        decomposition=dec, progress=say, warn=warn, argv=sys.argv).run()
    if a.json and dec.rank == 0:
        print(json.dumps(summary, default=str))
    return int(summary["exit_code"])


def _run_couple(a, case, out, dec, say, warn) -> int:
    from .couple import Couple
    summary = Couple(case, out, restart=a.restart, overwrite=a.overwrite, force=a.force, decomposition=dec,
                     progress=say, warn=warn, argv=sys.argv).run()
    if a.json and dec.rank == 0:
        print(json.dumps(summary, default=str))
    return int(summary["exit_code"])


def cmd_couple(a) -> int:
    from .config.chain import ChainCase
    dec, tag, say = _parallel_job(a.quiet)
    warn = (lambda m: print(f"{tag} {m}", file=sys.stderr, flush=True)) if dec.rank == 0 else (lambda m: None)
    with _abort_together(dec, tag):
        case = ChainCase.load(a.case, list(a.set or []))
        out = Path(a.out) if a.out else Path(a.case).resolve().parent / "out_couple"
        return _run_couple(a, case, out, dec, say, warn)


def cmd_info(a) -> int:
    from .info import format_text, summarize
    s = summarize(a.file, say=lambda m: print(f"[dampm] {m}", file=sys.stderr, flush=True))
    if a.json:
        print(json.dumps(s, default=str))
    else:
        print(format_text(s))
    return 0


PARTICLES_HELP = textwrap.dedent("""\
    Algorithm 1 of the reference paper: depth-averaged particles (material columns) inside a release
    zone Ψ on a terrain Ω, in any number independent of the raster resolution. The thickness at each
    particle is interpolated bilinearly from the input (or evaluated exactly for polygons of constant
    thickness and analytic fields), and total volume and mass are checked against the input data
    (Σ h_i × pixel area over Ψ) and against the exact integral where it is known.

    Inputs come from a TOML case file, from flags, or both (flags win). Any case key can be set with
    --set SECTION.KEY=VALUE (values are TOML: numbers, "5 m", [1, 2], true); every flag and --set is
    recorded in the output file. Keys and units: docs/case-files.md.

    Outputs: the HDF5 file given with -o (layout in docs/hdf5-layout.md) and, beside it, the formats of
    outputs.formats: csv, json, vtu (ParaView), png (hillshade, ∂Ψ, particles coloured by their thickness).

    examples:
      dampm particles cases/alr_release/case.toml
      dampm particles cases/alr_release/case.toml --set particles.n=4000000 -o big.h5
      dampm particles --dtm avaAlr.tif --release REL/relAlr.shp --n 200000 -o out.h5
      dampm particles --dtm dtm.asc --crs EPSG:31287 --release mask.tif --thickness 1.5 --n 1e5 -o o.h5
      dampm particles --dtm dtm.tif --release rel.shp --spacing 1 --sampling jitter --velocity 2,0 -o o.h5

    exit codes: 0 done, 2 bad input (the message names the file, the key and a fix),
                3 conservation check failed (check.tolerance / check.exact_tolerance).
    """)

RUN_HELP = textwrap.dedent("""\
    Depth-averaged MPM runout over the DTM (Savage-Hutter type balance, basal rheologies frictionless,
    coulomb, voellmy, bingham, herschel_bulkley; linear or quadratic B-spline shape functions; CFL time
    step). The case holds the sections of a particles case (so --set particles.n=... applies) plus
    [time] (end [s], cfl...), [solver], [rheology] (or rheology.preset from solvers/), [outputs],
    [checkpoint]. Physics: docs/physics.md; validation: docs/validation.md.

    Parallel: mpiexec -n N dampm run CASE partitions the active region (where the material is) into
    strips balanced by particle count, rebalanced as the flow moves.

    Outputs under --out DIR: timeseries.csv, peak_thickness (vertical, m), peak_flow_thickness
    (slope-normal, m: AvaFrame's pft), peak_speed (along the surface, m/s: pfv), peak_pressure (kPa: ppr),
    arrival_time (s) as .tif (GeoTIFF, the DTM's CRS, units in the band metadata) and .png, snapshots/ (ParaView .pvd + .vtu), checkpoints/ckpt_<step>.h5
    (at checkpoint.interval of simulated time, checkpoint.wall_interval of wall time, on SIGTERM, and
    at the end), run.json.

    examples:
      dampm run cases/alr_runout/case.toml
      mpiexec -n 2 dampm run cases/alr_runout/case.toml --out runs/alr
      dampm run cases/alr_runout/case.toml --out runs/alr --restart latest --set time.end=120
      dampm info runs/alr --json

    Run folders: --out DIR belongs to one run. Its manifest (run_manifest.json: case hash, inputs with
    their SHA-256, start, the restart chain, every file the run wrote) is written first, and a lock is
    held while the run writes. A new run into a folder that holds another run is refused unless
    --overwrite (removes only the files that run wrote) or --restart latest (continues its chain);
    a file there that dampm did not write is never replaced. Details: docs/run-folders.md.

    Stopping: SIGTERM or SIGINT (Ctrl-C) on any rank stops every rank at the end of the step, writes a
    checkpoint, the time series, the peak rasters and run.json, and exits 75; a second Ctrl-C exits at
    once (130). Checkpoints: every checkpoint.wall_interval of wall time (default 30 min), every
    checkpoint.interval of simulated time if set, on a stop and at the end; the newest checkpoint.keep
    (default 3) of the run's chain are kept. A restart checks the checkpoint's checksums, its case and
    the contents of the terrain and release files; a damaged newest checkpoint is passed over for the
    one before it (--restart latest), with a message.

    exit codes: 0 finished (end time or the energy criterion), 75 stopped by a signal with a checkpoint
                (restart: --restart latest; mpi/slurm.sbatch resubmits itself on 75), 2 bad input or a
                run that cannot go on (the message names file, key and fix), 3 failed conservation
                check, 4 an output could not be written (disk full: the message names the file and the
                free space; the last checkpoint is intact), 130 interrupted at once, 1 internal error.
    """)

CONVERT_HELP = textwrap.dedent("""\
    Algorithm 2 of the reference paper: each depth-averaged column becomes M_p = max(1, floor(h_p/r))
    fully 3D material points at its horizontal position, from the terrain (bilinear, as the solver's
    G2P) to the free surface, with mass and volume m_p/M_p, V_p/M_p, the column's horizontal velocity
    and a geostatic stress. Mass, volume and momentum of the 3D set are checked against the columns by
    global reductions. With mpiexec -n N the columns are split into chunks of equal 3D point counts;
    the output is identical for any N. Columns outside --region stay depth-averaged (reported).

    examples:
      dampm convert runs/alr --spacing-z 0.25 -o points.h5
      mpiexec -n 2 dampm convert runs/alr/checkpoints/ckpt_00001343.h5 --spacing-z 0.1 \\
          --region 255700,380000,255900,380200 -o impact.h5
      dampm convert particles.h5 --spacing-z 0.1 --placement midlayer --vertical-velocity terrain -o p.h5
    """)

CHAIN_HELP = textwrap.dedent("""\
    Every stage a case file holds, in order, from that one file: particles (a case without [time]:
    Algorithm 1), the depth-averaged runout ([time]: dampm run), the conversion to 3D points
    ([convert]: dampm convert), the KRATOS deck and its run ([kratos]: dampm kratos-deck, kratos-run).
    Each section's keys are the stage command's flags (docs/case-files.md names the flag of each key);
    --set SECTION.KEY=VALUE overrides any of them. A case with [couple] is a coupled run: dampm chain
    runs it as dampm couple does (see dampm couple --help).

    Outputs under --out DIR: particles.h5 or runout/ (a run folder: docs/run-folders.md), points3d.h5,
    deck/ with deck/run/ (summary.json, force.csv, force.png, points/points.pvd), and chain.json (the
    resolved case, every stage's totals, the checks between stages, timings). The totals handed from one
    stage to the next are checked (exit code 3 when they differ). Under mpiexec -n N the runout and the
    conversion use every rank; the deck and KRATOS run on rank 0.

    examples:
      dampm chain cases/sliding_wall/case.toml --out runs/wall
      dampm chain cases/sliding_wall/case.toml --out runs/wall --overwrite --set kratos.end_time=0.5
      dampm chain cases/sliding_wall/case.toml --out runs/wall --stages convert,kratos   # reuse the runout
      mpiexec -n 2 dampm chain cases/kot_dam/case.toml --out runs/kot
      dampm info runs/wall/deck --json

    exit codes: as dampm run's (0 done, 2 bad input, 3 a conservation or hand-over check failed,
                4 an output could not be written, 75 the runout stopped by a signal: restart with
                --restart latest, the later stages then run).
    """)

COUPLE_HELP = textwrap.dedent("""\
    Two-way coupling over time (docs/coupling.md). The depth-averaged runout runs until the first column
    enters the 3D region Ω3D ([couple] region: a box or polygon file); then the runout and KRATOS
    advance together in exchange intervals Δt_c ([couple] interval). At every exchange the columns
    inside Ω3D leave the runout and become 3D points (Algorithm 2, [convert]), and KRATOS's points
    outside Ω3D (they overtopped or bypassed the barrier) become columns again (the inverse conversion)
    that the runout carries on; KRATOS then runs the interval in a deck rebuilt from every point's
    state (position, velocity, mass, volume, stress; [kratos]). The mass of both models, what was
    exchanged each way and what flowed out balance to round-off at every exchange (checked: exit code 3).
    With one interval after the first exchange the run is the one-way hand-off of dampm chain.

    Outputs under --out DIR: couple.json (dampm info DIR --json: keys under couple), timeseries.csv (one
    row per exchange), series.pvd (ParaView: columns and 3D points together), force.csv/png (the
    barrier force over the whole event), overtopping.csv/png (hydrograph), balance.png, peak_*.tif,
    checkpoints/exchange_<k>/ (both sides at each exchange), kratos/interval_<k>/ (each interval's deck
    and KRATOS run). Under mpiexec -n N the runout uses every rank, KRATOS runs on rank 0.

    examples:
      dampm couple cases/sliding_wall/couple.toml --out runs/wall_coupled
      dampm couple cases/sliding_wall/couple.toml --out runs/wall_coupled --restart latest
      dampm couple cases/sliding_wall/couple.toml --out runs/w2 --set couple.interval=0.1
      dampm info runs/wall_coupled --json

    exit codes: 0 done, 2 bad input or a KRATOS failure (the interval is named; restart with --restart
                latest), 3 a mass balance failed, 4 an output could not be written.
    """)

INFO_HELP = textwrap.dedent("""\
    Summary of any file dampm writes: particle files (.h5/.json/.csv, columns or 3D points),
    checkpoints, run folders (their newest checkpoint and run.json), KRATOS decks, ParaView .vtu and
    GeoTIFF rasters. Totals are recomputed from the particles. With --json, one JSON object whose keys
    are a stable interface: kind, count, total_mass [kg], total_volume [m3], momentum [kg m/s],
    centroid [m, mass-weighted], bbox, crs; for particles made from input data input_volume,
    input_mass and errors (relative conservation errors); for checkpoints and run folders also time,
    step, steps_total, ranks.

    examples:
      dampm info out/particles.h5
      dampm info out/particles.h5 --json
      dampm info runs/alr --json
      dampm info runs/alr/checkpoints/ckpt_00001343.h5 --json | python -c "import json,sys; print(json.load(sys.stdin)['time'])"
    """)


def _int_like(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not v.is_integer():
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}")
    return int(v)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dampm", formatter_class=_Formatter,
        description="dampm-kratos: landslide runout with the depth-averaged MPM, and its hand-off to 3D "
                    "material points in KRATOS MPMApplication.",
        epilog=textwrap.dedent("""\
            start here:
              dampm chain cases/sliding_wall/case.toml --out runs/wall   the whole chain from one case file
              dampm particles cases/alr_release/case.toml   particles from a DTM and a release zone
              dampm info out/particles.h5 --json            totals of any file dampm writes
            Each subcommand has its own --help with examples."""))
    p.add_argument("--version", action="version", version=f"dampm-kratos {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    q = sub.add_parser("particles", help="depth-averaged particles from a DTM and a release zone (Algorithm 1)",
                       description=PARTICLES_HELP, formatter_class=_Formatter)
    q.add_argument("case", nargs="?", help="TOML case file (optional when the inputs are given as flags)")
    g = q.add_argument_group("terrain")
    g.add_argument("--dtm", metavar="FILE", help="DTM: GeoTIFF or ESRI ASCII grid (terrain.path)")
    g.add_argument("--crs", help="CRS of a DTM that has none, e.g. EPSG:31287 (terrain.crs)")
    g.add_argument("--bbox", metavar="XMIN,YMIN,XMAX,YMAX", help="crop the DTM, map coordinates (terrain.bbox)")
    g.add_argument("--nodata", choices=("error", "outside", "nearest"),
                   help="nodata in the domain: refuse (default), outside of Ω, or fill nearest (terrain.nodata)")
    g = q.add_argument_group("release")
    g.add_argument("--release", metavar="FILE", help="polygons (.shp/.geojson) or a mask/thickness raster (release.path)")
    g.add_argument("--thickness", type=float, metavar="M", help="constant thickness [m] (release.thickness)")
    g.add_argument("--clip", action="store_true", help="clip a release partly outside the DTM (release.clip)")
    g.add_argument("--reproject", action="store_true", help="reproject polygons in another CRS (release.reproject)")
    g = q.add_argument_group("particles")
    g.add_argument("--n", type=_int_like, metavar="N", help="number of particles N_p, e.g. 200000 or 4e6 (particles.n)")
    g.add_argument("--spacing", type=float, metavar="M", help="particle spacing [m] instead of --n (particles.spacing)")
    g.add_argument("--sampling", choices=("lattice", "jitter", "halton", "sobol", "gradient"),
                   help="where particles go (particles.sampling, default lattice)")
    g.add_argument("--seed", type=int, help="seed of the random samplings (particles.seed)")
    g.add_argument("--velocity", metavar="UX,UY", help="initial velocity [m/s] (particles.velocity)")
    g.add_argument("--density", type=float, metavar="KG_M3", help="density [kg/m3] (particles.density)")
    g = q.add_argument_group("output")
    g.add_argument("-o", "--output", metavar="FILE.h5", help="particle file (outputs.path); others go beside it")
    g.add_argument("--format", metavar="LIST", help="comma-separated: h5,csv,json,vtu,png (outputs.formats)")
    g.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any case key (repeatable)")
    g.add_argument("--json", action="store_true", help="print the report (totals, errors, timings) as JSON")
    g.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    q.set_defaults(func=cmd_particles)

    q = sub.add_parser("run", help="depth-averaged MPM runout (MPI-parallel: mpiexec -n N dampm run CASE)",
                       description=RUN_HELP, formatter_class=_Formatter)
    q.add_argument("case", help="TOML run case: [terrain], [release], [particles] (or solver.start), [time], ...")
    q.add_argument("--out", metavar="DIR", help="output folder (default: out/ beside the case file)")
    q.add_argument("--restart", metavar="latest|PATH", help="continue from the newest checkpoint in DIR, or from PATH")
    q.add_argument("--force", action="store_true", help="restart even if the checkpoint's case or input files differ")
    q.add_argument("--overwrite", action="store_true",
                   help="replace the run the folder holds (removes only the files that run wrote)")
    q.add_argument("--n", type=_int_like, metavar="N", help="number of particles (particles.n)")
    q.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any case key, e.g. time.end=60")
    q.add_argument("--json", action="store_true", help="print the run summary as JSON")
    q.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    q.set_defaults(func=cmd_run)

    q = sub.add_parser("convert", help="columns to fully 3D particles (Algorithm 2; mpiexec -n N for chunks over ranks)",
                       description=CONVERT_HELP, formatter_class=_Formatter)
    q.add_argument("input", help="a checkpoint, a run folder (its newest checkpoint) or a particle file of columns")
    q.add_argument("--spacing-z", type=float, required=True, metavar="R",
                   help="vertical spacing r [m] of the 3D points: M_p = max(1, floor(h_p / r)) per column")
    q.add_argument("--region", metavar="XMIN,YMIN,XMAX,YMAX|FILE",
                   help="convert only the columns inside this box or polygon (Ω3D); the others are reported")
    q.add_argument("--placement", choices=("paper", "midlayer"), default="paper",
                   help="paper: eq. (2), from the terrain to the free surface; midlayer: slice centroids")
    q.add_argument("--vertical-velocity", choices=("zero", "terrain"), default="zero",
                   help="zero (the paper's) or w = u . grad Z (follows the terrain)")
    q.add_argument("--profile", choices=("uniform", "bagnold"), default="uniform",
                   help="vertical velocity profile; both keep the column's momentum exactly")
    q.add_argument("--k0", type=float, default=0.5, help="lateral earth pressure at rest of the geostatic stress")
    q.add_argument("--dtm", metavar="FILE", help="terrain (default: the one recorded in the input)")
    q.add_argument("--drop-nonfinite", action="store_true", help="leave out columns with NaN/Inf (mass reported)")
    q.add_argument("-o", "--output", required=True, metavar="OUT.h5", help="3D particle file (HDF5)")
    q.add_argument("--format", metavar="LIST", help="h5 (always), csv, json (gathered on rank 0)")
    q.add_argument("--json", action="store_true", help="print the report as JSON")
    q.add_argument("-q", "--quiet", action="store_true")
    q.set_defaults(func=cmd_convert)

    q = sub.add_parser("chain", help="every stage of a case file: runout, 3D points, KRATOS deck and run",
                       description=CHAIN_HELP, formatter_class=_Formatter)
    q.add_argument("case", help="TOML case file with the sections of its stages")
    q.add_argument("--out", metavar="DIR", help="output folder (default: out/ beside the case file)")
    q.add_argument("--stages", metavar="LIST", help="only these of the case's stages, e.g. convert,kratos "
                                                   "(the later ones read what the earlier ones left in DIR)")
    q.add_argument("--restart", metavar="latest|PATH", help="continue the runout from its newest checkpoint (dampm run)")
    q.add_argument("--force", action="store_true", help="restart even if the checkpoint's case or inputs differ")
    q.add_argument("--overwrite", action="store_true", help="replace the runout the folder holds (dampm run)")
    q.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any case key, e.g. kratos.end_time=0.5")
    q.add_argument("--json", action="store_true", help="print the chain's summary as JSON")
    q.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    q.set_defaults(func=cmd_chain)

    q = sub.add_parser("couple", help="two-way coupled runout and 3D impact: material enters KRATOS in Ω3D and "
                                      "returns to the runout when it leaves", description=COUPLE_HELP,
                       formatter_class=_Formatter)
    q.add_argument("case", help="TOML case with [time], [convert], [kratos] and [couple] (region, interval)")
    q.add_argument("--out", metavar="DIR", help="output folder (default: out_couple/ beside the case file)")
    q.add_argument("--restart", metavar="latest|DIR",
                   help="continue from the newest consistent checkpoint pair in DIR/checkpoints (or this exchange_<k> folder)")
    q.add_argument("--force", action="store_true", help="restart even if the case differs from the checkpoint's")
    q.add_argument("--overwrite", action="store_true", help="replace the coupled run the folder holds")
    q.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any case key, e.g. couple.interval=0.1")
    q.add_argument("--json", action="store_true", help="print the summary (couple.json) as JSON")
    q.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    q.set_defaults(func=cmd_couple)

    q = sub.add_parser("info", help="summary of any file dampm writes", description=INFO_HELP,
                       formatter_class=_Formatter)
    q.add_argument("file", help="a file written by dampm")
    q.add_argument("--json", action="store_true", help="one JSON object (stable keys)")
    q.set_defaults(func=cmd_info)

    from .kratos.commands import add_subcommands as add_kratos_subcommands
    add_kratos_subcommands(sub, _Formatter)  # kratos-deck, kratos-run
    return p


def _quiet_pipe() -> int:
    """stdout was closed by the reader (``dampm info X | head``): no traceback, and none at exit either."""
    import os
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return EXIT_PIPE


def main(argv=None) -> int:
    if argv is None:                 # the dampm process itself (not a call from Python): see memory.start_up
        from .memory import start_up
        start_up()
    parser = build_parser()
    try:
        a = parser.parse_args(argv)
        if not getattr(a, "func", None):
            parser.print_help()
            return 0
    except BrokenPipeError:
        return _quiet_pipe()
    try:
        rc = a.func(a)
        sys.stdout.flush()
        return rc
    except BrokenPipeError:
        return _quiet_pipe()
    except ConservationError as exc:
        print(f"dampm {a.command}: conservation check failed: {exc}", file=sys.stderr)
        return EXIT_CHECK
    except OutputError as exc:
        print(f"dampm {a.command}: error: {exc}", file=sys.stderr)
        return EXIT_OUTPUT
    except InputError as exc:
        print(f"dampm {a.command}: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except DampmError as exc:
        print(f"dampm {a.command}: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except OSError as exc:
        if getattr(exc, "errno", None) not in WRITE_ERRNOS:
            raise                           # not a failed write: a bug or the environment, with its traceback
        # a failed write outside the atomic writers (which raise OutputError themselves): the same message
        err = OutputError.from_os(exc, exc.filename or Path.cwd())
        print(f"dampm {a.command}: error: {err}", file=sys.stderr)
        return EXIT_OUTPUT
    except KeyboardInterrupt:
        print(f"dampm {a.command}: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print(f"dampm {a.command}: error: out of memory: the request needs more memory than the machine has. "
              f"Fix: a smaller case (fewer particles, a coarser terrain.cell, a smaller terrain.extent)",
              file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
