#!/usr/bin/env python
"""Figures of the kot_dam chain: the runout's peak thickness, the impact force, and the 3D points at
the moment of the largest force in plan view with the dam's footprint.

Usage: figures.py OUT FIGURES_DIR   (OUT: the folder cases/kot_dam/run.sh wrote)
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import meshio  # noqa: E402
import numpy as np  # noqa: E402


def main(out: Path, figs: Path):
    figs.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(out / "runout" / "peak_thickness.png", figs / "peak_thickness.png")
    run = out / "deck" / "run"
    shutil.copyfile(run / "force.png", figs / "force.png")
    summary = json.loads((run / "summary.json").read_text())
    t_peak = summary["peak_force_time"]
    # the ParaView series: the snapshot closest to the peak force
    pvd = (run / "points" / "points.pvd").read_text()
    import re
    snaps = [(float(t), f) for t, f in re.findall(r'timestep="([^"]+)"[^>]*file="([^"]+)"', pvd)]
    t_snap, fname = min(snaps, key=lambda s: abs(s[0] - t_peak))
    m = meshio.read(run / "points" / fname)
    p, v = m.points, m.point_data["velocity"]
    barrier = json.loads((out / "deck" / "barrier.geojson").read_text())
    fig, ax = plt.subplots(figsize=(6.5, 8))
    for feat in barrier["features"]:
        geom = feat["geometry"]
        rings = geom["coordinates"] if geom["type"] == "Polygon" else [r for poly in geom["coordinates"] for r in poly]
        for ring in rings:
            r = np.asarray(ring)
            ax.fill(r[:, 0], r[:, 1], color="0.6", alpha=0.6, lw=0.8, ec="k", label="dam footprint")
    sc = ax.scatter(p[:, 0], p[:, 1], c=np.linalg.norm(v, axis=1), s=2, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="speed [m/s]", shrink=0.7)
    b = json.loads((out / "deck" / "manifest.json").read_text())["grid"]["bounds"]
    ax.plot([b[0], b[2], b[2], b[0], b[0]], [b[1], b[1], b[3], b[3], b[1]], "k--", lw=0.8, label="KRATOS grid")
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles))
    ax.legend(uniq.values(), uniq.keys(), loc="upper left", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (EPSG:31287)")
    ax.set_ylabel("y [m]")
    ax.set_title(f"3D material points at t = {t_snap:.2f} s (peak force {summary['peak_force'] / 1e6:.2f} MN "
                 f"at {t_peak:.2f} s)", fontsize=9)
    ax.ticklabel_format(useOffset=False, style="plain")
    fig.tight_layout()
    fig.savefig(figs / "impact_points.png", dpi=110)
    print(f"figures in {figs}: peak_thickness.png, force.png, impact_points.png (t = {t_snap:.2f} s)")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]))
