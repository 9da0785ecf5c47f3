#!/usr/bin/env python
"""DAMPM solver speed: particle-steps per second per core on the avaAlr terrain (Voellmy, full physics).

Configurations (each in a fresh process, ``NUMBA_NUM_THREADS=1``):

- N = 10^5 and 10^6 particles, linear and quadratic B-spline shape functions, one rank;
- the same on 2 ranks (``mpiexec -n 2``): speed-up against one rank;
- the active-region claim: the same flow on the full DTM and on a DTM cropped to the flow's extent (with a margin)
  around it — the cost per step must not follow the DTM size.

A run starts from the release (Algorithm 1), takes ``--warm`` untimed steps (JIT cache, first touch,
the flow gets going), then times ``--steps`` calls of ``Solver.advance`` (the same steps on 1 and 2
ranks, so the speed-up compares the same states). Memory per particle is (peak RSS − RSS before the
particles) / N.

Needs ``../shared/data/avaAlr``. Usage::

    .venv/bin/python benchmarks/bench_solver.py [--quick]

Writes ``benchmarks/results/solver.json`` and the section "DAMPM solver" of ``benchmarks/RESULTS.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: margin [m] around the flow's final extent of the active-region crop
CROP_MARGIN = 150.0
ROOT = HERE.parent
CASE = ROOT / "cases" / "alr_runout" / "case.toml"
DATA = ROOT.parent / "shared" / "data" / "avaAlr" / "avaAlr.tif"


def worker(n, shape, steps, warm, bbox):
    from dampm_kratos.config.run import RunCase
    from dampm_kratos.dampm.rheology import Physics
    from dampm_kratos.dampm.run import _initial_particles
    from dampm_kratos.dampm.solver import Solver
    from dampm_kratos.parallel.decomposition import make_decomposition
    dec = make_decomposition()
    over = [f"particles.n={n}", f'solver.shape="{shape}"'] + json.loads(os.environ.get("DAMPM_BENCH_SET", "[]"))
    if bbox:
        over.append(f"terrain.bbox={bbox}")
    case = RunCase.load(CASE, over)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    terrain, parts, _, rho = _initial_particles(case, dec.rank)
    sol = Solver(terrain, parts, Physics.from_case(case, rho), dec)
    for _ in range(warm):
        sol.advance()
    dec.barrier()
    m0 = dec.allreduce(float(sol.p["mass"].sum()), "sum")
    n0 = dec.allreduce(len(sol.p), "sum")
    t0 = time.perf_counter()
    local_steps = 0          # particle-steps of this rank: columns may be split during the timed steps
    for _ in range(steps):
        local_steps += len(sol.p)
        sol.advance()
    el = dec.allreduce(time.perf_counter() - t0, "max")
    psteps = dec.allreduce(float(local_steps), "sum")
    n_now = dec.allreduce(len(sol.p), "sum")
    m_now = dec.allreduce(float(sol.p["mass"].sum()), "sum")
    if abs(m_now - m0) > 1e-9 * m0:   # the same state on any number of ranks: nothing may leave while timed
        raise SystemExit(f"bench_solver: {m0 - m_now:.6g} kg left the DTM during the timed steps; time fewer")
    rss = dec.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0, "sum")
    pos = sol.p["position"]           # the flow's extent at the end (the active-region crop is made from it)
    ext = dec.allreduce_fields({"xmax": pos[:, 0].max(initial=-1e300), "ymax": pos[:, 1].max(initial=-1e300),
                                "mxmin": -pos[:, 0].min(initial=1e300), "mymin": -pos[:, 1].min(initial=1e300)},
                               "max")
    t = terrain
    if dec.rank == 0:
        print(json.dumps({"n": n_now, "shape": shape, "ranks": dec.size, "steps": steps, "seconds": el,
                          "ms_per_step": 1e3 * el / steps, "particle_steps_per_s": psteps / el, "n_start": n0,
                          "bytes_per_particle": rss * 1024 / n_now, "dtm": list(terrain.shape),
                          "active_box": list(sol.box), "time": sol.time,
                          "flow_bbox": [-ext["mxmin"], -ext["mymin"], ext["xmax"], ext["ymax"]],
                          "dtm_bbox": [t.x0, t.y0, t.x0 + (t.nx - 1) * t.dx, t.y0 + (t.ny - 1) * t.dy]}))


def run(cfg, args):
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    steps = args.steps if args.steps else max(60, int(8e7 / cfg["n"]))    # ~5 s at 2e7 particle-steps/s
    cmd = [sys.executable, __file__, "--worker", str(cfg["n"]), cfg["shape"], str(steps), str(args.warm),
           cfg.get("bbox", "")]
    if cfg.get("ranks", 1) > 1:
        cmd = [str(Path(sys.executable).parent / "mpiexec"), "-n", str(cfg["ranks"])] + cmd
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800)
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", nargs=5, help=argparse.SUPPRESS)
    ap.add_argument("--table", action="store_true", help="only rewrite RESULTS.md from results/solver.json")
    ap.add_argument("--quick", action="store_true", help="10^5 particles only, short runs")
    ap.add_argument("--steps", type=int, default=0,
                    help="timed steps per configuration (default 8e7 / N: 800 at 10^5, 80 at 10^6)")
    ap.add_argument("--warm", type=int, default=30, help="untimed steps first")
    ap.add_argument("--repeat", type=int, default=3, help="fresh processes per configuration (fastest kept)")
    a = ap.parse_args()
    if a.worker:
        n, shape, steps, warm, bbox = a.worker
        worker(int(float(n)), shape, int(steps), int(warm), bbox or None)
        return
    if a.table:
        _results_md(json.loads((HERE / "results" / "solver.json").read_text()))
        return
    if not DATA.exists():
        print(f"bench_solver: needs {DATA} (../shared/data); skipped", file=sys.stderr)
        return
    if a.quick:
        a.steps = a.steps or 300
    sizes = [100_000] if a.quick else [100_000, 1_000_000]
    results = []
    for n in sizes:
        for shape in ("linear", "quadratic"):
            # this VM is shared and noisy: each configuration runs --repeat times, interleaved with the
            # other rank count, and the table keeps the fastest (the machine's speed) and the median
            reps = {1: [], 2: []}
            for _ in range(a.repeat):
                for ranks in (1, 2):
                    reps[ranks].append(run({"n": n, "shape": shape, "ranks": ranks}, a))
            for ranks in (1, 2):
                rs = sorted(reps[ranks], key=lambda r: r["ms_per_step"])
                r = dict(rs[0])
                r["ms_per_step_all"] = [x["ms_per_step"] for x in reps[ranks]]
                r["ms_per_step_median"] = float(sorted(r["ms_per_step_all"])[len(rs) // 2])
                results.append(r)
                print(f"N={r['n']:>8} {shape:9} ranks={ranks}: {r['particle_steps_per_s']:.3g} particle-steps/s "
                      f"(best of {len(rs)}), {r['ms_per_step']:.2f} ms/step (median {r['ms_per_step_median']:.2f}), "
                      f"{r['bytes_per_particle']:.0f} B/particle", flush=True)
    # active region: the full DTM against a crop around the flow (same flow, same steps): the flow's extent at
    # the end of the full-DTM run with a margin of CROP_MARGIN, within the DTM (a fixed crop went stale when the
    # case's release changed: the flow left it during the timed steps)
    full = run({"n": 100_000, "shape": "quadratic", "ranks": 1, "bbox": ""}, a)
    fb, db = full["flow_bbox"], full["dtm_bbox"]
    box = [max(fb[0] - CROP_MARGIN, db[0]), max(fb[1] - CROP_MARGIN, db[1]),
           min(fb[2] + CROP_MARGIN, db[2]), min(fb[3] + CROP_MARGIN, db[3])]
    crop = "[" + ", ".join(f"{v:.1f}" for v in box) + "]"
    dtm = []
    full["bbox"] = "full"
    best = {"": full}                    # the run that gave the crop is the full DTM's first repetition
    for rep in range(a.repeat):
        for bbox in ("", crop):
            if bbox == "" and rep == 0:
                continue
            r = run({"n": 100_000, "shape": "quadratic", "ranks": 1, "bbox": bbox}, a)
            r["bbox"] = bbox or "full"
            if bbox not in best or r["ms_per_step"] < best[bbox]["ms_per_step"]:
                best[bbox] = r
    for bbox in ("", crop):
        dtm.append(best[bbox])
        print(f"DTM {best[bbox]['dtm']}: {best[bbox]['ms_per_step']:.2f} ms/step (best of {a.repeat})", flush=True)
    from _common import machine_info
    out = {"machine": machine_info(),
           "runs": results, "dtm_size": dtm}
    (HERE / "results").mkdir(exist_ok=True)
    name = "solver_quick.json" if a.quick else "solver.json"
    (HERE / "results" / name).write_text(json.dumps(out, indent=1))
    if not a.quick:
        _results_md(out)


def _results_md(out):
    lines = ["## DAMPM solver", "",
             "Particle-steps per second on the avaAlr terrain (5 m DTM, 417 x 915 nodes), release polygon, Voellmy "
             "(mu 0.155, xi 4000 m/s2), curvature term on, CFL 0.4; each configuration a fresh process, "
             "30 untimed steps, then the same number of timed steps on 1 and 2 ranks (800 at 10^5, 80 at 10^6 "
             "particles; the same states, no outflow yet), one thread per rank; each configuration 3 fresh "
             "processes interleaved with the other rank count, the fastest shown (median in brackets: this "
             "shared VM is noisy). "
             f"Machine: {out['machine'].get('cpu_model', out['machine'].get('cpu'))}, 2 cores; {out['machine']['date']}. "
             "Reproduce: `.venv/bin/python benchmarks/bench_solver.py`.", "",
             "| N | shape | ranks | particle-steps/s | ms/step (median) | speed-up (of medians) | bytes/particle (peak RSS) |",
             "|---:|---|---:|---:|---:|---:|---:|"]
    base = {}
    for r in out["runs"]:
        key = (r["n"] // 1000, r["shape"])
        if r["ranks"] == 1:
            base[key] = r
        b = base.get(key)
        sp = b["ms_per_step"] / r["ms_per_step"] if b else float("nan")
        spm = b["ms_per_step_median"] / r["ms_per_step_median"] if b else float("nan")
        lines.append(f"| {r['n']:,} | {r['shape']} | {r['ranks']} | {r['particle_steps_per_s']:.3g} | "
                     f"{r['ms_per_step']:.2f} ({r['ms_per_step_median']:.2f}) | {sp:.2f} ({spm:.2f}) | "
                     f"{r['bytes_per_particle']:.0f} |")
    runs = {(r["n"] // 1000, r["shape"], r["ranks"]): r for r in out["runs"]}
    verdict = []
    for (n, shape, ranks), r in sorted(runs.items()):
        if ranks == 1:
            target = 2e7 if shape == "linear" else 1e7
            ok = r["particle_steps_per_s"] >= target
            verdict.append(f"{shape} N={r['n']:,}: {r['particle_steps_per_s']:.3g} ({'met' if ok else 'MISSED'}, "
                           f"target {target:.0e})")
        elif (n, shape, 1) in runs:
            sp = runs[(n, shape, 1)]["ms_per_step"] / r["ms_per_step"]
            verdict.append(f"{shape} N={r['n']:,} on 2 ranks: speed-up {sp:.2f} ({'met' if sp >= 1.7 else 'MISSED'}, "
                           "target 1.7)")
    lines += ["", "Targets (issue 3, fastest runs): " + "; ".join(verdict) + "."]
    d = out["dtm_size"]
    lines += ["", f"Active region: the same flow on the full DTM ({d[0]['dtm'][1]} x {d[0]['dtm'][0]} nodes) costs "
              f"{d[0]['ms_per_step']:.2f} ms/step, on a crop around the flow ({d[1]['dtm'][1]} x {d[1]['dtm'][0]}) "
              f"{d[1]['ms_per_step']:.2f} ms/step (ratio {d[0]['ms_per_step'] / d[1]['ms_per_step']:.2f}; the crop "
              f"is the flow's extent after the timed steps with {CROP_MARGIN:g} m around it, "
              f"{d[1]['dtm'][0] * d[1]['dtm'][1] / (d[0]['dtm'][0] * d[0]['dtm'][1]):.0%} of the DTM's nodes).", ""]
    from _common import update_results_md
    update_results_md(HERE / "RESULTS.md", "\n".join(lines), "## DAMPM solver")


if __name__ == "__main__":
    main()
