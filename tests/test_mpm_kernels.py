"""The compiled DAMPM kernels (numba) agree with their numpy references to round-off, on random states.

Covers :func:`dampm_kratos.kernels.mpm.p2g`, :func:`~dampm_kratos.kernels.mpm.grid_update` (every rheology,
with and without the curvature term and the summed column areas, dry and empty nodes) and
:func:`~dampm_kratos.kernels.mpm.g2p` (constant and Savage–Hutter active/passive earth pressure), for the
linear (order 1) and quadratic B-spline (order 2) bases, on a local box offset inside a global terrain
grid; :func:`~dampm_kratos.kernels.mpm.g2p_accounted` (G2P fused with the outflow and strip tests and the
step's reductions) against the reference G2P followed by ``accounting_reference``. Also: the identities
the transfers must keep (partition of unity, internal forces summing to zero), :func:`stress_reference`
against the stress G2P writes, and the implicit resistance solving its own equation.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from dampm_kratos.dampm.rheology import savage_hutter_k
from dampm_kratos.kernels import basal, mpm
from dampm_kratos.kernels.layout import GRID_STRIDE


SEEDS = [0, 1, 2]
ORDERS = [1, 2]
MODELS = [mpm.FRICTIONLESS, mpm.COULOMB, mpm.VOELLMY, mpm.BINGHAM, mpm.HERSCHEL_BULKLEY]
RTOL = 1e-12   # the compiled kernels use fastmath: sums are reassociated


def close(a, b, rtol=RTOL):
    """Equal to ``rtol`` of the array's scale (zeros stay comparable)."""
    a, b = np.asarray(a), np.asarray(b)
    scale = max(float(np.max(np.abs(b))), 1e-300)
    return float(np.max(np.abs(a - b))) <= rtol * scale


# --- random states ---------------------------------------------------------------------------------------

class State:
    """A global terrain grid, a local box inside it and particles whose stencils lie in the box."""

    def __init__(self, seed, order, n=400):
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.order = order
        self.NY, self.NX = 30, 40
        self.j0, self.i0 = int(rng.integers(0, 8)), int(rng.integers(0, 10))
        self.ny, self.nx = int(rng.integers(8, 30 - self.j0)), int(rng.integers(8, 40 - self.i0))
        self.dx, self.dy = rng.uniform(0.5, 3.0), rng.uniform(0.5, 3.0)
        self.gx0, self.gy0 = rng.uniform(-1e3, 1e3), rng.uniform(-1e3, 1e3)
        shape = (self.NY, self.NX)
        self.slope = rng.normal(0.0, 0.6, shape + (2,))
        self.hessian = rng.normal(0.0, 0.05, shape + (3,))
        # particles: local coordinates (in cells) in [1, n - 2.5] keep the stencils (3 x 3, the spread volume 4 x 4) inside the box
        fx = rng.uniform(1.0, self.nx - 2.5, n)
        fy = rng.uniform(1.0, self.ny - 2.5, n)
        fx[:8] = np.floor(fx[:8])           # some exactly on nodes and half-nodes (branch points)
        fy[8:16] = np.floor(fy[8:16]) + 0.5
        self.pos = np.column_stack([self.gx0 + fx * self.dx, self.gy0 + fy * self.dy])
        self.vel = rng.normal(0.0, 3.0, (n, 2))
        self.area = rng.uniform(0.05, 1.0, n) * self.dx * self.dy
        self.height = rng.uniform(0.01, 3.0, n)
        self.volume = self.area * self.height
        self.mass = 1000.0 * self.volume * rng.uniform(0.9, 1.1, n)
        self.stress = rng.normal(0.0, 1e4, (n, 3))

    def block(self, k):
        """A zeroed (ny, nx, k) node block of the local box."""
        return np.zeros((self.ny, self.nx, k))


def _p2g(f, s):
    g = s.block(7)
    f(s.pos, s.vel, s.mass, s.volume, s.area, s.stress, g, gx0=s.gx0, gy0=s.gy0, dx=s.dx, dy=s.dy, order=s.order)
    return [g[..., k] for k in range(7)]


# --- P2G -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("by_cell", [False, True])
def test_p2g_matches_reference(seed, order, by_cell):
    """Random order (a new cell almost every particle) and sorted by cell (long runs of particles in one
    cell, which the linear kernel accumulates in registers)."""
    s = State(seed, order, n=4000 if by_cell else 400)
    if by_cell:
        key = np.floor((s.pos[:, 1] - s.gy0) / s.dy) * 1e4 + np.floor((s.pos[:, 0] - s.gx0) / s.dx)
        o = np.argsort(key, kind="stable")
        for name in ("pos", "vel", "mass", "volume", "area", "stress"):
            setattr(s, name, getattr(s, name)[o])
    ref = _p2g(mpm.p2g_reference, s)
    got = _p2g(mpm.p2g, s)
    for name, a, b in zip(mpm.GRID_FIELDS, got, ref):
        assert close(a, b), name


