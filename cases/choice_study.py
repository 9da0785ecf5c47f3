#!/usr/bin/env python
"""Numerical-choice study of an impact case: the same 3D phase rerun with one choice changed at a time.

Each variant is a folder holding the case's runout (``runout/``) and, for a KRATOS-only variant, its 3D
points (``points3d.h5``), copied from the folder the case's ``run.sh`` wrote; the variant's stages run
there with one override (``dampm chain CASE --out DIR --stages kratos --set kratos.cell=4.5m``, or
``--stages convert,kratos`` for a conversion key). This script does both:

    cases/choice_study.py run  CASE BASE DIR STAGES KEY=VALUE [KEY=VALUE ...]
    cases/choice_study.py table BASE_DIR DIR [DIR ...] [--windows 0.595 1.19]

``run`` copies BASE's runout (and points) into DIR and runs the stages with the overrides, then the
case's ``figures.py`` into DIR/figures (its results.json). ``table`` prints, for each folder, the
filtered peak force at the run's own window and at the fixed ``--windows`` (the default window is three
acoustic periods of the run's own wave speed, so a wave-speed change changes it too), its change against
the first folder, the impulse (the force's magnitude integrated over the run), and the overtopping, run-up (99 % of the band's mass), losses, barrier crossings and
the segments' normal peaks, as a Markdown table.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from dampm_kratos.kratos.processes.force_summary import summarize_series  # noqa: E402


def run(case: Path, base: Path, out: Path, stages: str, sets: list[str]) -> int:
    """Copy ``base``'s runout (and its points when ``stages`` is ``kratos``) into ``out``; run the stages."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    shutil.copytree(base / "runout", out / "runout")
    shutil.copy2(base / "chain.json", out / "chain.json")
    if stages == "kratos":
        shutil.copy2(base / "points3d.h5", out / "points3d.h5")
    cmd = [str(ROOT / ".venv" / "bin" / "dampm"), "chain", str(case), "--out", str(out), "--stages", stages]
    for s in sets:
        cmd += ["--set", s]
    rc = subprocess.call(cmd)
    if rc == 0:
        rc = subprocess.call([sys.executable, str(case.parent / "figures.py"), str(out), str(out / "figures")])
    return rc


def peak_at(deck: Path, window: float) -> float:
    """Filtered peak force magnitude [N] of a deck's run over ``window`` [s] (the barrier's total force)."""
    d = np.genfromtxt(deck / "run" / "force.csv", delimiter=",", names=True)
    F = np.column_stack([d["barrier_x"], d["barrier_y"], d["barrier_z"]])
    return float(summarize_series(d["time"], F, window)["peak"])


def impulse(deck: Path) -> float:
    """The barrier force's magnitude integrated over the run [N s] (trapezoids on force.csv)."""
    d = np.genfromtxt(deck / "run" / "force.csv", delimiter=",", names=True)
    F = np.linalg.norm(np.column_stack([d["barrier_x"], d["barrier_y"], d["barrier_z"]]), axis=1)
    return float(np.sum(0.5 * (F[1:] + F[:-1]) * np.diff(d["time"])))


def table(dirs: list[Path], windows: list[float]) -> str:
    rows, first = [], None
    head = (["folder", "points", "cell m", "c m/s", "peak MN (own window s)"] + [f"at {w:g} s" for w in windows]
            + ["Δ own", "impulse MN s", "behind the dam", "run-up 99 % m", "lost", "crossing", "segments' normal peaks MN"])
    for d in dirs:
        r = json.loads((d / "figures" / "results.json").read_text())
        at = [peak_at(d / "deck", w) for w in windows]
        if first is None:
            first = r["peak_force"]
        segs = "/".join(f"{s['peak_normal'] / 1e6:.2f}" for s in r["segments"] if s.get("peak_normal") is not None)
        rows.append([d.name, str(r["points"]), f"{r['grid']['cell']:g}", f"{r['wave_speed']:g}",
                     f"{r['peak_force'] / 1e6:.2f} ({r['filter_window']:.3g})"] + [f"{a / 1e6:.2f}" for a in at]
                    + [f"{100 * (r['peak_force'] / first - 1):+.1f} %", f"{impulse(d / 'deck') / 1e6:.2f}",
                       f"{100 * r['mass_behind_fraction']:.1f} %",
                       f"{r['runup_99']:.1f}", f"{100 * r['mass_lost_fraction']:.2f} %",
                       str(r["points_crossing_barrier"]), segs])
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    r = sub.add_parser("run")
    r.add_argument("case", type=Path)
    r.add_argument("base", type=Path)
    r.add_argument("out", type=Path)
    r.add_argument("stages", choices=["kratos", "convert,kratos"])
    r.add_argument("sets", nargs="+")
    t = sub.add_parser("table")
    t.add_argument("dirs", type=Path, nargs="+")
    t.add_argument("--windows", type=float, nargs="*", default=[])
    a = ap.parse_args(argv)
    if a.what == "run":
        return run(a.case.resolve(), a.base.resolve(), a.out.resolve(), a.stages, a.sets)
    print(table(a.dirs, a.windows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
