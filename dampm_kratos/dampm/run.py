"""``dampm run``: the time loop of a run case, its outputs, checkpoints and restarts.

Outputs under the run folder ``DIR``::

    DIR/terrain.tif              the terrain, when it was generated from an expression
    DIR/run.json                 summary: case hash, ranks, steps, end time, mass balance, wall time
    DIR/timeseries.csv           time, dt, step, mass, outflow, kinetic_energy, max_speed, centroid
    DIR/peak_thickness.tif       peak thickness, vertical [m], DTM grid and CRS
    DIR/peak_flow_thickness.tif  peak flow thickness normal to the slope [m] (AvaFrame's pft)
    DIR/peak_speed.tif           peak flow speed along the surface [m/s] (AvaFrame's pfv)
    DIR/peak_pressure.tif        peak pressure ρ V² [kPa] (AvaFrame's ppr)
    DIR/arrival_time.tif         first arrival (thickness ≥ outputs.arrival_threshold) [s], nodata -1
                                 (units in each band's metadata; see dampm/peaks.py)
    DIR/peak_*.png               maps of the peak fields over a hillshade
    DIR/snapshots/               particle snapshots (VTU) and snapshots.pvd (ParaView time series)
    DIR/checkpoints/ckpt_<step>.h5
"""
from __future__ import annotations

import json
import math
import signal
import time as _time
from pathlib import Path

import numpy as np

from .. import __version__
from ..checkpoint import checkpoint_name, load_latest, read_checkpoint, write_checkpoint
from ..config.run import physics_part
from ..errors import DampmError, InputError, exit_code_of
from ..io.atomic import write_text
from ..io.provenance import TIMESERIES_HEADER, OutputGuard, compare_inputs, digest_inputs, guarded, input_files
from ..memory import started
from ..parallel.decomposition import make_decomposition
from ..particles.particleset import ParticleSet
from ..particles.schema import COLUMNS
from .rheology import Physics
from .runfolder import RunFolder
from .faults import FaultKind, SolverFault
from .solver import Peaks, Solver

TS_COLUMNS = tuple(TIMESERIES_HEADER.split(","))


#: exit codes of ``dampm run`` (documented in ``dampm run --help`` and docs/run-folders.md)
EXIT_FINISHED = 0
EXIT_STOPPED = 75          # stopped by SIGTERM / SIGINT with a checkpoint: restart with --restart latest


