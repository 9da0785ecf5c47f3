"""``dampm couple CASE.toml --out DIR``: the runout and KRATOS advance together, exchanging material.

The time line (docs/coupling.md):

1. the depth-averaged runout runs alone until the first step after which a column is inside Ω3D
   (``[couple] region``; or until ``[couple] start``): the first exchange time ``t_0``;
2. at every exchange time ``t_k`` (:meth:`Couple.exchange`): the runout's columns inside Ω3D leave it
   (the sink; the time each entered Ω3D is recorded) and become 3D points (Algorithm 2); KRATOS's points
   outside Ω3D (they overtopped or bypassed the barrier, or were thrown back) leave KRATOS and become
   columns (the inverse conversion) that the runout carries on (the source); the mass balance is
   checked; both sides are checkpointed together (the pair a restart takes);
3. over ``[t_k, t_k + Δt_c]`` (``[couple] interval``) the runout advances its columns, and KRATOS its
   points in a deck rebuilt from their state (position, velocity, mass, reference volume, stress);
4. at ``time.end`` the last exchange books the totals without moving material.

Outputs under ``DIR``::

    couple.json                   summary: status, exchanges, balances, force, overtopping (dampm info DIR)
    timeseries.csv                one row per exchange: masses of each side, exchanged each way, outflows,
                                  mass balance, momentum handed over and its errors, wall times
    runout_timeseries.csv         the runout's own time series (one row per step)
    series.pvd                    ParaView collection: columns (part 0) and 3D points (part 1) over time
    columns/columns_<k>.vtu       the runout's columns at each output time
    force.csv, force.png          force on the barrier over the whole event (all intervals, event time)
    overtopping.csv, .png         mass that passed over the barrier, its rate (the hydrograph)
    balance.png                   mass in each model and exchanged over time
    peak_*.tif                    the runout's peak fields (GeoTIFF, the DTM's grid and CRS)
    terrain.tif                   the terrain, when it was generated from an expression
    checkpoints/exchange_<k>/     runout.h5 (a runout checkpoint), points.h5 (KRATOS's points), state.json
    kratos/interval_<k>/          the deck of interval k and its KRATOS run (deck/run/)

The runout side runs on every rank of the job (mpiexec); the exchange, the decks and KRATOS on rank 0
while the others wait.
"""
from __future__ import annotations

import hashlib
import json
import math
import shutil
import time as _time
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import ConservationError, DampmError, InputError, exit_code_of
from ..particles.particleset import ParticleSet
from ..particles.schema import COLUMNS, POINTS3D
from . import exchange as ex
from .region import Region3D

#: the columns of timeseries.csv (one row per exchange)
COUPLE_COLUMNS = ("time", "exchange", "runout_mass", "kratos_mass", "to_3d_mass", "to_runout_mass",
                  "to_3d_total", "to_runout_total", "runout_outflow", "kratos_lost", "kratos_removed", "total_mass",
                  "mass_balance_error", "runout_ledger_error", "kratos_ledger_error", "runout_columns",
                  "kratos_points", "from_outside_grid", "to_3d_columns", "to_3d_points", "to_runout_points", "to_runout_columns",
                  "momentum_x", "momentum_y", "to_3d_momentum_error", "to_runout_momentum_error",
                  "to_runout_vertical_momentum", "kratos_top", "entry_delay", "runout_wall", "exchange_wall", "deck_wall",
                  "kratos_wall")
STATE_FILE = "state.json"
#: the files of a coupled run's folder (besides peak_*.tif and the folders checkpoints/, kratos/, columns/)
OWN_FILES = ("couple.json", "timeseries.csv", "runout_timeseries.csv", "series.pvd", "force.csv", "force.png",
             "overtopping.csv", "overtopping.png", "balance.png", "terrain.tif", "arrival_time.tif")
#: relative tolerance of the conversions' own mass and momentum errors (sums of the same numbers)
HANDOVER_TOLERANCE = 1e-9


def _rel(a, b):
    return abs(a - b) / abs(b) if b else abs(a - b)


