"""``dampm run`` under ``mpiexec``: N ranks give the state of one rank, checkpoints restart on any number of
ranks, SIGTERM ends a run with a checkpoint that restarts exactly, and restarts refuse what they must.

Every case is written at test time into a temporary folder (generated terrain, no ../shared/data):

- ``plane``: a plane inclined towards +x (slope 0.5) that runs smoothly onto a flat, 300 m x 80 m on
  2 m cells; a 30 m x 20 m release polygon (GeoJSON with a ``crs`` member, EPSG:32632) of 2 m; Coulomb
  friction, quadratic B-splines. The flow travels ~150 m along the long axis (x) in T = 18 s
  (~360 steps): every particle ends far from where it started, so the strips move with the flow; near
  the end the flow has spread across the flat and the strips switch to the y axis.
- ``bump``: a plane inclined towards +y with a Gaussian bump in the path, 80 m x 300 m; a release
  expression (Gaussian thickness) over a small polygon; Voellmy friction, quadratic B-splines; the flow
  runs along y and the strips are cut along y (~270 steps).
- ``plane_linear``: ``plane`` with linear shape functions (the paper's), to T = 10 s (~180 steps).

Particles are compared by id (checkpoints store them sorted by id): each field's largest difference,
relative to the field's largest magnitude, must be <= 1e-9; masses and mass balance to round-off.

Why ``plane_linear`` stops earlier: with linear shape functions the thin, stretched particles at the
fringe of a flow amplify round-off, whatever its source. Shuffling the particles of a *one-rank* run
(which only changes the order of the particle-to-grid sums) moved the areas of the worst few particles
by ~4e-9 after 360 steps of ``plane`` and by ~1e-6 after 270 steps of ``bump`` (both with linear shape
functions, measured without the curvature term); N ranks differed from one rank by the same amounts. That is the conditioning of the problem, not of the decomposition, so the
long runs use quadratic B-splines (differences ~1e-14) and the linear one stays short (~1e-11).

The launcher is ``mpiexec`` beside the Python of this venv (the PyPI ``mpich`` wheel), else the one on
PATH, or ``$MPIEXEC``. A missing mpiexec is a failure, not a skip: CI must run these tests. Without an
importable mpi4py they are skipped. MPICH oversubscribes by itself (3 and 4 ranks on 2 cores work as
they are); for Open MPI ``--oversubscribe`` is added.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mpi4py")

from dampm_kratos.checkpoint import list_checkpoints, read_checkpoint  # noqa: E402

pytestmark = pytest.mark.mpi

RTOL = 1e-9                 # particle fields: largest difference / largest magnitude
MASS_RTOL = 1e-13           # totals of mass: round-off
TIMEOUT = 300               # seconds for one mpiexec call (a loaded CI runner is slow, a hang is not)
FIELDS = ("position", "velocity", "area", "thickness", "volume", "mass", "stress")

#: the cases: end time T, checkpoint interval (T/2, so that a run to T/2 ends on an interval checkpoint)
T = {"plane": 18.0, "bump": 20.0, "plane_linear": 10.0}
MIN_STEPS = {"plane": 300, "bump": 250, "plane_linear": 150}
RELEASE_XMAX = {"plane": 50.0}


# --- the launcher ------------------------------------------------------------------------------------
def _mpiexec() -> list[str]:
    env = os.environ.get("MPIEXEC")
    if env:
        return shlex.split(env)
    here = Path(sys.executable).parent / "mpiexec"
    if here.exists():
        return [str(here)]
    found = shutil.which("mpiexec")
    if found:
        return [found]
    pytest.fail("mpiexec not found (neither beside the Python of this environment nor on PATH): the MPI tests "
                "cannot run. Fix: pip install 'dampm-kratos[mpich]' (the PyPI MPICH wheel), load the site's MPI, "
                "or set MPIEXEC=/path/to/mpiexec", pytrace=False)


@pytest.fixture(scope="session")
def launcher():
    """``[mpiexec, flags...]`` and the command that starts dampm; skips if mpi4py's MPI cannot load."""
    probe = subprocess.run([sys.executable, "-c", "from mpi4py import MPI; print(MPI.Get_library_version())"],
                           capture_output=True, text=True, timeout=120)
    if probe.returncode != 0:
        pytest.skip(f"mpi4py cannot load its MPI library: {probe.stderr.strip()[-500:]}")
    cmd = _mpiexec()
    try:
        version = subprocess.run(cmd + ["--version"], capture_output=True, text=True, timeout=60)
    except OSError as exc:
        pytest.fail(f"{cmd[0]} cannot be started ({exc})", pytrace=False)
    text = version.stdout + version.stderr
    if "Open MPI" in text or "OpenRTE" in text:
        cmd = cmd + ["--oversubscribe"]
    dampm = Path(sys.executable).parent / "dampm"
    prog = [str(dampm)] if dampm.exists() else [sys.executable, "-m", "dampm_kratos"]
    return cmd, prog


def _env():
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PMI_", "PMIX_", "OMPI_", "MPI_LOCAL", "HYDRA_"))}
    env.update(OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return env


def _communicate(p, timeout):
    try:
        return p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)          # mpiexec and every rank (a new session each)
        out, err = p.communicate()
        pytest.fail(f"timed out after {timeout} s: {shlex.join(p.args)}\n{err[-3000:]}")


