"""``dampm chain CASE.toml --out DIR``: every stage a case file holds, in order, from one file.

Stages (:data:`~dampm_kratos.config.chain.STAGES`) and what each writes under ``DIR``::

    particles   DIR/particles.h5          a case without [time]: Algorithm 1 (dampm particles)
    run         DIR/runout/               a case with [time]: the depth-averaged runout (dampm run; its run folder)
    convert     DIR/points3d.h5           [convert]: Algorithm 2 on the runout's final checkpoint (dampm convert)
    kratos      DIR/deck/, DIR/deck/run/  [kratos]: the deck (dampm kratos-deck) and its KRATOS run (dampm kratos-run)
    couple      DIR/ (dampm couple)       [couple]: the coupled run (dampm_kratos.couple); the command line's
                                          dampm chain runs it, the Chain class refuses it
    DIR/chain.json                        the resolved case, each stage's summary, the hand-over checks, timings

Each stage calls the library function of its command with the options the case's section maps onto
(:mod:`dampm_kratos.config.chain`), so ``dampm chain`` and the stage commands give the same files. Between
stages the totals are checked: the conversion's columns are the runout's final mass, the deck's points
are the conversion's points (:class:`~dampm_kratos.errors.ConservationError` when they are not).

Under ``mpiexec -n N`` the runout and the conversion use every rank; the deck and the KRATOS run are
made by rank 0 while the others wait without spinning.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import time
from pathlib import Path

from .errors import ConservationError, DampmError, InputError

#: relative tolerance of the totals handed from one stage to the next (they are sums of the same numbers)
HANDOVER_TOLERANCE = 1e-9


def deck_options(k):
    """:class:`~dampm_kratos.kratos.options.DeckOptions` of a ``[kratos]`` section (the mapping of
    ``dampm kratos-deck``'s flags: same fields, same meaning; angles from radians to the deck's degrees)."""
    from .kratos.materials import read_materials_file
    from .kratos.options import DeckOptions

    def deg(v):
        return None if v is None else math.degrees(v)
    rheo = {"model": k.rheology, "mu": k.mu, "xi": k.xi, "tau_y": k.tau_y, "viscosity": k.viscosity}
    opts = DeckOptions(cell=k.cell, cell_z=k.cell_z, margin=k.margin, layers_in_flow=k.layers_in_flow,
                       layer_growth=k.layer_growth, grid_angle=deg(k.grid_angle),
                       region=tuple(k.region) if k.region else None, grid_height=k.grid_height,
                       runup_factor=k.runup_factor, sides=k.sides, ground=k.ground,
                       ground_depth=k.ground_depth, ground_shear=k.ground_shear, ground_smoothing=k.ground_smoothing or 0.0,
                       barrier_contact=k.barrier_contact,
                       barrier_friction=k.barrier_friction, material_model=k.material_model,
                       internal_friction=deg(k.internal_friction), cohesion=k.cohesion,
                       compaction_pressure=k.compaction_pressure, compacted_density=k.compacted_density,
                       bulk_viscosity=k.bulk_viscosity, smagorinsky=k.smagorinsky, filter_window=k.filter_window,
                       end_time=k.end_time, time_step=k.time_step, cfl=k.cfl, output_interval=k.output_interval,
                       gravity=k.gravity, wave_speed=k.wave_speed,
                       rheology={n: v for n, v in rheo.items() if v is not None} or None,
                       law=k.law, parameters={n: float(v) for n, v in k.parameters.items()},
                       materials=read_materials_file(k.materials) if k.materials else None,
                       remove_inside=k.remove_inside, check_kratos=k.check_laws, kratos=k.generation,
                       kratos_vtk=k.vtk, kratos_energy=k.energy)
    opts.barrier_height, opts.barrier_thickness = k.barrier_height, k.barrier_thickness
    opts.barrier_slope = deg(k.barrier_slope)
    return opts


def convert_options(c):
    """:class:`~dampm_kratos.convert.columns_to_points.ConvertOptions` of a ``[convert]`` section."""
    from .convert.columns_to_points import ConvertOptions
    return ConvertOptions(c.spacing_z, placement=c.placement, vertical_velocity=c.vertical_velocity,
                          profile=c.profile, k0=c.k0)


#: flags of the stage commands whose case key is not the flag's own name
FLAG_KEYS = {"--kratos": "kratos.generation", "--kratos-vtk": "kratos.vtk", "--kratos-energy": "kratos.energy",
             "--no-kratos-check": "kratos.check_laws", "--param": "kratos.parameters", "--kratos-python": "kratos.python",
             "--dtm": None, "--region": None}


def _as_case_error(exc, section, case):
    """An :class:`InputError` a stage function raised about one of its command's flags, re-addressed to the
    case key that set it (``--region`` -> ``convert.region``) and the case file."""
    from .config.chain import CHAIN_SECTIONS
    f = exc.field or ""
    if not f.startswith("--"):
        return exc
    name = FLAG_KEYS.get(f) or f"{section}.{f[2:].replace('-', '_')}"
    sec, k = name.split(".", 1)
    if k.split("[")[0] not in CHAIN_SECTIONS[sec].keys():
        return exc
    new = InputError(exc.message, file=exc.file or case.source, field=name,
                     fix=(exc.fix or "").replace(f, name) or None)
    new.collective = getattr(exc, "collective", False)
    return new


def _rel(a, b):
    return abs(a - b) / abs(b) if b else abs(a - b)


#: environment variables of an MPI launcher (mpiexec's PMI, Open MPI's, MPICH's hydra)
MPI_LAUNCHER_PREFIXES = ("PMI_", "PMIX_", "OMPI_", "HYDRA_", "MPI_LOCAL", "MPIR_")


@contextlib.contextmanager
def _without_mpi_launcher():
    """The KRATOS child process of a chain run under mpiexec must not see the launcher's variables:
    KRATOS takes them for an MPI run of its own and, in the pip wheels, fails to load libmpi. They are
    taken out of this process's environment (which the child inherits) while the block runs."""
    saved = {k: v for k, v in os.environ.items() if k.startswith(MPI_LAUNCHER_PREFIXES)}
    for k in saved:
        del os.environ[k]
    try:
        yield
    finally:
        os.environ.update(saved)


