"""Run a deck in KRATOS in a child process, watch it, and summarise the results.

:func:`run_deck` checks the deck (its manifest's keys, every file's sha256: a hand-edited deck is
refused unless ``allow_edited``), checks that the Python that will run it (this one, or
``kratos_python``) has the deck's KRATOS generation, then starts ``PYTHON DECK/MainKratos.py --run-dir
run.new`` with ``OMP_NUM_THREADS`` (default 1: on a shared machine more threads are often slower), sends
its output to ``run.new/kratos.log``, reports progress from the log's ``dampm step`` lines, and on a crash
(a Python error or a C++ abort that kills the process) raises :class:`KratosRunError` with the step, the
time and the last lines of the log. The new run is written aside: only a run that finished (and passed
the health checks) replaces ``DECK/run/``, by renames at the end; a failed one is left in
``DECK/run.failed/`` and the previous results stay in ``run/``. At the end it merges the processes'
summaries into ``run/summary.json`` and plots the impact force (``run/force.png``).
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import DampmError, InputError

STEP_LINE = re.compile(rb"dampm step (\d+) time (\S+) points (\d+)(?: wall (\S+))?(?: cpu (\S+))?")
#: manifest keys that kratos-run and dampm info read (dotted paths)
MANIFEST_KEYS = ("kind", "deck_version", "files", "kratos.generation", "kratos.application", "time.end_time",
                 "time.time_step", "time.steps", "totals.count", "grid.elements", "grid.cell", "grid.cell_z",
                 "grid.nx", "grid.ny", "grid.nz", "grid.height", "grid.bounds", "grid.runup.estimate",
                 "generated_by.version", "generated_by.kratos", "parts")


class KratosRunError(DampmError):
    """KRATOS stopped before the end of the run."""


def _key(man, path):
    cur = man
    for k in path.split("."):
        if not isinstance(cur, dict) or k not in cur:
            return False, None
        cur = cur[k]
    return True, cur


def read_manifest(deck) -> dict:
    """The deck's manifest, with every key kratos-run and ``dampm info`` need (else :class:`InputError`)."""
    deck = Path(deck)
    m = deck / "manifest.json"
    if not deck.is_dir() or not m.exists():
        raise InputError("not a KRATOS deck (no manifest.json)", file=deck,
                         fix="write one with dampm kratos-deck PARTICLES3D --dtm DTM --barrier B -o DECK/")
    try:
        man = json.loads(m.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"manifest.json is not valid JSON ({exc})", file=m, fix="write the deck again") from None
    if not isinstance(man, dict) or man.get("kind") != "kratos-deck":
        raise InputError(f"not a KRATOS deck manifest (kind {man.get('kind') if isinstance(man, dict) else None!r})",
                         file=m, fix="give the folder written by dampm kratos-deck")
    from .writers import DECK_VERSION
    version = man.get("deck_version")
    if isinstance(version, int) and version < DECK_VERSION:
        raise InputError(f"the deck was written by an older dampm-kratos (deck version {version}: no MainKratos.py, "
                         f"processes not in the deck)", file=m, field="deck_version",
                         fix="write the deck again with dampm kratos-deck (same inputs)")
    for path in MANIFEST_KEYS:
        ok, _ = _key(man, path)
        if not ok:
            raise InputError(f"manifest.json lacks the key {path!r}", file=m, field=path,
                             fix="the manifest was edited or damaged: write the deck again with dampm kratos-deck")
    if not isinstance(man["files"], dict):
        raise InputError("manifest.json 'files' is not an object", file=m, field="files",
                         fix="write the deck again with dampm kratos-deck")
    for f in ("ProjectParameters.json", "body.mdpa", "grid.mdpa", "materials.json", "state/points.npy",
              "MainKratos.py"):
        if not (deck / f).exists():
            raise InputError(f"the deck lacks {f}", file=deck, fix="write the deck again with dampm kratos-deck")
    return man