def mpirun(launcher, n, case, out, *args, expect=0, prog=None, timeout=TIMEOUT):
    """``mpiexec -n N dampm run CASE --out OUT -q ARGS``; checks the exit code, returns the process."""
    cmd, dampm = launcher
    argv = cmd + ["-n", str(n)] + (prog or dampm) + ["run", str(case), "--out", str(out), "-q", *map(str, args)]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
                         start_new_session=True)
    p.stdout_text, p.stderr_text = _communicate(p, timeout)
    if expect is not None and p.returncode != expect:
        pytest.fail(f"exit code {p.returncode} (expected {expect}): {shlex.join(argv)}\n{p.stderr_text[-4000:]}")
    return p


# --- the cases ---------------------------------------------------------------------------------------
def _geojson(path, ring, props):
    doc = {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "EPSG:32632"}},
           "features": [{"type": "Feature", "properties": props,
                         "geometry": {"type": "Polygon", "coordinates": [ring + ring[:1]]}}]}
    path.write_text(json.dumps(doc))
    return path


def write_case(root: Path, name: str) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    if name in ("plane", "plane_linear"):
        rel = _geojson(root / "release.geojson", [[20, 30], [50, 30], [50, 50], [20, 50]], {"thickness": 2.0})
        text = f"""
[terrain]
expression = "10*log(1 + exp((150 - x)/20))"   # slope 0.5 upstream, flat downstream of x = 150 m
extent = [0, 0, 300, 80]
cell = 2.0
crs = "EPSG:32632"

[release]
path = "{rel.name}"

[particles]
n = 3000

[rheology]
model = "coulomb"
mu = 0.3

[solver]
shape = "{'linear' if name == 'plane_linear' else 'quadratic'}"
"""
    elif name == "bump":
        rel = _geojson(root / "release.geojson", [[25, 20], [55, 20], [55, 50], [25, 50]], {})
        text = f"""
[terrain]
expression = "0.4*(300 - y) + 6*exp(-((x - 40)**2 + (y - 150)**2)/150)"
extent = [0, 0, 80, 300]
cell = 2.0
crs = "EPSG:32632"

[release]
path = "{rel.name}"
kind = "expression"
expression = "0.5 + 1.5*exp(-((x - 40)**2 + (y - 35)**2)/200)"

[particles]
n = 3000

[rheology]
model = "voellmy"
mu = 0.2
xi = "1000 m/s2"

[solver]
shape = "quadratic"
"""
    else:
        raise ValueError(name)
    text += f"""
[time]
end = {T[name]}

[outputs]
png = false

[checkpoint]
interval = {T[name] / 2}
"""
    path = root / "case.toml"
    path.write_text(text)
    return path


#: run the 4-rank runs through this wrapper: the same entry point as the ``dampm`` script, with the strip
#: bounds and the particles each rank sends away recorded at every step, and the columns each rank splits
TRACER = r'''
import json, os, sys
from dampm_kratos.parallel import decomposition as D
from dampm_kratos.dampm import solver as S
from dampm_kratos.cli import main
log = {"rank": None, "bounds": [], "sent": [], "split": []}
set_bounds, migrate = D.MPIDecomposition.set_bounds, D.MPIDecomposition.migrate
def traced_set_bounds(self, axis, bounds):
    set_bounds(self, axis, bounds)
    log["rank"] = self.rank
    log["bounds"].append([int(axis)] + [int(b) for b in self.bounds])
def traced_migrate(self, send, *args, **kw):
    log["sent"].append(sum(len(d["id"]) for d in send if d is not None))
    return migrate(self, send, *args, **kw)
D.MPIDecomposition.set_bounds, D.MPIDecomposition.migrate = traced_set_bounds, traced_migrate
split = S.Solver._split
def traced_split(self, idx, *args, **kw):
    before = self.splits
    split(self, idx, *args, **kw)
    log["split"].append([int(self.step_count), int(self.splits - before)])   # the step, columns split here
S.Solver._split = traced_split
rc = main(sys.argv[1:])
with open(os.environ["DAMPM_TRACE"] + f".{log['rank']}.json", "w") as fh:
    json.dump(log, fh)
sys.exit(rc)
'''


class Runs:
    """Runs shared by the tests of this module, made on first use."""

    def __init__(self, root: Path, launcher):
        self.root, self.launcher = root, launcher
        self.cases, self.done = {}, {}

    def case(self, name):
        if name not in self.cases:
            self.cases[name] = write_case(self.root / name, name)
        return self.cases[name]

    def full(self, name, n):
        """Run ``name`` from t = 0 to T on n ranks (4 ranks: traced); returns the run folder."""
        key = ("full", name, n)
        if key not in self.done:
            out = self.root / f"{name}_n{n}"
            prog = None
            if n == 4:
                tracer = self.root / "tracer.py"
                tracer.write_text(TRACER)
                prog = [sys.executable, str(tracer)]
                os.environ["DAMPM_TRACE"] = str(self.root / f"trace_{name}")
            try:
                mpirun(self.launcher, n, self.case(name), out, prog=prog)
            finally:
                os.environ.pop("DAMPM_TRACE", None)
            self.done[key] = out
        return self.done[key]

    def half(self, name, n):
        """A pristine run folder of ``name`` stopped at T/2 on n ranks (copy it before restarting)."""
        key = ("half", name, n)
        if key not in self.done:
            out = self.root / f"{name}_half_n{n}"
            mpirun(self.launcher, n, self.case(name), out, "--set", f"time.end={T[name] / 2}")
            self.done[key] = out
        return self.done[key]

    def trace(self, name, nranks=4):
        self.full(name, nranks)
        return [json.loads((self.root / f"trace_{name}.{r}.json").read_text()) for r in range(nranks)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, launcher):
    return Runs(tmp_path_factory.mktemp("mpi"), launcher)