def _on_root(dec, fn):
    """``fn()`` on rank 0; every rank gets its result or its error (the others wait without spinning)."""
    out, err = None, None
    if dec.rank == 0:
        try:
            out = fn()
        except DampmError as exc:
            err = exc
    if dec.size > 1:
        out, err = dec.bcast_idle((out, err))
    if err is not None:
        err.collective = True
        raise err
    return out


class Chain:
    """The stages of a :class:`~dampm_kratos.config.chain.ChainCase` into one folder.

    Parameters
    ----------
    case : ChainCase
    out : path
        The chain's folder (``DIR`` in the module docstring).
    stages : list of str, optional
        Run only these of the case's stages (the later ones read what the earlier ones left in ``out``).
    restart, overwrite, force : as ``dampm run``'s (the runout stage)
    decomposition : Decomposition, optional
    progress, warn : callable(str), optional
    argv : list of str, optional
    """

    def __init__(self, case, out, *, stages=None, restart=None, overwrite=False, force=False, decomposition=None,
                 progress=None, warn=None, argv=None):
        from .config.chain import STAGES
        from .parallel.decomposition import make_decomposition
        self.case = case
        self.out = Path(out).resolve()
        self.dec = decomposition or make_decomposition()
        self.say = progress or (lambda m: None)
        self.warn = warn or self.say
        self.restart, self.overwrite, self.force, self.argv = restart, overwrite, force, argv
        have = case.stages()
        if stages is None:
            stages = have
        for s in stages:
            if s not in STAGES:
                raise InputError(f"unknown stage {s!r}", field="--stages", fix=f"choose from {', '.join(have)}")
            if s not in have:
                raise InputError(f"the case has no stage {s!r} (its stages: {', '.join(have)})", file=case.source,
                                 field="--stages", fix=f"choose from {', '.join(have)}")
        self.stages = [s for s in have if s in stages]
        if "couple" in self.stages:
            raise InputError("a case with [couple] is a coupled run: the runout and KRATOS exchange material over "
                             "time, which dampm couple runs (dampm chain from the command line does the same)",
                             file=case.source, field="couple",
                             fix="run dampm couple CASE --out DIR (from Python: dampm_kratos.couple.Couple), or run "
                                 "the one-way stages with --stages "
                                 f"{','.join(s for s in self.stages if s != 'couple') or 'run'}")
        self.summary = {}
        self.timings = {}

    # --- paths -------------------------------------------------------------------------------------
    @property
    def particles_file(self):
        return self.out / "particles.h5"

    @property
    def run_dir(self):
        return self.out / "runout"

    @property
    def points_file(self):
        return self.out / "points3d.h5"

    @property
    def deck_dir(self):
        return self.out / "deck"

    def columns_source(self) -> Path:
        """What [convert] converts: ``convert.source``, the runout's folder or the particle file."""
        c = self.case
        if c.convert.source is not None:
            return c.convert.source
        if c.run is not None:
            return self.run_dir
        return self.particles_file

    def deck_terrain(self) -> Path:
        c = self.case
        if c.kratos.dtm is not None:
            return c.kratos.dtm
        if c.terrain.path is not None:
            return c.terrain.path
        return self.run_dir / "terrain.tif"       # a generated terrain, written by the runout

    # --- stages ------------------------------------------------------------------------------------
    def run(self) -> dict:
        """Run the stages; returns the chain's summary (``chain.json``) on every rank."""
        t_all = time.perf_counter()
        n = len(self.stages)
        for k, stage in enumerate(self.stages, 1):
            if self.dec.rank == 0:
                self.say(f"== {k}/{n} {stage}")
            t0 = time.perf_counter()
            try:
                rc = getattr(self, f"stage_{stage}")()
            except InputError as exc:
                if stage in ("convert", "kratos"):
                    raise _as_case_error(exc, stage, self.case) from None
                raise
            self.timings[stage] = time.perf_counter() - t0
            if rc:
                self.say(f"stage {stage} stopped with exit code {rc}: the later stages are not run")
                return self._finish(rc, time.perf_counter() - t_all)
        return self._finish(0, time.perf_counter() - t_all)

    def stage_particles(self):
        from .io.provenance import OutputGuard, guarded, input_files
        from .pipeline import run_particles
        case = self.case.particles
        inputs = [p for ps in input_files(case).values() for p in ps]

        def make():
            with guarded(OutputGuard(inputs)):
                return run_particles(case, output=self.particles_file, progress=self.say)[1]
        rep = _on_root(self.dec, make)
        self.summary["particles"] = {"file": str(self.particles_file), "count": rep["count"] if "count" in rep else None,
                                     "total_mass": rep.get("total_mass"), "total_volume": rep.get("total_volume"),
                                     "errors": rep.get("errors")}
        return 0

    def stage_run(self):
        from .dampm.run import Run
        s = Run(self.case.run, self.run_dir, restart=self.restart, force=self.force, overwrite=self.overwrite,
                progress=self.say if self.dec.rank == 0 else None, decomposition=self.dec, argv=self.argv,
                warn=self.warn).run()
        s = self.dec.bcast(s if self.dec.rank == 0 else None) if self.dec.size > 1 else s
        keep = ("status", "exit_code", "time", "step", "ranks", "mass_start", "mass_end", "outflow",
                "mass_balance_error", "wall_time", "final_checkpoint", "case_hash")
        self.summary["run"] = {k: s.get(k) for k in keep}
        self.summary["run"]["folder"] = str(self.run_dir)
        return int(s["exit_code"])

    def stage_convert(self):
        from .convert.pipeline import run_convert
        from .io.provenance import OutputGuard, guarded
        c = self.case.convert
        src = self.columns_source()
        region = c.region
        inputs = [p for p in (src, c.dtm, region if isinstance(region, Path) else None)
                  if p is not None and not Path(p).is_dir()]
        with guarded(OutputGuard(inputs)):
            rep = run_convert(src, self.points_file, convert_options(c), region=region,
                              drop_nonfinite=c.drop_nonfinite, dtm=c.dtm, formats=c.formats, dec=self.dec,
                              progress=self.say if self.dec.rank == 0 else None)
        columns_mass = rep["totals_columns"]["mass"] + rep["outside_region"]["mass"] + rep["dropped_nonfinite"]["mass"]
        checks = {}
        run = self.summary.get("run")
        if run is None and "run" not in self.stages and self.case.run is not None and not c.source:
            run = self._run_summary_on_disk()
        if run is not None and run.get("mass_end") is not None:
            # the columns converted or left outside are the runout's final state, not another one
            checks["columns_vs_runout_mass"] = _rel(columns_mass, run["mass_end"])
        made = self.summary.get("particles")
        if made is not None and not c.source and made.get("total_mass") is not None:
            checks["columns_vs_particles_mass"] = _rel(columns_mass, made["total_mass"])
        checks.update({f"points_vs_columns_{k}": v for k, v in rep["errors"].items()})
        self.summary["convert"] = {"file": str(self.points_file), "input": rep["input"], "points": rep["points"],
                                   "columns_converted": rep["columns_converted"], "columns_total": rep["columns_total"],
                                   "outside_region": rep["outside_region"], "dropped_nonfinite": rep["dropped_nonfinite"],
                                   "totals_points": rep["totals_points"], "checks": checks, "ranks": rep["ranks"]}
        if "eq4" in rep:
            self.summary["convert"]["eq4"] = rep["eq4"]
        self._check(checks, "convert")
        return 0

    def _run_summary_on_disk(self):
        try:
            return json.loads((self.run_dir / "run.json").read_text())
        except (OSError, ValueError):
            return None

    def stage_kratos(self):
        k = self.case.kratos
        points = k.points if k.points is not None else self.points_file
        opts = deck_options(k)

        def deck():
            from .kratos.deck import write_deck
            if not Path(points).exists():
                raise InputError("the 3D points to build the deck from are not there", file=points,
                                 field="kratos.points", fix="run the convert stage first (dampm chain without --stages)")
            dtm = self.deck_terrain()
            if not Path(dtm).exists():
                raise InputError("the deck's terrain is not there", file=dtm, field="kratos.dtm",
                                 fix="run the runout stage first (it writes a generated terrain), or set kratos.dtm")
            with _without_mpi_launcher():       # the deck's laws are checked by KRATOS in a child process
                man = write_deck(points, dtm, k.barrier_spec(self.case.base), self.deck_dir, opts, crs=k.crs,
                                 progress=self.say)
            out = {"folder": str(self.deck_dir), "kratos": man["kratos"], "totals": man["totals"],
                   "grid": {n: man["grid"].get(n) for n in ("nx", "ny", "nz", "elements", "height")},
                   "time": man["time"], "warnings": man.get("warnings", []),
                   "removed_inside_barrier": man.get("removed_inside_barrier", {"count": 0, "mass": 0.0})}
            if k.run:
                from .kratos.runner import run_deck
                with _without_mpi_launcher():
                    s = run_deck(self.deck_dir, None, threads=k.threads, progress=self.say, timeout=k.timeout,
                                 plot=k.plot, kratos_python=k.python)
                keep = ("end_time", "steps", "points_start", "points_end", "points_lost", "mass_start", "mass_end",
                        "mass_lost", "mass_balance_error", "points_crossing_barrier", "peak_force", "peak_force_time",
                        "peak_force_momentum", "wall_time", "threads")
                out["run"] = {n: s.get(n) for n in keep}
                out["run"]["summary"] = str(self.deck_dir / "run" / "summary.json")
            return out
        got = _on_root(self.dec, deck)
        checks = {}
        conv = self.summary.get("convert")
        if conv is not None:
            # the points dropped inside the barrier (kratos.remove_inside, reported) are part of the hand-over
            removed = (got.get("removed_inside_barrier") or {}).get("mass", 0.0)
            checks["deck_vs_points_mass"] = _rel(got["totals"]["total_mass"] + removed, conv["totals_points"]["mass"])
        run = got.get("run")
        if run and run.get("mass_start") is not None:
            checks["kratos_start_vs_deck_mass"] = _rel(run["mass_start"], got["totals"]["total_mass"])
        got["checks"] = checks
        self.summary["kratos"] = got
        self._check(checks, "kratos")
        return 0

    # --- checks and the summary ---------------------------------------------------------------------
    def _check(self, checks, stage):
        bad = {k: v for k, v in checks.items() if v is not None and not v <= HANDOVER_TOLERANCE}
        if bad:
            raise ConservationError(f"stage {stage}: the totals handed over differ beyond {HANDOVER_TOLERANCE:g} "
                                    "(relative): " + ", ".join(f"{k} {v:.3g}" for k, v in bad.items())
                                    + f"; the stages' files are in {self.out}")

    def _finish(self, rc, wall):
        from . import __version__
        from .io.atomic import write_text
        c = self.case
        resolved = {}
        for part in (c.run, c.particles):
            if part is not None:
                resolved.update(part.resolved())
        for name in ("convert", "kratos", "couple"):
            sec = getattr(c, name)
            if sec is not None:
                resolved[name] = sec.to_dict()
        from .config.schema import config_hash
        doc = {"format": "dampm-kratos", "kind": "chain-summary", "package_version": __version__,
               "case": str(c.source) if c.source else None, "overrides": c.overrides, "config": resolved,
               "config_hash": config_hash(resolved), "stages": self.stages, "exit_code": rc,
               "ranks": self.dec.size, **self.summary, "timings": {**self.timings, "total": wall}}
        if self.dec.rank == 0:
            from .io.provenance import OutputGuard, guarded
            with guarded(OutputGuard([])):
                write_text(self.out / "chain.json", json.dumps(doc, indent=1, default=str))
            self.say(f"chain done: {', '.join(self.stages)} in {wall:.1f} s; summary {self.out / 'chain.json'}")
        return doc
