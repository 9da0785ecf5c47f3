"""Validation of the DAMPM solver against analytic solutions (docs/validation.md has the numbers).

(a) Ritter dam break on a dry, flat, frictionless bed: thickness and velocity profiles at t = 1 s, L1
    errors at three resolutions and their observed order.
(b) A uniform layer on an inclined plane: Coulomb travel ½ g (sin θ − μ cos θ) t², and the Voellmy
    terminal speed sqrt(ξ h_n (sin θ − μ cos θ)) with h_n the slope-normal thickness.
(c) The Savage–Hutter similarity solution of Hutter, Siegel, Savage & Nohguchi (1993): a parabolic cap
    on a 35° plane, δ = 25°, K = 1, L = 80 m, H = 4 m; relative L2 error of the thickness at t = 5 s.
(d) A conical pile whose flank slope equals the Coulomb μ stays at rest on a flat bed.
(e) Energy line: Coulomb friction without pressure, incline onto a flat; the travel angle of the centre
    of mass is atan μ.
(f) The reference paper's Section 4.4.1 analogue: a water column on an 18° incline onto a frictionless
    flat; the speed on the flat follows from energy conservation of the centre of mass.
(g) Mass and volume conservation over a run on curved terrain.
(c') The similarity solution at AvaFrame's comparison time, 20 s, and the part of its error that is the
     difference between the models (the reference's linearised friction).
(i) A point mass on a curved profile with centrifugal friction against its ODE; (j) the curvature at the
    flow's scale makes the runout insensitive to DTM roughness below it.
(k) The Mangeney dam break on an incline (AvaFrame's damBreak settings): thickness on the grid, front,
    robustness to the grid's phase.

The case builders (``ritter_case``, ``similarity_case``...) are plain functions so that
docs/figures/make_validation_figures.py draws the same runs. Terrains are analytic
(:meth:`Terrain.from_function`, nodes at pixel centres); particles are regular lattices.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from dampm_kratos.dampm.rheology import Physics
from dampm_kratos.dampm.solver import Solver
from dampm_kratos.io.terrain import Terrain
from dampm_kratos.kernels import mpm
from dampm_kratos.particles import sampling
from dampm_kratos.particles.particleset import ParticleSet

G = 9.81
RHO = 1000.0
FRICTIONLESS, COULOMB, VOELLMY = mpm.FRICTIONLESS, mpm.COULOMB, mpm.VOELLMY
#: the numerics a case file gets by default (config/run.py): quadratic B-splines, FLIP 0.95, the grid's
#: thickness for the pressure, columns split when longer than a cell
DEFAULTS = dict(order=2, flip=0.95, thickness=mpm.THICKNESS_GRID, split_length=1.0)


# --- helpers -------------------------------------------------------------------------------------------

def columns(pos, area, height, rho=RHO) -> ParticleSet:
    """Columns of vertical thickness ``height`` (m) on plan areas ``area`` (m²)."""
    pos = np.ascontiguousarray(pos, dtype=float)
    area = np.asarray(area, dtype=float) * np.ones(len(pos))
    height = np.asarray(height, dtype=float) * np.ones(len(pos))
    return ParticleSet("columns", {"position": pos, "area": area, "thickness": height, "volume": height * area,
                                   "mass": rho * height * area, "id": np.arange(len(pos))})


def lattice(x0, x1, y0, y1, spacing):
    """Cell centres of a square lattice over the box (positions, areas)."""
    nx = int(round((x1 - x0) / spacing))
    ny = int(round((y1 - y0) / spacing))
    X, Y = np.meshgrid(x0 + (np.arange(nx) + 0.5) * spacing, y0 + (np.arange(ny) + 0.5) * spacing)
    return np.column_stack([X.ravel(), Y.ravel()]), np.full(X.size, spacing * spacing)


def run_until(sol: Solver, T: float):
    """Advance to exactly ``T``; returns the last time-series row."""
    row = None
    while sol.time < T - 1e-12:
        row = sol.advance(limit=T - sol.time)
    return row


def nodal_fields(sol: Solver):
    """Thickness (vertical, m) and velocity (m/s) at every DTM node, from a fresh P2G of the particles.

    The thickness is ``Σ w V / (dx dy)``, the field the solver writes as its thickness output.
    """
    t, p = sol.terrain, sol.p
    grid = np.zeros((t.ny, t.nx, len(mpm.GRID_FIELDS)))
    mpm.p2g(p["position"], p["velocity"], p["mass"], p["volume"], p["area"], p["stress"], grid, gx0=t.x0, gy0=t.y0,
            dx=t.dx, dy=t.dy, order=sol.phys.order)
    acc = np.moveaxis(grid, -1, 0)
    m = acc[0]
    safe = np.where(m > 0, m, 1.0)
    return acc[5] / (t.dx * t.dy), np.where(m > 0, acc[1] / safe, 0.0), np.where(m > 0, acc[2] / safe, 0.0)


def observed_order(dx, err):
    """Least-squares slope of log(err) against log(dx)."""
    return float(np.polyfit(np.log(dx), np.log(err), 1)[0])


# --- (a) Ritter dam break ------------------------------------------------------------------------------

def ritter_exact(x, t, h0, g=G):
    """Ritter (1892): dam at x = 0, depth h0 upstream, dry bed downstream, no friction."""
    c0 = math.sqrt(g * h0)
    xi = np.asarray(x, float) / t
    fan = (xi >= -c0) & (xi <= 2 * c0)
    h = np.where(xi < -c0, h0, np.where(fan, (2 * c0 - xi) ** 2 / (9 * g), 0.0))
    u = np.where(fan, 2.0 / 3.0 * (xi + c0), 0.0)
    return h, u


#: (grid spacing [m], particles per cell and axis): the particle spacing shrinks faster than the grid,
#: which the dry front needs (see docs/validation.md)
RITTER_LEVELS = ((0.4, 2), (0.2, 3), (0.1, 4))


def ritter_case(dx, ppc, *, T=1.0, h0=1.0, order=2, flip=0.95):
    """Dam break of a reservoir ``x in [-L, 0]`` into a dry bed, in a strip wide enough that the lateral
    rarefactions (speed ≤ c0) do not reach the centre line by ``T``; the back of the reservoir is far
    enough that its rarefaction does not reach ``x = -c0 T`` either.

    Returns the centre-line node profiles, the exact ones and the errors: ``e_h`` = Σ|h − h_ex| / Σ h_ex
    and ``e_u`` = Σ h_ex |u − u_ex| / Σ h_ex |u_ex| (momentum-weighted, so that the dry tip where u is
    undefined does not dominate), both over the nodes ``x > −c0 T − 0.5 m``.
    """
    c0 = math.sqrt(G * h0)
    sp = dx / ppc
    L = sp * math.ceil((2 * c0 * T + 2.0) / sp)         # whole particle rows: the dam is at x = 0 exactly
    half_w = sp * math.ceil((c0 * T + 1.5) / sp)
    xmin, xmax = -L - 2.0, 2 * c0 * T + 3.0
    nx = int(round((xmax - xmin) / dx)) + 1
    ny = 2 * int(round((half_w + 2.0) / dx)) + 1
    ter = Terrain.from_function(lambda x, y: 0.0 * x, nx=nx, ny=ny, dx=dx, x0=-dx * round(-xmin / dx),
                                y0=-dx * (ny // 2))
    pos, area = lattice(-L, 0.0, -half_w, half_w, sp)
    sol = Solver(ter, columns(pos, area, h0), Physics(order=order, model=FRICTIONLESS, k_earth=1.0, flip=flip))
    run_until(sol, T)
    h, u, _ = nodal_fields(sol)
    j = int(np.argmin(np.abs(ter.y)))
    x = ter.x
    he, ue = ritter_exact(x, T, h0)
    sel = x > -c0 * T - 0.5
    e_h = float(np.sum(np.abs(h[j] - he)[sel]) / np.sum(he[sel]))
    e_u = float(np.sum((he * np.abs(u[j] - ue))[sel]) / np.sum((he * np.abs(ue))[sel]))
    wet = x[h[j] > 1e-3 * h0]
    return {"dx": dx, "ppc": ppc, "n": len(pos), "steps": sol.step_count, "x": x, "h": h[j], "u": u[j],
            "h_exact": he, "u_exact": ue, "e_h": e_h, "e_u": e_u, "front": float(wet.max()),
            "front_exact": 2 * c0 * T, "T": T, "h0": h0}


@pytest.mark.slow
def test_ritter_dam_break_converges():
    res = [ritter_case(dx, ppc) for dx, ppc in RITTER_LEVELS]
    dx = [r["dx"] for r in res]
    e_h = [r["e_h"] for r in res]
    e_u = [r["e_u"] for r in res]
    # measured: e_h 0.115, 0.077, 0.048 (order 0.63); e_u 0.185, 0.111, 0.059 (order 0.82)
    assert e_h[0] > e_h[1] > e_h[2] and e_u[0] > e_u[1] > e_u[2], (e_h, e_u)
    assert observed_order(dx, e_h) >= 0.5, e_h
    assert observed_order(dx, e_u) >= 0.5, e_u
    assert e_h[-1] < 0.06 and e_u[-1] < 0.08, (e_h, e_u)
    # the front moves towards 2 c0 t from behind
    fronts = [r["front"] for r in res]
    assert fronts[0] < fronts[1] < fronts[2] < res[0]["front_exact"]


def test_ritter_upstream_fan_first_order():
    """Where the columns stay dense (x ≤ 0, h ≥ 4/9 h0) the error falls at a fixed number of particles per
    cell (about first order); the thin part of the fan needs the particles refined faster (see above)."""
    errs = []
    for dx in (0.4, 0.2, 0.1):
        r = ritter_case(dx, 2)
        k = (r["x"] > -math.sqrt(G) * r["T"] - 0.5) & (r["x"] <= 0.0)
        errs.append(float(np.sum(np.abs(r["h"] - r["h_exact"])[k]) / np.sum(r["h_exact"][k])))
    # measured: 0.0409, 0.0214, 0.0136 (order 0.80)
    assert observed_order((0.4, 0.2, 0.1), errs) >= 0.7, errs
    assert errs[-1] < 0.02, errs


# --- (b) uniform layer on an inclined plane ------------------------------------------------------------

def incline_layer(theta, *, dx=2.0, length=30.0, width=24.0, h=1.0, run=200.0, **physics):
    """A uniform layer (vertical thickness ``h``) on the plane z = −x tan θ."""
    nx = int((run + length + 30.0) / dx)
    ny = int((width + 16.0) / dx)
    ter = Terrain.from_function(lambda x, y: -x * math.tan(theta), nx=nx, ny=ny, dx=dx)
    pos, area = lattice(10.0, 10.0 + length, 8.0, 8.0 + width, dx / 2)
    return Solver(ter, columns(pos, area, h), Physics(**physics))


def test_coulomb_incline_travel():
    th, mu, T = math.radians(30.0), 0.3, 5.0
    sol = incline_layer(th, dx=1.0, length=20.0, width=20.0, h=0.2, run=40.0, model=COULOMB, mu=mu,
                        k_earth=0.0, flip=1.0)
    x0 = sol.p["position"][:, 0].mean()
    run_until(sol, T)
    s = (sol.p["position"][:, 0].mean() - x0) / math.cos(th)
    s_exact = 0.5 * G * (math.sin(th) - mu * math.cos(th)) * T ** 2
    # measured: exact to round-off (1e-15): the resistance is applied to the 3D speed, the position with
    # the mean of the old and new grid velocities
    assert abs(s / s_exact - 1) < 0.01
    assert abs(s / s_exact - 1) < 1e-9


def voellmy_case(*, theta=math.radians(30.0), mu=0.2, xi=200.0, h=1.0, tau_count=6.0, k_earth=0.0):
    hn = h * math.cos(theta)
    drive = math.sin(theta) - mu * math.cos(theta)
    a, vt = G * drive, math.sqrt(xi * hn * drive)
    T = tau_count * vt / a
    run = (vt ** 2 / a) * math.log(math.cosh(a * T / vt)) * math.cos(theta)
    sol = incline_layer(theta, h=h, run=run, model=VOELLMY, mu=mu, xi=xi, k_earth=k_earth)
    c = math.cos(theta)
    m = sol.p["mass"]
    t, v = [0.0], [0.0]
    while sol.time < T - 1e-12:
        sol.advance(limit=T - sol.time)
        t.append(sol.time)
        v.append(float(m @ sol.p["velocity"][:, 0]) / m.sum() / c)    # along-slope speed
    t, v = np.array(t), np.array(v)
    return {"t": t, "v": v, "v_exact": vt * np.tanh(a * t / vt), "vt": vt, "sol": sol}


def test_voellmy_terminal_velocity():
    """K = 0: a uniform layer has no pressure gradient inside; with K > 0 its margins would spread and thin
    it, so its terminal speed would drift away from the one of the initial thickness. K = 0 isolates the
    basal law, which uses the slope-normal thickness h_n = h cos θ."""
    r = voellmy_case()
    vt = r["vt"]
    # measured: −1.8e-5 at t = 6 τ (tanh(6) = 1 − 1.2e-5); the layer moves as a rigid body
    assert abs(r["v"][-1] / vt - 1) < 0.01
    assert abs(r["v"][-1] / vt - 1) < 1e-4
    # and the approach V(t) = V_t tanh(a t / V_t): the implicit drag is first order in dt (measured 0.98 %)
    assert np.max(np.abs(r["v"] - r["v_exact"])) / vt < 0.015
    h = r["sol"].p["thickness"]
    assert np.ptp(h) < 1e-9


# --- (c) the Savage–Hutter similarity solution ---------------------------------------------------------

def similarity_solution(zeta, delta, L, H, K=1.0, g=G, t_end=5.0):
    """Hutter, Siegel, Savage & Nohguchi (1993): a parabolic cap sliding down a plane of inclination ζ with
    bed friction angle δ and earth pressure K (the same K along and across the slope).

    In slope coordinates (ξ down-slope from the centre ``x_c(t)``, η across), with slope-normal thickness

        h_n = H / (F Q) · (1 − ξ² / (F L)² − η² / (Q L)²),   u = u_c + ξ F'/F,   v = η Q'/Q,

    the SH equations (friction μ g cos ζ along the mean velocity, linearised in v/u_c across the slope)
    reduce to

        x_c'' = g (sin ζ − tan δ cos ζ) = a,   u_c = a t,
        F'' = 2 K g cos ζ H / (L² F² Q),
        Q'' = 2 K g cos ζ H / (L² F Q²) − g cos ζ tan δ · Q' / u_c,

    with F = Q = 1, F' = Q' = 0 at t = 0 (eq. 3.2 of the paper, in dimensional form). The singular last
    term is started from the series F = 1 + ½ B t², Q = 1 + ½ B E t² (B = 2 K g cos ζ H / L²,
    E = a / (g sin ζ)).

    Returns ``(sol, a)``: the dense ODE solution of ``[F, F', Q, Q']`` and the centre's acceleration.
    """
    from scipy.integrate import solve_ivp
    A = g * math.sin(zeta)
    C = g * math.cos(zeta) * math.tan(delta)
    a = A - C
    B = 2.0 * K * g * math.cos(zeta) * H / L ** 2

    def rhs(t, y):
        F, Fp, Q, Qp = y
        return [Fp, B / (F * F * Q), Qp, B / (F * Q * Q) - (C * Qp / (a * t) if C else 0.0)]

    t1 = 1e-3
    E = a / A
    y1 = [1 + 0.5 * B * t1 ** 2, B * t1, 1 + 0.5 * B * E * t1 ** 2, B * E * t1]
    sol = solve_ivp(rhs, (t1, max(t_end, 2 * t1)), y1, rtol=1e-11, atol=1e-13, dense_output=True)
    return sol, a


def similarity_thickness(x, y, t, *, zeta, delta, L, H, K=1.0):
    """Vertical thickness of the similarity solution on the plane z = −x tan ζ (cap centre at x = 0 at t = 0).

    The slope-normal thickness at slope coordinate s = x / cos ζ maps to the vertical thickness
    h = h_n / cos ζ of the horizontal projection the solver uses (the same thin-layer body).
    """
    sol, a = similarity_solution(zeta, delta, L, H, K, t_end=t)
    F, _, Q, _ = sol.sol(t)
    c = math.cos(zeta)
    s = np.asarray(x) / c - 0.5 * a * t * t
    hn = H / (F * Q) * np.clip(1 - (s / (F * L)) ** 2 - (np.asarray(y) / (Q * L)) ** 2, 0.0, None)
    return hn / c


SIMI = {"zeta": math.radians(35.0), "delta": math.radians(25.0), "L": 80.0, "H": 4.0}


def similarity_case(n=30000, T=5.0, *, order=2, ppc=2, flip=0.95, **numerics):
    """The cap on the 35° plane: the package's lattice sampler over the ellipse (the circle of radius L
    on the slope, seen from above), ``ppc`` particles per cell and axis, thickness exact at the particles."""
    import shapely
    zeta, delta, L, H = SIMI["zeta"], SIMI["delta"], SIMI["L"], SIMI["H"]
    c = math.cos(zeta)
    a = G * (math.sin(zeta) - math.tan(delta) * c)
    spacing = math.sqrt(math.pi * L * L * c / n)
    dx = ppc * spacing
    ode, _ = similarity_solution(zeta, delta, L, H, t_end=T)
    F_T, _, Q_T, _ = ode.sol(T)
    xmin, xmax = -1.25 * L * c, ((F_T + 0.3) * L + 0.5 * a * T * T + 10.0) * c
    half = (Q_T + 0.25) * L          # the cap spreads across the slope (Q = 1.38 at 20 s): no outflow
    ter = Terrain.from_function(lambda x, y: -x * math.tan(zeta), nx=int((xmax - xmin) / dx) + 1,
                                ny=int(2 * half / dx) + 1, dx=dx, x0=xmin, y0=-half)
    th = np.linspace(0.0, 2 * np.pi, 1441)[:-1]
    poly = shapely.Polygon(np.column_stack([L * c * np.cos(th), L * np.sin(th)]))
    s = sampling.lattice(poly, spacing)
    x, y = s.position[:, 0], s.position[:, 1]
    hv = H * np.clip(1 - (x / c / L) ** 2 - (y / L) ** 2, 0.0, None) / c
    sol = Solver(ter, columns(s.position, s.area, hv),
                 Physics(**{**DEFAULTS, "order": order, "flip": flip, **numerics}, model=COULOMB, mu=math.tan(delta),
                         k_earth=1.0))
    run_until(sol, T)
    h, _, _ = nodal_fields(sol)
    X, Y = np.meshgrid(ter.x, ter.y)
    he = similarity_thickness(X, Y, T, **SIMI)
    err = float(np.sqrt(np.sum((h - he) ** 2) / np.sum(he ** 2)))
    m = sol.p["mass"]
    xc = float(m @ sol.p["position"][:, 0]) / m.sum() / c
    return {"n": len(s.area), "dx": dx, "steps": sol.step_count, "err": err, "terrain": ter, "h": h, "h_exact": he,
            "xc": xc, "xc_exact": 0.5 * a * T * T, "T": T}


def test_similarity_solution_ode():
    """The ODE integration: frictionless and K = 1 the cap stays circular and ½F'² + B/(2F²) is conserved
    (the x equation with Q = F is F'' = B/F³); the semi-axes' early growth follows the series."""
    zeta, L, H = SIMI["zeta"], SIMI["L"], SIMI["H"]
    B = 2 * G * math.cos(zeta) * H / L ** 2
    sol, _ = similarity_solution(zeta, 0.0, L, H, t_end=20.0)
    F, Fp, Q, Qp = sol.sol(np.linspace(0.01, 20.0, 50))
    assert np.allclose(F, Q, rtol=1e-9)
    e = 0.5 * Fp ** 2 + 0.5 * B / F ** 2
    assert np.allclose(e, 0.5 * B, rtol=1e-8)
    sol, a = similarity_solution(zeta, SIMI["delta"], L, H, t_end=0.2)
    t = 0.1
    F, _, Q, _ = sol.sol(t)
    assert abs(F - (1 + 0.5 * B * t * t)) < 1e-6
    assert abs(Q - (1 + 0.5 * B * a / (G * math.sin(zeta)) * t * t)) < 1e-6
    assert Q < F    # lateral spreading is braked by the friction across the mean motion