def final(run_dir):
    """(particles, info, timeseries rows) of the newest checkpoint of a run folder."""
    cps = list_checkpoints(run_dir)
    assert cps, f"no checkpoint in {run_dir}"
    parts, info, _, rows = read_checkpoint(cps[-1])
    return parts, info, rows


def assert_same_peaks(a_dir, b_dir, *, what):
    """The peak fields of two run folders' newest checkpoints agree: thickness, speed and pressure to
    :data:`RTOL` of their largest value, the arrival time reached at the same nodes and at the same time
    (each rank folds the peaks at the nodes it owns, reduced over the ranks when they are written)."""
    pa = read_checkpoint(list_checkpoints(a_dir)[-1])[2]
    pb = read_checkpoint(list_checkpoints(b_dir)[-1])[2]
    for f in ("thickness", "speed", "pressure"):
        x, y = np.asarray(pa[f]), np.asarray(pb[f])
        assert x.max() > 0, f"{what}: no {f} peak"
        err = float(np.abs(x - y).max()) / float(x.max())
        assert err <= RTOL, f"{what}: peak {f} differs by {err:.2e} of its largest value"
    xa, xb = np.asarray(pa["arrival"]), np.asarray(pb["arrival"])
    reached = np.isfinite(xa)
    assert reached.any() and np.array_equal(reached, np.isfinite(xb)), f"{what}: not the same nodes reached"
    np.testing.assert_allclose(xa[reached], xb[reached], rtol=1e-12, err_msg=what)


def assert_same_state(a_dir, b_dir, *, what):
    """The end states of two run folders agree (see the module docstring)."""
    a, ai, arows = final(a_dir)
    b, bi, brows = final(b_dir)
    assert ai["time"] == pytest.approx(bi["time"], rel=1e-12, abs=1e-12), what
    assert ai["step"] == bi["step"], f"{what}: {ai['step']} vs {bi['step']} steps"
    np.testing.assert_array_equal(a["id"], b["id"], err_msg=f"{what}: not the same particles left")
    errs = {}
    for f in FIELDS:
        x, y = a[f], b[f]
        scale = float(np.abs(x).max()) if x.size else 0.0
        errs[f] = float(np.abs(x - y).max()) / scale if scale > 0 else 0.0
    bad = {f: e for f, e in errs.items() if e > RTOL}
    assert not bad, f"{what}: relative differences above {RTOL:g}: {bad} (all: {errs})"
    ma, mb = float(a["mass"].sum()), float(b["mass"].sum())
    assert abs(ma - mb) <= MASS_RTOL * ma, f"{what}: total mass {ma!r} vs {mb!r}"
    assert abs(ai["outflow_mass"] - bi["outflow_mass"]) <= MASS_RTOL * ai["mass_start"], what
    for parts, info in ((a, ai), (b, bi)):
        balance = abs(float(parts["mass"].sum()) + info["outflow_mass"] - info["mass_start"]) / info["mass_start"]
        assert balance <= MASS_RTOL, f"{what}: mass balance error {balance:.2e}"
    # the time series of the two runs (restored rows included after a restart) describe the same steps
    assert len(arows) == len(brows) == ai["step"], what
    ta, tb = np.array([r["time"] for r in arows]), np.array([r["time"] for r in brows])
    np.testing.assert_allclose(ta, tb, rtol=1e-9, err_msg=what)
    assert np.all(np.diff(ta) > 0), f"{what}: time series not strictly increasing"
    return errs


# --- N ranks give the state of one rank -----------------------------------------------------------------
@pytest.mark.parametrize("name, n", [(name, n) for name in ("plane", "bump") for n in (2, 3, 4)]
                         + [("plane_linear", 2), ("plane_linear", 4)])
def test_ranks_match_one_rank(runs, name, n):
    one, many = runs.full(name, 1), runs.full(name, n)
    summary = json.loads((many / "run.json").read_text())
    assert summary["ranks"] == n and summary["status"] == "end time"
    _, info, _ = final(many)
    assert info["ranks"] == n and info["time"] == pytest.approx(T[name])
    assert info["step"] >= MIN_STEPS[name], "fewer steps than the test is meant to cover"
    assert_same_state(one, many, what=f"{name}: {n} ranks vs 1")
    assert_same_peaks(one, many, what=f"{name}: {n} ranks vs 1")


