#!/usr/bin/env python
"""Speed as the user times it: whole processes (``time dampm ...``), beside the in-process figures.

Measured, each in fresh processes, the pairs interleaved (A, B, A, B, ...) so that both see the same load
of this shared machine; medians reported:

1. ``dampm --help``: start-up;
2. ``dampm particles`` for 4·10⁶ particles on the Gaussian bump (the paper's Section 4.1, 100 × 100 nodal
   image, bilinear thickness) with the default outputs (HDF5 + preview PNG), against a plain numpy +
   h5py script doing the same job (lattice, bilinear thickness, area, volume, mass, stress, ids; the same
   non-constant fields written to HDF5, contiguous, no checksums, no checks); the in-process stage times
   from the report;
3. snapshots at 10⁶ particles (in-process): the cost of one VTU snapshot against one solver step, and the
   steps between two snapshots of the case at ``outputs.snapshot_interval``;
4. a small case as AvaFrame users run it: avaAlr (``cases/alr_runout``) at 10⁴ particles to t = 20 s as a
   whole process with a warm cache; in process, the time per step at 10³, 3·10³ and 10⁴ particles (one
   solver per size in one process, their steps in rotated rounds: each size sees the same load), whose
   intercept is the step's fixed cost, and at 10⁶ in the same rounds (the per-column throughput without a
   fixed cost to speak of, against which the rate at 10⁴ is read);
   The small run is timed on the ahead-of-time kernels (``dampm_kratos.kernels.aot``, built by the
   warm-up) and, interleaved, on numba's JIT kernels (``DAMPM_AOT=0``);
5. the first run's compile time: the same small ``dampm run`` with an empty numba cache
   (``NUMBA_CACHE_DIR`` a fresh folder) against a warm one, with the ahead-of-time build and without it
   (``DAMPM_AOT=0``), and ``python -m dampm_kratos.warmup`` from an empty cache.

Items 3 and 4 need ``../shared/data/avaAlr``. Usage::

    .venv/bin/python benchmarks/bench_process.py [--reps 5] [--quick]

Writes ``benchmarks/results/process.json`` and the section "Whole processes" of ``benchmarks/RESULTS.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from _common import machine_info, update_results_md  # noqa: E402

PY = sys.executable
DAMPM = [PY, "-m", "dampm_kratos.cli"]
ALR = ROOT.parent / "shared" / "data" / "avaAlr" / "avaAlr.tif"
ENV = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")

PLAIN = r'''
import sys, time
t0 = time.perf_counter()
import numpy as np, h5py
n_side = int(round(float(sys.argv[2]) ** 0.5))
s = 100.0 / n_side
x = (np.arange(n_side) + 0.5) * s
X, Y = np.meshgrid(x, 100.0 - x)
# the thickness as the case gives it: a 100 x 100 nodal image, interpolated bilinearly
gx = (np.arange(100) + 0.5)
G = 1 + 2 * np.exp(-((gx[None, :] - 50) ** 2 + (gx[:, None] - 50) ** 2) / 150)
fx = np.clip(X.ravel() - 0.5, 0, 99.0); fy = np.clip(Y.ravel() - 0.5, 0, 99.0)
i = np.minimum(fx.astype(np.int64), 98); j = np.minimum(fy.astype(np.int64), 98)
tx = fx - i; ty = fy - j
h = (1 - tx) * (1 - ty) * G[j, i] + tx * (1 - ty) * G[j, i + 1] + (1 - tx) * ty * G[j + 1, i] + tx * ty * G[j + 1, i + 1]
n = h.size
area = np.full(n, s * s); vol = h * area; mass = 1000.0 * vol
stress = np.zeros((n, 3)); stress[:, 0] = stress[:, 1] = -0.5 * 1000.0 * 9.81 * h * h
with h5py.File(sys.argv[1], "w") as f:
    g = f.create_group("particles")
    g["id"] = np.arange(n); g["position"] = np.column_stack([X.ravel(), Y.ravel()]); g["area"] = area
    g["thickness"] = h; g["volume"] = vol; g["mass"] = mass; g["stress"] = stress
print(time.perf_counter() - t0)
'''


def wall(cmd, env=None, cwd=ROOT):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env or ENV, cwd=cwd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))}: exit {p.returncode}\n{p.stderr[-2000:]}")
    return dt, p.stdout


def med(xs):
    return statistics.median(xs) if xs else None


def bench_help(reps):
    return {"help_wall": med([wall(DAMPM[:0] + [str(Path(PY).parent / "dampm"), "--help"])[0] for _ in range(reps)])}


def bench_particles(reps, n, tmp):
    a, b, stages = [], [], []
    script = tmp / "plain.py"
    script.write_text(PLAIN)
    for _ in range(reps):
        dt, out = wall(DAMPM + ["particles", "cases/gaussian_bump/case.toml", "--set", f"particles.n={n}",
                                "-o", str(tmp / "dampm.h5"), "-q", "--json"])
        a.append(dt)
        stages.append(json.loads(out)["timings"])
        b.append(wall([PY, str(script), str(tmp / "plain.h5"), str(n)])[0])
    ratio = [x / y for x, y in zip(a, b)]
    keys = stages[0].keys()
    return {"particles_n": n, "particles_wall": med(a), "plain_wall": med(b), "ratio_median": med(ratio),
            "ratios": ratio, "dampm_walls": a, "plain_walls": b,
            "stages": {k: med([s[k] for s in stages]) for k in keys},
            "bytes_dampm": (tmp / "dampm.h5").stat().st_size, "bytes_plain": (tmp / "plain.h5").stat().st_size,
            "png_bytes": (tmp / "dampm.png").stat().st_size}


SNAP = r'''
import json, sys, time, tempfile
from pathlib import Path
from dampm_kratos.config.run import RunCase
from dampm_kratos.dampm.run import Run
n = int(sys.argv[1])
case = RunCase.load("cases/alr_runout/case.toml", [f"particles.n={n}", "outputs.png=false"])
with tempfile.TemporaryDirectory() as tmp:
    r = Run(case, Path(tmp) / "run")
    r.setup()
    s = r.solver
    for _ in range(20):
        s.advance()
    t0 = time.perf_counter(); k = 0
    while k < 20:
        s.advance(); k += 1
    step = (time.perf_counter() - t0) / k
    snaps = []
    for j in range(3):
        t0 = time.perf_counter(); r.snapshot(j); snaps.append(time.perf_counter() - t0)
    size = sum(p.stat().st_size for p in (Path(tmp) / "run" / "snapshots").glob("*.vtu")) / 3
    r.folder.release()
print(json.dumps({"n": len(s.p), "step": step, "snapshot": sorted(snaps)[1], "dt": s.dt,
                  "interval": case.outputs.snapshot_interval, "vtu_bytes": size}))
'''

STEPS = r'''
import json, statistics, sys, time
from dampm_kratos.config.run import RunCase
from dampm_kratos.dampm.rheology import Physics
from dampm_kratos.dampm.run import _initial_particles
from dampm_kratos.dampm.solver import Solver
# one solver per size in this one process, warmed, then rounds of a few steps per size in turn (rotated), so
# that every size sees the same load of this shared machine; per size the median of its rounds' step times.
# The largest size (10^6) is the reference without a fixed cost worth the name: its rate is the machine's
# per-column throughput, against which the small sizes' rates are read (its steps sweep the caches: a small
# size's block starts after two untimed steps, as a run's steps follow each other with the caches warm)
sizes = [int(v) for v in sys.argv[1:]]
solvers = {}
for n in sizes:
    case = RunCase.load("cases/alr_runout/case.toml", [f"particles.n={n}"])
    terrain, parts, _, rho = _initial_particles(case, 0)
    s = Solver(terrain, parts, Physics.from_case(case, rho))
    for _ in range(50 if n < 10 ** 5 else 5):
        s.advance()
    solvers[n] = s
rounds = 40
times = {n: [] for n in sizes}
counts = {n: [] for n in sizes}
for r in range(rounds):
    for n in sizes[r % len(sizes):] + sizes[:r % len(sizes)]:
        s = solvers[n]
        block = 10 if n < 10 ** 5 else 1
        if n < 10 ** 5:                  # the caches refilled after the large size's step, untimed
            s.advance()
            s.advance()
        ps = 0
        t0 = time.perf_counter()
        for _ in range(block):
            ps += len(s.p)
            s.advance()
        times[n].append((time.perf_counter() - t0) / block)
        counts[n].append(ps / block)
out = {}
for n in sizes:
    step = statistics.median(times[n])
    particles = statistics.mean(counts[n])
    out[n] = {"particles": particles, "step": step, "rate": particles / step}
print(json.dumps(out))
'''


def bench_snapshots(n):
    return json.loads(wall([PY, "-c", SNAP, str(n)])[1])


def bench_small(reps, tmp):
    run = DAMPM + ["run", "cases/alr_runout/case.toml", "--out", str(tmp / "alr"), "--overwrite", "-q",
                   "--set", "particles.n=10000", "--set", "time.end=20", "--set", "outputs.snapshot_interval=0",
                   "--set", "checkpoint.interval=0"]
    jit_env = dict(ENV, DAMPM_AOT="0")      # the same run on numba's JIT kernels (from its cache)
    wall(run)                               # warm the caches and the page cache
    wall(run, env=jit_env)
    walls, jit_walls = [], []
    for _ in range(reps):                   # interleaved pairs: the ahead-of-time kernels against the JIT's
        walls.append(wall(run)[0])
        jit_walls.append(wall(run, env=jit_env)[0])
    steps = json.loads(wall([PY, "-c", STEPS, "1000", "3000", "10000", "1000000"])[1])
    small = [v for k, v in steps.items() if int(k) <= 10000]
    xs = [v["particles"] for v in small]
    ys = [v["step"] for v in small]
    # least squares step = a + b N: a is the fixed cost of a step
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    fixed = my - slope * mx
    sys.path.insert(0, str(ROOT))
    from dampm_kratos.kernels import aot
    return {"small_run_wall": med(walls), "small_run_walls": walls, "jit_run_wall": med(jit_walls),
            "jit_run_walls": jit_walls, "aot_over_jit": med([a / b for a, b in zip(walls, jit_walls)]),
            "aot_built": aot._find() is not None, "steps": steps, "fixed_cost": fixed, "cost_per_particle": slope}


def bench_compile(tmp):
    small = DAMPM + ["run", "cases/sliding_wall/case.toml", "--out", str(tmp / "sw"), "--overwrite", "-q",
                     "--set", "particles.n=600", "--set", "time.end=0.2", "--set", "outputs.png=false"]
    # without an ahead-of-time build (DAMPM_AOT=0): the first run compiles what it uses with numba
    cold_env = dict(ENV, NUMBA_CACHE_DIR=str(tmp / "nbcache"), DAMPM_AOT="0")
    cold = wall(small, env=cold_env)[0]
    warm = wall(small, env=cold_env)[0]
    shutil.rmtree(tmp / "nbcache")
    # with the build the warm-up made at install: an empty numba cache, and the run compiles nothing
    aot_env = dict(ENV, NUMBA_CACHE_DIR=str(tmp / "nbcache2"))
    aot_cold = wall(small, env=aot_env)[0]
    aot_warm = wall(small, env=aot_env)[0]
    shutil.rmtree(tmp / "nbcache2", ignore_errors=True)
    # the warm-up itself, from an empty cache, building into a folder of its own
    t0 = time.perf_counter()
    subprocess.run([PY, "-m", "dampm_kratos.warmup"], env=dict(ENV, NUMBA_CACHE_DIR=str(tmp / "nbcache"),
                                                              DAMPM_AOT_DIR=str(tmp / "aot")),
                   cwd=ROOT, capture_output=True, check=True)
    warmup = time.perf_counter() - t0
    return {"first_run_cold": cold, "first_run_warm": warm, "compile": cold - warm, "warmup_all_kernels": warmup,
            "aot_first_run": aot_cold, "aot_second_run": aot_warm, "aot_compile": aot_cold - aot_warm}


def section(r) -> str:
    m = r["machine"]
    p = r.get("particles") or {}
    lines = ["## Whole processes", "",
             "`benchmarks/bench_process.py`: whole processes as a user times them, in fresh processes, the pairs "
             "interleaved in one run (the ratios are what counts on this shared machine), medians; beside them the "
             "in-process figures.", "",
             f"- machine: {m['cpu_model']}, {m['logical_cpus']} logical CPUs; {m['date']}; load average "
             f"{r['load_before']} before, {r['load_after']} after", ""]
    lines += ["| measure | value | target |", "|---|---:|---|"]
    lines.append(f"| `dampm --help` start-up | {r['help']['help_wall']:.3f} s | < 0.3 s |")
    if p:
        st = p["stages"]
        lines.append(f"| `dampm particles`, {p['particles_n']:.0e} particles, default outputs (h5 + png), whole process "
                     f"| {p['particles_wall']:.2f} s | — |")
        lines.append(f"| plain numpy + h5py script, same job | {p['plain_wall']:.2f} s | — |")
        lines.append(f"| ratio (median of the interleaved pairs) | **{p['ratio_median']:.2f}** | ≤ 1.2 |")
        lines.append("| in process: " + ", ".join(f"{k} {v:.3f} s" for k, v in st.items()) + " | | |")
    s = r.get("snapshots")
    if s:
        between = s["interval"] / s["dt"] if s["dt"] else float("nan")
        lines.append(f"| one snapshot at {s['n']:.3g} particles (in process) | {s['snapshot']:.3f} s = "
                     f"{s['snapshot'] / s['step']:.2f} steps ({s['vtu_bytes'] / 1e6:.0f} MB) | — |")
        lines.append(f"| snapshot / steps between two snapshots (interval {s['interval']:g} s ≈ {between:.0f} steps) "
                     f"| **{s['snapshot'] / (between * s['step']):.3f}** | ≤ 0.10 |")
    q = r.get("small")
    if q:
        rate = q["steps"].get("10000", {}).get("rate")
        built = "ahead-of-time kernels" if q.get("aot_built") else "no ahead-of-time build: numba's cache"
        lines.append(f"| avaAlr, 10⁴ particles, t = 20 s, whole process, warm cache ({built}) | "
                     f"**{q['small_run_wall']:.2f} s** | < 1.5 s |")
        if "jit_run_wall" in q:
            lines.append(f"| the same on numba's JIT kernels (`DAMPM_AOT=0`), interleaved | {q['jit_run_wall']:.2f} s; "
                         f"ratio {q['aot_over_jit']:.2f} | — |")
        lines.append(f"| fixed cost of a step (intercept of step time vs particles at 10³–10⁴) | "
                     f"**{q['fixed_cost'] * 1e3:.3f} ms** | ≤ 0.2 ms |")
        if rate:
            lines.append(f"| particle-steps/s at 10⁴ particles | **{rate:.3g}** | ≥ 1.5·10⁷ |")
        big = q["steps"].get("1000000")
        if rate and big:
            lines.append(f"| the same process at 10⁶ particles (no fixed cost to speak of: the machine's per-column "
                         f"throughput) | {big['rate']:.3g}; 10⁴ / 10⁶ **{rate / big['rate']:.2f}** | — |")
    c = r.get("compile")
    if c:
        if "aot_compile" in c:
            lines.append(f"| first run after install (ahead-of-time build, empty numba cache) − a second run | "
                         f"**{abs(c['aot_compile']) if abs(c['aot_compile']) < 0.05 else c['aot_compile']:.1f} s** "
                         f"({c['aot_first_run']:.1f} s vs {c['aot_second_run']:.1f} s) "
                         f"| < 10 s |")
        lines.append(f"| first run without the build (`DAMPM_AOT=0`, empty numba cache) − the same run warm | "
                     f"**{c['compile']:.1f} s** ({c['first_run_cold']:.1f} s vs {c['first_run_warm']:.1f} s) | < 10 s |")
        lines.append(f"| `python -m dampm_kratos.warmup` (every kernel into numba's cache, then the ahead-of-time "
                     f"build; run by bootstrap.sh) | {c['warmup_all_kernels']:.1f} s | — |")
    lines += ["", "- raw data: `benchmarks/results/process.json`."]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--n", type=int, default=4_000_000, help="particles of the dampm particles comparison")
    ap.add_argument("--snapshot-n", type=int, default=1_000_000)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, smaller sizes; not written to RESULTS.md")
    a = ap.parse_args(argv)
    if a.quick:
        a.reps, a.n, a.snapshot_n = 2, 400_000, 100_000
    r = {"machine": machine_info(), "load_before": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(dir=ROOT / "benchmarks") as tmp:
        tmp = Path(tmp)
        r["help"] = bench_help(max(a.reps, 5))
        r["particles"] = bench_particles(a.reps, a.n, tmp)
        if ALR.exists():
            r["snapshots"] = bench_snapshots(a.snapshot_n)
            r["small"] = bench_small(a.reps, tmp)
        r["compile"] = bench_compile(tmp)
    r["load_after"] = os.getloadavg()[0]
    out = HERE / "results" / ("process_quick.json" if a.quick else "process.json")
    out.write_text(json.dumps(r, indent=1, default=str))
    text = section(r)
    print(text)
    if not a.quick:
        update_results_md(HERE / "RESULTS.md", text + _notes(HERE / "RESULTS.md"), "## Whole processes")


def _notes(path) -> str:
    """The hand-written notes under the section's table in RESULTS.md (the lines after its raw-data line),
    carried over into the regenerated section."""
    if not path.exists():
        return ""
    text = path.read_text()
    head = "## Whole processes"
    if head not in text:
        return ""
    start = text.index(head)
    nxt = text.find("\n## ", start + len(head))
    lines = text[start:nxt if nxt >= 0 else len(text)].rstrip().splitlines()
    raw = [k for k, ln in enumerate(lines) if ln.startswith("- raw data:")]
    return "\n".join(lines[raw[0] + 1:]) + "\n" if raw and raw[0] + 1 < len(lines) else ""


if __name__ == "__main__":
    main()
