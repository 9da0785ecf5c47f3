#!/usr/bin/env python
"""Is the 3D material on the ground? A census of a KRATOS run's point snapshots against the grid's ground.

For every ParaView snapshot of a deck's run (``run/points/points_*.vtu``, or ``run.new/`` while it runs),
mass-weighted over the points in the grid: the mean speed and horizontal speed; the points' height above
the grid's ground (5 / 25 / 50 / 75 / 95 % mass quantiles) and the mass share within the bottom node
layer (the only material the ground contact's basal resistance reaches); the normal velocity ``v·n`` to
the ground at each point (10 / 50 / 90 %; > 0 moves away from it); the median and 90 % pressure; the
points' kinetic energy. A flow that rests on the ground keeps its depth, a pressure of about ``ρ g h / 2``
and ``v·n`` near zero; one that lifts off shows heights that grow, a bottom-layer share that falls and
zero pressure (free fall). ``cases/lbarrier_mudflow/README.md`` ("Honest doubts") quotes it.

Usage::

    .venv/bin/python scripts/ground_contact_census.py DECK [--every 0.25]
"""
from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dampm_kratos.kratos.processes.terrain_grid import load_grid  # noqa: E402


def _quantiles(values, weights, qs):
    o = np.argsort(values)
    c = np.cumsum(weights[o]) / weights.sum()
    return [float(values[o][min(np.searchsorted(c, q), len(o) - 1)]) for q in qs]


def census(deck, every=0.25):
    """Rows (dicts) of the census, one per snapshot ``every`` seconds apart."""
    import meshio
    deck = Path(deck)
    grid = load_grid(deck)
    dt = json.loads((deck / "manifest.json").read_text())["time"]["time_step"]
    files = []
    for sub in ("run/points", "run", "run.new/points", "run.new"):
        files = sorted(glob.glob(str(deck / sub / "points_*.vtu")))
        if files:
            break
    if not files:
        raise SystemExit(f"{deck}: no run/points/points_*.vtu (run the deck first: dampm kratos-run {deck})")
    bottom = float(grid.levels[1])
    rows, next_t = [], 0.0
    for fn in files:
        t = int(Path(fn).stem.split("_")[-1]) * dt
        if t < next_t - 0.5 * dt:
            continue
        next_t = t + every
        m = meshio.read(fn)
        pd = m.point_data
        if not len(m.points):
            continue
        mass = np.ravel(pd["mass"])
        xl = grid.to_local(m.points[:, :2])
        vl = grid.vector_to_local(np.asarray(pd["velocity"], float))
        x, y = xl[:, 0], xl[:, 1]
        s = m.points[:, 2] - grid.ground_at(x, y)
        e = 0.05
        gx = (grid.ground_at(x + e, y) - grid.ground_at(x - e, y)) / (2 * e)
        gy = (grid.ground_at(x, y + e) - grid.ground_at(x, y - e)) / (2 * e)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=1)
        n /= np.linalg.norm(n, axis=1)[:, None]
        vn = np.einsum("ij,ij->i", vl, n)
        sp = np.linalg.norm(vl, axis=1)
        st = np.asarray(pd["stress"], float)
        p = -(st[:, 0] + st[:, 1] + st[:, 2]) / 3.0
        M = mass.sum()
        rows.append({"time": t, "points": int(len(mass)), "mass": float(M),
                     "mean_speed": float(np.sum(mass * sp) / M),
                     "mean_horizontal_speed": float(np.sum(mass * np.hypot(vl[:, 0], vl[:, 1])) / M),
                     "height_quantiles": _quantiles(s, mass, (0.05, 0.25, 0.5, 0.75, 0.95)),
                     "bottom_layer": bottom, "bottom_layer_mass_share": float(mass[s < bottom].sum() / M),
                     "normal_velocity_quantiles": _quantiles(vn, mass, (0.1, 0.5, 0.9)),
                     "pressure_quantiles": _quantiles(p, mass, (0.5, 0.9)),
                     "kinetic_energy": float(0.5 * np.sum(mass * sp * sp))})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("deck", help="a deck folder that KRATOS ran (dampm kratos-run / dampm chain)")
    ap.add_argument("--every", type=float, default=0.25, help="seconds between the rows (default 0.25)")
    ap.add_argument("--json", action="store_true", help="the rows as JSON")
    a = ap.parse_args(argv)
    rows = census(a.deck, a.every)
    if a.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"{'t [s]':>6} {'mass [kg]':>10} {'|v|':>6} {'|v_h|':>6}   height above ground, 5/25/50/75/95 % [m]   "
          f"share in the bottom layer   v.n 10/50/90 % [m/s]   p 50/90 % [kPa]   KE [MJ]")
    for r in rows:
        h = " ".join(f"{v:5.2f}" for v in r["height_quantiles"])
        vn = " ".join(f"{v:6.2f}" for v in r["normal_velocity_quantiles"])
        pq = " ".join(f"{v / 1e3:6.1f}" for v in r["pressure_quantiles"])
        print(f"{r['time']:6.2f} {r['mass']:10.4g} {r['mean_speed']:6.2f} {r['mean_horizontal_speed']:6.2f}   {h}   "
              f"{r['bottom_layer_mass_share']:5.3f} (< {r['bottom_layer']:.2f} m)   {vn}   {pq}   {r['kinetic_energy'] / 1e6:8.1f}")


if __name__ == "__main__":
    main()