@pytest.mark.parametrize("name", ["plane", "bump"])
def test_flow_crosses_strips_and_rebalances(runs, name):
    """The 4-rank run really exercises the decomposition: strips recut as the flow moves, particles migrate
    between ranks all along the run (not only in the first step, which spreads rank 0's particles)."""
    logs = runs.trace(name)
    steps = len(logs[0]["bounds"])
    assert steps == final(runs.full(name, 4))[1]["step"]
    assert all(len(lg["bounds"]) == steps for lg in logs), "the ranks did not take the same steps"
    assert all(lg["bounds"] == logs[0]["bounds"] for lg in logs), "the ranks disagree on the strip bounds"
    bounds = np.array(logs[0]["bounds"])
    axis, cuts = bounds[:, 0], bounds[:, 1:]
    assert len({tuple(b) for b in bounds.tolist()}) > steps // 4, "the strips were hardly ever recut"
    assert np.all(np.diff(cuts, axis=1) >= 1), "empty or inverted strips"
    sent = np.array([lg["sent"] for lg in logs]).sum(axis=0)
    later = sent[steps // 10:]
    assert (later > 0).sum() > steps // 10, f"particles rarely change ranks after the start: {later.tolist()}"
    if name == "plane":
        along_x = np.flatnonzero(axis == 0)
        assert len(along_x) > 0.75 * steps, "the plane's flow runs along x: strips along x (most of the run)"
        assert cuts[along_x[-1], 0] > cuts[0, -1], "the strips of the end do not lie downstream of the first ones"
        parts, _, _ = final(runs.full(name, 4))
        assert parts["position"][:, 0].min() > RELEASE_XMAX["plane"] + 20.0, "material left behind"
    else:
        assert (axis == 1).mean() > 0.75, "the bump's flow runs along y: strips along y"


@pytest.mark.parametrize("name", ["plane", "bump"])
def test_splitting_on_several_ranks_matches_one_rank(runs, name):
    """Column splitting (``solver.split_length``, default 1 cell) under the decomposition: the columns of the
    4-rank run are split on every rank that holds stretched ones, the halves migrate with the flow, and the
    end state is the one-rank run's, split children included (same ids, so the same columns split at the
    same steps: ids encode the binary tree of splits), each column split at most ``split_levels`` (4) times."""
    logs = runs.trace(name)
    parts4, info4, _ = final(runs.full(name, 4))
    parts1, _, _ = final(runs.full(name, 1))
    per_rank = [sum(k for _, k in lg["split"]) for lg in logs]
    total = sum(per_rank)
    children = parts1["id"] >= 2 ** 32
    # the test is about splitting: most columns of these flows are split, on several ranks, all along the run
    assert children.sum() > 0.5 * len(parts1["id"]), f"{name}: few split columns ({children.sum()})"
    assert sum(1 for k in per_rank if k > 0) >= 3, f"{name}: splits on fewer than 3 of 4 ranks: {per_rank}"
    steps_with_splits = sorted({s for lg in logs for s, k in lg["split"] if k > 0})
    assert len(steps_with_splits) > 20 and steps_with_splits[-1] > info4["step"] // 4, steps_with_splits[-5:]
    # every split adds one column (some leave the DTM): the pieces beyond one per initial column still
    # present are at most the splits the ranks made
    n_first = int(np.unique(parts1["id"] & (2 ** 32 - 1)).size)
    assert 0 < len(parts4["id"]) - n_first <= total, (len(parts4["id"]), n_first, total)
    # ids: a binary tree per initial column, at most split_levels = 4 deep (heap index < 2^5)
    heap = (parts4["id"] >> 32) + 1
    assert heap.max() < 2 ** 5 and heap.max() >= 2 ** 4, f"{name}: deepest split level {int(heap.max()).bit_length() - 1}"
    np.testing.assert_array_equal(parts4["id"], parts1["id"])
    # per initial column, the same mass in its pieces on 4 ranks as on one
    root = parts1["id"] & (2 ** 32 - 1)
    m1 = np.bincount(root, weights=parts1["mass"])
    m4 = np.bincount(parts4["id"] & (2 ** 32 - 1), weights=parts4["mass"])
    assert np.allclose(m1, m4, rtol=1e-13, atol=0)
    assert_same_state(runs.full(name, 1), runs.full(name, 4), what=f"{name} with splitting: 4 ranks vs 1")


# --- restarts on another number of ranks -------------------------------------------------------------------
@pytest.mark.parametrize("first, second", [(2, 1), (1, 3)])
def test_restart_on_other_rank_count(runs, tmp_path, first, second):
    name = "plane"
    ref = runs.full(name, 1)
    out = tmp_path / "run"
    shutil.copytree(runs.half(name, first), out)
    _, info, _ = final(out)
    assert info["time"] == pytest.approx(T[name] / 2) and info["ranks"] == first
    mpirun(runs.launcher, second, runs.case(name), out, "--restart", "latest", "--set", f"time.end={T[name]}")
    summary = json.loads((out / "run.json").read_text())
    assert summary["status"] == "end time" and summary["ranks"] == second
    assert summary["time"] == pytest.approx(T[name])
    _, end, _ = final(out)
    assert end["ranks"] == second
    assert_same_state(ref, out, what=f"restart {first} -> {second} ranks vs uninterrupted")
    # the restarted run's peaks cover the whole run: they equal the uninterrupted run's. (Not the peak
    # speed: it is taken at grid nodes of tiny mass too, where it reaches hundreds of m/s, far above any
    # particle's speed, and such values carry round-off like the fringe particles' areas.)
    _, _, peaks_ref, _ = read_checkpoint(list_checkpoints(ref)[-1])
    _, _, peaks, _ = read_checkpoint(list_checkpoints(out)[-1])
    np.testing.assert_allclose(peaks["thickness"], peaks_ref["thickness"], rtol=1e-9,
                               atol=1e-9 * peaks_ref["thickness"].max())


def _progress_step(path):
    steps = re.findall(r"step (\d+),", path.read_text(errors="replace")) if path.exists() else []
    return int(steps[-1]) if steps else -1


def test_sigterm_checkpoint_and_restart(runs, tmp_path):
    """SIGTERM to mpiexec (what a batch system sends before the time limit): the ranks stop together at
    the end of a step, write a checkpoint whose reason is SIGTERM and exit 75 (stopped, restartable: not
    0, which means finished); restarting from it reaches the state of an uninterrupted run."""
    name = "bump"
    cmd, dampm = runs.launcher
    out, log = tmp_path / "run", tmp_path / "stderr.txt"
    argv = cmd + ["-n", "2"] + dampm + ["run", str(runs.case(name)), "--out", str(out), "--set", "time.end=1000",
                                        "--set", "outputs.progress_interval=0"]
    with open(log, "w") as err:
        p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err, text=True, env=_env(),
                             start_new_session=True)
        t0 = time.monotonic()
        while _progress_step(log) < 30:
            if p.poll() is not None:
                pytest.fail(f"the run ended (exit {p.returncode}) before SIGTERM was sent:\n{log.read_text()[-3000:]}")
            if time.monotonic() - t0 > TIMEOUT:
                os.killpg(p.pid, signal.SIGKILL)
                pytest.fail(f"no progress after {TIMEOUT} s:\n{log.read_text()[-3000:]}")
            time.sleep(0.02)
        sent_at = _progress_step(log)
        p.send_signal(signal.SIGTERM)                 # to mpiexec, which forwards it to the ranks
        _communicate(p, TIMEOUT)
    text = log.read_text()
    assert p.returncode == 75, f"exit code {p.returncode} after SIGTERM:\n{text[-3000:]}"
    assert "SIGTERM" in text
    summary = json.loads((out / "run.json").read_text())
    assert summary["status"] == "SIGTERM"
    cps = list_checkpoints(out)
    _, info, _, _ = read_checkpoint(cps[-1])
    assert info["reason"] == "SIGTERM" and info["ranks"] == 2
    assert info["step"] >= sent_at and 0 < info["time"] < 1000
    assert summary["final_checkpoint"] == str(cps[-1])
    assert not [q for q in (out / "checkpoints").iterdir() if q.name.endswith(".tmp")], "temporary file left"

    # restart on 3 ranks to T; the reference is the uninterrupted run if the signal came before T
    if info["time"] < T[name] - 1.0:
        end, ref = T[name], runs.full(name, 1)
    else:                                                   # a very slow machine: a later end time
        end = float(np.ceil(info["time"])) + 2.0
        ref = tmp_path / "ref"
        mpirun(runs.launcher, 1, runs.case(name), ref, "--set", f"time.end={end}")
    mpirun(runs.launcher, 3, runs.case(name), out, "--restart", "latest", "--set", f"time.end={end}")
    assert json.loads((out / "run.json").read_text())["status"] == "end time"
    assert_same_state(ref, out, what="restart after SIGTERM vs uninterrupted")