def test_similarity_solution():
    r = similarity_case()
    # measured: relative L2 error 0.0066 with 30372 particles (dx = 1.48 m, 4 per cell); the centre of
    # mass 23.571 m down the slope against 23.495 m (+0.3 %)
    assert r["err"] <= 0.01, r["err"]
    assert abs(r["xc"] / r["xc_exact"] - 1) < 0.01


class ReferenceFriction:
    """The similarity solution's own basal law in place of the solver's, to separate the numerical error
    from the difference of the models: Hutter et al. linearise the friction across the mean motion,
    ``μ g cos ζ`` along x and ``μ g cos ζ v / u_c`` across (u_c = a t the centre's speed), where
    Savage–Hutter (and this solver, and AvaFrame) apply ``μ g cos ζ`` along the local velocity, whose
    along-slope part ``u = u_c + ξ F'/F`` differs from u_c by ±20–40 % at the rear and the front. Used only
    by the test below (a vectorised nodal update: the frictionless update, then this law explicitly)."""

    def __init__(self, zeta, delta, g=G):
        self.zeta, self.mu, self.g = zeta, math.tan(delta), g
        self.a = g * (math.sin(zeta) - math.tan(delta) * math.cos(zeta))
        self.t = 0.0
        self.update = mpm.grid_update

    def __call__(self, grid, slope, hessian, nodes, *, dt, model, **kw):
        self.update(grid, slope, hessian, nodes, dt=dt, model=FRICTIONLESS, **kw)
        wet = grid[..., 0] > 0
        c = math.cos(self.zeta)
        self.t += dt
        ux, uy = nodes[..., 0], nodes[..., 1]
        vx0, vy0 = ux - nodes[..., 2], uy - nodes[..., 3]
        nux = np.where(wet, ux - dt * self.mu * self.g * c * c, 0.0)
        nuy = np.where(wet, uy - dt * self.mu * self.g * c * uy / (self.a * self.t), 0.0)
        nodes[..., 0], nodes[..., 1] = nux, nuy
        nodes[..., 2], nodes[..., 3] = np.where(wet, nux - vx0, 0.0), np.where(wet, nuy - vy0, 0.0)


