#!/usr/bin/env python
"""Cost of the granular compaction cap in the deck's material update (``drucker_prager_update``).

The update of ``n`` points (the size of kot_dam's deck, 7000) with and without the cap, for a share of
points on the cap (their bisection runs; the others only test it): interleaved rounds in one process,
the ratio with / without per round, its median. Prints a Markdown table (benchmarks/RESULTS.md, "KRATOS
decks and runs")::

    .venv/bin/python benchmarks/bench_compaction.py [--points 7000] [--rounds 15]
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dampm_kratos.kratos.processes import materials3d as M  # noqa: E402

CAP = {"pressure": 2e4, "density_ref": 200.0, "density_max": 450.0}


def _inputs(n, share, rng):
    """Points under a compression whose trial pressure exceeds the cap for ``share`` of them."""
    K, G = 7.7e6, 3.6e6                                  # 200 kg/m3 at c = 250 m/s, nu 0.3
    p0 = np.where(rng.random(n) < share, 3e4, 2e3)      # above / well below the 20 kPa onset
    sig = np.zeros((n, 6))
    sig[:, :3] = -p0[:, None]
    L = rng.normal(0.0, 0.2, (n, 3, 3))
    L[:, 0, 0] -= 1.0                                    # compressing: + ~5 kPa in the step
    return sig, np.ones(n), L, K, G


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=7000)
    ap.add_argument("--rounds", type=int, default=15)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(1)
    A, B = M.drucker_prager_constants(math.radians(30.0))
    dt, size = 6.9e-4, np.full(a.points, 6.0)
    rows = []
    for share in (0.0, 0.1, 1.0):
        sig, J, L, K, G = _inputs(a.points, share, rng)
        rho = np.full(a.points, 200.0)
        kw = dict(bulk=K, shear=G, A=A, B=B, density=200.0, size=size, wave_speed=250.0, bulk_viscosity=0.5)

        def plain():
            M.drucker_prager_update(sig, J, L, dt, **kw)

        def capped():
            M.drucker_prager_update(sig, J, L, dt, compaction=CAP, density_plastic=rho, **kw)
        for f in (plain, capped):
            f()
        ratios, tp, tc = [], [], []
        for r in range(a.rounds):
            pair = []
            for f in ((plain, capped) if r % 2 == 0 else (capped, plain)):
                t0 = time.perf_counter()
                for _ in range(5):
                    f()
                pair.append((f is capped, (time.perf_counter() - t0) / 5))
            t_plain = next(t for c, t in pair if not c)
            t_cap = next(t for c, t in pair if c)
            tp.append(t_plain)
            tc.append(t_cap)
            ratios.append(t_cap / t_plain)
        tr = L[:, 0, 0] + L[:, 1, 1] + L[:, 2, 2]
        _, _, on = M.compaction_return(-(sig[:, 0] + sig[:, 1] + sig[:, 2]) / 3.0 - K * dt * tr, rho, K, **CAP)
        rows.append((on.mean(), np.median(tp), np.median(tc), np.median(ratios), np.percentile(ratios, 25),
                     np.percentile(ratios, 75)))
    print(f"| points on the cap | without the cap ms | with ms | with / without (median [IQR]) |  ({a.points} points, {a.rounds} rounds)")
    print("|---:|---:|---:|---|")
    for share, p, c, m, q1, q3 in rows:
        print(f"| {100 * share:.0f} % | {1e3 * p:.2f} | {1e3 * c:.2f} | {m:.2f} [{q1:.2f}, {q3:.2f}] |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