# --- restarts that must be refused ----------------------------------------------------------------------------
def _snapshot(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_restart_from_other_case_refused_then_forced(runs, tmp_path):
    name = "plane"
    out = tmp_path / "run"
    shutil.copytree(runs.half(name, 1), out)
    before = _snapshot(out)
    p = mpirun(runs.launcher, 2, runs.case(name), out, "--restart", "latest", "--set", f"time.end={T[name]}",
               "--set", "rheology.mu=0.35", expect=2)
    err = p.stderr_text
    assert "the checkpoint is from a different case" in err, err
    assert "rheology.mu: checkpoint 0.3, case 0.35" in err, err
    assert "--force" in err and str(list_checkpoints(out)[-1]) in err, err
    assert _snapshot(out) == before, "a refused restart changed the run folder"

    mpirun(runs.launcher, 1, runs.case(name), out, "--restart", "latest", "--force", "--set", f"time.end={T[name]}",
           "--set", "rheology.mu=0.35")
    summary = json.loads((out / "run.json").read_text())
    assert summary["status"] == "end time" and summary["time"] == pytest.approx(T[name])
    parts, info, _ = final(out)
    assert info["config"]["rheology"]["mu"] == 0.35, "the forced restart did not run the new case"
    ref, _, _ = final(runs.full(name, 1))
    if np.array_equal(parts["id"], ref["id"]):
        assert np.abs(parts["position"] - ref["position"]).max() > 1e-3, "mu = 0.35 ran like mu = 0.3"


def test_time_step_collapse_on_three_ranks(runs, tmp_path):
    """A run that cannot go on stops on every rank with one message (where and when), exit code 2 as on one
    rank, and the checkpoint of the state before (the other ranks wait for rank 0 to write it)."""
    out = tmp_path / "run"
    p = mpirun(runs.launcher, 3, runs.case("plane"), out, "--set", "time.dt_min=0.1", expect=2)
    err = p.stderr_text
    m = re.search(r"the time step collapsed to .* at t = ([\d.e+-]+) s; .* at x = [\d.-]+ m, y = [\d.-]+ m "
                  r"\(particle \d+, h = [\d.e+-]+ m\); checkpoint (\S+\.h5)", err)
    assert m, err
    cps = list_checkpoints(out)
    assert cps and str(cps[-1]) == m.group(2), err
    parts, info, _, _ = read_checkpoint(cps[-1])
    assert info["reason"] == "time-step collapse" and info["ranks"] == 3
    assert float(m.group(1)) == pytest.approx(info["time"], rel=1e-3)
    assert abs(float(parts["mass"].sum()) + info["outflow_mass"] - info["mass_start"]) <= MASS_RTOL * info["mass_start"]
    assert not [q for q in (out / "checkpoints").iterdir() if q.name.endswith(".tmp")]


@pytest.mark.parametrize("n", [1, 2])
def test_restart_latest_without_checkpoint_refuses(runs, tmp_path, n):
    """``--restart latest`` in a folder without (complete) checkpoints exits 2 and never starts from t = 0."""
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / ".ckpt_00000010.h5.x.h5.tmp").write_bytes(b"half")   # a write that died
    p = mpirun(runs.launcher, n, runs.case("plane"), out, "--restart", "latest", expect=2)
    assert "no complete checkpoint to restart from" in p.stderr_text, p.stderr_text
    assert "Fix:" in p.stderr_text
    assert not list_checkpoints(out), "a checkpoint was written: the run started from t = 0"
    assert not (out / "run.json").exists() and not (out / "timeseries.csv").exists()