def test_similarity_solution_at_20s(monkeypatch):
    """AvaFrame's comparison time, 20 s (the cap 376 m down the slope, F = 2.33, Q = 1.38), 3·10⁴ columns.
    With the solver's friction (along the local velocity): relative L2 0.031 (AvaFrame 0.028), the same at
    10⁵ columns (0.031): the difference of the models, not a numerical error. With the similarity
    solution's own linearised friction the same run gives 0.0071 (0.0063 at 10⁵): the numerical error,
    within the issue's 0.01 since the quadratic P2G spreads each column's volume over its extent (0.016
    with point deposition). The issue's 0.01 for the solver's own law is not met (docs/validation.md)."""
    r = similarity_case(T=20.0)
    assert r["err"] <= 0.033, r["err"]
    assert abs(r["xc"] / r["xc_exact"] - 1) < 0.005
    monkeypatch.setattr(mpm, "grid_update", ReferenceFriction(SIMI["zeta"], SIMI["delta"]))
    r = similarity_case(T=20.0)
    assert r["err"] <= 0.01, r["err"]
    assert abs(r["xc"] / r["xc_exact"] - 1) < 1e-6


# --- (d) conical pile at rest ----------------------------------------------------------------------------

def cone_case(mu=0.5, slope_ratio=1.0, *, R=20.0, dx=1.0, steps=200, order=2):
    """A cone h = H (1 − r/R) with flank slope H/R = slope_ratio · μ on a flat bed, K = 1, Coulomb μ."""
    import shapely
    n = int(2 * (R + 15) / dx) + 1
    ter = Terrain.from_function(lambda x, y: 0.0 * x, nx=n, ny=n, dx=dx, x0=-(n // 2) * dx, y0=-(n // 2) * dx)
    s = sampling.lattice(shapely.Point(0.0, 0.0).buffer(R, 256), dx / 2)
    r = np.hypot(s.position[:, 0], s.position[:, 1])
    H = slope_ratio * mu * R
    P = columns(s.position, s.area, H * np.clip(1 - r / R, 0.0, None))
    pos0 = P["position"].copy()
    sol = Solver(ter, P, Physics(order=order, model=COULOMB, mu=mu, k_earth=1.0))
    vmax = 0.0
    for _ in range(steps):
        vmax = max(vmax, sol.advance()["max_speed"])
    d = np.hypot(*(sol.p["position"][np.argsort(sol.p["id"])] - pos0[np.argsort(P["id"])]).T)
    return {"vmax": vmax, "dmax": float(d.max()), "dmean": float(d.mean()), "H": H, "R": R, "time": sol.time}


def test_cone_at_angle_of_repose_stays():
    """The pressure gradient K g |∇h| equals μ g on the flanks: no motion in the continuum. The discrete
    force at the toe (a few cm thick) slightly exceeds it, so the outermost columns creep by centimetres."""
    r = cone_case()
    # measured over 200 steps (8.2 s): max speed 0.060 m/s (0.6 % of sqrt(g H)), max displacement 3.2 cm
    # (toe particles, h ≈ 5 cm), mean displacement 1.4 mm
    assert r["vmax"] < 0.01 * math.sqrt(G * r["H"])
    assert r["dmax"] < 2.5e-3 * r["R"]
    assert r["dmean"] < 1e-4 * r["R"]
    # control: a steeper cone slumps
    steep = cone_case(slope_ratio=1.5, steps=100)
    assert steep["dmean"] > 50 * r["dmean"]


# --- (e) energy line ----------------------------------------------------------------------------------------

def energy_line_case(theta_deg=15.0, mu_deg=8.0, *, dx=1.0, curvature=False, t_max=200.0):
    """A 10 m x 10 m x 0.5 m block, K = 0 (no pressure), released on the incline z = (60 − x) tan θ for
    x < 60 that turns into the flat z = 0; runs until nothing moves. Returns the travel angle of the centre
    of mass (basal elevation) and the point-mass prediction with the loss at the break in slope."""
    import shapely
    th, mu = math.radians(theta_deg), math.tan(math.radians(mu_deg))
    xk = 60.0

    def Z(x, y):
        return np.maximum(xk - x, 0.0) * math.tan(th)

    d_i = xk - 25.0
    # a point mass keeps its horizontal speed across the break (the normal component is lost) when the
    # curvature term is off: u² = V² cos²θ, so the flat run is cos²θ d_i (tanθ − μ)/μ
    d_f = math.cos(th) ** 2 * d_i * (math.tan(th) - mu) / mu
    ter = Terrain.from_function(Z, nx=int((xk + 1.3 * d_f + 30.0) / dx), ny=int(30.0 / dx), dx=dx)
    s = sampling.lattice(shapely.box(20.0, 10.0, 30.0, 20.0), dx / 2)
    sol = Solver(ter, columns(s.position, s.area, 0.5),
                 Physics(order=2, model=COULOMB, mu=mu, k_earth=0.0, curvature_friction=curvature))
    m = sol.p["mass"]

    def centre():
        p = sol.p["position"]
        return float(m @ p[:, 0]) / m.sum(), float(m @ Z(p[:, 0], p[:, 1])) / m.sum()

    x0, z0 = centre()
    while sol.time < t_max:
        if sol.advance()["max_speed"] < 1e-6:
            break
    x1, z1 = centre()
    return {"alpha": math.degrees(math.atan((z0 - z1) / (x1 - x0))), "alpha_energy_line": mu_deg,
            "alpha_point_mass": math.degrees(math.atan(math.tan(th) / (1 + d_f / d_i))), "time": sol.time,
            "travel": x1 - x0, "stopped": sol.time < t_max}


def test_energy_line_travel_angle():
    r = energy_line_case()
    assert r["stopped"]
    # measured: 7.994° against atan μ = 8°. The speed-preserving reprojection keeps the surface-tangent
    # speed through the break in slope, so the block follows the energy line (a scheme that kept only the
    # horizontal velocity would stop at the point-mass value with the loss, 8.260°)
    assert abs(r["alpha"] - r["alpha_energy_line"]) < 0.1, r["alpha"]


# --- (f) the paper's Section 4.4.1 analogue -----------------------------------------------------------------

def sliding_column_case(*, curvature=True, dx=0.25, ppc=4, T=4.0, h0=2.0, flip=0.95):
    """A 4 m x 5 m x 2 m water column (frictionless, K = 1) at rest on the 18° incline
    z = (24 − x) tan 18° (x < 24), which turns into a frictionless flat z = 0.

    Energy of the columns: kinetic ½ m (u² + (∇Z·u)²) and potential m g (Z + ½ h cos²θ) (the centre of a
    slope-normal slab of vertical thickness h lies ½ h cos²θ above the bed; its pressure energy is the
    same ½ K ρ g cos²θ h² per plan area). Returns the rms speed sqrt(2 KE / M) at T against
    sqrt(2 g Δz_cm), the speed the drop of the centre of mass gives without losses.
    """
    th = math.radians(18.0)
    tt = math.tan(th)
    xk = 24.0

    def Z(x, y):
        return np.maximum(xk - x, 0.0) * tt

    ter = Terrain.from_function(Z, nx=int(round(80.0 / dx)) + 1, ny=int(round(90.0 / dx)) + 1, dx=dx)
    pos, area = lattice(17.5, 21.5, 42.5, 47.5, dx / ppc)
    sol = Solver(ter, columns(pos, area, h0),
                 Physics(order=2, model=FRICTIONLESS, k_earth=1.0, flip=flip, curvature_acceleration=curvature))
    m = sol.p["mass"]
    M = m.sum()

    def state():
        p = sol.p["position"]
        v = sol.p["velocity"]
        s = np.where(p[:, 0] < xk, -tt, 0.0)
        ke = 0.5 * float(m @ (v[:, 0] ** 2 + v[:, 1] ** 2 + (s * v[:, 0]) ** 2))
        zc = float(m @ (Z(p[:, 0], p[:, 1]) + 0.5 * sol.p["thickness"] / (1 + s * s))) / M
        return ke, zc

    _, zc0 = state()
    hist = []
    while sol.time < T - 1e-12:
        sol.advance(limit=T - sol.time)
        ke, zc = state()
        hist.append((sol.time, math.sqrt(2 * ke / M), math.sqrt(2 * G * max(zc0 - zc, 0.0))))
    on_flat = float(m @ (sol.p["position"][:, 0] > xk + 1.0)) / M
    hist = np.array(hist)
    return {"t": hist[:, 0], "v_rms": hist[:, 1], "v_energy": hist[:, 2], "on_flat": on_flat,
            "outflow": sol.outflow_mass, "ratio": hist[-1, 1] / hist[-1, 2], "v_cm_drop": math.sqrt(2 * G * zc0)}


def test_sliding_column_energy():
    r = sliding_column_case()
    assert r["outflow"] == 0.0 and r["on_flat"] > 0.9
    # measured at 4 s (93 % of the mass on the flat): −1.3 % against the energy-conservation speed; the paper
    # reports about 6.8 m/s for its geometry
    assert abs(r["ratio"] - 1) < 0.02, r["ratio"]


@pytest.mark.slow
def test_sliding_column_without_curvature():
    """The speed through the break in slope comes from the curvature in the acceleration (the velocity
    follows the surface, keeping its speed): without it the horizontal velocity passes the break unchanged
    and the slope-normal part of the speed is lost (a fraction sin²18° of the kinetic energy at most)."""
    r0 = sliding_column_case(curvature=False)
    r1 = sliding_column_case(curvature=True)
    assert abs(r1["ratio"] - 1) < 0.02, r1["ratio"]
    assert r0["ratio"] < 0.97 and r0["ratio"] > math.cos(math.radians(18.0)) - 0.02, r0["ratio"]


# --- (g) conservation ---------------------------------------------------------------------------------------

def test_mass_and_volume_conservation():
    """A Voellmy cap sliding over a Gaussian bump with curvature: Σ m is constant and Σ h A = Σ V =
    Σ (nodal thickness) dx dy to round-off, step after step (no outflow)."""
    import shapely

    def Z(x, y):
        return -0.4 * x + 8.0 * np.exp(-((x - 60.0) ** 2 + (y - 30.0) ** 2) / 200.0)

    ter = Terrain.from_function(Z, nx=120, ny=60, dx=1.0)
    s = sampling.lattice(shapely.Point(25.0, 30.0).buffer(8.0, 128), 0.5)
    r2 = (s.position[:, 0] - 25.0) ** 2 + (s.position[:, 1] - 30.0) ** 2
    P = columns(s.position, s.area, 2.0 * np.clip(1 - r2 / 64.0, 0.0, None) + 0.05)
    mass0 = float(np.sum(P["mass"]))
    vol0 = float(np.sum(P["volume"]))
    sol = Solver(ter, P, Physics(order=2, model=VOELLMY, mu=0.15, xi=500.0, k_earth=1.0, curvature_friction=True))
    for _ in range(150):
        row = sol.advance()
        p = sol.p
        assert row["outflow"] == 0.0
        assert abs(row["mass"] - mass0) <= 1e-12 * mass0
        assert abs(float(np.sum(p["thickness"] * p["area"])) - vol0) <= 1e-12 * vol0
    h, _, _ = nodal_fields(sol)
    assert abs(float(h.sum()) * ter.dx * ter.dy - vol0) <= 1e-12 * vol0
    assert sol.p["position"][:, 0].mean() > 35.0   # it did move over the bump


# --- (i) curvature: a point mass on a curved path with centrifugal friction ------------------------------

#: the curved profile: a parabola of constant Z'' = tan θ0 / L from 35° at x = 0 to level at x = L, then flat
CURVE = {"theta0": math.radians(35.0), "L": 300.0}


def curve_profile(x, *, theta0=CURVE["theta0"], L=CURVE["L"]):
    """Z, Z', Z'' of the profile (m, -, 1/m)."""
    x = np.asarray(x, dtype=float)
    t = math.tan(theta0)
    on = x < L
    Z = np.where(on, (L - x) ** 2 * t / (2 * L), 0.0)
    Zp = np.where(on, -(L - x) * t / L, 0.0)
    Zpp = np.where(on, t / L, 0.0)
    return Z, Zp, Zpp


def point_mass_runout(x0, mu, *, centrifugal=True, g=G, **profile):
    """A point mass released at rest at ``x0`` on the profile, Coulomb friction μ N with the normal force
    per unit mass N = g cos θ + κ_s V² (κ_s = Z'' / (1 + Z'²)^{3/2}, the path's curvature): integrates

        dx/dt = V cos θ,   dV/dt = g sin θ − μ (g cos θ + κ_s V²)   (sin θ > 0 downhill)

    until V = 0. Returns the horizontal runout x_stop − x0 [m] and the time [s]."""
    from scipy.integrate import solve_ivp

    def rhs(t, y):
        x, V = y
        _, zp, zpp = curve_profile(x, **profile)
        q = math.sqrt(1 + zp * zp)
        ks = zpp / q ** 3 if centrifugal else 0.0
        return [V / q, g * (-zp) / q - mu * (max(g / q + ks * V * V, 0.0))]

    def stop(t, y):
        return y[1] if t > 0.1 else 1.0
    stop.terminal, stop.direction = True, -1
    sol = solve_ivp(rhs, (0.0, 500.0), [x0, 0.0], events=stop, rtol=1e-10, atol=1e-10, max_step=0.05)
    return float(sol.y[0, -1] - x0), float(sol.t[-1])


def curved_path_case(mu=0.3, *, curvature_friction=True, curvature_scale=20.0, rough=0.0, wavelength=3.0,
                     dx=1.0, x0=20.0, size=6.0):
    """A 6 m x 6 m x 0.5 m block (K = 0: no pressure, a point mass per column) released at rest at x0 on the
    curved profile, run until it stops; ``rough`` adds a ripple of amplitude ``rough`` [m] and wavelength
    ``wavelength`` [m] (below the flow's scale) to the DTM. Returns the runout of the centre of mass."""
    import shapely
    L = CURVE["L"]

    def Z(x, y):
        return curve_profile(x)[0] + rough * np.sin(2 * np.pi * x / wavelength)

    ter = Terrain.from_function(Z, nx=int((L + 150.0) / dx), ny=int(24.0 / dx), dx=dx)
    s = sampling.lattice(shapely.box(x0 - size / 2, 12.0 - size / 2, x0 + size / 2, 12.0 + size / 2), dx / 2)
    sol = Solver(ter, columns(s.position, s.area, 0.5),
                 Physics(order=2, model=COULOMB, mu=mu, k_earth=0.0, curvature_friction=curvature_friction,
                         curvature_scale=curvature_scale))
    m = sol.p["mass"]
    xc0 = float(m @ sol.p["position"][:, 0]) / m.sum()
    while sol.time < 200.0:
        if sol.advance()["max_speed"] < 1e-6:
            break
    xc = float(m @ sol.p["position"][:, 0]) / m.sum()
    return {"runout": xc - xc0, "x0": xc0, "time": sol.time, "stopped": sol.time < 200.0}


def test_curved_path_point_mass_runout():
    """Coulomb μ = 0.3 on the parabola (35° easing to level over 300 m, then flat): the block's runout is
    the point mass's with the centrifugal normal force κ_s V² (ODE), within 2 %; without the friction term
    it is the ODE's without it (the energy line). Measured: 287.28 m vs 285.97 m (+0.46 %); 305.35 m vs
    304.98 m (+0.12 %)."""
    with_c, _ = point_mass_runout(20.0, 0.3, centrifugal=True)
    without, _ = point_mass_runout(20.0, 0.3, centrifugal=False)
    assert without / with_c - 1 > 0.05          # the centrifugal friction matters here
    r = curved_path_case(0.3)
    assert r["stopped"] and abs(r["runout"] / with_c - 1) < 0.02, (r["runout"], with_c)
    r = curved_path_case(0.3, curvature_friction=False)
    assert r["stopped"] and abs(r["runout"] / without - 1) < 0.02, (r["runout"], without)


def test_curvature_insensitive_to_roughness_below_the_flow_scale():
    """A 10 cm ripple of 3 m wavelength on the DTM (1 m cells): its central-difference curvature is
    ±0.44 1/m, so κ = uᵀHu reaches hundreds of m/s² and, clipped at max(g + κ, 0), adds friction that
    depends on the roughness — the raw-DTM curvature shortens the runout by 12.6 %. Taken over
    solver.curvature_scale = 20 m the runout moves by 0.2 % (measured 286.63 m vs 287.28 m)."""
    smooth = curved_path_case(0.3)["runout"]
    rough = curved_path_case(0.3, rough=0.1)["runout"]
    assert abs(rough / smooth - 1) < 0.01, (rough, smooth)
    raw = curved_path_case(0.3, rough=0.1, curvature_scale=0.0)["runout"]
    assert raw / smooth - 1 < -0.08, (raw, smooth)       # what the raw DTM's curvature did
    # without the curvature friction the ripple changes nothing either (the energy line)
    flat = curved_path_case(0.3, rough=0.1, curvature_friction=False)["runout"]
    assert abs(flat / curved_path_case(0.3, curvature_friction=False)["runout"] - 1) < 0.01



# --- (k) the Mangeney dam break on an incline -------------------------------------------------------------

#: AvaFrame's damBreak test (ana1Tests/damBreak.py, data/avaDamBreak): a 1 m (slope-normal) reservoir
#: x in [-120, 0] m, y in [-80, 80] m on a 22° plane, bed friction 21°, compared at 15 s
DAM = {"phi": math.radians(22.0), "delta": math.radians(21.0), "h0": 1.0, "xb": 120.0, "w": 80.0, "T": 15.0}


def dam_break_exact(s, t, *, phi=DAM["phi"], delta=DAM["delta"], h0=DAM["h0"], g=G):
    """Mangeney et al. (2000) / Faccanoni & Mangeney (2012): slope-normal thickness at the slope coordinate
    ``s`` (dam at 0) of a dam break on a plane of angle φ with Coulomb friction δ < φ:
    h0 for s ≤ (m t/2 − c) t, (2c − s/t + m t/2)² / (9 g cos φ) up to s = (2c + m t/2) t, 0 beyond;
    c = sqrt(g cos φ h0), m = g cos φ (tan φ − tan δ). The rarefaction from the reservoir's back is not in
    it (the comparison starts ahead of it, as AvaFrame's)."""
    gz = g * math.cos(phi)
    m0 = gz * (math.tan(phi) - math.tan(delta))
    c = math.sqrt(gz * h0)
    s = np.asarray(s, dtype=float)
    c1, c2 = (m0 * t / 2 - c) * t, (2 * c + m0 * t / 2) * t
    return np.where(s <= c1, h0, np.where(s <= c2, (2 * c - s / t + m0 * t / 2) ** 2 / (9 * gz), 0.0))


def dam_front_exact(threshold, t=DAM["T"], *, phi=DAM["phi"], delta=DAM["delta"], h0=DAM["h0"], g=G):
    """Slope coordinate where the exact thickness falls to ``threshold`` [m]."""
    gz = g * math.cos(phi)
    m0 = gz * (math.tan(phi) - math.tan(delta))
    return (2 * math.sqrt(gz * h0) + m0 * t / 2) * t - 3 * t * math.sqrt(gz * threshold)


def dam_break_case(n=30000, *, ppc=2, cell_factor=1.0, shift=0.0, band=30.0, threshold=0.01, **numerics):
    """The dam break with ``n`` columns (a lattice, ``ppc`` per cell and axis), the grid spacing times
    ``cell_factor`` and its nodes shifted by ``shift`` cells. The error is the relative L2 norm of the
    slope-normal thickness on the grid nodes of the band |y| ≤ 30 m (where the lateral rarefactions from
    the reservoir's sides, c t = 45 m inwards from |y| = 80 m, have not arrived) from AvaFrame's start of
    the comparison, x ≥ −45 m (ahead of the back rarefaction) to the end of the domain; the front is the
    farthest band node with h_n ≥ ``threshold`` against the exact position of that thickness."""
    phi, c = DAM["phi"], math.cos(DAM["phi"])
    xb, w, T = DAM["xb"], DAM["w"], DAM["T"]
    sp = math.sqrt(xb * 2 * w / n)
    dx = ppc * sp * cell_factor
    xmin, xmax = -xb - 10.0, 240.0
    ter = Terrain.from_function(lambda x, y: -x * math.tan(phi), nx=int((xmax - xmin) / dx) + 1,
                                ny=int((2 * w + 20) / dx) + 1, dx=dx, x0=xmin + shift * dx, y0=-w - 10.0 + shift * dx)
    pos, area = lattice(-xb, 0.0, -w, w, sp)
    sol = Solver(ter, columns(pos, area, DAM["h0"] / c),
                 Physics(**{**DEFAULTS, **numerics}, model=COULOMB, mu=math.tan(DAM["delta"]), k_earth=1.0))
    run_until(sol, T)
    h, _, _ = nodal_fields(sol)
    hn = h * c
    X, Y = np.meshgrid(ter.x, ter.y)
    he = dam_break_exact(X / c, T)
    sel = (np.abs(Y) <= band) & (X >= -45.0)
    err = float(np.sqrt(np.sum((hn - he)[sel] ** 2) / np.sum(he[sel] ** 2)))
    rows = np.abs(ter.y) <= band
    wet = (hn[rows] >= threshold).any(0)
    front = float(ter.x[wet].max()) / c
    return {"n": len(pos), "n_end": len(sol.p), "dx": dx, "steps": sol.step_count, "err": err, "front": front,
            "front_exact": dam_front_exact(threshold), "x": ter.x, "h": hn[np.argmin(np.abs(ter.y))],
            "h_exact": he[np.argmin(np.abs(ter.y))], "mass": float(sol.p["mass"].sum()) + sol.outflow_mass,
            "mass0": float(RHO * DAM["h0"] / c * xb * 2 * w)}


def test_dam_break_on_an_incline():
    """3·10⁴ columns at AvaFrame's comparison time (15 s): hL2 ≤ 0.035 on the grid (AvaFrame 0.072), the
    1 cm front within 3 % of the exact one; mass (in the domain + through the lateral edges) conserved to
    round-off through the splits. Measured: hL2 0.0177, front 96.2 m against 97.5 m (−1.4 %), 30 000 columns
    split into 44 686."""
    r = dam_break_case()
    assert r["err"] <= 0.035, r["err"]
    assert abs(r["front"] / r["front_exact"] - 1) <= 0.03, (r["front"], r["front_exact"])
    assert r["n_end"] > r["n"]          # the fan's columns were split
    assert abs(r["mass"] / r["mass0"] - 1) < 1e-12


def test_dam_break_robust_to_the_grid_phase():
    """A 1 % larger cell (and, separately, the nodes shifted by a third of a cell) changes the error by at
    most 10 % of itself (before the columns were split: 0.056 -> 0.070 for a 0.4 % change)."""
    base = dam_break_case()["err"]
    for kw in ({"cell_factor": 1.01}, {"shift": 1.0 / 3.0}):
        e = dam_break_case(**kw)["err"]
        assert abs(e / base - 1) <= 0.10, (kw, e, base)