def edited_files(deck, man) -> list:
    """Deck files whose sha256 differs from the manifest's, or that are missing: ``[(name, why)]``."""
    from .sha import sha256_file
    deck = Path(deck)
    out = []
    for name, digest in sorted(man["files"].items()):
        p = deck / name
        if not p.is_file():
            out.append((name, "missing"))
        elif sha256_file(p) != digest:
            out.append((name, "changed"))
    return out


def check_end_time(end_time, field="--end-time"):
    """A finite number > 0 (else :class:`InputError`)."""
    if end_time is None:
        return None
    try:
        t = float(end_time)
    except (TypeError, ValueError):
        raise InputError(f"end time must be a number, got {end_time!r}", field=field) from None
    if not (math.isfinite(t) and t > 0):
        raise InputError(f"end time must be a finite number > 0 s, got {end_time!r}", field=field,
                         fix="give the simulated time in seconds, e.g. --end-time 3")
    return t


def _tail(path: Path, nbytes: int = 65536) -> bytes:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            size = fh.tell()
            fh.seek(max(0, size - nbytes))
            return fh.read()
    except OSError:
        return b""


def _last_step(path: Path):
    m = None
    for m in STEP_LINE.finditer(_tail(path)):
        pass
    if m is None:
        return None
    return int(m.group(1)), float(m.group(2)), int(m.group(3))