# --- signals, faults and full disks under MPI (issue 12) ---------------------------------------------------------
#: the entry point of ``dampm`` with each rank's pid written to $DAMPM_PIDS/rank<r>, and optionally
#: (DAMPM_SLOW_CHECKPOINT=K) the K-th checkpoint written half, then held (a marker file says when), or
#: (DAMPM_FULL_DISK=K:BYTES) rank 0's files limited to BYTES from the K-th checkpoint on (EFBIG)
WRAPPER = r'''
import contextlib, io, os, sys, time
rank = int(os.environ.get("PMI_RANK", "0"))
pids = os.environ.get("DAMPM_PIDS")
def marker(name, text):
    """A marker file the test polls for, written whole or not at all (the test may read it at once)."""
    tmp = os.path.join(pids, f".{name}.{os.getpid()}")
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, os.path.join(pids, name))
if pids:
    marker(f"rank{rank}", str(os.getpid()))
import dampm_kratos.checkpoint as C
from dampm_kratos.io import h5group as H
slow = int(os.environ.get("DAMPM_SLOW_CHECKPOINT", "0"))
if slow:
    real, n = H.file_image, [0]
    @contextlib.contextmanager
    def file_image(path, **kw):
        n[0] += 1
        if n[0] != slow:
            with real(path, **kw) as h5:
                yield h5
            return
        import h5py
        bio = io.BytesIO()
        h5 = h5py.File(bio, "w", libver=H.LIBVER)
        yield h5
        h5.close()
        buf = bio.getbuffer()
        with open(path, "wb") as fh:
            fh.write(buf[:len(buf) // 2])
            fh.flush()
            marker("in_checkpoint", str(path))
            time.sleep(300)
            fh.write(buf[len(buf) // 2:])
    C.file_image = file_image
full = os.environ.get("DAMPM_FULL_DISK")
if full and rank == 0:
    import resource, signal
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    k, limit = (int(v) for v in full.split(":"))
    from dampm_kratos.dampm import run as R
    real_w, m = R.write_checkpoint, [0]
    def write_checkpoint(*a, **kw):
        m[0] += 1
        if m[0] == k:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
        return real_w(*a, **kw)
    R.write_checkpoint = write_checkpoint
from dampm_kratos.cli import main
sys.exit(main(sys.argv[1:]))
'''


def _wrapper(root):
    path = root / "wrapper.py"
    path.write_text(WRAPPER)
    return [sys.executable, str(path)]


def _start(runs, n, case, out, pids, *args, env=None):
    cmd, _ = runs.launcher
    pids.mkdir(exist_ok=True)
    e = _env()
    e.update(DAMPM_PIDS=str(pids), **(env or {}))
    argv = cmd + ["-n", str(n)] + _wrapper(pids) + ["run", str(case), "--out", str(out), *map(str, args)]
    log = open(pids / "stderr.txt", "w")
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=log, text=True, env=e, start_new_session=True)


def _wait_for(cond, p, log, what, timeout=TIMEOUT):
    t0 = time.monotonic()
    while not cond():
        if p.poll() is not None:
            pytest.fail(f"the run ended (exit {p.returncode}) before {what}:\n{log.read_text()[-3000:]}")
        if time.monotonic() - t0 > timeout:
            os.killpg(p.pid, signal.SIGKILL)
            pytest.fail(f"timed out waiting for {what}:\n{log.read_text()[-3000:]}")
        time.sleep(0.02)