def _vec_rel(a, b, scale):
    d = float(np.linalg.norm(np.subtract(a, b)))
    return d / scale if scale > 0 else d


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class Couple:
    """A coupled run of a case with ``[time]``, ``[convert]``, ``[kratos]`` and ``[couple]``.

    Parameters
    ----------
    case : ChainCase
    out : path
        The coupled run's folder (its files are listed in the module docstring).
    restart : 'latest' or path, optional
        Continue from the newest consistent checkpoint pair in ``out`` (or from the exchange folder given).
    overwrite : bool
        Replace the coupled run the folder holds.
    force : bool
        Restart although the case differs from the one that wrote the checkpoint.
    decomposition : Decomposition, optional
    progress, warn : callable(str), optional
    argv : list of str, optional
    stop_after : int, optional
        Stop (as if killed) after this many exchanges: tests of the restart.
    """

    def __init__(self, case, out, *, restart=None, overwrite=False, force=False, decomposition=None,
                 progress=None, warn=None, argv=None, stop_after=None):
        from ..parallel.decomposition import make_decomposition
        self.case = case
        self.out = Path(out).resolve()
        self.dec = decomposition or make_decomposition()
        self.rank = self.dec.rank
        self.say = (progress or (lambda m: None)) if self.rank == 0 else (lambda m: None)
        self.warn = (warn or self.say) if self.rank == 0 else (lambda m: None)
        self.restart, self.overwrite, self.force, self.argv = restart, overwrite, force, argv
        self.stop_after = stop_after
        if restart and overwrite:
            raise InputError("--restart continues the coupled run in the folder, --overwrite replaces it: give one",
                             field="--overwrite", fix="drop --overwrite to continue, or --restart to start again")
        self._check_case()
        self.rows = []            # one per exchange
        self.runout_rows = []     # one per runout step
        self.snapshots = []       # (time, part, file relative to out)
        self.intervals = []       # per KRATOS interval: k, t0, t1, folder, summary extract
        self._last_runout_wall = 0.0
        self.timings = {"runout": 0.0, "exchange": 0.0, "deck": 0.0, "kratos": 0.0, "outputs": 0.0}
        self.wall0 = _time.perf_counter()

    # --- the case ---------------------------------------------------------------------------------
    def _check_case(self):
        c = self.case
        f = c.source
        if c.couple is None:
            raise InputError("the case has no [couple] section", file=f, field="couple",
                             fix="add [couple] with region = [xmin, ymin, xmax, ymax] and interval = \"0.1 s\"")
        if c.run is None:
            raise InputError("a coupled run needs the runout: the case has no [time]", file=f, field="time",
                             fix="add [time] with end = the end of the whole event")
        if c.convert is None:
            raise InputError("a coupled run converts columns to 3D points: the case has no [convert]", file=f,
                             field="convert", fix="add [convert] with spacing_z = \"0.2 m\"")
        if c.kratos is None:
            raise InputError("a coupled run needs the KRATOS deck's settings: the case has no [kratos]", file=f,
                             field="kratos", fix="add [kratos] (barrier, cell, grid_height, rheology ...)")
        cp, k, end = c.couple, c.kratos, c.run.time.end
        if c.convert.region is not None and c.convert.region != cp.region:
            raise InputError("convert.region differs from couple.region: a coupled run converts the columns in Ω3D "
                             "(couple.region)", file=f, field="convert.region", fix="leave convert.region out")
        if c.convert.source is not None or k.points is not None:
            raise InputError("a coupled run makes its 3D points from its own runout", file=f,
                             field="convert.source" if c.convert.source is not None else "kratos.points",
                             fix="leave it out")
        if k.material_model == "kratos":
            raise InputError("a coupled run hands each point's stress from one interval's deck to the next; KRATOS's "
                             "own constitutive laws cannot be given a stress state", file=f,
                             field="kratos.material_model", fix="use kratos.material_model = \"dampm\" (the default)")
        if cp.interval > end:
            raise InputError(f"the exchange interval {cp.interval:g} s is longer than the run ({end:g} s, time.end)",
                             file=f, field="couple.interval",
                             fix=f"give an interval of at most {end:g} s (one interval after the first exchange is "
                                 "the one-way hand-off)")
        if k.time_step is not None and cp.interval < k.time_step:
            raise InputError(f"the exchange interval {cp.interval:g} s is shorter than KRATOS's time step "
                             f"{k.time_step:g} s (kratos.time_step)", file=f, field="couple.interval",
                             fix=f"give an interval of at least {k.time_step:g} s")
        if cp.start is not None and cp.start >= end:
            raise InputError(f"couple.start = {cp.start:g} s is not before time.end = {end:g} s", file=f,
                             field="couple.start", fix="give a start time before the end of the run, or leave it out")
        if c.run.time.stop_energy_fraction > 0:
            self.warn_later = "time.stop_energy_fraction is not used by a coupled run (it runs to time.end)"

    # --- folder --------------------------------------------------------------------------------------
    @property
    def state_dir(self):
        return self.out / "checkpoints"

    def interval_dir(self, k):
        return self.out / "kratos" / f"interval_{k:04d}"

    def _claim_folder(self):
        """Rank 0: this run may write into ``out`` (a new folder, its own coupled run, or --overwrite)."""
        out = self.out
        mine = (out / "couple.json").exists() or self.state_dir.exists()
        if self.restart:
            if not mine:
                raise InputError("no coupled run to restart here (no couple.json, no checkpoints/)", file=out,
                                 field="--restart", fix="give the --out folder of a dampm couple run")
            return
        if out.exists() and any(out.iterdir()):
            if not mine:
                raise InputError("the folder exists and holds something other than a coupled run", file=out,
                                 field="--out", fix="give a new or empty folder")
            if not self.overwrite:
                raise InputError("the folder holds a coupled run", file=out, field="--out",
                                 fix="continue it with --restart latest, or replace it with --overwrite")
            for name in ("checkpoints", "kratos", "columns"):
                if (out / name).exists():
                    shutil.rmtree(out / name)
            for p in out.iterdir():       # the files a coupled run writes (module docstring), nothing else
                if p.is_file() and (p.name in OWN_FILES or (p.name.startswith("peak_") and p.suffix in (".tif", ".png"))):
                    p.unlink()
        out.mkdir(parents=True, exist_ok=True)

    def guard(self):
        from ..io.provenance import OutputGuard, input_files
        paths = [p for ps in input_files(self.case.run).values() for p in ps]
        out = self.out

        def owns(p):
            try:
                Path(p).resolve().relative_to(out)
                return True
            except ValueError:
                return False
        return OutputGuard(paths, owns=owns, folder=out)

    # --- set-up ------------------------------------------------------------------------------------
    def _setup_common(self, terrain):
        """Ω3D, the barrier and the options every interval shares (rank 0 checks, every rank gets them)."""
        from ..chain import convert_options, deck_options
        c = self.case
        self.terrain = terrain
        self.region = Region3D(c.couple.region, crs=terrain.crs, file=c.source)
        self.conv_opts = convert_options(c.convert)
        self.deck_opts = deck_options(c.kratos)

        def checks():
            self.region.check_terrain(terrain)
            if c.kratos.region is not None:
                self.region.check_grid_region(c.kratos.region)
            spec = c.kratos.barrier_spec(c.base)
            barrier = None
            if spec is not None:
                from ..kratos.barrier import parse_barrier_spec
                from ..kratos.plan import terrain_ground
                o = self.deck_opts
                barrier = parse_barrier_spec(spec, crs=terrain.crs, height=o.barrier_height,
                                             thickness=o.barrier_thickness, slope=o.barrier_slope)
                self.region.check_barrier(barrier.footprint(lambda x, y: terrain_ground(terrain, x, y)))
            return barrier
        from ..dampm.run import collective
        self.barrier = collective(self.dec, checks)

    def _new(self):
        from ..dampm.rheology import Physics
        from ..dampm.run import _initial_particles, collective, everywhere
        from ..dampm.solver import Solver
        c, dec = self.case.run, self.dec
        terrain, parts, report, density = everywhere(dec, _initial_particles, c, self.rank)
        self.density = dec.bcast(density)
        self._setup_common(terrain)
        self.phys = Physics.from_case(c, self.density)
        self.solver = Solver(terrain, parts, self.phys, dec, arrival_threshold=c.outputs.arrival_threshold)
        self.mass0 = dec.allreduce(float(parts["mass"].sum()), "sum")
        spacing = None
        if self.rank == 0:
            spacing = self.case.couple.column_spacing or float(math.sqrt(np.median(parts["area"])))
        self.spacing = dec.bcast(spacing)
        self.points = ex.empty_points()
        self.k = 0
        self.ledger = {"to_3d": 0.0, "to_runout": 0.0, "kratos_lost": 0.0, "kratos_removed": 0.0, "next_point_id": 0,
                       "next_column_id": dec.bcast(ex.next_column_id(parts) if self.rank == 0 else None),
                       "first_exchange": None, "grid_region": None, "cell": None, "wave_speed": None,
                       "kratos_time_step": None, "max_points": 0}
        self._entries = (np.zeros(0, np.int64), np.zeros(0))
        if terrain.path is None:
            from ..io.terrain import write_geotiff
            collective(dec, lambda: write_geotiff(self.out / "terrain.tif", terrain, terrain.z,
                                                  description="terrain elevation [m]"))
        self.say(f"start: {dec.size} rank(s), {len(parts) if self.rank == 0 else 0} columns, "
                 f"{self.mass0:.6g} kg; Ω3D {self.region.describe()}, interval {self.case.couple.interval:g} s, "
                 f"end {c.time.end:g} s; folder {self.out}")

    # --- the runout side ------------------------------------------------------------------------------
    def _advance_runout(self, t_stop, *, first_entry=False):
        """Advance the runout to ``t_stop`` (or, with ``first_entry``, until a column is inside Ω3D);
        record each column's entry time into Ω3D. Returns True when it stopped on an entry."""
        s, dec = self.solver, self.dec
        tol = 1e-9 * max(1.0, t_stop)
        t0 = _time.perf_counter()
        entered = False
        while s.time < t_stop - tol:
            if s.global_count() == 0:      # everything is in KRATOS (or gone): the runout only keeps time
                s.time = t_stop
                break
            row = s.advance(limit=t_stop - s.time)
            self.runout_rows.append(row)
            n_in = self._record_entries()
            if first_entry and n_in > 0:
                entered = True
                break
        self.timings["runout"] += _time.perf_counter() - t0
        return entered

    def _record_entries(self) -> int:
        """Entry times of the columns found inside Ω3D for the first time after this step; returns the
        number of columns inside Ω3D on all ranks."""
        p = self.solver.p
        inside = self.region.contains(p["position"])
        ids = p["id"][inside]
        known, times = self._entries
        new = ids[~np.isin(ids, known)]
        if len(new):
            self._entries = (np.concatenate([known, new]), np.concatenate([times, np.full(len(new), self.solver.time)]))
        return int(self.dec.allreduce_fields({"inside": float(len(ids))}, "sum")["inside"])

    def _gather_entries(self):
        got = self.dec.gather(self._entries, 0) if self.dec.size > 1 else [self._entries]
        if got is None:
            return None
        ids = np.concatenate([g[0] for g in got])
        times = np.concatenate([g[1] for g in got])
        return dict(zip(ids.tolist(), times.tolist()))

    # --- the exchange ---------------------------------------------------------------------------------
    def exchange(self, *, move=True):
        """The exchange at the current time (see the module docstring); ``move=False`` (the end) books the
        totals only. Every rank calls it; the material moves on rank 0."""
        from ..dampm.run import collective
        t0 = _time.perf_counter()
        s = self.solver
        cols = s.gather_particles()
        entries = self._gather_entries()
        outflow = s.outflow_mass

        def on_root():
            row, self._new_cols = self._exchange_root(cols, entries, outflow, move)
            return row
        row = collective(self.dec, on_root)
        if self.dec.size > 1:
            row = self.dec.bcast(row)
        if move:
            new_cols, self._new_cols = getattr(self, "_new_cols", None), None
            self._restart_solver(new_cols if self.rank == 0 else ParticleSet(COLUMNS, {"id": np.zeros(0, np.int64)}))
            self._entries = (np.zeros(0, np.int64), np.zeros(0))
        row["exchange_wall"] = _time.perf_counter() - t0
        self.timings["exchange"] += row["exchange_wall"]
        return row

    def _restart_solver(self, parts):
        """The runout goes on from the exchanged, id-sorted columns on rank 0 in a new solver with the old
        one's time, step, outflow, peaks and last time step — what a restart from this exchange's pair
        does (the first step migrates the columns to their ranks). Replacing the particles of a solver
        that has run on several ranks is not supported by the solver's strip balancing."""
        from ..dampm.solver import Solver
        old = self.solver
        new = Solver(old.terrain, parts, old.phys, self.dec, time=old.time, step=old.step_count,
                     outflow_mass=old.outflow_mass, peaks=old.peaks, arrival_threshold=old.arrival_threshold,
                     peak_ke=old.peak_ke, initial_stress=False)
        new.dt = old.dt
        self.solver = new

    def _exchange_root(self, cols, entries, outflow, move):
        c, L = self.case, self.ledger
        t = self.solver.time
        row = {k: 0.0 for k in COUPLE_COLUMNS}
        row.update(time=t, exchange=self.k)
        new_cols = cols
        if move:
            sunk, stay = ex.split_columns(cols, self.region)
            new_pts = ex.columns_to_new_points(sunk, self.terrain, self.conv_opts, L["next_point_id"]) if len(sunk) \
                else ex.empty_points()
            L["next_point_id"] += len(new_pts)
            ts, tp = ex.totals(sunk), ex.totals(new_pts)
            checks = {"to_3d_mass": _rel(tp["mass"], ts["mass"]),
                      "to_3d_momentum": _vec_rel(tp["momentum"][:2], ts["momentum"][:2],
                                                 max(float(np.linalg.norm(ts["momentum"])), ts["mass"] * 1e-12))}
            top = 0
            up_pts = None
            if c.kratos.grid_height is not None and len(self.points):
                up = ex.above_grid(self.points, self.terrain, c.kratos.grid_height)
                if up.any():    # leaving through the grid's top (the next deck cannot hold them): to the runout
                    up_pts, self.points = ex.take(self.points, up)
                    top = len(up_pts)
            keep, leave = ex.split_points(self.points, self.region)
            if up_pts is not None:
                leave = ex.concat(leave, up_pts)
            pend = getattr(self, "pending", None)
            if pend is not None and len(pend):      # the points that left KRATOS's grid in the interval
                leave = ex.concat(leave, pend)
                row["from_outside_grid"] = float(pend["mass"].sum())
                self.pending = ex.empty_points()
            back = ex.points_to_new_columns(leave, self.spacing, (self.terrain.x0, self.terrain.y0),
                                            L["next_column_id"])
            L["next_column_id"] += len(back)
            if len(back):
                self.solver.at_rest_stress(back)
            tl, tb = ex.totals(leave), ex.totals(back)
            checks["to_runout_mass"] = _rel(tb["mass"], tl["mass"])
            checks["to_runout_momentum"] = _vec_rel(tb["momentum"][:2], tl["momentum"][:2],
                                                    max(float(np.linalg.norm(tl["momentum"])), tl["mass"] * 1e-12))
            bad = {k: v for k, v in checks.items() if not v <= HANDOVER_TOLERANCE}
            if bad:
                raise ConservationError(f"exchange {self.k} at t = {t:.6g} s: the conversions changed the totals "
                                        "handed over: " + ", ".join(f"{k} {v:.3g}" for k, v in bad.items()))
            delays = np.array([t - entries.get(int(i), t) for i in sunk["id"]]) if len(sunk) else np.zeros(0)
            row.update(to_3d_mass=ts["mass"], to_runout_mass=tl["mass"], to_3d_columns=len(sunk),
                       to_3d_points=len(new_pts), to_runout_points=len(leave), to_runout_columns=len(back),
                       to_3d_momentum_error=checks["to_3d_momentum"],
                       to_runout_momentum_error=checks["to_runout_momentum"],
                       to_runout_vertical_momentum=tl["momentum"][2], kratos_top=top,
                       entry_delay=float(sunk["mass"] @ delays / ts["mass"]) if ts["mass"] > 0 else 0.0)
            L["to_3d"] += ts["mass"]
            L["to_runout"] += tl["mass"]
            new_cols = ex.concat(stay, back)
            self.points = ex.concat(keep, new_pts)
            L["max_points"] = max(L["max_points"], len(self.points))
        rm = float(new_cols["mass"].sum()) if len(new_cols) else 0.0
        km = float(self.points["mass"].sum()) if len(self.points) else 0.0
        pend = getattr(self, "pending", None)
        if pend is not None and len(pend):          # the last interval's: they stay booked to KRATOS
            km += float(pend["mass"].sum())
        m0 = self.mass0
        removed = L.get("kratos_removed", 0.0)
        total = rm + km + outflow + L["kratos_lost"] + removed
        pr = ex.totals(new_cols)["momentum"]
        pk = ex.totals(self.points)["momentum"]
        row.update(runout_mass=rm, kratos_mass=km, to_3d_total=L["to_3d"], to_runout_total=L["to_runout"],
                   runout_outflow=outflow, kratos_lost=L["kratos_lost"], kratos_removed=removed, total_mass=total,
                   mass_balance_error=_rel(total, m0),
                   runout_ledger_error=abs(rm - (m0 - outflow - L["to_3d"] + L["to_runout"])) / m0,
                   kratos_ledger_error=abs(km - (L["to_3d"] - L["to_runout"] - L["kratos_lost"] - removed)) / m0,
                   runout_columns=len(new_cols), kratos_points=len(self.points),
                   momentum_x=pr[0] + pk[0], momentum_y=pr[1] + pk[1])
        return row, new_cols

    def _check_balance(self, row):
        tol = self.case.couple.balance_tolerance
        bad = {k: row[k] for k in ("mass_balance_error", "runout_ledger_error", "kratos_ledger_error")
               if not row[k] <= tol}
        if bad:
            raise ConservationError(f"exchange {int(row['exchange'])} at t = {row['time']:.6g} s: the mass balance "
                                    f"(runout {row['runout_mass']:.10g} + KRATOS {row['kratos_mass']:.10g} + outflow "
                                    f"{row['runout_outflow']:.6g} + left the grid {row['kratos_lost']:.6g} kg against "
                                    f"{self.mass0:.10g} kg) is off by " + ", ".join(f"{k} {v:.3g}" for k, v in bad.items())
                                    + f" (couple.balance_tolerance {tol:g}); the files are in {self.out}")

    # --- KRATOS ----------------------------------------------------------------------------------------
    def _grid_region(self):
        """The KRATOS grid's plan extent: kratos.region, or Ω3D plus the margin (fixed at the first exchange)."""
        L, c = self.ledger, self.case
        if L["grid_region"] is not None:
            return L["grid_region"]
        if c.kratos.region is not None:
            L["grid_region"] = [float(v) for v in c.kratos.region]
            return L["grid_region"]
        pts = self.points
        if c.kratos.cell is not None:
            cell = c.kratos.cell
        else:
            from ..kratos.plan import _nice
            cell = _nice(2.0 * float(np.median(np.cbrt(pts["volume"])))) if len(pts) else 1.0
        speed = float(np.linalg.norm(pts["velocity"], axis=1).max()) if len(pts) else 0.0
        vmax = max(speed, self._runout_speed)
        margin = c.couple.margin if c.couple.margin is not None else max(3.0 * cell, 1.5 * vmax * c.couple.interval)
        x0, y0, x1, y1 = self.region.bounds
        fx0, fy0, fx1, fy1 = self.terrain.footprint
        L["grid_region"] = [max(x0 - margin, fx0), max(y0 - margin, fy0), min(x1 + margin, fx1), min(y1 + margin, fy1)]
        L["margin"] = margin
        return L["grid_region"]

    def _interval_options(self, length, first):
        import dataclasses
        c, L = self.case, self.ledger
        o = dataclasses.replace(self.deck_opts)
        o.barrier_height, o.barrier_thickness = self.deck_opts.barrier_height, self.deck_opts.barrier_thickness
        o.barrier_slope = self.deck_opts.barrier_slope
        o.region = tuple(self._grid_region())
        o.end_time = length
        if L["cell"] is not None and c.kratos.cell is None:
            o.cell = L["cell"]
        if L["wave_speed"] is not None and c.kratos.wave_speed is None:
            o.wave_speed = L["wave_speed"]
        o.check_kratos = bool(c.kratos.check_laws and first)
        o.output_interval = None
        # after the first interval a point inside the barrier came there from the runout, which does not see the
        # barrier (a column returned beside it that slid back in), or crossed it in KRATOS: it is dropped and
        # booked (kratos_removed), not a reason to stop the event
        o.remove_inside = bool(c.kratos.remove_inside or not first)
        return o

    def _output_steps(self, length):
        """Number of ParaView outputs of an interval: kratos.output_interval, else one at its end."""
        oi = self.case.kratos.output_interval
        return max(1, int(round(length / oi))) if oi else 1

    def _write_deck(self, k, t0, length):
        """The deck of interval k from the current points: its time step divides the interval exactly."""
        from ..chain import _without_mpi_launcher
        from ..kratos.deck import load_inputs, plan_deck, write_plan
        L = self.ledger
        first = L["cell"] is None
        opts = self._interval_options(length, first)
        pts = ParticleSet(POINTS3D, {n: a for n, a in self.points.items()},
                          {"config": self.case.run.resolved(), "crs": self.terrain.crs})
        folder = self.interval_dir(k)
        try:
            with _without_mpi_launcher():
                opts.check()
                parts, terrain, barrier, inputs, _ = load_inputs(pts, self.terrain, self.barrier, opts)
                plan = plan_deck(parts, terrain, barrier, opts, inputs=inputs)
        except InputError as exc:
            from ..chain import _as_case_error
            exc = _as_case_error(exc, "kratos", self.case)
            fix = exc.fix or ""
            if "inside the barrier" in exc.message:
                fix = ("the runout does not see the barrier: its columns travel up to v x interval into Ω3D before "
                       "an exchange; give a shorter couple.interval, a larger couple.region (its upstream edge "
                       "farther from the barrier), or kratos.remove_inside = true (reported)")
            raise InputError(f"the deck of interval {k} (t = {t0:.6g} s): {exc.message}",
                             file=exc.file or self.case.source, field=exc.field or "kratos", fix=fix) from None
        dt = float(plan.time["time_step"])
        if first:
            if self.case.couple.interval < dt - 1e-15:
                raise InputError(f"the exchange interval {self.case.couple.interval:g} s is shorter than KRATOS's time "
                                 f"step {dt:.3g} s (from the wave speed {plan.time['wave_speed']:.4g} m/s and the "
                                 f"cell)", file=self.case.source, field="couple.interval",
                                 fix=f"give an interval of at least {dt:.3g} s (a few dozen steps: "
                                     f"{30 * dt:.2g} s or more)")
            L["cell"] = float(plan.manifest_parts["grid"]["cell"])
            L["wave_speed"] = float(plan.time["wave_speed"])
            L["kratos_time_step"] = dt
        m = self._output_steps(length)
        n = int(math.ceil(length / dt - 1e-9))
        n = m * int(math.ceil(n / m))
        # KRATOS steps while its time (a sum of dt) is below the end time: the end half a step early gives n
        # steps exactly, whatever the round-off of that sum
        plan.time.update(time_step=length / n, steps=n, end_time=(n - 0.5) * (length / n), output_interval=length / m)
        plan.options.end_time = plan.time["end_time"]
        plan.options.output_interval = length / m
        with _without_mpi_launcher():
            man = write_plan(plan, folder)
        for w in plan.warnings:
            if first:
                self.say(f"warning (interval {k}): {w}")
        return man

    def _run_kratos(self, k, t0, length):
        """KRATOS over ``[t0, t0 + length]`` from the current points (rank 0); the points are replaced by
        its end state, the mass that left the grid is booked."""
        from ..chain import _without_mpi_launcher
        from ..kratos.runner import KratosRunError, run_deck
        kc = self.case.kratos
        w0 = _time.perf_counter()
        man = self._write_deck(k, t0, length)
        w1 = _time.perf_counter()
        self.say(f"interval {k}: KRATOS t = {t0:.6g} .. {t0 + length:.6g} s, {len(self.points)} points, "
                 f"{man['grid']['elements']} cells, {man['time']['steps']} steps of {man['time']['time_step']:.3g} s")
        try:
            with _without_mpi_launcher():
                summ = run_deck(self.interval_dir(k), None, threads=kc.threads, progress=self.say, timeout=kc.timeout,
                                plot=False, kratos_python=kc.python)
        except KratosRunError as exc:
            raise KratosRunError(f"KRATOS failed in interval {k} (t = {t0:.6g} .. {t0 + length:.6g} s): {exc}\n"
                                 f"The coupled state at the start of interval {k} (after interval {k - 1}) is kept "
                                 f"in {self.state_dir / f'exchange_{k:05d}'}; restart with dampm couple CASE --out "
                                 f"{self.out} --restart latest (after changing what made KRATOS fail)") from None
        w2 = _time.perf_counter()
        run = self.interval_dir(k) / "run"
        # a deck on a smoothed ground (kratos.ground_smoothing) ends in its frame: back onto the DTM's ground
        # before the points meet the runout or the next deck (which moves them again)
        from ..kratos.ground_smoothing import to_dtm_frame
        sigma = kc.ground_smoothing or 0.0
        end = to_dtm_frame(np.load(run / "end_state.npy"), self.terrain, sigma)
        before = self.points
        self.points = ex.points_from_end_state(end, before)
        self.points.attrs.update(before.attrs)
        # the points KRATOS erased when they left its grid (through the top: splash): back to the runout at the
        # next exchange from their last position in the grid, with the velocity they had (not lost to the event)
        gone = np.load(run / "lost_state.npy") if (run / "lost_state.npy").exists() else None
        gone = to_dtm_frame(gone, self.terrain, sigma)
        self.pending = ex.points_from_end_state(gone, before) if gone is not None and len(gone) else ex.empty_points()
        returned = float(self.pending["mass"].sum()) if len(self.pending) else 0.0
        lost = float(summ.get("mass_lost") or 0.0)
        removed = man.get("removed_inside_barrier") or {}
        rem = float(removed.get("mass") or 0.0)        # kratos.remove_inside: dropped by the deck, reported
        if rem:
            self.say(f"interval {k}: {removed.get('count')} points ({rem:.6g} kg) inside the barrier dropped "
                     "(kratos.remove_inside)")
        m_end = float(self.points["mass"].sum()) if len(self.points) else 0.0
        m_start = float(before["mass"].sum())
        err = _rel(m_end + lost + rem, m_start)
        if not _rel(returned, lost) <= HANDOVER_TOLERANCE:
            raise ConservationError(f"interval {k}: the points that left the grid hold {returned:.10g} kg in "
                                    f"lost_state.npy, but KRATOS's summary books {lost:.10g} kg")
        if not err <= HANDOVER_TOLERANCE:
            raise ConservationError(f"interval {k}: KRATOS's points hold {m_end:.10g} kg + {lost:.6g} kg that left the "
                                    f"grid + {rem:.6g} kg dropped inside the barrier, but started with {m_start:.10g} kg "
                                    f"(relative {err:.3g})")
        # what left the grid stays in KRATOS's account (pending) until the exchange returns it
        self.ledger["kratos_removed"] = self.ledger.get("kratos_removed", 0.0) + rem
        rec = {"k": k, "t0": t0, "t1": t0 + length, "folder": str(self.interval_dir(k)), "points": len(before),
               "steps": summ.get("steps"), "time_step": man["time"]["time_step"], "mass_start": m_start,
               "mass_end": m_end, "mass_lost": lost, "returned_from_outside_grid": len(self.pending), "removed_inside_barrier": rem, "peak_force": summ.get("peak_force"),
               "peak_force_time": (t0 + summ["peak_force_time"]) if summ.get("peak_force_time") is not None else None,
               "impulse": summ.get("impulse"), "window": (summ.get("filter") or {}).get("window"),
               "points_crossing_barrier": summ.get("points_crossing_barrier"),
               "deck_wall": w1 - w0, "kratos_wall": w2 - w1, "kratos_seconds_per_step": summ.get("seconds_per_step")}
        from .outputs import retained_in
        rec["retained"] = retained_in(self.interval_dir(k), self.points)
        self.intervals = [r for r in self.intervals if r["k"] != k] + [rec]
        self.timings["deck"] += w1 - w0
        self.timings["kratos"] += w2 - w1
        return rec

    # --- checkpoints ------------------------------------------------------------------------------------
    def _checkpoint(self, reason):
        """Both sides at this exchange, after it (rank 0 writes; every rank calls)."""
        from ..checkpoint import write_checkpoint
        from ..dampm.run import collective
        from ..io.atomic import write_text
        from ..io.particle_files import write_h5
        s = self.solver
        parts = s.gather_particles()
        peaks = s.global_peaks()
        folder = self.state_dir / f"exchange_{self.k:05d}"

        def write():
            folder.mkdir(parents=True, exist_ok=True)
            c = self.case.run
            attrs = {"crs": s.terrain.crs, "config": c.resolved(), "config_hash": c.hash(),
                     "physics_hash": c.physics_hash(), "overrides": c.overrides, "density": self.density}
            state = {"time": s.time, "step": s.step_count, "dt": s.dt, "steps_total": s.step_count,
                     "outflow_mass": s.outflow_mass, "peak_kinetic_energy": s.peak_ke, "ranks": self.dec.size,
                     "mass_start": self.mass0, "reason": reason, "run_id": "couple", "parent": "",
                     "snapshots": []}
            write_checkpoint(folder / "runout.h5", parts, state=state, peaks=peaks.as_dict(),
                             timeseries=self.runout_rows, attrs=attrs)
            write_h5(folder / "points.h5", self.points, attrs={"crs": s.terrain.crs, "coupled_time": s.time})
            doc = {"format": "dampm-kratos", "kind": "couple-checkpoint", "exchange": self.k, "time": s.time,
                   "reason": reason, "config_hash": self._case_hash(), "ledger": self.ledger, "mass_start": self.mass0,
                   "spacing": self.spacing, "rows": self.rows, "intervals": self.intervals,
                   "snapshots": self.snapshots, "ranks": self.dec.size, "timings": self.timings,
                   "files": {n: _sha256(folder / n) for n in ("runout.h5", "points.h5")}}
            write_text(folder / STATE_FILE, json.dumps(doc, indent=1, default=float))
            return folder
        return collective(self.dec, write)

    def _case_hash(self):
        from ..config.schema import config_hash
        c = self.case
        d = c.run.resolved()
        for n in ("convert", "kratos", "couple"):
            d[n] = getattr(c, n).to_dict()
        # time.end and the outputs may change on a restart (as in dampm run)
        d = {k: v for k, v in d.items() if k != "outputs"}
        d["time"] = {k: v for k, v in d["time"].items() if k != "end"}
        return config_hash(json.loads(json.dumps(d, default=str)))

    def _find_restart(self):
        """Rank 0: the newest exchange folder whose state.json reads and whose two files match it."""
        if str(self.restart) != "latest":
            cands = [Path(self.restart)]
        else:
            cands = sorted(self.state_dir.glob("exchange_*"), reverse=True)
        tried = []
        for folder in cands:
            try:
                doc = json.loads((folder / STATE_FILE).read_text())
                for n, h in doc["files"].items():
                    if _sha256(folder / n) != h:
                        raise ValueError(f"{n} does not match its sha256 in {STATE_FILE}")
                return folder, doc
            except (OSError, ValueError, KeyError) as exc:
                tried.append(f"{folder.name}: {exc}")
                if str(self.restart) != "latest":
                    break
        raise InputError("no consistent checkpoint pair to restart from" + (f" ({'; '.join(tried[:4])})" if tried else ""),
                         file=self.state_dir, field="--restart",
                         fix="rerun from the start (without --restart, with --overwrite)")

    def _restore(self):
        from ..checkpoint import read_checkpoint
        from ..dampm.rheology import Physics
        from ..dampm.run import collective, everywhere
        from ..dampm.solver import Peaks, Solver
        from ..io.particle_files import read_h5
        from ..io.terrain import load_terrain
        c, dec = self.case.run, self.dec

        def read():
            folder, doc = self._find_restart()
            if doc["config_hash"] != self._case_hash() and not self.force:
                raise InputError("the checkpoint is from a different case (only time.end and [outputs] may change)",
                                 file=folder / STATE_FILE, field="--restart",
                                 fix="restart with the case that wrote it, or pass --force")
            parts, info, peaks, rows = read_checkpoint(folder / "runout.h5")
            pts = read_h5(folder / "points.h5", kind="points3d")
            return folder, doc, parts, info, peaks, rows, pts
        got = collective(dec, read)
        keys = ("time", "step", "dt", "outflow_mass", "peak_kinetic_energy", "mass_start", "density")
        if self.rank == 0:
            folder, doc, parts, info, peaks, rows, pts = got
            info = {k: info.get(k) for k in keys}
            small = {k: doc.get(k) for k in ("exchange", "ledger", "mass_start", "spacing", "rows", "intervals",
                                             "snapshots", "timings")}
        head = dec.bcast((str(folder), info, small) if self.rank == 0 else None) if dec.size > 1 else \
            (str(folder), info, small)
        folder, info, small = head
        terrain = everywhere(dec, load_terrain, c.terrain, c.release)
        self._setup_common(terrain)
        self.density = float(info["density"])
        self.phys = Physics.from_case(c, self.density)
        if self.rank != 0:
            parts = ParticleSet(COLUMNS, {"id": np.zeros(0, np.int64)})
            peaks, rows, pts = None, [], ex.empty_points()
        self.solver = Solver(terrain, parts, self.phys, dec, time=info["time"], step=int(info["step"]),
                             outflow_mass=info["outflow_mass"], peaks=Peaks(**peaks) if peaks is not None else None,
                             arrival_threshold=c.outputs.arrival_threshold, peak_ke=info["peak_kinetic_energy"],
                             initial_stress=False)
        self.solver.dt = info["dt"]
        self.runout_rows = rows
        self.points = ParticleSet(POINTS3D, {n: a for n, a in pts.items()}, {})
        self.mass0 = small["mass_start"]
        self.k = int(small["exchange"])
        self.ledger = small["ledger"]
        self.spacing = small["spacing"]
        self.rows = small["rows"]
        self.intervals = [r for r in small["intervals"] if r["k"] < self.k]
        self.snapshots = [tuple(x) for x in small["snapshots"]]
        if small.get("timings"):       # the time spent before the restart counts (the benchmark's split)
            self.timings.update(small["timings"])
        self._entries = (np.zeros(0, np.int64), np.zeros(0))
        self.say(f"restart from {folder}: exchange {self.k} at t = {info['time']:.6g} s ({dec.size} rank(s))")

    # --- outputs -----------------------------------------------------------------------------------------
    def _snapshot_columns(self, tag):
        """The runout's columns now as columns/columns_<tag>.vtu (rank 0 writes; every rank calls)."""
        from ..dampm.run import collective
        from ..io.particle_files import write_vtu
        s = self.solver
        parts = s.gather_particles()
        name = f"columns/columns_{tag}.vtu"

        def write():
            (self.out / "columns").mkdir(exist_ok=True)
            t = s.terrain
            z = t.interpolate(t.z, parts["position"][:, 0], parts["position"][:, 1]) + parts["thickness"] \
                if len(parts) else np.zeros(0)
            write_vtu(self.out / name, parts, z)
        collective(self.dec, write)
        self.snapshots = [x for x in self.snapshots if x[2] != name] + [(s.time, 0, name)]

    def write_progress(self, status, exit_code=None, error=None):
        """timeseries.csv, series.pvd and couple.json as they are now (rank 0)."""
        if self.rank != 0:
            return
        from .outputs import write_series, write_summary, write_timeseries
        write_timeseries(self.out / "timeseries.csv", self.rows)
        write_series(self.out, self.snapshots, self.intervals)
        write_summary(self, status, exit_code, error)

    # --- the loop ------------------------------------------------------------------------------------------
    def run(self) -> dict:
        """Run the coupled event; returns the summary (couple.json) on rank 0, ``{"exit_code": ...}`` elsewhere."""
        from ..dampm.run import collective
        from ..io.provenance import guarded
        with guarded(self.guard()):
            collective(self.dec, self._claim_folder)
            if self.restart:
                self._restore()
            else:
                self._new()
            if getattr(self, "warn_later", None):
                self.warn(self.warn_later)
            try:
                return self._loop()
            except (DampmError, KeyboardInterrupt) as exc:
                try:
                    self.write_progress("failed" if not isinstance(exc, KeyboardInterrupt) else "interrupted",
                                        exit_code_of(exc), str(exc))
                except DampmError:
                    pass
                raise

    def _loop(self):
        from ..memory import started
        started()                    # the process's start-up is over (memory.started: the collector back on)
        c = self.case
        end, dtc = c.run.time.end, c.couple.interval
        tol = 1e-9 * max(1.0, end)
        s = self.solver
        if not self.restart:
            self._snapshot_columns("start")
            start = c.couple.start
            self._runout_speed = 0.0
            hit = False
            if start is not None:
                self._advance_runout(start)
                hit = self.dec.allreduce_fields({"n": float(self.region.contains(s.p["position"]).sum())}, "sum")["n"] > 0
            if not hit:
                hit = self._advance_runout(end, first_entry=True)
            if not hit:
                self._not_crossed()
            self.ledger["first_exchange"] = s.time
            self.say(f"first column in Ω3D at t = {s.time:.6g} s (step {s.step_count})")
        stopped_early = False
        resume = bool(self.restart)      # the pair holds the state after exchange k: go on with interval k
        while True:
            s = self.solver               # a new one after every exchange
            t_k = s.time
            last = t_k >= end - tol
            if resume:
                resume = False
                if last:
                    break
                t_next = min(t_k + dtc, end)
                if end - t_next < 1e-6 * dtc:
                    t_next = end
                self._interval(t_k, t_next, tol)
                continue
            if not last:
                self._runout_speed = self.dec.allreduce(
                    float(np.linalg.norm(s.p["velocity"], axis=1).max()) if len(s.p) else 0.0, "max")
            row = self.exchange(move=not last)
            s = self.solver
            prev = self.intervals[-1] if self.intervals and self.intervals[-1]["k"] == self.k - 1 else None
            if prev is not None:
                row.update(deck_wall=prev["deck_wall"], kratos_wall=prev["kratos_wall"])
            row["runout_wall"] = getattr(self, "_last_runout_wall", 0.0)
            self.rows.append(row)
            self._snapshot_columns(f"{self.k:05d}")
            self.say(f"exchange {self.k} at t = {t_k:.6g} s: {row['to_3d_columns']:.0f} columns "
                     f"({row['to_3d_mass']:.6g} kg) -> {row['to_3d_points']:.0f} points, {row['to_runout_points']:.0f} "
                     f"points ({row['to_runout_mass']:.6g} kg) -> {row['to_runout_columns']:.0f} columns; runout "
                     f"{row['runout_mass']:.6g} kg, KRATOS {row['kratos_mass']:.6g} kg, balance "
                     f"{row['mass_balance_error']:.1e}")
            self._check_balance(row)
            if last:
                break
            self._checkpoint("exchange")
            self.write_progress("running")
            if self.stop_after is not None and self.k + 1 >= self.stop_after:
                stopped_early = True
                break
            t_next = min(t_k + dtc, end)
            if end - t_next < 1e-6 * dtc:
                t_next = end
            self._interval(t_k, t_next, tol)
        s = self.solver
        status = "stopped" if stopped_early else "finished"
        t0 = _time.perf_counter()
        if not stopped_early:
            from ..dampm.run import collective
            self.final_peaks = s.global_peaks()
            collective(self.dec, self._final_outputs)
        self.timings["outputs"] += _time.perf_counter() - t0
        self.write_progress(status, 0)
        if self.rank == 0:
            from .outputs import summary
            doc = summary(self, status, 0, None)
            b = max((r["mass_balance_error"] for r in self.rows), default=0.0)
            self.say(f"coupled run {status}: t = {s.time:.6g} s, {len(self.rows)} exchanges, {len(self.intervals)} "
                     f"KRATOS intervals; worst mass balance {b:.1e}; {self.out / 'couple.json'}")
            return doc
        return {"exit_code": 0}

    def _interval(self, t_k, t_next, tol):
        """Interval k: the runout to ``t_next`` (columns written at the interval's output times), then
        KRATOS over the same interval on rank 0."""
        from ..chain import _on_root
        s = self.solver
        length = t_next - t_k
        w0 = _time.perf_counter()
        m = self._output_steps(length)
        for j in range(1, m + 1):
            self._advance_runout(t_k + length * j / m if j < m else t_next)
            if j < m:
                self._snapshot_columns(f"{self.k:05d}_{j:03d}")
        if abs(s.time - t_next) <= tol:
            s.time = t_next
        self._last_runout_wall = _time.perf_counter() - w0
        _on_root(self.dec, lambda: self._run_kratos(self.k, t_k, length) if len(self.points) else None)
        self.k += 1

    def _not_crossed(self):
        from ..dampm.run import collective
        pk = self.solver.global_peaks()

        def fail():
            t = self.terrain
            have = pk.thickness > 0
            if have.any():
                jj, ii = np.nonzero(have)
                ext = [t.x0 + ii.min() * t.dx, t.y0 + jj.min() * t.dy, t.x0 + ii.max() * t.dx, t.y0 + jj.max() * t.dy]
                where = f"the flow covered [{ext[0]:.2f}, {ext[1]:.2f}, {ext[2]:.2f}, {ext[3]:.2f}]"
            else:
                where = "the flow left no trace"
            raise InputError(f"no column entered Ω3D {self.region.describe()} before the end of the run "
                             f"({self.case.run.time.end:g} s): {where}", file=self.case.source, field="couple.region",
                             fix="place Ω3D across the flow's path (the peak_thickness of a dampm run shows it), or "
                                 "run longer (time.end)")
        collective(self.dec, fail)

    def _final_outputs(self):
        from .outputs import final_outputs
        final_outputs(self)