class _Stop:
    """SIGTERM / SIGINT flag: batch systems send SIGTERM before the time limit, a user presses Ctrl-C.

    The first signal only sets the flag; the ranks agree on it at the end of each step (one reduction)
    and stop together with a checkpoint. A second signal, for someone who will not wait, raises
    KeyboardInterrupt at once (the last complete checkpoint stays as it was).
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.flag = False
        self.name = None
        self._old = {}

    def __enter__(self):
        for s in self.SIGNALS:
            try:
                self._old[s] = signal.signal(s, self._handler)
            except ValueError:  # not in the main thread
                pass
        return self

    def _handler(self, signum, frame):
        if self.flag:
            self.__exit__()
            raise KeyboardInterrupt
        self.flag = True
        self.name = signal.Signals(signum).name

    def __exit__(self, *a):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}
        return False


def collective(dec, fn, *args, **kw):
    """Run ``fn`` on rank 0 and give every rank its result or its error (a :class:`DampmError`):
    an error on rank 0 (bad input, a full disk) stops every rank with the same message and exit code,
    instead of leaving the others waiting in the next collective call."""
    out, err = None, None
    if dec.rank == 0:
        try:
            out = fn(*args, **kw)
        except DampmError as exc:
            err = exc
    if dec.size > 1:
        err = dec.bcast(err)
    if err is not None:
        err.collective = True
        raise err
    return out


def everywhere(dec, fn, *args, **kw):
    """Run ``fn`` on every rank; an error on rank 0 is raised on every rank (as :func:`collective`), an
    error on another rank alone on that rank (the command line then aborts the job)."""
    out, err = None, None
    try:
        out = fn(*args, **kw)
    except DampmError as exc:
        err = exc
    first = dec.bcast(err if dec.rank == 0 else None) if dec.size > 1 else err
    if first is not None:
        first.collective = True
        raise first
    if err is not None:
        raise err
    return out


def _initial_particles(case, rank):
    """Rank 0 builds (or reads) the particles; the other ranks start empty (the first step migrates)."""
    from ..io.particle_files import read_h5
    from ..io.release import build_release
    from ..io.terrain import load_terrain
    from ..particles.generate import generate_columns
    terrain = load_terrain(case.terrain, case.release)
    density = case.particles.density if case.particles is not None else None
    if rank != 0:
        parts = ParticleSet(COLUMNS, {"id": np.zeros(0, np.int64)})
        report = None
    elif case.solver.start is not None:
        parts = read_h5(case.solver.start, kind="columns")
        report = parts.attrs.get("report")
        density = density or float(parts.attrs.get("density", 1000.0))
    else:
        zone = build_release(terrain, case.release)
        parts, report = generate_columns(terrain, zone, case.particles, case.check)
    return terrain, parts, report, density or 1000.0


def _compare_configs(old: dict, new: dict) -> list[str]:
    a, b = physics_part(old), physics_part(new)
    diffs = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            diffs.append(f"{k}: checkpoint {a.get(k)!r}, case {b.get(k)!r}")
    return diffs


class Run:
    """A run of a :class:`~dampm_kratos.config.run.RunCase` on the current MPI job (or one process).

    Parameters
    ----------
    case : RunCase
    out_dir : path
        The run folder (``docs/run-folders.md``): it belongs to one run.
    restart : 'latest' or path, optional
        Continue the folder's chain from its newest checkpoint, or from this checkpoint.
    force : bool
        Restart even if the checkpoint's case or inputs differ.
    overwrite : bool
        Replace the run the folder holds (only the files it wrote are removed).
    argv : list of str, optional
        The command line, recorded in the manifest.
    """

    def __init__(self, case, out_dir, *, restart=None, force=False, overwrite=False, progress=None,
                 decomposition=None, argv=None, warn=None):
        self.case = case
        self.out = Path(out_dir).resolve()
        self.dec = decomposition or make_decomposition()
        self.rank = self.dec.rank
        self.say = progress or (lambda m: None)
        self.warn = warn or self.say          # what is said even with --quiet (fallbacks, files moved)
        self.force = force
        self.overwrite = overwrite
        self.restart = restart
        self.argv = argv
        self.rows = []
        self.snapshots = []
        self.parent = None
        self.folder = None
        self._last_cp_step, self._last_cp_path = None, None
        self.wall0 = _time.perf_counter()
        known = [f for f in COLUMNS.names if f != "position"]
        bad = [f for f in case.outputs.snapshot_fields if f not in known and case.outputs.snapshot_fields != ["all"]]
        if bad:
            raise InputError(f"unknown snapshot field '{bad[0]}'", file=case.source, field="outputs.snapshot_fields",
                             fix="choose from " + ", ".join(known) + ', or ["all"]')
        if restart and overwrite:
            raise InputError("--restart continues the run in the folder, --overwrite replaces it: give one of them",
                             field="--overwrite", fix="drop --overwrite to continue, or --restart to start again")

    # --- set-up ------------------------------------------------------------------------------
    def _claim_folder(self):
        """Rank 0: lock the folder and check that this run may write into it (nothing written yet)."""
        self.folder = RunFolder(self.out, say=self.warn)
        self.folder.acquire()
        if not self.restart:
            self.folder.check_new(overwrite=self.overwrite)    # refused before the particles are made
        self.inputs = digest_inputs(self.case)

    def guard(self):
        """The output guard of this run: its own files may be replaced, its inputs and foreign files not."""
        paths = [p for ps in input_files(self.case).values() for p in ps]
        return OutputGuard(paths, owns=lambda p: self.folder is not None and self.folder.owns(p), folder=self.out)

    def setup(self):
        case, dec = self.case, self.dec
        try:
            collective(dec, self._claim_folder)
        except DampmError:
            if self.folder is not None:
                self.folder.release(failed_before_start=True)
            raise
        try:
            if self.restart:
                self._setup_restart()
            else:
                self._setup_new()
        except BaseException as exc:
            if self.folder is not None:
                if self.folder.manifest is not None and self.rank == 0:
                    self.folder.manifest["segments"][-1].update(status="failed", exit_code=exit_code_of(exc))
                    try:
                        self.folder.write()
                    except DampmError:
                        pass
                self.folder.release(failed_before_start=True)
            raise

    def _setup_new(self):
        case, dec = self.case, self.dec
        terrain, parts, report, density = everywhere(dec, _initial_particles, case, self.rank)
        density = dec.bcast(density)
        self.report = report
        self.density = density
        collective(dec, lambda: self.folder.start_new(overwrite=self.overwrite, case=case, inputs=self.inputs,
                                                      ranks=dec.size, argv=self.argv))
        self.phys = Physics.from_case(case, density)
        self.solver = Solver(terrain, parts, self.phys, dec, arrival_threshold=case.outputs.arrival_threshold)
        self.solver.outflow_mass = 0.0
        if self.rank == 0:
            self.say(f"start: {dec.size} rank(s), {len(parts)} particles, case hash {case.hash()}, "
                     f"dampm-kratos {__version__}, run {self.folder.manifest['run_id']} in {self.out}")
        self.mass0 = dec.allreduce(float(parts["mass"].sum()), "sum")
        if terrain.path is None:
            # a generated terrain is written beside the outputs, for GIS and for the later stages
            # (dampm convert --dtm, dampm kratos-deck --dtm)
            from ..io.terrain import write_geotiff
            self._write(lambda: write_geotiff(self.out / "terrain.tif", terrain, terrain.z,
                                              description="terrain elevation [m]"), self.out / "terrain.tif")

    def _read_restart(self):
        """Rank 0: the checkpoint to restart from, read and checked against the case and the inputs."""
        if str(self.restart) == "latest":
            path, parts, info, peaks, rows = load_latest(self.out, say=self.warn)
        else:
            path = Path(self.restart).resolve()
            parts, info, peaks, rows = read_checkpoint(path)
        diffs = _compare_configs(info.get("config") or {}, self.case.resolved())
        diffs += compare_inputs(info.get("inputs") or {}, self.inputs) if info.get("inputs") is not None else []
        if diffs and not self.force:
            raise InputError("the checkpoint is from a different case: " + "; ".join(diffs[:6]),
                             file=path, field="--restart",
                             fix="restart with the case and input files that wrote it (only time.end and output keys "
                                 "may change), or pass --force to restart anyway")
        if diffs:
            self.warn("restart with --force although: " + "; ".join(diffs[:6]))
        self.folder.continue_from(path, info, case=self.case, inputs=self.inputs, ranks=self.dec.size, argv=self.argv)
        return path, parts, info, peaks, rows

    def _setup_restart(self):
        case, dec = self.case, self.dec
        from ..io.terrain import load_terrain
        got = collective(dec, self._read_restart)
        if self.rank == 0:
            path, parts, info, peaks, rows = got
        keys = ("time", "step", "dt", "outflow_mass", "peak_kinetic_energy", "mass_start", "density", "snapshots")
        path, info = dec.bcast((path, {k: info.get(k) for k in keys}) if self.rank == 0 else None)
        terrain = everywhere(dec, load_terrain, case.terrain, case.release)
        if self.rank != 0:
            parts = ParticleSet(COLUMNS, {"id": np.zeros(0, np.int64)})
            peaks = None
            rows = []
        self.parent = path
        self.density = float(info["density"])
        self.phys = Physics.from_case(case, self.density)
        pk = Peaks(**peaks) if peaks is not None else None
        self.solver = Solver(terrain, parts, self.phys, dec, time=info["time"], step=int(info["step"]),
                             outflow_mass=info["outflow_mass"], peaks=pk,
                             arrival_threshold=case.outputs.arrival_threshold, peak_ke=info["peak_kinetic_energy"],
                             initial_stress=False)   # the checkpoint's stress is part of the state
        self.solver.dt = info["dt"]
        self.rows = rows
        self.snapshots = [tuple(x) for x in (info.get("snapshots") or [])]
        self.report = None
        self.mass0 = info["mass_start"]
        if self.rank == 0:
            self.say(f"restart from {path} at t = {info['time']:.6g} s, step {int(info['step'])} "
                     f"({dec.size} rank(s))")

    # --- outputs -----------------------------------------------------------------------------
    def _write(self, fn, *paths):
        """Rank 0 lists ``paths`` in the manifest, then writes them with ``fn``; an error (a full disk)
        reaches every rank (:func:`collective`)."""
        def both():
            self.folder.claim(*paths)
            return fn()
        return collective(self.dec, both)

    def checkpoint(self, reason=""):
        s = self.solver
        parts = s.gather_particles()
        peaks = s.global_peaks()
        c = self.case
        path = self.out / "checkpoints" / checkpoint_name(s.step_count)

        def write():
            attrs = {"crs": s.terrain.crs, "config": c.resolved(), "config_hash": c.hash(),
                     "physics_hash": c.physics_hash(), "overrides": c.overrides, "density": self.density}
            state = {"time": s.time, "step": s.step_count, "dt": s.dt, "steps_total": s.step_count,
                     "outflow_mass": s.outflow_mass, "peak_kinetic_energy": s.peak_ke, "ranks": self.dec.size,
                     "mass_start": self.mass0, "reason": reason, "run_id": self.folder.manifest["run_id"],
                     "inputs": self.inputs, "parent": str(self.parent) if self.parent else "",
                     "snapshots": [list(x) for x in self.snapshots]}
            self.folder.claim(path)
            write_checkpoint(path, parts, state=state, peaks=peaks.as_dict(), timeseries=self.rows, attrs=attrs)
            self.folder.add_checkpoint(path)
            gone = self.folder.prune(c.checkpoint.keep)
            self.say(f"checkpoint {path.name} at t = {s.time:.6g} s ({reason})"
                     + (f"; removed {', '.join(p.name for p in gone)} (checkpoint.keep = {c.checkpoint.keep})"
                        if gone else ""))
            return path
        collective(self.dec, write)
        self._last_cp_step, self._last_cp_path = s.step_count, path
        return path

    def snapshot(self, k):
        from ..io.particle_files import write_vtu
        parts = self.solver.gather_particles()
        folder = self.out / "snapshots"
        name = f"snap_{k:05d}.vtu"

        fields = self.case.outputs.snapshot_fields

        def write():
            t = self.solver.terrain
            z = t.interpolate(t.z, parts["position"][:, 0], parts["position"][:, 1]) + parts["thickness"]
            self.folder.claim(folder / name, folder / "snapshots.pvd")
            write_vtu(folder / name, parts, z, fields=None if fields == ["all"] else fields)
            series = [x for x in self.snapshots if x[1] != name] + [(self.solver.time, name)]
            entries = "\n".join(f'    <DataSet timestep="{tt:.9g}" file="{n}"/>' for tt, n in series)
            write_text(folder / "snapshots.pvd", f'<?xml version="1.0"?>\n<!-- written by dampm-kratos -->\n'
                                                 f'<VTKFile type="Collection" version="0.1">\n'
                                                 f"  <Collection>\n{entries}\n  </Collection>\n</VTKFile>\n")
        collective(self.dec, write)
        self.snapshots = [x for x in self.snapshots if x[1] != name] + [(self.solver.time, name)]

    def write_timeseries(self):
        def write():
            lines = [",".join(TS_COLUMNS)]
            for r in self.rows:
                lines.append(",".join(f"{r[c]:.10g}" for c in TS_COLUMNS))
            write_text(self.out / "timeseries.csv", "\n".join(lines) + "\n")
        self._write(write, self.out / "timeseries.csv")

    def write_peaks(self):
        from ..io.terrain import write_geotiff
        from .peaks import peak_products
        peaks = self.solver.global_peaks()
        t = self.solver.terrain
        products = peak_products(t, peaks)          # one table for the GeoTIFFs and the PNG labels
        names = [self.out / f"{pr.name}.tif" for pr in products]
        if self.case.outputs.png:
            names += [self.out / f"{pr.name}.png" for pr in products]

        def write():
            # the maps are drawn and encoded in a worker thread while GDAL writes the GeoTIFFs (numpy, zlib and
            # GDAL leave the GIL); leaving the block waits for both, and an error of either reaches the caller
            from concurrent.futures import ThreadPoolExecutor
            with ThreadPoolExecutor(max_workers=1) as pool:
                maps = None
                if self.case.outputs.png:
                    from ..plots import peak_maps
                    maps = pool.submit(peak_maps, self.out, t, products, peaks.thickness > 0)
                for pr in products:
                    write_geotiff(self.out / f"{pr.name}.tif", t, pr.values, nodata=pr.nodata,
                                  description=pr.description, units=pr.unit)
                if maps is not None:
                    maps.result()
        self._write(write, *names)

    # --- the loop --------------------------------------------------------------------------------
    def run(self):
        """Run to the end time (or a stop); returns the summary (``run.json``) on rank 0, None elsewhere.

        ``summary["exit_code"]``: :data:`EXIT_FINISHED` at the end time or the energy criterion,
        :data:`EXIT_STOPPED` after SIGTERM / SIGINT (a checkpoint was written: restart it).
        """
        with _Stop() as stop, guarded(self.guard()):
            self.setup()
            try:
                return self._loop(stop)
            finally:
                if self.folder is not None:
                    self.folder.release()

    def _loop(self, stop):
        started()                    # the process's start-up is over (memory.started: the collector back on)
        case, s, dec = self.case, self.solver, self.dec
        end = case.time.end
        cp_dt = case.checkpoint.interval
        snap_dt = case.outputs.snapshot_interval
        next_cp = (math.floor(s.time / cp_dt + 1e-9) + 1) * cp_dt if cp_dt > 0 else math.inf
        next_snap = (math.floor(s.time / snap_dt + 1e-9) + 1) * snap_dt if snap_dt > 0 else math.inf
        if snap_dt > 0 and s.time == 0:
            self.snapshot(0)
        last_wall_cp = _time.perf_counter()
        last_progress = _time.perf_counter()
        t_start, wall_start = s.time, _time.perf_counter()
        status = "end time"
        exit_code = EXIT_FINISHED
        tol = 1e-9 * max(1.0, end)
        try:
            while s.time < end - tol:
                limit = min(end, next_cp, next_snap) - s.time
                try:
                    row = s.advance(limit=limit)
                except SolverFault as exc:
                    if exc.kind is FaultKind.NONFINITE:
                        raise SolverFault(f"{exc}; the last good checkpoint is kept in {self.out / 'checkpoints'}",
                                          kind=exc.kind, details=exc.details) from None
                    # the failed step changed nothing: the state is the one after the last row
                    path = self.checkpoint(exc.kind.value)
                    self.write_timeseries()
                    raise SolverFault(f"{exc}; checkpoint {path}", kind=exc.kind, details=exc.details) from None
                self.rows.append(row)
                now = _time.perf_counter()
                wall_due = case.checkpoint.wall_interval > 0 and now - last_wall_cp >= case.checkpoint.wall_interval
                flags = dec.allreduce_fields({"stop": float(stop.flag), "wall_checkpoint": float(wall_due),
                                              "sigint": float(stop.name == "SIGINT")}, "max")
                if s.time >= next_snap - tol:          # before the checkpoint, which records the series
                    self.snapshot(len(self.snapshots))
                    next_snap += snap_dt
                if flags["stop"]:                      # the final checkpoint below records the signal
                    status = "SIGINT" if flags["sigint"] else "SIGTERM"
                    exit_code = EXIT_STOPPED
                    break
                if s.time >= next_cp - tol:
                    self.checkpoint("interval")
                    next_cp += cp_dt
                elif flags["wall_checkpoint"]:
                    self.checkpoint("wall-clock interval")
                if flags["wall_checkpoint"]:
                    last_wall_cp = now
                frac = case.time.stop_energy_fraction
                if frac > 0 and s.time >= case.time.stop_after and row["kinetic_energy"] < frac * s.peak_ke:
                    status = "stopped (kinetic energy below {:g} of its peak)".format(frac)
                    break
                if self.rank == 0 and now - last_progress >= case.outputs.progress_interval:
                    last_progress = now
                    rate = (s.time - t_start) / max(now - wall_start, 1e-9)
                    eta = (end - s.time) / rate if rate > 0 else float("inf")
                    self.say(f"t = {s.time:9.4f} s / {end:g} s, dt = {s.dt:.3e} s, step {s.step_count}, "
                             f"max speed {row['max_speed']:.3g} m/s, mass {row['mass']:.6g} kg, "
                             f"remaining ~{eta:.0f} s")
            if exit_code == EXIT_STOPPED and self.rank == 0:
                self.say(f"{status}: stopping all ranks at t = {s.time:.6g} s (step {s.step_count}) with a checkpoint")
            if self._last_cp_step == s.step_count:
                path = self._last_cp_path      # the checkpoint of this very step is the final one
            else:
                path = self.checkpoint("final" if exit_code == EXIT_FINISHED else status)
            self.write_timeseries()
            self.write_peaks()
        except DampmError as exc:
            self._finish_manifest("failed", exit_code_of(exc))
            raise
        except KeyboardInterrupt:
            self._finish_manifest("interrupted", 130)
            raise
        summary = None
        if self.rank == 0:
            last = self.rows[-1] if self.rows else {}
            summary = {"format": "dampm-kratos", "kind": "run-summary", "status": status, "exit_code": exit_code,
                       "restartable": exit_code == EXIT_STOPPED, "time": s.time, "step": s.step_count,
                       "ranks": dec.size, "run_id": self.folder.manifest["run_id"],
                       "case_hash": case.hash(), "physics_hash": case.physics_hash(), "package_version": __version__,
                       "mass_start": self.mass0, "mass_end": last.get("mass"), "outflow": s.outflow_mass,
                       "mass_balance_error": (abs(last.get("mass", self.mass0) + s.outflow_mass - self.mass0) / self.mass0
                                              if self.mass0 else None),
                       "wall_time": _time.perf_counter() - self.wall0, "final_checkpoint": str(path),
                       "particles_report": self.report}
        self._write(lambda: write_text(self.out / "run.json", json.dumps(summary, indent=1, default=str)),
                    self.out / "run.json")
        self._finish_manifest(status, exit_code)
        if self.rank == 0:
            self.say(f"done ({status}): t = {s.time:.6g} s, {s.step_count} steps, mass in domain "
                     f"{summary['mass_end']:.6g} kg + outflow {s.outflow_mass:.6g} kg "
                     f"(balance error {summary['mass_balance_error']:.1e}), wall {summary['wall_time']:.1f} s"
                     + (f"; continue with --restart latest (exit code {EXIT_STOPPED})" if exit_code == EXIT_STOPPED
                        else ""))
        return summary if self.rank == 0 else {"exit_code": exit_code}

    def _finish_manifest(self, status, code):
        if self.rank != 0 or self.folder is None or self.folder.manifest is None:
            return
        try:
            self.folder.finish(status=status, exit_code=code, time=self.solver.time, step=self.solver.step_count)
        except DampmError:
            pass                     # the run's own error is the one to report