@pytest.mark.parametrize("order", ORDERS)
def test_p2g_on_every_grid_layout(order):
    """The solver's padded grid (``mpm.new_grid``: GRID_STRIDE doubles per node, the quadratic kernel's
    one vector per node), the references' 7 fields and a Fortran-ordered padded grid (both through a padded
    copy) hold the same deposit, added to what the grid held; the pad stays 0."""
    s = State(5, order, n=3000)
    args = (s.pos, s.vel, s.mass, s.volume, s.area, s.stress)
    kw = dict(gx0=s.gx0, gy0=s.gy0, dx=s.dx, dy=s.dy, order=order)
    start = np.random.default_rng(1).normal(size=(s.ny, s.nx, 7))
    padded = mpm.new_grid(s.ny, s.nx)
    assert padded.shape[-1] == GRID_STRIDE and padded.flags.c_contiguous
    padded[..., :7] = start
    seven = start.copy()
    fortran = np.asfortranarray(padded)
    for g in (padded, seven, fortran):
        mpm.p2g(*args, g, **kw)
    ref = start.copy()
    mpm.p2g_reference(*args, ref, **kw)
    for g in (padded, seven, fortran):
        for k, name in enumerate(mpm.GRID_FIELDS):
            assert close(g[..., k], ref[..., k]), name
    assert not padded[..., 7].any() and not fortran[..., 7].any()
    np.testing.assert_allclose(seven, padded[..., :7], rtol=1e-14, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
def test_p2g_conserves(seed, order):
    """Partition of unity: the grid holds the particles' mass, momentum, volume and area; the internal
    forces sum to zero (Σ_i ∇w_i = 0)."""
    s = State(seed, order)
    gm, gpx, gpy, gfx, gfy, gvol, garea = _p2g(mpm.p2g, s)
    assert math.isclose(gm.sum(), s.mass.sum(), rel_tol=1e-13)
    assert math.isclose(gvol.sum(), s.volume.sum(), rel_tol=1e-13)
    assert math.isclose(garea.sum(), s.area.sum(), rel_tol=1e-13)
    assert math.isclose(gpx.sum(), s.mass @ s.vel[:, 0], rel_tol=1e-11, abs_tol=1e-9 * np.abs(s.mass) @ np.abs(s.vel[:, 0]))
    assert math.isclose(gpy.sum(), s.mass @ s.vel[:, 1], rel_tol=1e-11, abs_tol=1e-9 * np.abs(s.mass) @ np.abs(s.vel[:, 1]))
    assert abs(gfx.sum()) <= 1e-11 * np.abs(gfx).sum()
    assert abs(gfy.sum()) <= 1e-11 * np.abs(gfy).sum()


def test_p2g_spread_deposition():
    """Quadratic P2G deposits volume and area averaged over the four points ``x ± ex ± ey`` of a column
    (``mpm.spread_half_width``), mass at the point; columns below ``spread_min_area`` at the point. A
    lattice of columns 0.7 cells apart (incommensurate with the grid) then gives a nodal thickness with
    a far smaller cell-scale ripple than point sampling."""
    dx = dy = 2.0
    n = 60
    sp = 0.7 * dx
    xs = 10.0 + sp * np.arange(n)
    X, Y = np.meshgrid(xs, 10.0 + sp * np.arange(n))
    pos = np.column_stack([X.ravel(), Y.ravel()])
    m = len(pos)
    area = np.full(m, sp * sp)
    vol = area * 1.0
    zeros2, zeros3 = np.zeros((m, 2)), np.zeros((m, 3))

    def nodal(a):
        g = np.zeros((int(n * 0.7) + 20, int(n * 0.7) + 20, 7))
        mpm.p2g(pos, zeros2, vol, vol, a, zeros3, g, gx0=0.0, gy0=0.0, dx=dx, dy=dy, order=2)
        r = np.zeros_like(g)
        mpm.p2g_reference(pos, zeros2, vol, vol, a, zeros3, r, gx0=0.0, gy0=0.0, dx=dx, dy=dy, order=2)
        assert close(g, r)
        return g
    g = nodal(area)
    assert math.isclose(g[..., 5].sum(), vol.sum(), rel_tol=1e-13)
    inner = g[12:32, 12:32]
    h_spread = inner[..., 5] / (dx * dy)
    # point sampling, as for columns below the spread area: the same mass; the volume as the mass
    small = np.full(m, 0.99 * mpm.spread_min_area(dx, dy))
    assert np.all(mpm.spread_half_width(small, dx, dy)[0] == 0)
    gp = np.zeros_like(g)
    mpm.p2g(pos, zeros2, vol, vol, small, zeros3, gp, gx0=0.0, gy0=0.0, dx=dx, dy=dy, order=2)
    assert np.allclose(gp[..., 5], gp[..., 0], rtol=1e-13, atol=0) and np.allclose(g[..., 0], gp[..., 0])
    h_point = gp[12:32, 12:32, 5] / (dx * dy)
    ripple = lambda h: float(np.ptp(h) / h.mean())
    assert ripple(h_spread) < 0.25 * ripple(h_point), (ripple(h_spread), ripple(h_point))
    assert abs(h_spread.mean() - 1.0) < 2e-3


# --- nodal update ------------------------------------------------------------------------------------------

def _node_state(s):
    """Summed node values with empty nodes, thin (dry) nodes and partly covered nodes."""
    rng = s.rng
    shape = (s.ny, s.nx)
    cover = rng.uniform(0.05, 1.2, shape) * s.dx * s.dy
    h = rng.uniform(0.02, 3.0, shape)
    h[rng.random(shape) < 0.1] = 1e-8                       # below H_DRY
    vol = cover * h
    m = 1000.0 * vol
    empty = rng.random(shape) < 0.15
    m[empty] = 0.0
    vol[empty] = 0.0
    cover[empty] = 0.0
    vx, vy = rng.normal(0.0, 4.0, shape), rng.normal(0.0, 4.0, shape)
    vx[rng.random(shape) < 0.05] = 0.0                      # some at rest
    vy[vx == 0.0] = 0.0
    fx, fy = rng.normal(0.0, 5.0, shape) * m, rng.normal(0.0, 5.0, shape) * m
    return m, m * vx, m * vy, fx, fy, vol, cover


def _grid_update(f, s, nodes, model, curvature, with_area, dt=0.05):
    m, px, py, fx, fy, vol, cover = nodes
    if not with_area:   # every covered node fully covered: the thickness is Σ w V / (dx dy)
        cover = np.where(m > 0, s.dx * s.dy, 0.0)
    grid = np.stack([m, px, py, fx, fy, vol, cover], -1)
    out = s.block(len(mpm.NODE_FIELDS))
    f(grid, s.slope, s.hessian, out, j0=s.j0, i0=s.i0, dt=dt, g=9.81, dx=s.dx, dy=s.dy, rho=1000.0, model=model,
      mu=0.35, xi=400.0, tau_y=800.0, eta=(0.0 if model == mpm.VOELLMY else 60.0),
      n_hb=(0.45 if s.order == 1 else 1.6), curvature=curvature)
    return [out[..., k] for k in range(len(mpm.NODE_FIELDS))]


@pytest.mark.parametrize("order", ORDERS)         # here: only a different seed stream and HB exponent
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("curvature", [False, True])
@pytest.mark.parametrize("with_area", [False, True])
def test_grid_update_matches_reference(seed, model, order, curvature, with_area):
    s = State(100 * seed + order, order)
    nodes = _node_state(s)
    ref = _grid_update(mpm.grid_update_reference, s, nodes, model, curvature, with_area)
    got = _grid_update(mpm.grid_update, s, nodes, model, curvature, with_area)
    for name, a, b in zip(mpm.NODE_FIELDS, got, ref):
        assert close(a, b, 1e-11), name
    m = nodes[0]
    assert np.all(got[0][m == 0] == 0) and np.all(got[1][m == 0] == 0)


def test_grid_update_resistance_never_reverses():
    """The implicit resistance only scales the trial velocity by a factor in [0, 1]."""
    s = State(11, 2)
    nodes = _node_state(s)
    free = _grid_update(mpm.grid_update, s, nodes, mpm.FRICTIONLESS, True, True)
    for model in MODELS[1:]:
        res = _grid_update(mpm.grid_update, s, nodes, model, True, True)
        dot = res[0] * free[0] + res[1] * free[1]
        assert np.all(dot >= -1e-12)
        assert np.all(np.hypot(res[0], res[1]) <= np.hypot(free[0], free[1]) * (1 + 1e-12))


@pytest.mark.parametrize("model", MODELS[2:])
def test_resist_solves_the_implicit_equation(model):
    """V_new + dt τ_b(V_new) / (ρ h_n) = V* − dt a0 for the rate-dependent part of each law."""
    rng = np.random.default_rng(3)
    dt, g, rho, xi, eta = 0.05, 9.81, 1000.0, 400.0, 60.0
    for _ in range(200):
        V, a0, hn = rng.uniform(0.0, 20.0), rng.uniform(0.0, 5.0), rng.uniform(0.01, 3.0)
        n_hb = rng.uniform(0.2, 2.0)
        Vn = basal.resist(V, dt, a0, model, xi, eta, n_hb, rho, hn, g)
        R = V - dt * a0
        if R <= 0:
            assert Vn == 0.0
            continue
        assert 0.0 <= Vn <= R
        if model == mpm.VOELLMY:
            lhs = Vn + dt * g * Vn * Vn / (xi * hn)
        elif model == mpm.BINGHAM:
            lhs = Vn + dt * 3.0 * eta * Vn / (rho * hn * hn)
        else:
            lhs = Vn + dt * eta * ((2 * n_hb + 1) * Vn / (n_hb * hn)) ** n_hb / (rho * hn)
        assert math.isclose(lhs, R, rel_tol=1e-10, abs_tol=1e-12)


# --- G2P -----------------------------------------------------------------------------------------------------

def _g2p(f, s, nodes, *, dt, flip, k_act, k_pass, reproject=True, thickness=mpm.THICKNESS_PARTICLES):
    pos, vel, area = s.pos.copy(), s.vel.copy(), s.area.copy()
    height, stress = np.empty(len(pos)), np.empty((len(pos), 3))
    f(pos, vel, s.volume, area, height, stress, s.slope, np.stack(nodes, -1), gx0=s.gx0, gy0=s.gy0, dx=s.dx,
      dy=s.dy, j0=s.j0, i0=s.i0, order=s.order, dt=dt, flip=flip, rho=1000.0, g=9.81, k_earth=0.8, k_act=k_act,
      k_pass=k_pass, reproject=reproject, thickness=thickness)
    return pos, vel, area, height, stress


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("earth", ["constant", "savage_hutter", "no_reprojection", "grid_thickness"])
def test_g2p_matches_reference(seed, order, earth):
    s = State(seed, order)
    rng = s.rng
    shape = (s.ny, s.nx)
    nodes = [rng.normal(0.0, 3.0, shape), rng.normal(0.0, 3.0, shape), rng.normal(0.0, 0.3, shape),
             rng.normal(0.0, 0.3, shape), rng.uniform(0.1, 3.0, shape)]
    k_act, k_pass = savage_hutter_k(math.radians(35.0), math.radians(25.0)) if earth == "savage_hutter" else (-1.0, -1.0)
    kw = dict(dt=rng.uniform(0.001, 0.05), flip=rng.uniform(0.0, 1.0), k_act=k_act, k_pass=k_pass,
              reproject=earth != "no_reprojection",
              thickness=mpm.THICKNESS_GRID if earth == "grid_thickness" else mpm.THICKNESS_PARTICLES)
    ref = _g2p(mpm.g2p_reference, s, nodes, **kw)
    got = _g2p(mpm.g2p, s, nodes, **kw)
    for name, a, b in zip(("position", "velocity", "area", "thickness", "stress"), got, ref):
        assert close(a, b), name
    if earth == "grid_thickness":     # h = Σ w h_i / det(I + dt L): differs from the tracked V / A
        assert not close(ref[3], s.volume / s.area)
    if earth == "savage_hutter":   # both coefficients occur
        K = -ref[4][:, 0] / (0.5 * 1000.0 * 9.81 * ref[3] ** 2)
        assert np.any(K > 1.0) and np.any(K < 1.0)


@pytest.mark.parametrize("order", ORDERS)
def test_stress_reference_is_the_g2p_stress(order):
    """With dt = 0, G2P keeps positions and areas and writes σ = −P I, P = ½ K ρ g cos²θ h², h = V/A: the
    same as :func:`stress_reference` (used for the initial state)."""
    s = State(21, order)
    zeros = [np.zeros((s.ny, s.nx))] * 4
    pos, vel, area, height, stress = _g2p(mpm.g2p, s, zeros, dt=0.0, flip=1.0, k_act=-1.0, k_pass=-1.0)
    assert np.array_equal(pos, s.pos) and np.allclose(area, s.area, rtol=1e-15)
    assert np.allclose(height, s.volume / s.area, rtol=1e-15)
    ref = np.empty_like(stress)
    mpm.stress_reference(s.pos, height, ref, s.slope, gx0=s.gx0, gy0=s.gy0, dx=s.dx, dy=s.dy, j0=s.j0,
                         i0=s.i0, rho=1000.0, g=9.81, k_earth=0.8)
    assert close(stress, ref)
    assert np.all(stress[:, 2] == 0.0) and np.array_equal(stress[:, 0], stress[:, 1])


@pytest.mark.parametrize("order", ORDERS)
def test_g2p_uniform_field_is_exact(order):
    """A uniform nodal velocity and acceleration move every particle rigidly: v = v_old·flip + ..., x += dt
    (v_new − Δv/2), J = 1 (the area does not change)."""
    s = State(31, order)
    vx, vy, ax, ay, dt = 2.0, -1.5, 0.4, 0.3, 0.02
    nodes = [np.full((s.ny, s.nx), vx), np.full((s.ny, s.nx), vy), np.full((s.ny, s.nx), ax * dt),
             np.full((s.ny, s.nx), ay * dt)]
    pos, vel, area, _, _ = _g2p(mpm.g2p, s, nodes, dt=dt, flip=0.7, k_act=-1.0, k_pass=-1.0)
    assert np.allclose(pos[:, 0], s.pos[:, 0] + dt * (vx - 0.5 * ax * dt), rtol=0, atol=1e-12)
    assert np.allclose(pos[:, 1], s.pos[:, 1] + dt * (vy - 0.5 * ay * dt), rtol=0, atol=1e-12)
    # the velocity is then rescaled to keep its surface-tangent speed on the terrain under the new position
    X0, Y0 = s.gx0 - s.i0 * s.dx, s.gy0 - s.j0 * s.dy
    u = np.column_stack([0.7 * (s.vel[:, 0] + ax * dt) + 0.3 * vx, 0.7 * (s.vel[:, 1] + ay * dt) + 0.3 * vy])
    go = mpm._grad_bilinear_reference(s.slope, s.pos, X0, Y0, s.dx, s.dy)
    gn = mpm._grad_bilinear_reference(s.slope, pos, X0, Y0, s.dx, s.dy)
    assert np.allclose(vel, mpm.tangent_projection(u, go, gn), rtol=1e-12)
    # the speed along the surface is kept
    v3 = np.hypot(np.hypot(vel[:, 0], vel[:, 1]), np.einsum("ij,ij->i", vel, gn))
    assert np.allclose(v3, np.hypot(np.hypot(u[:, 0], u[:, 1]), np.einsum("ij,ij->i", u, go)), rtol=1e-12)
    assert np.allclose(area, s.area, rtol=1e-13)


# --- G2P with the step's accounting ------------------------------------------------------------------------

def _accounted(f_g2p, f_acc, s, nodes, flags, cells, hist, valid, own, axis, footprint, split, ids, **kw):
    pos, vel, area = s.pos.copy(), s.vel.copy(), s.area.copy()
    fp = footprint.copy()
    height, stress = np.empty(len(pos)), np.empty((len(pos), 3))
    X0, Y0 = s.gx0 - s.i0 * s.dx, s.gy0 - s.j0 * s.dy
    common = dict(gx0=s.gx0, gy0=s.gy0, dx=s.dx, dy=s.dy, j0=s.j0, i0=s.i0, order=s.order, rho=1000.0, g=9.81,
                  k_earth=0.8, footprint=fp, **kw)
    acc = dict(x0=X0, y0=Y0, nx=s.NX, ny=s.NY, edge=1, g_wave=9.81, axis=axis, own_lo=own[0], own_hi=own[1])
    split2 = (0.3 * s.dx) ** 2
    limit = 3 << 32          # ids from 3·2^32 on: split twice already (split_levels = 2)
    if f_acc is None:
        st = f_g2p(pos, vel, s.mass, s.volume, area, height, stress, s.slope, np.stack(nodes, -1), valid, flags,
                   cells, hist, split2=split2, split_area=0.3 * s.area.mean(), split_idx=split, ids=ids,
                   split_id_limit=limit, **common, **acc)
    else:
        f_g2p(pos, vel, s.volume, area, height, stress, s.slope, np.stack(nodes, -1), **common)
        st = f_acc(pos, vel, s.mass, height, valid, flags, cells, hist, dx=s.dx, dy=s.dy, footprint=fp,
                   split2=split2, split_idx=split, area=area, split_area=0.3 * s.area.mean(), ids=ids,
                   split_id_limit=limit, **acc)
    return st, pos, vel, fp, area


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("axis", [0, 1])
def test_g2p_accounted_matches_reference(seed, order, axis):
    """Fused G2P + accounting = reference G2P, then the reference accounting: the same flags (outflow off
    the DTM edge and on nodata cells, non-finite particles, particles leaving the strip) and sums."""
    s = State(seed + 40, order)
    rng = s.rng
    shape = (s.ny, s.nx)
    # large nodal velocities carry particles across cells and off the DTM edge within one step
    nodes = [rng.normal(0.0, 3.0, shape), rng.normal(0.0, 3.0, shape), rng.normal(0.0, 0.3, shape),
             rng.normal(0.0, 0.3, shape)]
    nodes[0][:, : s.nx // 3] -= 40.0 * s.dx
    s.vel[5] = np.nan                                  # one non-finite particle
    valid = rng.random((s.NY - 1, s.NX - 1)) > 0.1     # nodata cells
    lo, n_box = (s.i0, s.nx) if axis == 0 else (s.j0, s.ny)
    own = (lo + n_box // 3, lo + (2 * n_box) // 3)     # this rank's strip: a middle third of the box
    kw = dict(dt=0.05, flip=0.8, k_act=-1.0, k_pass=-1.0)
    fr, fg = np.empty(len(s.pos), np.uint8), np.empty(len(s.pos), np.uint8)
    n_hist = (s.NX if axis == 0 else s.NY) - 8          # the last bin also takes the cells beyond it
    hr, hg = np.ones(n_hist, np.int64), np.ones(n_hist, np.int64)
    cr, cg = np.empty(len(s.pos), np.int64), np.empty(len(s.pos), np.int64)
    fp = np.column_stack([rng.uniform(0.05, 0.4, len(s.pos)) * s.dx, rng.normal(0, 0.05, len(s.pos)) * s.dx,
                          rng.normal(0, 0.05, len(s.pos)) * s.dx,
                          rng.uniform(0.05, 0.4, len(s.pos)) * s.dx]).astype(np.float32)   # the schema's dtype
    sr, sg = np.full(len(s.pos), -1, np.int64), np.full(len(s.pos), -1, np.int64)
    ids = np.arange(len(s.pos), dtype=np.int64) + (rng.integers(0, 4, len(s.pos)) << 32)   # 0-2 splits so far
    ref, rpos, rvel, rfp, rarea = _accounted(mpm.g2p_reference, mpm.accounting_reference, s, nodes, fr, cr, hr,
                                             valid, own, axis, fp, sr, ids, **kw)
    got, gpos, gvel, gfp, _ = _accounted(mpm.g2p_accounted, None, s, nodes, fg, cg, hg, valid, own, axis, fp, sg, ids,
                                         **kw)
    n_split = int(got[mpm.STATS.index("split")])
    assert 0 < n_split < len(s.pos) and np.array_equal(sr[:n_split], sg[:n_split])
    assert np.all(ids[sg[:n_split]] < 3 << 32) and np.any(ids >= 3 << 32)   # past split_levels: never listed
    fin0 = np.isfinite(rfp).all(1)
    assert np.allclose(gfp[fin0], rfp[fin0], rtol=1e-6, atol=1e-6 * s.dx)    # float32
    assert not np.allclose(rfp[fin0], fp[fin0])     # the footprints were deformed
    assert np.array_equal(cr, cg) and np.all((cr >= 0) == ((fr == 0) | (fr == 3)))
    assert np.array_equal(fr, fg)
    assert np.array_equal(hr, hg) and hr.sum() == n_hist + np.count_nonzero((fr == 0) | (fr == 3))
    for flag in (mpm.FLAG_KEEP, mpm.FLAG_GONE, mpm.FLAG_NONFINITE, mpm.FLAG_LEAVING):
        assert np.any(fr == flag), flag                # every case occurs
    fin = fr != mpm.FLAG_NONFINITE
    assert close(gpos[fin], rpos[fin]) and close(gvel[fin], rvel[fin])
    assert ref.shape == got.shape == (len(mpm.STATS),)
    for name, a, b in zip(mpm.STATS, got, ref):
        assert math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-9), name
    assert got[mpm.STATS.index("gone")] == np.count_nonzero(fr == mpm.FLAG_GONE)
    kept = (fr == mpm.FLAG_KEEP) | (fr == mpm.FLAG_LEAVING)
    assert math.isclose(got[0] + got[mpm.STATS.index("gone_mass")], s.mass[fin].sum(), rel_tol=1e-13)
    assert math.isclose(got[0], s.mass[kept].sum(), rel_tol=1e-13)


def test_column_stats_matches_reference():
    s = State(77, 1)
    s.pos[3, 0] = np.inf
    a = mpm.column_stats(s.pos, s.vel, s.mass, s.height, 9.81)
    b = mpm.column_stats_reference(s.pos, s.vel, s.mass, s.height, 9.81)
    assert a[4] == b[4] == 1
    assert np.allclose(a, b, rtol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_update_peaks_matches_reference(seed):
    s = State(seed + 60, 1)
    rng = s.rng
    grid = np.zeros((s.ny, s.nx, 7))
    grid[..., 5] = rng.uniform(0.0, 2.0, (s.ny, s.nx)) * s.dx * s.dy * (rng.random((s.ny, s.nx)) > 0.3)
    nodes = rng.normal(0.0, 5.0, (s.ny, s.nx, 4))
    shape = (s.NY, s.NX)
    ref = [rng.uniform(0, 1, shape), rng.uniform(0, 5, shape), rng.uniform(0, 5e3, shape),
           np.where(rng.random(shape) > 0.5, np.inf, 3.0)]
    got = [a.copy() for a in ref]
    kw = dict(j0=s.j0, i0=s.i0, cell_area=s.dx * s.dy, rho=1000.0, threshold=0.05, time=7.5)
    mpm.update_peaks_reference(grid, nodes, s.slope, *ref, **kw)
    mpm.update_peaks(grid, nodes, s.slope, *got, **kw)
    for a, b in zip(got[:3], ref[:3]):
        assert close(a, b, 1e-14)
    assert np.array_equal(got[3], ref[3])
    assert np.any(ref[3] == 7.5) and np.any(ref[3] == 3.0) and np.any(np.isinf(ref[3]))


def test_peak_speed_is_along_the_surface():
    """On a plane of gradient (0.5, 0) a node moving at u = (2, 0) m/s moves at 2 sqrt(1.25) along the
    surface; the peak pressure is ρ V² (AvaFrame's ppr and pfv)."""
    grid = np.zeros((3, 3, 7))
    grid[..., 5] = 1.0
    nodes = np.zeros((3, 3, 4))
    nodes[..., 0] = 2.0
    slope = np.zeros((3, 3, 2))
    slope[..., 0] = 0.5
    out = [np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), np.full((3, 3), np.inf)]
    for f in (mpm.update_peaks_reference, mpm.update_peaks):
        f(grid, nodes, slope, *out, j0=0, i0=0, cell_area=1.0, rho=200.0, threshold=0.01, time=1.0)
        assert np.allclose(out[1], 2.0 * math.sqrt(1.25)) and np.allclose(out[2], 200.0 * 5.0)


def test_tangent_projection_turns_with_the_surface():
    """1D: u sqrt((1 + s_o²) / (1 + s_n²)); a flow running along a bank (u ⟂ ∇Z) that then meets a slope
    across its path keeps its speed and is turned back from climbing (its cross-slope component shrinks), and the
    3D velocity lies in the new tangent plane."""
    u = np.array([[3.0, 0.0]])
    got = mpm.tangent_projection(u, np.array([[0.2, 0.0]]), np.array([[0.5, 0.0]]))
    assert np.allclose(got, [[3.0 * math.sqrt(1.04 / 1.25), 0.0]], rtol=1e-13)
    u = np.array([[10.0, 0.0]])
    gn = np.array([[0.0, 0.4]])        # the new point lies on a bank rising towards +y
    got = mpm.tangent_projection(u, np.array([[0.0, 0.0]]), gn)
    assert np.allclose(got, [[10.0, 0.0]])  # moving along the bank: nothing to turn
    got = mpm.tangent_projection(np.array([[10.0, 1.0]]), np.array([[0.0, 0.0]]), gn)
    w = got[0] @ gn[0]
    assert math.isclose(got[0, 0] ** 2 + got[0, 1] ** 2 + w * w, 101.0, rel_tol=1e-12)
    assert got[0, 1] < 1.0 and got[0, 0] > 0


# --- splitting long columns --------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("nbins", [1, 37])
def test_split_kernels_match_reference(seed, nbins):
    """The plan (which columns split: both halves on usable cells, fewer than max_levels splits) and the halves
    (mass, volume, area, footprint, positions, ids, strip flags, cells, histogram, extent) exactly as the
    numpy references, the footprints first limited to the reach (some half-axes are longer, some not); with
    one histogram bin (one rank) the histogram is left alone."""
    rng = np.random.default_rng(700 + seed)
    nx, ny, dx, dy, x0, y0 = 40, 30, rng.uniform(0.5, 3.0), rng.uniform(0.5, 3.0), rng.uniform(-1e3, 1e3), 50.0
    valid = rng.random((ny - 1, nx - 1)) > 0.1
    n, k = 500, 120
    pos = np.column_stack([x0 + rng.uniform(-2, nx + 1, n) * dx, y0 + rng.uniform(-2, ny + 1, n) * dy])
    fp = rng.normal(0.0, 1.5 * dx, (n, 4)).astype(np.float32)
    fp[:10, 2:] = fp[:10, :2]                          # ties: equal half-axes
    ids = np.arange(n, dtype=np.int64) + (rng.integers(0, 5, n) << 32)
    idx = np.sort(rng.choice(n, k, replace=False)).astype(np.int64)
    geo = dict(x0=x0, y0=y0, dx=dx, dy=dy)
    out = {}
    for name, plan, apply in (("ref", mpm.split_plan_reference, mpm.split_apply_reference),
                              ("numba", mpm.split_plan, mpm.split_apply)):
        i, f = idx.copy(), fp.copy()
        m = plan(i, pos, f, ids, valid, nx=nx, ny=ny, edge=1, max_levels=3, reach=2.0 * dx, **geo)
        kept = i[:m].copy()
        limited = f
        # the store's copies of the parents appended (ParticleStore.duplicate), the same fields on both sides
        state = {"pos": np.concatenate([pos, pos[kept]]), "fp": np.concatenate([f, f[kept]]),
                 "ids": np.concatenate([ids, ids[kept]]), "hist": np.full(nbins, 1000, np.int64)}
        r2 = np.random.default_rng(800 + seed)
        state["mass"] = r2.uniform(1, 2, n)[np.r_[np.arange(n), kept]]
        state["flags"] = r2.integers(0, 4, n + m).astype(np.uint8)
        state["cells"] = r2.integers(0, nbins, n + m).astype(np.int64)
        state["volume"], state["area"] = state["mass"] * 2.0, state["mass"] * 3.0
        ret = apply(kept, n, state["pos"], state["fp"], state["ids"], state["mass"], state["volume"], state["area"],
                    state["flags"], state["cells"], state["hist"], axis=seed % 2, own_lo=5, own_hi=20, **geo)
        out[name] = (m, kept, ret, state, limited)
    (mr, kr, rr, sr, lr), (mg, kg, rg, sg, lg) = out["ref"], out["numba"]
    np.testing.assert_array_equal(lg, lr)             # the limited footprints, bit for bit
    cand = np.zeros(n, bool)
    cand[idx] = True
    assert np.array_equal(lr[~cand], fp[~cand]) and not np.array_equal(lr[cand], fp[cand])
    assert np.all(np.hypot(lr[cand][:, 0::2], lr[cand][:, 1::2]) <= 2.0 * dx * (1 + 1e-6))
    assert 0 < mr < k and mr == mg and np.array_equal(kr, kg)
    assert rr == rg
    for key in sr:
        np.testing.assert_array_equal(sg[key], sr[key], err_msg=key)
    if nbins == 1:
        assert sr["hist"][0] == 1000
    # the halves keep mass and centre of mass, their ids are the children's
    a, b = sr["ids"][kr], sr["ids"][n:]
    assert np.all((a >> 32) % 2 == 1) and np.array_equal(b - a, np.full(mr, 1 << 32))
    np.testing.assert_allclose(0.5 * (sr["pos"][kr] + sr["pos"][n:]), pos[kr], rtol=0, atol=1e-9)


# --- tiles: the nodes P2G reaches, and only those updated ---------------------------------------------------

def _tile_of_nodes(s):
    """Per tile of the box: does any node of it receive a deposit (any of the 7 fields nonzero) by the
    reference P2G of ``s`` (every particle and, separately, each particle's own nodes)?"""
    g = s.block(7)
    mpm.p2g_reference(s.pos, s.vel, s.mass, s.volume, s.area, s.stress, g, gx0=s.gx0, gy0=s.gy0, dx=s.dx,
                      dy=s.dy, order=s.order)
    touched = np.any(g != 0.0, axis=2)
    t = mpm.TILE
    want = np.zeros(mpm.new_tiles(s.ny, s.nx).shape, bool)
    for tj in range(want.shape[0]):
        for ti in range(want.shape[1]):
            want[tj, ti] = touched[tj * t:(tj + 1) * t, ti * t:(ti + 1) * t].any()
    return want


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("few", [False, True])
def test_p2g_marks_every_tile_it_deposits_in(seed, order, few, monkeypatch):
    """Every tile holding a node P2G wrote (the quadratic spread's 4 x 4 included) is marked, and no tile
    beyond the particles' base node -1 .. +3 is (marking forced for any density here)."""
    monkeypatch.setattr(mpm, "SPARSE_BELOW", 1e9)
    s = State(seed + 300, order, n=6 if few else 400)
    tiles = mpm.new_tiles(s.ny, s.nx)
    g = s.block(7)
    mpm.p2g(s.pos, s.vel, s.mass, s.volume, s.area, s.stress, g, gx0=s.gx0, gy0=s.gy0, dx=s.dx, dy=s.dy,
            order=s.order, tiles=tiles)
    want = _tile_of_nodes(s)
    assert np.all(tiles[want] == 1), "a tile with deposits is not marked"
    # the marks' reach: the tiles of nodes base - 1 .. base + 3 of some particle (base: the quadratic
    # stencil's first node, the linear's cell; the reach itself is cell - 1 .. cell + 2)
    t = mpm.TILE
    reach = np.zeros(tiles.shape, bool)
    shift = 0.5 if order == 2 else 0.0
    bi = np.floor((s.pos[:, 0] - s.gx0) / s.dx - shift).astype(int)
    bj = np.floor((s.pos[:, 1] - s.gy0) / s.dy - shift).astype(int)
    for a, b in zip(bj, bi):
        reach[max(a - 1, 0) // t:min(a + 3, s.ny - 1) // t + 1, max(b - 1, 0) // t:min(b + 3, s.nx - 1) // t + 1] = True
    assert np.all(reach[tiles == 1]), "a tile beyond every particle's reach is marked"


@pytest.mark.parametrize("order", ORDERS)
def test_p2g_marks_a_dense_box_whole(order):
    """At least :data:`~dampm_kratos.kernels.mpm.SPARSE_BELOW` particles per node: every tile marked."""
    s = State(7, order, n=4000)
    assert len(s.pos) >= mpm.SPARSE_BELOW * s.ny * s.nx
    tiles = mpm.new_tiles(s.ny, s.nx)
    mpm.p2g(s.pos, s.vel, s.mass, s.volume, s.area, s.stress, s.block(7), gx0=s.gx0, gy0=s.gy0, dx=s.dx, dy=s.dy,
            order=order, tiles=tiles)
    assert np.all(tiles == 1)


@pytest.mark.parametrize("seed", SEEDS)
def test_grid_update_and_peaks_visit_only_marked_tiles(seed):
    """The grid update writes every node of the marked tiles (as the reference does) and no other; the peak
    fields change only under marked tiles."""
    s = State(seed + 400, 2)
    nodes_in = _node_state(s)
    grid = s.block(7)
    for k, a in enumerate(nodes_in):
        grid[..., k] = a
    tiles = (s.rng.random(mpm.new_tiles(s.ny, s.nx).shape) < 0.5).astype(np.uint8)
    kw = dict(j0=s.j0, i0=s.i0, dt=0.01, g=9.81, dx=s.dx, dy=s.dy, rho=1000.0, model=mpm.VOELLMY, mu=0.155,
              xi=4000.0, tau_y=0.0, eta=0.0, n_hb=1.0, curvature=True)
    ref = np.zeros((s.ny, s.nx, 5))
    mpm.grid_update_reference(grid, s.slope, s.hessian, ref, **kw)
    got = np.full((s.ny, s.nx, 5), np.nan)
    mpm.grid_update(grid, s.slope, s.hessian, got, tiles=tiles, **kw)
    on = np.kron(tiles, np.ones((mpm.TILE, mpm.TILE), np.uint8))[:s.ny, :s.nx].astype(bool)
    assert np.all(np.isnan(got[~on])), "a node outside the marked tiles was written"
    assert close(got[on], ref[on], 1e-11)
    # peaks: only under marked tiles
    grid[..., 5] = np.abs(grid[..., 5])
    shape = (s.NY, s.NX)
    pk = [np.zeros(shape), np.zeros(shape), np.zeros(shape), np.full(shape, np.inf)]
    mpm.update_peaks(grid, ref, s.slope, *pk, j0=s.j0, i0=s.i0, cell_area=s.dx * s.dy, rho=1000.0, threshold=0.05,
                     time=2.0, tiles=tiles)
    full = [np.zeros(shape), np.zeros(shape), np.zeros(shape), np.full(shape, np.inf)]
    mpm.update_peaks_reference(np.where(on[..., None], grid, 0.0), ref, s.slope, *full, j0=s.j0, i0=s.i0,
                               cell_area=s.dx * s.dy, rho=1000.0, threshold=0.05, time=2.0)
    for a, b in zip(pk[:3], full[:3]):
        assert close(a, b, 1e-14)
    assert np.array_equal(pk[3], full[3])
    assert np.any(pk[0] > 0) and np.any(np.isfinite(pk[3])) and np.any(np.isinf(pk[3]))
