"""Figures and numbers of docs/validation.md, from the same runs as tests/test_validation.py.

    .venv/bin/python docs/figures/make_validation_figures.py

writes docs/figures/validation_ritter.png, validation_similarity.png and validation_energy.png and prints
the numbers of the tables (markdown) on stdout. About a minute on two cores.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "tests"))

import test_validation as tv  # noqa: E402  (the case builders of the tests)


def main():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = []

    def say(s=""):
        print(s, flush=True)
        lines.append(s)

    # --- (a) Ritter ------------------------------------------------------------------------------------
    res = [tv.ritter_case(dx, ppc) for dx, ppc in tv.RITTER_LEVELS]
    say("## Ritter dam break (t = 1 s, h0 = 1 m)")
    say("| dx [m] | particles/cell/axis | particles | steps | L1(h) | L1(u) | front [m] (exact 6.26) |")
    say("|---|---|---|---|---|---|---|")
    for r in res:
        say(f"| {r['dx']} | {r['ppc']} | {r['n']} | {r['steps']} | {r['e_h']:.4f} | {r['e_u']:.4f} | {r['front']:.2f} |")
    dx = [r["dx"] for r in res]
    say(f"observed order (least squares): h {tv.observed_order(dx, [r['e_h'] for r in res]):.2f}, "
        f"u {tv.observed_order(dx, [r['e_u'] for r in res]):.2f}")
    fixed = [tv.ritter_case(d, 2) for d in (0.4, 0.2, 0.1)]
    up = []
    for r in fixed:
        k = (r["x"] > -math.sqrt(tv.G) * r["T"] - 0.5) & (r["x"] <= 0.0)
        up.append(float(np.sum(np.abs(r["h"] - r["h_exact"])[k]) / np.sum(r["h_exact"][k])))
    say("fixed 2 particles/cell/axis: L1(h) whole profile " + ", ".join(f"{r['e_h']:.4f}" for r in fixed)
        + "; upstream fan x <= 0 only " + ", ".join(f"{e:.4f}" for e in up)
        + f" (order {tv.observed_order((0.4, 0.2, 0.1), up):.2f})")
    say()

    fig, ax = plt.subplots(1, 2, figsize=(11, 4), dpi=120)
    x = np.linspace(-5.0, 8.0, 1000)
    he, ue = tv.ritter_exact(x, 1.0, 1.0)
    ax[0].plot(x, he, "k-", lw=2, label="Ritter (exact)")
    ax[1].plot(x, np.where(he > 0, ue, np.nan), "k-", lw=2, label="Ritter (exact)")
    for r, c in zip(res, ("tab:blue", "tab:orange", "tab:green")):
        lab = f"dx = {r['dx']} m, {r['ppc']}×{r['ppc']} per cell"
        ax[0].plot(r["x"], r["h"], "-", color=c, lw=1, label=lab)
        wet = r["h"] > 1e-3
        ax[1].plot(r["x"][wet], r["u"][wet], "-", color=c, lw=1, label=lab)
    ax[0].set(xlabel="x [m]", ylabel="thickness h [m]", xlim=(-5, 8), title="Dam break on a dry bed, t = 1 s")
    ax[1].set(xlabel="x [m]", ylabel="velocity u [m/s]", xlim=(-5, 8), ylim=(-0.5, 6.8),
              title="centre line, nodal values (where h > 1 mm)")
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "validation_ritter.png")
    plt.close(fig)

    # --- (b) incline -------------------------------------------------------------------------------------
    v = tv.voellmy_case()
    say("## Inclined plane")
    say(f"Voellmy: terminal speed {v['v'][-1]:.6f} m/s against {v['vt']:.6f} m/s "
        f"({v['v'][-1] / v['vt'] - 1:+.2e}); max |V(t) − V_t tanh(a t/V_t)| / V_t = "
        f"{np.max(np.abs(v['v'] - v['v_exact'])) / v['vt']:.4f}")
    say()

    # --- (c) similarity solution -----------------------------------------------------------------------------
    say("## Savage–Hutter similarity solution (35°, δ = 25°, K = 1, L = 80 m, H = 4 m, t = 5 s)")
    say("| target particles | particles | dx [m] | steps | relative L2(h) | centre of mass / exact − 1 |")
    say("|---|---|---|---|---|---|")
    for n in (10000, 30000, 100000):
        r = tv.similarity_case(n)
        say(f"| {n} | {r['n']} | {r['dx']:.3f} | {r['steps']} | {r['err']:.4f} | {r['xc'] / r['xc_exact'] - 1:+.4f} |")
        if n == 30000:
            simi = r
    for flip in (0.0, 1.0):
        r = tv.similarity_case(30000, flip=flip)
        say(f"30 000 particles, flip = {flip}: L2 {r['err']:.4f}")
    r = tv.similarity_case(30000, order=1)
    say(f"30 000 particles, linear shape functions: L2 {r['err']:.4f}")
    say()

    ter, h, he = simi["terrain"], simi["h"], simi["h_exact"]
    c = math.cos(tv.SIMI["zeta"])
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5), dpi=120)
    X, Y = np.meshgrid(ter.x / c, ter.y)
    lev = np.linspace(0.25, 3.25, 7)
    cs = ax[0].contour(X, Y, h * c, levels=lev, colors="tab:blue", linewidths=1)
    ax[0].contour(X, Y, he * c, levels=lev, colors="k", linestyles="dashed", linewidths=1)
    ax[0].clabel(cs, fontsize=7)
    ax[0].set(xlabel="down-slope distance [m]", ylabel="y [m]", aspect="equal",
              title="slope-normal thickness at 5 s: DAMPM (blue), similarity (dashed)")
    j = int(np.argmin(np.abs(ter.y)))
    ax[1].plot(ter.x / c, he[j] * c, "k--", label="similarity solution")
    ax[1].plot(ter.x / c, h[j] * c, "tab:blue", lw=1, label=f"DAMPM, {simi['n']} particles")
    ax[1].set(xlabel="down-slope distance [m]", ylabel="h_n [m]", title="along the slope (y = 0)")
    ax[1].legend(fontsize=8)
    i = int(np.argmin(np.abs(ter.x / c - simi["xc_exact"])))
    ax[2].plot(ter.y, he[:, i] * c, "k--", label="similarity solution")
    ax[2].plot(ter.y, h[:, i] * c, "tab:blue", lw=1, label="DAMPM")
    ax[2].set(xlabel="y [m]", ylabel="h_n [m]", title="across the slope, through the centre")
    fig.tight_layout()
    fig.savefig(HERE / "validation_similarity.png")
    plt.close(fig)

    # --- (d), (e) ------------------------------------------------------------------------------------------------
    r = tv.cone_case()
    say("## Cone at the angle of repose (μ = 0.5, R = 20 m, H = 10 m, 200 steps)")
    say(f"max speed {r['vmax']:.3f} m/s, max displacement {r['dmax'] * 100:.1f} cm, mean {r['dmean'] * 1000:.2f} mm"
        f" after {r['time']:.1f} s")
    say()
    say("## Energy line (Coulomb, K = 0, block on an incline onto a flat)")
    say("| θ | atan μ | curvature | α (centre of mass) | point mass with the break-in-slope loss |")
    say("|---|---|---|---|---|")
    for th, mu in ((10.0, 5.0), (15.0, 8.0), (20.0, 10.0)):
        for curv in (False, True):
            e = tv.energy_line_case(th, mu, curvature=curv)
            say(f"| {th}° | {mu}° | {'on' if curv else 'off'} | {e['alpha']:.3f}° | {e['alpha_point_mass']:.3f}° |")
    say()

    # --- (f) sliding column -------------------------------------------------------------------------------------
    say("## Section 4.4.1 analogue (18° incline onto a frictionless flat, t = 4 s)")
    say("| curvature | dx [m] | particles/cell/axis | on the flat | v_rms [m/s] | sqrt(2 g Δz_cm) [m/s] | ratio |")
    say("|---|---|---|---|---|---|---|")
    runs = {}
    for curv, dx_, ppc in ((True, 0.5, 4), (True, 0.25, 2), (True, 0.25, 4), (True, 0.25, 8), (False, 0.25, 4)):
        s = tv.sliding_column_case(curvature=curv, dx=dx_, ppc=ppc)
        runs[(curv, dx_, ppc)] = s
        say(f"| {'on' if curv else 'off'} | {dx_} | {ppc} | {s['on_flat']:.3f} | {s['v_rms'][-1]:.3f} | "
            f"{s['v_energy'][-1]:.3f} | {s['ratio']:.4f} |")
    s = tv.sliding_column_case(flip=1.0)
    say(f"pure FLIP (flip = 1): ratio {s['ratio']:.4f}")
    say()

    fig, ax = plt.subplots(1, 2, figsize=(11, 4), dpi=120)
    for key, lab in (((True, 0.25, 4), "with curvature term"), ((False, 0.25, 4), "without")):
        s = runs[key]
        ax[0].plot(s["t"], s["v_rms"], label=f"v_rms, {lab}")
    s = runs[(True, 0.25, 4)]
    ax[0].plot(s["t"], s["v_energy"], "k--", label="sqrt(2 g Δz_cm) (no loss)")
    ax[0].set(xlabel="t [s]", ylabel="speed [m/s]", title="water column, 18° incline onto a frictionless flat")
    ax[0].legend(fontsize=8)
    ax[1].plot(v["t"], v["v"], "tab:blue", label="DAMPM (mean along-slope speed)")
    ax[1].plot(v["t"], v["v_exact"], "k--", label="V_t tanh(a t / V_t)")
    ax[1].set(xlabel="t [s]", ylabel="speed [m/s]", title="Voellmy layer on a 30° plane (μ = 0.2, ξ = 200 m/s²)")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "validation_energy.png")
    plt.close(fig)


if __name__ == "__main__":
    main()
