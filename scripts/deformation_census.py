#!/usr/bin/env python
"""How much a column's thickness changes in one step: a census of h_new / h_old over a runout.

Runs a case's runout (one rank, in process, no outputs) and, at every step, for every column that was not
split or removed in that step, takes the ratio of its thickness after and before the step (with
``solver.thickness = grid``, ``h = (Σ w h_i) / det(I + dt L)``: a ratio far above 1 is a column that the
step's velocity gradient compressed to a fraction of its area). Prints the histogram of the ratio over all
particle-steps and the columns whose thickness grew more than ``--worst`` times in one step, with their
speed before and after; and, of every split, how far its halves are placed from the parent (a quarter of the
split length since ``kernels.mpm.limit_split_reach``) and how far the unlimited rule, ``x ∓ d/2`` of the
footprint as it grew, would have placed them. docs/validation.md ("(n) Splits that moved material far")
quotes it; the same census on the code before the limit (commit 298a924) gave the figures "before" there.

Usage::

    .venv/bin/python scripts/deformation_census.py cases/alr_runout/case.toml --until 400 [--set KEY=VALUE ...]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dampm_kratos.config.run import RunCase  # noqa: E402
from dampm_kratos.dampm.rheology import Physics  # noqa: E402
from dampm_kratos.dampm.run import _initial_particles  # noqa: E402
from dampm_kratos.dampm.solver import Solver, SolverFault  # noqa: E402
from dampm_kratos.kernels import mpm  # noqa: E402

EDGES = (0.0, 0.5, 0.9, 1.1, 2.0, 10.0, 100.0, 1000.0, np.inf)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("case")
    ap.add_argument("--until", type=float, default=None, help="end time [s] (default: the case's time.end)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--worst", type=float, default=100.0, help="list the columns whose thickness grew more "
                    "than this many times in one step")
    a = ap.parse_args(argv)
    case = RunCase.load(a.case, a.set)
    terrain, parts, _, rho = _initial_particles(case, 0)
    would, placed = [], []          # split half-distances [cells]: unlimited rule, as placed
    plan, apply = mpm.split_plan, mpm.split_apply

    def longest_half(fp):
        fp = fp.astype(np.float64).reshape(-1, 2, 2)
        return 0.5 * np.sqrt(np.einsum("kai,kai->ka", fp, fp)).max(1) / min(terrain.dx, terrain.dy)

    def recording_plan(idx, pos, footprint, *args, **kw):
        would.append(longest_half(footprint[idx]))     # before split_plan limits the reach
        return plan(idx, pos, footprint, *args, **kw)

    def recording_apply(idx, n0, pos, footprint, *args, **kw):
        placed.append(longest_half(footprint[idx]))
        return apply(idx, n0, pos, footprint, *args, **kw)

    mpm.split_plan = recording_plan
    mpm.split_apply = recording_apply
    s = Solver(terrain, parts, Physics.from_case(case, rho))
    end = case.time.end if a.until is None else a.until
    counts = np.zeros(len(EDGES) - 1, np.int64)
    worst = []
    while s.time < end:
        ids = s.p["id"].copy()
        h0, v0 = s.p["thickness"].copy(), np.hypot(*s.p["velocity"].T)
        try:
            s.advance(end - s.time)
        except SolverFault as exc:
            print(f"stopped: {exc}")
            break
        n = min(len(ids), len(s.p))
        # the same column at the same row, not split this step (a split changes the id and halves d)
        same = np.flatnonzero(ids[:n] == s.p["id"][:n])
        r = s.p["thickness"][same] / np.maximum(h0[same], 1e-300)
        counts += np.histogram(r, EDGES)[0]
        for k in np.flatnonzero(r > a.worst):
            i = same[k]
            worst.append((s.time, r[k], h0[i], s.p["thickness"][i], v0[i], float(np.hypot(*s.p["velocity"][i])),
                          s.dt))
    total = counts.sum()
    print(f"{a.case}: t = {s.time:.2f} s, {s.step_count} steps, {total} particle-steps of unsplit columns")
    for lo, hi, c in zip(EDGES[:-1], EDGES[1:], counts):
        print(f"  h_new / h_old in [{lo:g}, {hi:g}): {c:12d}  ({c / max(total, 1):.2e})")
    print(f"{len(worst)} column-steps whose thickness grew more than {a.worst:g} times; the first 10:")
    for t, r, h0, h1, v0, v1, dt in worst[:10]:
        print(f"  t = {t:7.3f} s  x{r:.3g}  h {h0:.3g} -> {h1:.3g} m  |v| {v0:.3g} -> {v1:.3g} m/s  dt {dt:.3g} s")
    for name, d in (("placed", placed), ("unlimited rule", would)):
        if d and np.concatenate(d).size:
            d = np.concatenate(d)
            q = np.quantile(d, (0.5, 0.9, 0.99, 1.0))
            print(f"splits, halves' distance from the parent [cells], {name}: {d.size} splits, median {q[0]:.3g}, "
                  f"90 % {q[1]:.3g}, 99 % {q[2]:.3g}, max {q[3]:.3g}; > 1 cell: {np.count_nonzero(d > 1)}")
    if worst:
        w = np.array([(x[2], x[3]) for x in worst])
        print(f"  their thickness before: median {np.median(w[:, 0]):.3g} m, max {w[:, 0].max():.3g} m; "
              f"after: median {np.median(w[:, 1]):.3g} m, max {w[:, 1].max():.3g} m")


if __name__ == "__main__":
    main()