def _wait_end(p, log, seconds):
    """The job ends within ``seconds`` (else it hangs: killed, failed)."""
    try:
        p.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        pytest.fail(f"the job did not end within {seconds} s (it hangs):\n{log.read_text()[-3000:]}")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_to_one_rank_stops_the_whole_job(runs, tmp_path, sig):
    """SIGINT or SIGTERM to rank 1 alone (not to mpiexec): before, SIGINT hung the job (rank 0 waited
    forever) and wrote nothing. Now every rank stops at the end of the step, with a checkpoint, the
    rasters and run.json, exit 75; the checkpoint restarts on another rank count to the uninterrupted
    state."""
    name = "plane"
    out, pids = tmp_path / "run", tmp_path / "pids"
    p = _start(runs, 2, runs.case(name), out, pids, "--set", "time.end=1000", "--set", "outputs.progress_interval=0")
    log = pids / "stderr.txt"
    _wait_for(lambda: _progress_step(log) >= 30 and (pids / "rank1").exists(), p, log, "30 steps")
    os.kill(int((pids / "rank1").read_text()), sig)
    t0 = time.monotonic()
    _wait_end(p, log, 120)
    took = time.monotonic() - t0
    text = log.read_text()
    assert p.returncode == 75, f"exit {p.returncode}:\n{text[-3000:]}"
    assert took < 60, f"the job took {took:.0f} s to stop"
    assert "Traceback" not in text
    summary = json.loads((out / "run.json").read_text())
    assert summary["status"] == signal.Signals(sig).name and summary["exit_code"] == 75
    _, info, _ = final(out)
    assert info["reason"] == signal.Signals(sig).name and info["ranks"] == 2 and 0 < info["time"] < T[name]
    for f in ("timeseries.csv", "peak_thickness.tif", "arrival_time.tif"):
        assert (out / f).exists(), f
    mpirun(runs.launcher, 3, runs.case(name), out, "--restart", "latest", "--set", f"time.end={T[name]}")
    assert_same_state(runs.full(name, 1), out, what=f"{signal.Signals(sig).name} to rank 1, restart on 3 ranks")


@pytest.mark.parametrize("victim", [0, 1])
def test_rank_killed_during_a_checkpoint_then_restart_on_another_rank_count(runs, tmp_path, victim):
    """Fault injection: kill -9 one rank (0: the one writing; 1: one waiting for it) while the third
    checkpoint is half written. The job ends (no hang), the earlier checkpoints are intact, the half file
    is no checkpoint, the folder is not left locked, and a restart on 3 ranks reaches the state of the
    uninterrupted run."""
    name = "plane"
    every = ["--set", "checkpoint.interval=3", "--set", "checkpoint.keep=0"]
    ref = tmp_path / "ref"
    mpirun(runs.launcher, 1, runs.case(name), ref, *every)
    out, pids = tmp_path / "run", tmp_path / "pids"
    p = _start(runs, 2, runs.case(name), out, pids, "-q", *every, env={"DAMPM_SLOW_CHECKPOINT": "3"})
    log = pids / "stderr.txt"
    _wait_for(lambda: (pids / "in_checkpoint").exists() and (pids / f"rank{victim}").exists(), p, log,
              "the third checkpoint")
    half = Path((pids / "in_checkpoint").read_text())
    assert half.exists() and half.name.endswith(".tmp")
    os.kill(int((pids / f"rank{victim}").read_text()), signal.SIGKILL)
    _wait_end(p, log, 120)
    assert p.returncode != 0
    cps = list_checkpoints(out)
    assert len(cps) == 2, cps
    for c in cps:
        read_checkpoint(c)                    # whole, checksums verified
    mpirun(runs.launcher, 3, runs.case(name), out, "--restart", "latest", *every)
    summary = json.loads((out / "run.json").read_text())
    assert summary["status"] == "end time" and summary["ranks"] == 3
    assert_same_state(ref, out, what=f"rank {victim} killed during a checkpoint, restart 2 -> 3 ranks")
    m = json.loads((out / "run_manifest.json").read_text())
    assert [s["ranks"] for s in m["segments"]] == [2, 3] and m["segments"][0]["status"] == "running"


def test_full_disk_under_mpi(runs, tmp_path):
    """Rank 0 cannot write the second checkpoint (its files are limited: EFBIG, as a full disk): every
    rank ends with exit 4 and one message naming the file and the free space; no traceback, no hang, no
    segmentation fault; the first checkpoint is intact and restarts."""
    name = "plane"
    every = ["--set", "checkpoint.interval=3", "--set", "checkpoint.keep=0"]
    out, pids = tmp_path / "run", tmp_path / "pids"
    p = _start(runs, 2, runs.case(name), out, pids, "-q", *every, env={"DAMPM_FULL_DISK": "2:60000"})
    log = pids / "stderr.txt"
    _wait_end(p, log, TIMEOUT)
    text = log.read_text()
    assert p.returncode == 4, f"exit {p.returncode}:\n{text[-3000:]}"
    assert "Traceback" not in text and "Segmentation" not in text and "signal" not in text.lower(), text
    assert text.count("cannot be written: File too large") == 1 and "free on its file system" in text, text
    cps = list_checkpoints(out)
    assert len(cps) == 1
    read_checkpoint(cps[0])
    assert not [q for q in (out / "checkpoints").iterdir() if q.name.endswith(".tmp")]
    mpirun(runs.launcher, 2, runs.case(name), out, "--restart", "latest", *every)


FAKE_SRUN = r'''#!/bin/bash
# srun of the test: runs the task under mpiexec; the first job of the chain gets SIGTERM after 30 steps
# (as Slurm's --signal=TERM@120 before the time limit)
log="$FAKE_DIR/job${SLURM_JOB_ID}.err"
$FAKE_MPIEXEC -n "$FAKE_NTASKS" "$@" --set outputs.progress_interval=0 2> "$log" &
pid=$!
if [ "$SLURM_JOB_ID" = "1" ]; then
  while kill -0 $pid 2>/dev/null; do
    n=$(grep -o 'step [0-9]*,' "$log" | tail -1 | tr -dc 0-9)
    if [ -n "$n" ] && [ "$n" -ge 30 ]; then kill -TERM $pid; break; fi
    sleep 0.05
  done
fi
wait $pid
'''
FAKE_SBATCH = r'''#!/bin/bash
# sbatch of the test: records the submission (one line of NUL-separated arguments, and the --export)
printf '%s\0' "$@" > "$FAKE_DIR/submitted.$((SLURM_JOB_ID + 1))"
echo $((SLURM_JOB_ID + 1))
'''