def _loop_cost(path: Path, group: int = 4):
    """Seconds per step of the time loop (group 4: wall, 5: CPU), from the first and the last step
    lines (no start-up)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(1 << 18)
    except OSError:
        return None
    first = STEP_LINE.search(head)
    last = None
    for last in STEP_LINE.finditer(_tail(path)):
        pass
    if not first or not last or first.group(group) is None or last.group(group) is None:
        return None
    n = int(last.group(1)) - int(first.group(1))
    return (float(last.group(group)) - float(first.group(group))) / n if n > 0 else None


def _describe_rc(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by signal {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit code {rc}"


def run_deck(deck, end_time: float | None = None, *, threads: int | None = None, progress=None,
             timeout: float | None = None, plot: bool = True, kratos_python=None,
             allow_edited: bool = False) -> dict:
    """Run a deck in KRATOS (child process) and return the run summary.

    Parameters
    ----------
    deck : path
        A folder written by :func:`~dampm_kratos.kratos.deck.write_deck`.
    end_time : float, optional, s
        Replaces the deck's end time (finite, > 0).
    threads : int, optional
        OpenMP threads of KRATOS (default: ``OMP_NUM_THREADS`` of this process, else 1).
    progress : callable(str), optional
        Receives a progress line about every 2 s.
    timeout : float, optional, s
        Kill the run after this wall time.
    plot : bool
        Write ``run/force.png``.
    kratos_python : path, optional
        The Python that runs ``MainKratos.py`` (default: this one); it needs the deck's KRATOS generation
        and numpy only (a second environment with the KRATOS 9 wheels, a user's own build).
    allow_edited : bool
        Run a deck whose files differ from the manifest's sha256 (hand-edited); recorded in the summary.

    Returns
    -------
    dict
        ``run/summary.json``: end_time, steps, points_start, points_end, points_lost, mass_start,
        mass_end, mass_lost, points_crossing_barrier, peak_force [N] (the contact's, on the barrier, filtered),
        peak_force_time, peak_force_momentum [N], wall_time, threads, kratos, files...
    """
    from . import generations
    deck = Path(deck).resolve()
    man = read_manifest(deck)
    end_time = check_end_time(end_time)
    if timeout is not None and not (isinstance(timeout, (int, float)) and math.isfinite(timeout) and timeout > 0):
        raise InputError(f"timeout must be a finite number > 0 s, got {timeout!r}", field="--timeout")
    if threads is not None and not (isinstance(threads, int) and threads >= 1):
        raise InputError(f"threads must be an integer >= 1, got {threads!r}", field="--threads")
    gen = generations.get(man["kratos"]["generation"], field="kratos.generation", file=deck / "manifest.json")
    edited = edited_files(deck, man)
    if edited and not allow_edited:
        listed = ", ".join(f"{n} ({why})" for n, why in edited[:6]) + (" ..." if len(edited) > 6 else "")
        raise InputError(f"{len(edited)} file(s) of the deck differ from its manifest: {listed}", file=deck,
                         field="manifest.json files",
                         fix="write the deck again with dampm kratos-deck, or run the edited deck on purpose with "
                             "--allow-edited")
    python = sys.executable
    if kratos_python:  # a path relative to here (the run's working directory is the deck), or a name on PATH
        python = str(kratos_python)
        python = os.path.abspath(python) if os.sep in python else (shutil.which(python) or python)
    info = generations.check_python(python, gen, deck=deck)
    t_end = float(end_time if end_time is not None else man["time"]["end_time"])
    say = progress or (lambda m: None)
    with _deck_lock(deck):
        return _run_locked(deck, man, gen, info, python, end_time, t_end, threads, say, timeout, plot, edited)


class _deck_lock:
    """An exclusive lock on the deck while a run writes (a second kratos-run is refused)."""

    def __init__(self, deck: Path):
        self.path = deck / ".kratos-run.lock"

    def __enter__(self):
        import fcntl
        self.fh = open(self.path, "w")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.close()
            raise InputError("another dampm kratos-run is running this deck", file=self.path.parent,
                             fix="wait for it to finish (or stop it), then run again") from None
        self.fh.write(f"{os.getpid()}\n")
        self.fh.flush()
        return self

    def __exit__(self, *exc):
        import fcntl
        fcntl.flock(self.fh, fcntl.LOCK_UN)
        self.fh.close()
        try:
            self.path.unlink()
        except OSError:
            pass
        return False


def _run_locked(deck, man, gen, info, python, end_time, t_end, threads, say, timeout, plot, edited):
    new, run, failed = deck / "run.new", deck / "run", deck / "run.failed"
    if new.exists():
        shutil.rmtree(new)  # a previous attempt that was killed before its end
    new.mkdir()
    log = new / "kratos.log"
    env = dict(os.environ)
    nthreads = int(threads) if threads else int(env.get("OMP_NUM_THREADS") or 1)
    env["OMP_NUM_THREADS"] = str(nthreads)
    cmd = [python, str(deck / "MainKratos.py"), "--run-dir", new.name]
    if end_time is not None:
        cmd += ["--end-time", repr(float(end_time))]
    steps_total = int(np.ceil(t_end / man["time"]["time_step"] - 1e-9))
    say(f"KRATOS {info.get('kratos_version')} ({gen.application}, {python}): {man['totals']['count']} points, "
        f"{man['grid']['elements']} cells, {steps_total} steps of {man['time']['time_step']:g} s to t = {t_end:g} s "
        f"on {nthreads} thread(s); log {run / 'kratos.log'}")
    t0 = time.perf_counter()
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=deck, env=env)
        last_report = t0
        try:
            while True:
                try:
                    rc = proc.wait(timeout=0.5)
                    break
                except subprocess.TimeoutExpired:
                    pass
                now = time.perf_counter()
                if timeout is not None and now - t0 > timeout:
                    proc.kill()
                    proc.wait()
                    rc = None
                    break
                if now - last_report >= 2.0:
                    last_report = now
                    ls = _last_step(log)
                    if ls:
                        step, t, npts = ls[:3]
                        frac = min(1.0, t / t_end) if t_end else 0.0
                        eta = (now - t0) * (1 - frac) / frac if frac > 0 else float("nan")
                        say(f"  step {step}/{steps_total}  t = {t:.4g} s  ({100 * frac:.0f} %)  points {npts}  "
                            f"elapsed {now - t0:.0f} s, about {eta:.0f} s left")
        except KeyboardInterrupt:
            proc.kill()
            proc.wait()
            _set_aside(new, failed)
            raise
    wall = time.perf_counter() - t0
    kept = (f" The previous run's results are unchanged in {run}." if run.exists() else "")
    if rc != 0:
        _set_aside(new, failed)
        flog = failed / "kratos.log"
        ls = _last_step(flog)
        where = (f"at step {ls[0]}, t = {ls[1]:.6g} s of {t_end:g} s ({ls[2]} points)" if ls
                 else "before the first step (while reading or setting up the deck)")
        tail = _tail(flog, 4096).decode(errors="replace").strip().splitlines()[-15:]
        why = "timed out after %.0f s" % wall if rc is None else _describe_rc(rc)
        try:  # keep what the run computed: force and totals up to the last step, marked incomplete
            partial = summarize_run(deck, man, t_end, wall, nthreads, folder=failed, complete=False)
            partial["stopped"] = {"where": where, "why": why}
            from ..io.atomic import write_text
            write_text(failed / "summary.json", json.dumps(partial, indent=2, default=str) + "\n")
        except Exception:  # the error below is what matters
            pass
        raise KratosRunError(f"KRATOS stopped {where}: {why}.{kept} The force and totals up to then are in "
                             f"{failed / 'summary.json'}. Last lines of {flog}:\n    " + "\n    ".join(tail))
    summary = summarize_run(deck, man, t_end, wall, nthreads, folder=new)
    summary["kratos"] = {"generation": gen.number, "application": gen.application, "python": info.get("executable"),
                         "python_version": info.get("python"), "versions": info.get("versions")}
    summary["edited_files"] = [{"file": n, "why": w} for n, w in edited]
    if plot:
        try:
            plot_force(deck, folder=new)
            summary["files"]["force_png"] = str(run / "force.png")
            from .figures import plot_barrier_flow, plot_pressure, pressure_profile
            if plot_pressure(deck, new):
                summary["files"]["pressure_png"] = str(run / "pressure.png")
            if plot_barrier_flow(deck, new):
                summary["files"]["barrier_flow_png"] = str(run / "barrier_flow.png")
            summary["pressure_at_peak"] = pressure_profile(deck, new)
        except Exception as exc:  # a missing plot must not lose the run
            summary["plot_error"] = str(exc)
    from ..io.atomic import write_text
    write_text(new / "summary.json", json.dumps(summary, indent=2) + "\n")
    problems = _health_problems(summary)
    if problems:
        _set_aside(new, failed)
        raise KratosRunError("KRATOS ran to the end, but " + "; ".join(problems) + f".{kept} This run's summary "
                             f"is in {failed / 'summary.json'}; see {failed / 'kratos.log'} (look for 'Search "
                             f"Element for Material Point'). Try a finer grid (--cell), a smaller time step (--cfl) "
                             f"or --vertical-velocity terrain in dampm convert")
    _replace(new, run)
    if failed.exists():
        shutil.rmtree(failed, ignore_errors=True)
    return summary


def _set_aside(new: Path, failed: Path):
    """Keep a failed run's folder as ``run.failed`` (replacing an older failed one)."""
    if failed.exists():
        shutil.rmtree(failed)
    os.replace(new, failed)


def _replace(new: Path, run: Path):
    """Make ``new`` the run folder: two renames (the old one goes only once the new one is in place)."""
    old = run.with_name("run.old")
    if old.exists():
        shutil.rmtree(old)
    if run.exists():
        os.replace(run, old)
    os.replace(new, run)
    if old.exists():
        shutil.rmtree(old, ignore_errors=True)


#: a run that loses more than this fraction of its points inside the grid (not through its faces) diverged
MAX_LOST_INSIDE = 0.5


def _health_problems(summary) -> list:
    """Why a run that reached its end time failed: KRATOS erased most points inside the grid, or the
    force is not finite (empty list: healthy)."""
    n0 = summary.get("points_start") or 0
    inside = (summary.get("lost_where") or {}).get("inside", 0)
    problems = []
    if n0 and inside > MAX_LOST_INSIDE * n0:
        problems.append(f"{inside} of {n0} material points were erased inside the grid (KRATOS's point search "
                        f"failed: the run diverged)")
    pf, pm = summary.get("peak_force"), summary.get("peak_force_momentum")
    if any(v is not None and not math.isfinite(v) for v in (pf, pm)):
        problems.append("the impact force is not finite")
    return problems


def summarize_run(deck: Path, man: dict, t_end: float, wall: float, threads: int, folder=None, *,
                  complete: bool = True) -> dict:
    """Merge ``points_summary.json`` and ``force_summary.json`` of the run (in ``folder``, default
    ``DECK/run``) into the run summary; its file names are those in ``DECK/run`` (where a complete run
    ends up), or in ``folder`` itself for an incomplete one (it stays in ``DECK/run.failed``).

    A run that stopped early (``complete=False``) has no points summary and maybe no force summary:
    the force summary is then computed from ``force.csv`` (written row by row), and the summary is
    marked incomplete.
    """
    src = Path(folder) if folder is not None else deck / "run"
    run = deck / "run" if complete else src
    pts, frc = {}, {}
    try:
        pts = json.loads((src / "points_summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        if complete:
            if src.name == "run.new":
                _set_aside(src, deck / "run.failed")
            raise KratosRunError(f"KRATOS ended but its points summary is missing or damaged; see "
                                 f"{deck / 'run.failed' / 'kratos.log'}") from None
    try:
        frc = json.loads((src / "force_summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        frc = _force_summary_from_csv(deck, src)
        if complete and not frc:
            if src.name == "run.new":
                _set_aside(src, deck / "run.failed")
            raise KratosRunError(f"KRATOS ended but its force summary is missing or damaged; see "
                                 f"{deck / 'run.failed' / 'kratos.log'}") from None
    bar = frc.get("barrier", {})
    bm = frc.get("barrier_momentum", {})
    steps = pts.get("steps", frc.get("steps"))
    s = {
        "complete": bool(complete and pts and frc.get("complete", True)),
        "end_time": pts.get("end_time", frc.get("last_time")), "requested_end_time": t_end, "steps": steps,
        "time_step": man["time"]["time_step"],
        "points_start": pts.get("points_start", man["totals"]["count"]), "points_end": pts.get("points_end"),
        "points_lost": pts.get("points_lost"), "lost_where": pts.get("lost_where"),
        "mass_lost_where": pts.get("mass_lost_where"),
        "mass_start": pts.get("mass_start", man["totals"]["total_mass"]), "mass_end": pts.get("mass_end"),
        "mass_lost": pts.get("mass_lost"), "mass_balance_error": pts.get("mass_balance_error"),
        "points_crossing_barrier": pts.get("points_crossing_barrier"),
        "ground_projections": pts.get("ground_projections"),
        "peak_force": bar.get("peak"), "peak_force_time": bar.get("peak_time"),
        "peak_force_horizontal": bar.get("peak_horizontal"), "peak_force_raw": bar.get("peak_raw"),
        "peak_force_momentum": bm.get("peak"), "peak_force_momentum_time": bm.get("peak_time"),
        "peak_at_end": bar.get("peak_at_end"),
        "impulse": bar.get("impulse"), "impulse_momentum": bm.get("impulse"),
        "filter": {"window": frc.get("window"), "wave_speed": frc.get("wave_speed"),
                   "reference_height": frc.get("reference_height"),
                   "acoustic_period": man.get("force", {}).get("acoustic_period")},
        "segments": frc.get("segments", []),
        "runup_max": pts.get("runup_max"), "mass_behind_barrier": pts.get("mass_behind_barrier"),
        "wall_time": wall, "threads": threads,
        "seconds_per_step": _loop_cost(src / "kratos.log"),
        "cpu_seconds_per_step": _loop_cost(src / "kratos.log", 5),
        "process_seconds_per_step": ({k: v / steps for k, v in (pts.get("process_seconds") or {}).items()}
                                     if steps else None),
        "process_cpu_seconds_per_step": ({k: v / steps for k, v in (pts.get("process_cpu_seconds") or {}).items()}
                                         if steps else None),
        "files": {"log": str(run / "kratos.log"), "force_csv": str(run / "force.csv"),
                  "points_series": str(run / "points" / "points.pvd"), "start_state": str(run / "start_state.npy"),
                  "barrier_levels": str(run / "barrier_levels.npy"), "barrier_flow": str(run / "barrier_flow.csv")},
        "force": frc,
        "points": {k: pts.get(k) for k in ("lost_ids", "crossing_ids", "check_every", "max_speed_sampled", "outputs",
                                          "ground_projection_max", "wall_shear_depth")},
    }
    return s


def _force_summary_from_csv(deck: Path, folder=None) -> dict:
    """The force summary of a run that stopped before writing it, from its ``force.csv``."""
    src = Path(folder) if folder is not None else deck / "run"
    if not (src / "force.csv").exists():
        return {}
    try:
        pp = json.loads((deck / "ProjectParameters.json").read_text())
        params = next(p["Parameters"] for p in pp["processes"]["list_other_processes"]
                      if p["python_module"].endswith("impact_force"))
        f = read_force(deck, src)
    except (OSError, ValueError, StopIteration, KeyError):
        return {}
    from .processes.impact_force import summarize_record
    cols = list(f)
    a = np.column_stack([f[c] for c in cols]) if cols and len(f[cols[0]]) else np.zeros((0, len(cols)))
    out = summarize_record(a, cols, params, params.get("segments", []))
    out["complete"] = False
    out["last_time"] = float(a[-1, 0]) if len(a) else None
    return out


def read_force(deck, folder=None) -> dict:
    """``run/force.csv`` (or ``folder/force.csv``) as a dict of columns."""
    path = (Path(folder) if folder is not None else Path(deck) / "run") / "force.csv"
    with open(path) as fh:
        head = fh.readline().strip().split(",")
    a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {h: a[:, i] for i, h in enumerate(head)}


def plot_force(deck, folder=None) -> Path:
    """Impact force against time: raw and filtered (the summary's window), the momentum-based check,
    and the normal force of each barrier segment; ``force.png`` of the run folder (default ``DECK/run``)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from .processes.force_summary import moving_average_valid
    deck = Path(deck)
    folder = Path(folder) if folder is not None else deck / "run"
    f = read_force(deck, folder)
    frc = json.loads((folder / "force_summary.json").read_text()) if (folder / "force_summary.json").exists() \
        else _force_summary_from_csv(deck, folder)
    t = f["time"]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    window = float(frc.get("window") or 0.0)
    w = max(1, int(round(window / dt)) | 1)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    F = np.column_stack([f[f"barrier_{c}"] for c in "xyz"])
    Fm = np.column_stack([f[f"barrier_momentum_{c}"] for c in "xyz"])
    ax = axes[0]
    ax.plot(t, np.linalg.norm(F[:, :2], axis=1) / 1e3, color="0.75", lw=0.8, label="horizontal, every step")
    ax.plot(t, np.linalg.norm(moving_average_valid(F, w)[:, :2], axis=1) / 1e3, "C0", lw=1.8,
            label=f"horizontal, filtered ({window:.3g} s)")
    ax.plot(t, np.linalg.norm(moving_average_valid(Fm, w)[:, :2], axis=1) / 1e3, "C1--", lw=1.2,
            label="momentum-based check, filtered")
    ax.set_ylabel("force on the barrier [kN]")
    ax.legend(fontsize=8)
    ax = axes[1]
    k = 0
    while f"segment{k}_normal" in f:
        name = (frc.get("segments") or [{}] * (k + 1))[k].get("name", f"segment {k}") if k < len(frc.get("segments") or []) else f"segment {k}"
        ax.plot(t, moving_average_valid(f[f"segment{k}_normal"], w) / 1e3, lw=1.4, label=name)
        k += 1
    ax.set_ylabel("normal force, filtered [kN]")
    ax.set_xlabel("time [s]")
    if k:
        ax.legend(fontsize=8)
    for a_ in axes:
        a_.grid(alpha=0.3)
    fig.tight_layout()
    out = folder / "force.png"
    from ..io.atomic import atomic_path
    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return out
