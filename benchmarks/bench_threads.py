#!/usr/bin/env python
"""Would two threads pay in one ``dampm run`` process? The step's kernels on two threads at 10⁴ columns.

Not a feature: the solver steps on one thread per rank (MPI ranks are its parallelism). This script measures
why, so that the answer can be checked again on another machine:

1. the hand-off latency of a worker thread (``concurrent.futures``: submit + result of an empty job), after the
   worker idled 0.5 ms (as it would between two steps' kernels) and back to back;
2. in one process, one solver on avaAlr (``cases/alr_runout``, ``particles.n``) warmed, then rounds of a few
   steps in turn (rotated) in three modes: ``serial`` (as shipped); ``g2p``: the G2P (with its accounting) in
   two halves of the particles, the second on a worker thread (the kernels release the GIL: ``nogil``), the
   halves' reductions, histograms and split lists merged; ``g2p+p2g``: the P2G too, the second half into a
   grid of its own, added after. Reported: ns per column a step, and serial / mode (median of the rounds'
   ratios);
3. that the threaded G2P leaves the state bit for bit the serial one's (two solvers, 20 steps).

Needs ``../shared/data/avaAlr``. Usage::

    .venv/bin/python benchmarks/bench_threads.py [--particles 10000] [--rounds 40]

Writes ``benchmarks/results/threads.json``; the figures are quoted in RESULTS.md ("Threads in one process").
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dampm_kratos.config.run import RunCase  # noqa: E402
from dampm_kratos.dampm import solver as solver_module  # noqa: E402
from dampm_kratos.dampm.rheology import Physics  # noqa: E402
from dampm_kratos.dampm.run import _initial_particles  # noqa: E402
from dampm_kratos.kernels import mpm  # noqa: E402

SERIAL_G2P, SERIAL_P2G = mpm.g2p_accounted, mpm.p2g
POOL = ThreadPoolExecutor(1)
#: the accounting array's entries (mpm.STATS order) merged by sum, by max and by min
SUM = (0, 1, 2, 3, 4, 11, 12, 13, 14)
MAX = (5, 6, 8, 10)
MIN = (7, 9)


def handoff_latency(n=2000):
    POOL.submit(lambda: None).result()
    idle, busy = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        POOL.submit(lambda: None).result()
        idle.append(time.perf_counter() - t0)
        time.sleep(0.0005)
    for _ in range(n):
        t0 = time.perf_counter()
        POOL.submit(lambda: None).result()
        busy.append(time.perf_counter() - t0)
    return {"after_idle_s": statistics.median(idle), "back_to_back_s": statistics.median(busy)}


def g2p_two_threads(pos, vel, mass, volume, area, height, stress, slope, nodes, valid_cell, flags, cells, hist, **kw):
    """mpm.g2p_accounted in two halves, the second on the worker thread; the same result."""
    n = len(pos)
    m = n // 2
    split_idx, ids, footprint = kw.pop("split_idx"), kw.pop("ids"), kw.pop("footprint")
    hist2 = np.zeros_like(hist)
    split2 = np.empty(n - m, np.int64)

    def half(lo, hi, h, s):
        return SERIAL_G2P(pos[lo:hi], vel[lo:hi], mass[lo:hi], volume[lo:hi], area[lo:hi], height[lo:hi],
                          stress[lo:hi], slope, nodes, valid_cell, flags[lo:hi], cells[lo:hi], h, split_idx=s,
                          ids=ids[lo:hi], footprint=footprint[lo:hi], **kw)

    job = POOL.submit(half, m, n, hist2, split2)
    a = half(0, m, hist, split_idx)
    b = job.result()
    hist += hist2
    ka, kb = int(a[14]), int(b[14])
    split_idx[ka:ka + kb] = split2[:kb] + m
    out = a.copy()
    out[list(SUM)] = a[list(SUM)] + b[list(SUM)]
    out[list(MAX)] = np.maximum(a[list(MAX)], b[list(MAX)])
    out[list(MIN)] = np.minimum(a[list(MIN)], b[list(MIN)])
    return out


def p2g_two_threads(pos, vel, mass, volume, area, stress, grid, **kw):
    """mpm.p2g in two halves, the second into a grid of its own on the worker thread, added after."""
    n = len(pos)
    m = n // 2
    tiles = kw.pop("tiles")
    tiles2 = np.zeros_like(tiles)

    def second():
        g = mpm.new_grid(grid.shape[0], grid.shape[1])
        SERIAL_P2G(pos[m:], vel[m:], mass[m:], volume[m:], area[m:], stress[m:], g, tiles=tiles2, **kw)
        return g

    job = POOL.submit(second)
    SERIAL_P2G(pos[:m], vel[:m], mass[:m], volume[:m], area[:m], stress[:m], grid, tiles=tiles, **kw)
    grid += job.result()
    tiles |= tiles2


MODES = {"serial": (SERIAL_G2P, SERIAL_P2G), "g2p": (g2p_two_threads, SERIAL_P2G),
         "g2p+p2g": (g2p_two_threads, p2g_two_threads)}


def use(mode):
    mpm.g2p_accounted, mpm.p2g = MODES[mode]


def new_solver(n, warm):
    case = RunCase.load(str(ROOT / "cases/alr_runout/case.toml"), [f"particles.n={n}"])
    terrain, parts, _, rho = _initial_particles(case, 0)
    s = solver_module.Solver(terrain, parts, Physics.from_case(case, rho))
    for _ in range(warm):
        s.advance()
    return s


def step_modes(n, rounds, block=5):
    s = new_solver(n, 50)
    modes = list(MODES)
    for m in modes:
        use(m)
        for _ in range(3):
            s.advance()
    per_col = {m: [] for m in modes}
    for r in range(rounds):
        for m in modes[r % len(modes):] + modes[:r % len(modes)]:
            use(m)
            cols = 0
            t0 = time.perf_counter()
            for _ in range(block):
                cols += len(s.p)
                s.advance()
            per_col[m].append((time.perf_counter() - t0) / cols)
    use("serial")
    return {m: {"ns_per_column": statistics.median(v) * 1e9,
                "serial_over_mode": statistics.median([a / b for a, b in zip(per_col["serial"], v)])}
            for m, v in per_col.items()} | {"columns_at_end": len(s.p)}


def same_state(n, steps=20):
    use("serial")
    a = new_solver(n, 0)
    b = new_solver(n, 0)
    for _ in range(steps):
        use("serial")
        a.advance()
        use("g2p")
        b.advance()
    use("serial")
    return all(np.array_equal(a.p[f], b.p[f]) for f in ("position", "velocity", "area", "thickness", "id"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--particles", type=int, default=10000)
    ap.add_argument("--rounds", type=int, default=40)
    a = ap.parse_args(argv)
    out = {"machine": platform.processor() or platform.machine(),
           "when": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "handoff": handoff_latency(), "steps": step_modes(a.particles, a.rounds),
           "threaded_g2p_state_bit_identical": same_state(a.particles)}
    print(json.dumps(out, indent=1))
    path = ROOT / "benchmarks/results/threads.json"
    path.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