def test_slurm_script_resubmits_itself_until_the_run_finishes(runs, tmp_path):
    """mpi/slurm.sbatch as a restart chain, with fake srun and sbatch: job 1 is stopped by SIGTERM
    (exit 75) and submits job 2 with --restart latest (after job 1, on 3 tasks instead of 2); job 2 runs
    to the end (exit 0) and submits nothing. The end state is that of an uninterrupted run."""
    name = "bump"
    script = Path(__file__).resolve().parents[1] / "mpi" / "slurm.sbatch"
    fake = tmp_path / "bin"
    fake.mkdir()
    for tool, text in (("srun", FAKE_SRUN), ("sbatch", FAKE_SBATCH)):
        (fake / tool).write_text(text)
        (fake / tool).chmod(0o755)
    cmd, dampm = runs.launcher
    out = tmp_path / "run"
    env = _env()
    env.update(PATH=f"{fake}:{env['PATH']}", FAKE_DIR=str(tmp_path), FAKE_MPIEXEC=shlex.join(cmd),
               DAMPM=shlex.join(dampm), SLURM_SUBMIT_DIR=str(tmp_path))
    env.pop("DAMPM_RESTART", None)
    jobs = []
    job, extra = 1, {}
    while True:
        e = dict(env, SLURM_JOB_ID=str(job), FAKE_NTASKS="2" if job == 1 else "3", **extra)
        p = subprocess.run(["bash", str(script), str(runs.case(name)), str(out)], capture_output=True, text=True,
                           env=e, timeout=TIMEOUT)
        jobs.append((job, p.returncode, p.stdout + p.stderr))
        nxt = tmp_path / f"submitted.{job + 1}"
        if not nxt.exists():
            break
        args = nxt.read_bytes().split(b"\0")[:-1]
        args = [a.decode() for a in args]
        assert f"--dependency=afterany:{job}" in args and Path(args[-3]) == script
        export = next(a for a in args if a.startswith("--export="))
        assert "DAMPM_RESTART=latest" in export
        extra = dict(kv.split("=", 1) for kv in export[len("--export=ALL,"):].split(","))
        job += 1
        assert job <= 3, jobs
    assert [rc for _, rc, _ in jobs] == [75, 0], jobs
    assert "resubmitted as job 2" in jobs[0][2] and "the run has finished" in jobs[1][2], jobs
    m = json.loads((out / "run_manifest.json").read_text())
    assert [(s["ranks"], s["exit_code"]) for s in m["segments"]] == [(2, 75), (3, 0)]
    assert m["segments"][1]["restart_from"] and "--restart" in m["segments"][1]["argv"]
    assert_same_state(runs.full(name, 1), out, what="the Slurm chain vs an uninterrupted run")


MIGRATE = r'''
import json, sys
import numpy as np
from dampm_kratos.parallel.decomposition import make_decomposition
dec = make_decomposition()
r, size = dec.rank, dec.size
layout = {"id": (np.dtype(np.int64), ()), "position": (np.dtype(np.float64), (2,)),
          "footprint": (np.dtype(np.float32), (4,)), "flag": (np.dtype(np.uint8), ())}
def particles(src, dst):
    k = (3 * src + dst) % 4          # some pairs send nothing
    if k == 0:
        return None
    rng = np.random.default_rng(10 * src + dst)
    return {"id": np.arange(k) + 1000 * src + 100 * dst, "position": rng.normal(size=(k, 2)),
            "footprint": rng.normal(size=(k, 4)).astype(np.float32), "flag": rng.integers(0, 255, k).astype(np.uint8)}
send = [None if d == r else particles(r, d) for d in range(size)]
packed = dec.migrate(send, layout)
pickled = dec.migrate(send)
ok = len(packed) == len(pickled) and all(
    set(a) == set(b) and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)
    for a, b in zip(packed, pickled))
want = [particles(s, r) for s in range(size) if s != r and particles(s, r) is not None]
ok = ok and len(want) == len(packed) and all(np.array_equal(w["id"], g["id"]) for w, g in zip(want, packed))
with open(sys.argv[1] + f".{r}.json", "w") as fh:
    json.dump({"rank": r, "ok": bool(ok), "got": [len(g["id"]) for g in packed]}, fh)
'''


def test_packed_migration_equals_the_pickled_one(launcher, tmp_path):
    """The migration's packed exchange (one Alltoallv of every field of every particle, by the store's
    layout) delivers on 3 ranks exactly what pickling the dicts delivers: every field, dtype and row, in rank
    order, none from a rank that sent nothing."""
    cmd, _ = launcher
    script = tmp_path / "migrate.py"
    script.write_text(MIGRATE)
    cp = subprocess.run(cmd + ["-n", "3", sys.executable, str(script), str(tmp_path / "m")], capture_output=True,
                        text=True, timeout=TIMEOUT, env=_env(), cwd=Path(__file__).resolve().parents[1])
    assert cp.returncode == 0, cp.stderr[-3000:]
    rows = [json.loads((tmp_path / f"m.{r}.json").read_text()) for r in range(3)]
    assert sorted(r["rank"] for r in rows) == [0, 1, 2]
    assert all(r["ok"] for r in rows), rows
