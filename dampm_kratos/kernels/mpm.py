"""Depth-averaged MPM transfer kernels on the horizontal DTM grid: P2G, nodal update, G2P.

Every kernel is a pure function of arrays with scalars passed explicitly and outputs written into
``out`` buffers. The compiled versions (numba) and the numpy references (``*_reference``) share one
signature; ``tests/test_mpm_kernels.py`` compares them.

Grid: a local box of the DTM grid, node ``(j, i)`` at ``(gx0 + i dx, gy0 + j dy)``; terrain fields are
passed as the global arrays plus the box offset ``(j0, i0)`` so nothing is copied per step.

Shape functions (``order``): 1 = linear tent (2 x 2 nodes, the reference paper's), 2 = quadratic
B-spline (3 x 3 nodes, C¹ across cells, which removes cell-crossing noise).

Physics (docs/physics.md): a particle is a column of constant mass ``m``, volume ``V``, horizontal area
``A`` and vertical thickness ``h = V / A``; its depth-integrated stress is isotropic, ``σ = −P I`` with
``P = ½ K ρ g cos²θ h²``. P2G scatters ``m``, ``m v``, ``V``, ``A`` and the internal force ``A P ∇w``.
The basal rheology at a node uses the node's mean column thickness ``Σ w V / Σ w A`` (not ``Σ w V / (dx dy)``,
which tapers to zero across the margin of the flow and would put a full cell's drag on a partly covered node).
The nodal update adds gravity along the terrain, projects the force onto the surface constraint
and applies the basal resistance implicitly (it never reverses the velocity). G2P blends PIC and FLIP,
moves the particle with the mean of the old and new grid velocities (second order in time for a
smooth acceleration), rescales its horizontal velocity so that its surface-tangent speed is kept
when the slope under it changes (reprojection onto the new tangent plane; exact on planes, where it
is 1) and updates ``A`` with ``det(I + dt ∇v)``.
"""
from __future__ import annotations

import math

import numpy as np

from .basal import BINGHAM, COULOMB, FRICTIONLESS, H_DRY, HERSCHEL_BULKLEY, VOELLMY, resist as _resist
from .interp import bilinear_reference

__all__ = ["GRID_FIELDS", "NODE_FIELDS", "STATS", "FLAG_KEEP", "FLAG_GONE", "FLAG_NONFINITE", "FLAG_LEAVING",
           "p2g", "grid_update", "g2p", "g2p_accounted", "update_peaks", "column_stats", "stress_reference",
           "FRICTIONLESS", "COULOMB", "VOELLMY", "BINGHAM", "HERSCHEL_BULKLEY", "H_DRY", "THICKNESS_PARTICLES",
           "THICKNESS_GRID", "tangent_projection", "spread_half_width", "spread_min_area", "SPREAD_MIN_SIDE", "split_plan",
           "split_apply", "limit_split_reach", "ID_BITS", "child_ids"]

#: P2G accumulators, the last axis of the grid block ``grid[..., k]`` (one cache line per node):
#: mass [kg], momentum x, y [kg m/s], internal force x, y [N], volume [m³], covered plan area [m²]
GRID_FIELDS = ("mass", "px", "py", "fx", "fy", "vol", "area")
#: nodal update outputs, the last axis of ``nodes[..., k]``: new velocity x, y and its change [m/s], and the
#: nodal (vertical) thickness ``Σ w V / (dx dy)`` [m] that G2P reads with ``thickness = 'grid'``
NODE_FIELDS = ("vx", "vy", "dvx", "dvy", "h")
#: ``thickness`` modes of G2P: the particles' own ``V / A`` (A by det(I + dt ∇v)), or the grid's
THICKNESS_PARTICLES, THICKNESS_GRID = 0, 1
#: entries of the per-rank accounting array (:func:`column_stats`, :func:`g2p_accounted`), over the
#: particles kept: mass, kinetic energy, Σ m x, Σ m y; non-finite count; max |v|; max(|v| + sqrt(g h));
#: extent; then (accounting only) how many left the DTM, their mass, how many now lie outside this
#: rank's strip, and how many kept columns are longer than the split length (their indices in ``split_idx``)
STATS = ("mass", "kinetic_energy", "mx", "my", "nonfinite", "max_speed", "max_wave_speed", "xmin", "xmax",
         "ymin", "ymax", "gone", "gone_mass", "leaving", "split")
#: per-particle flags written by :func:`g2p_accounted`
FLAG_KEEP, FLAG_GONE, FLAG_NONFINITE, FLAG_LEAVING = 0, 1, 2, 3


def _weights_reference(f, order):
    """Base node, weights and weight derivatives (per unit grid spacing) along one axis."""
    if order == 1:
        base = np.floor(f).astype(np.int64)
        t = f - base
        w = np.stack([1 - t, t], -1)
        dw = np.stack([-np.ones_like(t), np.ones_like(t)], -1)
    else:
        base = np.floor(f - 0.5).astype(np.int64)
        d = f - base
        w = np.stack([0.5 * (1.5 - d) ** 2, 0.75 - (d - 1) ** 2, 0.5 * (d - 0.5) ** 2], -1)
        dw = np.stack([-(1.5 - d), -2 * (d - 1), d - 0.5], -1)
    return base, w, dw


#: columns whose side ``sqrt(A)`` is below this many cells (more than 25 per cell) are deposited at their
#: point: the B-spline's aliasing of their lattice is below ``(SPREAD_MIN_SIDE / π)³ ≈ 3·10⁻⁴`` of the
#: thickness, and the spread costs ~10 % of the quadratic P2G (benchmarks/RESULTS.md)
SPREAD_MIN_SIDE = 0.2


def spread_min_area(dx, dy):
    """Plan area [m²] from which a column's volume and area are spread (:data:`SPREAD_MIN_SIDE`)."""
    return (SPREAD_MIN_SIDE * min(dx, dy)) ** 2


def spread_half_width(area, dx, dy):
    """Half-distances ``(ex, ey)`` [cells] of the two deposition points per axis of a column of plan area
    ``area`` [m²]: a quarter of its side ``sqrt(A)``, at most half a cell (the stencil then spans at most
    four nodes per axis, inside the same halo as the point's three); 0 below :func:`spread_min_area`."""
    area = np.maximum(np.asarray(area, dtype=float), 0.0)
    side = np.where(area >= spread_min_area(dx, dy), 0.25 * np.sqrt(area), 0.0)
    return np.minimum(side / dx, 0.5), np.minimum(side / dy, 0.5)


def _spread_weights_reference(f, e):
    """Quadratic B-spline weights averaged over the two points ``f ∓ e`` [cells] along one axis: base node
    ``floor(f − e − 0.5)`` and the weights of four consecutive nodes (the last zero when both points share
    a stencil)."""
    b1, w1, _ = _weights_reference(f - e, 2)
    b2, w2, _ = _weights_reference(f + e, 2)
    W = np.zeros((len(f), 4))
    W[:, :3] += 0.5 * w1
    rows = np.arange(len(f))
    for k in range(3):
        W[rows, b2 - b1 + k] += 0.5 * w2[:, k]
    return b1, W


def p2g_reference(pos, vel, mass, volume, area, stress, grid, *, gx0, gy0, dx, dy, order):
    """Particle-to-grid: scatter mass, momentum, internal force, volume and area (adds into ``grid``).

    With the quadratic basis the volume and the area of a column are deposited as if they were spread
    over its plan extent: the B-spline weights averaged over the four points ``x ± ex dx ± ey dy``
    (:func:`spread_half_width`, the centres of the four quarters of a square of the column's area). A
    lattice of columns whose spacing is not commensurate with the cell (every flow that stretches:
    spacings of 0.5–1 cell between two splits) is then deposited without the cell-scale ripple of point
    sampling: the averaging's transform ``cos(k ex dx)`` vanishes at the lattice's first harmonic
    ``k = 2π / sqrt(A)``, which point sampling aliases onto the grid (±2 % of the thickness at a spacing
    of ⅔ cell with the quadratic B-spline). Mass, momentum and forces stay point-sampled (docs/physics.md).

    Parameters
    ----------
    pos, vel : ndarray, shape (n, 2)
    mass, volume, area : ndarray, shape (n,)
    stress : ndarray, shape (n, 3), N/m
        Depth-integrated stress (xx, yy, xy).
    grid : ndarray, shape (ny, nx, 7)
        Accumulators in the order of :data:`GRID_FIELDS` (not zeroed here); ``area`` is ``Σ w A``, the
        plan area the particles cover at a node.
    gx0, gy0, dx, dy : float
        Local grid origin and spacing.
    order : {1, 2}
    """
    fx = (pos[:, 0] - gx0) / dx
    fy = (pos[:, 1] - gy0) / dy
    bi, wx, dwx = _weights_reference(fx, order)
    bj, wy, dwy = _weights_reference(fy, order)
    for a in range(order + 1):
        for b in range(order + 1):
            j = bj + a
            i = bi + b
            w = wy[:, a] * wx[:, b]
            gwx = wy[:, a] * dwx[:, b] / dx
            gwy = dwy[:, a] * wx[:, b] / dy
            np.add.at(grid[..., 0], (j, i), w * mass)
            np.add.at(grid[..., 1], (j, i), w * mass * vel[:, 0])
            np.add.at(grid[..., 2], (j, i), w * mass * vel[:, 1])
            # f_i = -sum_p A_p sigma_p . grad w
            np.add.at(grid[..., 3], (j, i), -area * (stress[:, 0] * gwx + stress[:, 2] * gwy))
            np.add.at(grid[..., 4], (j, i), -area * (stress[:, 2] * gwx + stress[:, 1] * gwy))
            if order == 1:
                np.add.at(grid[..., 5], (j, i), w * volume)
                np.add.at(grid[..., 6], (j, i), w * area)
    if order == 2:
        ex, ey = spread_half_width(area, dx, dy)
        si, sx = _spread_weights_reference(fx, ex)
        sj, sy = _spread_weights_reference(fy, ey)
        for a in range(4):
            for b in range(4):
                w = sy[:, a] * sx[:, b]
                on = w > 0.0
                idx = (sj[on] + a, si[on] + b)
                np.add.at(grid[..., 5], idx, w[on] * volume[on])
                np.add.at(grid[..., 6], idx, w[on] * area[on])


def grid_update_reference(grid, slope, hessian, nodes, *, j0, i0, dt, g, dx, dy, rho, model, mu, xi, tau_y,
                          eta, n_hb, curvature):
    """Nodal update with gravity along the terrain, the surface constraint and basal resistance.

    Parameters
    ----------
    grid : ndarray, shape (ny, nx, 7)
        Summed P2G results of the local box (:data:`GRID_FIELDS`); the rheology's thickness at a node
        is ``vol / area`` (the mean column thickness there), times cos θ for the slope-normal one.
    slope : ndarray, shape (NY, NX, 2)
        Terrain gradient ``(∂Z/∂x, ∂Z/∂y)`` on the global DTM grid; the box starts at node ``(j0, i0)``.
    hessian : ndarray, shape (NY, NX, 3)
        ``(Z_xx, Z_xy, Z_yy)`` on the global grid [1/m].
    nodes : ndarray, shape (ny, nx, 5)
        Output (:data:`NODE_FIELDS`): new nodal velocity, its change (for FLIP) and the nodal thickness
        ``vol / (dx dy)``.
    dt, g, dx, dy, rho : float
    model : int
        Rheology id; ``mu`` [-], ``xi`` [m/s²], ``tau_y`` [Pa], ``eta`` [Pa s] (or consistency
        k [Pa sⁿ]), ``n_hb`` [-] its parameters.
    curvature : bool
        Add the centrifugal term ``uᵀ H u`` to the basal normal stress.
    """
    ny, nx = grid.shape[:2]
    for j in range(ny):
        for i in range(nx):
            m = grid[j, i, 0]
            if m <= 0.0:
                nodes[j, i] = 0.0
                continue
            nodes[j, i, 4] = grid[j, i, 5] / (dx * dy)
            vx0 = grid[j, i, 1] / m
            vy0 = grid[j, i, 2] / m
            sx, sy = slope[j0 + j, i0 + i]
            s2 = sx * sx + sy * sy
            inv = 1.0 / (1.0 + s2)
            kappa = 0.0
            if curvature:
                hxx, hxy, hyy = hessian[j0 + j, i0 + i]
                kappa = vx0 * vx0 * hxx + 2 * vx0 * vy0 * hxy + vy0 * vy0 * hyy
            gn = max(g + kappa, 0.0)            # normal reaction per unit mass / cos(theta)
            ax = grid[j, i, 3] / m
            ay = grid[j, i, 4] / m
            adz = ax * sx + ay * sy
            ax = ax - (adz + g) * sx * inv
            ay = ay - (adz + g) * sy * inv
            ux = vx0 + dt * ax
            uy = vy0 + dt * ay
            if model != FRICTIONLESS:
                cos_t = math.sqrt(inv)
                ga = grid[j, i, 6]
                hn = grid[j, i, 5] / ga * cos_t if ga > 0.0 else 0.0  # slope-normal
                w = ux * sx + uy * sy
                V = math.sqrt(ux * ux + uy * uy + w * w)
                if V > 0.0:
                    if model == COULOMB or model == VOELLMY:
                        a0 = mu * gn * cos_t
                    else:
                        a0 = tau_y / (rho * max(hn, H_DRY))
                    if hn < H_DRY and model != COULOMB:
                        Vn = max(V - dt * a0, 0.0)
                    else:
                        Vn = _resist(V, dt, a0, model, xi, eta, n_hb, rho, max(hn, H_DRY), g)
                    ux *= Vn / V
                    uy *= Vn / V
            nodes[j, i, :4] = (ux, uy, ux - vx0, uy - vy0)


def g2p_reference(pos, vel, volume, area, height, stress, slope, nodes,
                  *, gx0, gy0, dx, dy, j0, i0, order, dt, flip, rho, g, k_earth, k_act, k_pass, reproject=True,
                  thickness=THICKNESS_PARTICLES, footprint=None):
    """Grid-to-particle: velocity (PIC/FLIP blend), position, area, thickness and stress (in place).

    Parameters
    ----------
    pos, vel : ndarray, shape (n, 2)
    volume, area, height : ndarray, shape (n,)
    stress : ndarray, shape (n, 3)
    slope : ndarray, shape (NY, NX, 2)
        Terrain gradient on the global DTM grid (the local box starts at node ``(j0, i0)``).
    nodes : ndarray, shape (ny, nx, 4)
        Nodal velocity and its change (:data:`NODE_FIELDS`).

    ``k_earth`` is used when ``k_act < 0`` (constant earth pressure); else the Savage–Hutter
    coefficient is ``k_act`` where the flow expands (∇·v > 0) and ``k_pass`` where it contracts.
    The terrain slope of ``cos²θ`` in ``P`` is the DTM's bilinear gradient at the particle's position at
    the start of the step (the one the tangent projection starts from).
    ``reproject`` (the curvature in the acceleration): project the velocity onto the tangent plane at the
    new position, keeping its speed along the surface (:func:`tangent_projection`).
    ``thickness``: :data:`THICKNESS_PARTICLES` updates the area ``A ← A det(I + dt L)`` and ``h = V / A``;
    :data:`THICKNESS_GRID` takes the grid's thickness at the particle (the one this step's P2G gave, the
    basis-weighted ``Σ w h_i`` of ``nodes[..., 4]``) carried through this step's deformation,
    ``h = Σ w h_i / det(I + dt L)``, and ``A = V / h``: the columns then feel how close their neighbours
    are, which keeps the particle distribution, hence the thickness on the grid, free of the cell-scale
    clustering the tracked areas cannot see (docs/physics.md, "Thickness").
    ``footprint`` (n, 4), optional: the half-axes ``r1, r2`` of each column's plan footprint (the
    parallelogram ``x ± r1 ± r2``), deformed with the flow, ``r ← (I + dt L) r``.
    """
    fx = (pos[:, 0] - gx0) / dx
    fy = (pos[:, 1] - gy0) / dy
    bi, wx, dwx = _weights_reference(fx, order)
    bj, wy, dwy = _weights_reference(fy, order)
    n = len(pos)
    v_pic = np.zeros((n, 2))
    dv = np.zeros((n, 2))
    L = np.zeros((n, 2, 2))
    hg = np.zeros(n)
    for a in range(order + 1):
        for b in range(order + 1):
            j = bj + a
            i = bi + b
            w = wy[:, a] * wx[:, b]
            gwx = wy[:, a] * dwx[:, b] / dx
            gwy = dwy[:, a] * wx[:, b] / dy
            gvx, gvy = nodes[j, i, 0], nodes[j, i, 1]
            v_pic[:, 0] += w * gvx
            v_pic[:, 1] += w * gvy
            dv[:, 0] += w * nodes[j, i, 2]
            dv[:, 1] += w * nodes[j, i, 3]
            L[:, 0, 0] += gvx * gwx
            L[:, 0, 1] += gvx * gwy
            L[:, 1, 0] += gvy * gwx
            L[:, 1, 1] += gvy * gwy
            if thickness == THICKNESS_GRID:
                hg += w * nodes[j, i, 4]
    vel[:] = flip * (vel + dv) + (1 - flip) * v_pic
    X0, Y0 = gx0 - i0 * dx, gy0 - j0 * dy
    go = _grad_bilinear_reference(slope, pos, X0, Y0, dx, dy)
    pos += dt * (v_pic - 0.5 * dv)      # trapezoidal in time: exact for a uniform acceleration
    gn = _grad_bilinear_reference(slope, pos, X0, Y0, dx, dy)
    if reproject:
        vel[:] = tangent_projection(vel, go, gn)
    J = (1 + dt * L[:, 0, 0]) * (1 + dt * L[:, 1, 1]) - dt * dt * L[:, 0, 1] * L[:, 1, 0]
    if thickness == THICKNESS_GRID:
        area[:] = volume * J / hg
    else:
        area *= J
    if footprint is not None:
        for k in (0, 2):
            r = footprint[:, k:k + 2].astype(float)
            footprint[:, k:k + 2] = r + dt * np.einsum("nij,nj->ni", L, r)
    height[:] = volume / area
    cos2 = 1.0 / (1.0 + go[:, 0] ** 2 + go[:, 1] ** 2)
    if k_act < 0:
        K = np.full(n, k_earth)
    else:
        K = np.where(L[:, 0, 0] + L[:, 1, 1] > 0, k_act, k_pass)
    P = 0.5 * K * rho * g * cos2 * height ** 2
    stress[:, 0] = -P
    stress[:, 1] = -P
    stress[:, 2] = 0.0


def _grad_bilinear_reference(slope, pos, X0, Y0, dx, dy):
    """∇Z at points by the bilinear basis of the global DTM grid (origin ``X0, Y0``), shape (n, 2)."""
    return np.column_stack([bilinear_reference(slope[..., k], pos[:, 0], pos[:, 1], x0=X0, y0=Y0, dx=dx, dy=dy)
                            for k in range(2)])


def tangent_projection(vel, g_old, g_new):
    """Horizontal velocity after a particle moves from where the terrain gradient is ``g_old`` to where it
    is ``g_new`` (shape (n, 2) each): the 3D velocity ``(u, g_old · u)`` projected onto the new tangent
    plane (normal ``(−g_new, 1)``) and scaled back to its speed. The direction turns with the surface
    (a flow climbing a bank sideways is turned back, its velocity along the bank kept); on a 1D profile
    this is ``u sqrt((1 + g_old²) / (1 + g_new²))``; on a plane the identity."""
    u = np.asarray(vel, dtype=float)
    wo = np.einsum("ij,ij->i", u, g_old)
    d = (wo - np.einsum("ij,ij->i", u, g_new)) / (1.0 + np.einsum("ij,ij->i", g_new, g_new))
    p = u + d[:, None] * g_new
    wn = np.einsum("ij,ij->i", p, g_new)
    n2 = np.einsum("ij,ij->i", p, p) + wn * wn
    s2 = np.einsum("ij,ij->i", u, u) + wo * wo
    f = np.where(n2 > 0, np.sqrt(s2 / np.where(n2 > 0, n2, 1.0)), 1.0)
    return np.where((np.einsum("ij,ij->i", u, u) > 0)[:, None], p * f[:, None], u)


def stress_reference(pos, height, stress, slope, *, gx0, gy0, dx, dy, j0, i0, rho, g, k_earth):
    """Depth-integrated stress ``σ = −P I``, ``P = ½ K ρ g cos²θ h²`` at the particles (in place), θ from
    the DTM's bilinear gradient at ``pos`` (G2P's stress with ``pos`` its positions at the start of the step)."""
    sl = _grad_bilinear_reference(slope, pos, gx0 - i0 * dx, gy0 - j0 * dy, dx, dy)
    P = 0.5 * k_earth * rho * g * height ** 2 / (1.0 + sl[:, 0] ** 2 + sl[:, 1] ** 2)
    stress[:, 0] = -P
    stress[:, 1] = -P
    stress[:, 2] = 0.0


# --- per-step accounting: the outflow test, the strip test and the reductions ----------------------------
def column_stats_reference(pos, vel, mass, height, g):
    """Per-rank sums and extrema of a column set: the first 11 entries of :data:`STATS`.

    Returns
    -------
    ndarray, shape (11,)
        ``[mass, kinetic energy, m x, m y, non-finite count, max |v|, max(|v| + sqrt(g h)),
        min x, max x, min y, max y]`` over the finite particles (extrema ±inf on an empty set).
    """
    fin = np.isfinite(pos).all(1) & np.isfinite(vel).all(1) & np.isfinite(height)
    out = np.array([0, 0, 0, 0, float((~fin).sum()), 0, 0, np.inf, -np.inf, np.inf, -np.inf], float)
    if not fin.any():
        return out
    pos, vel, mass, height = pos[fin], vel[fin], mass[fin], height[fin]
    sp = np.hypot(vel[:, 0], vel[:, 1])
    out[[0, 1, 2, 3]] = [mass.sum(), 0.5 * float(mass @ sp ** 2), float(mass @ pos[:, 0]), float(mass @ pos[:, 1])]
    out[5] = sp.max()
    out[6] = (sp + np.sqrt(g * np.maximum(height, 0))).max()
    out[7:] = [pos[:, 0].min(), pos[:, 0].max(), pos[:, 1].min(), pos[:, 1].max()]
    return out


def outside_reference(pos, x0, y0, dx, dy, nx, ny, edge, valid_cell, keep):
    """Mark in ``keep`` the particles inside the usable DTM (cells ``edge .. n-2-edge``, valid).

    Returns ``(removed, nonfinite)``: how many are not kept, and how many of those have a non-finite
    position (a fault, never booked as outflow).
    """
    ci = np.floor((pos[:, 0] - x0) * (1.0 / dx))     # the cell rule of every kernel: times 1/dx
    cj = np.floor((pos[:, 1] - y0) * (1.0 / dy))
    fin = np.isfinite(ci) & np.isfinite(cj)
    ok = fin & (ci >= edge) & (ci <= nx - 2 - edge) & (cj >= edge) & (cj <= ny - 2 - edge)
    k = ok.copy()
    k[ok] = valid_cell[cj[ok].astype(np.int64), ci[ok].astype(np.int64)]
    keep[:] = k
    return int((~k).sum()), int((~fin).sum())


def accounting_reference(pos, vel, mass, height, valid_cell, flags, cells, hist, *, x0, y0, dx, dy, nx, ny, edge, g_wave,
                         axis, own_lo, own_hi, footprint=None, split2=0.0, split_idx=None, area=None, split_area=0.0,
                         ids=None, split_id_limit=2 ** 62):
    """Flag each particle and reduce the kept ones (the end of a step; :data:`STATS`).

    Parameters
    ----------
    pos, vel, mass, height : ndarray
        The particles after G2P.
    valid_cell : ndarray of bool, shape (NY-1, NX-1)
        DTM cells whose four nodes hold data.
    flags : ndarray of uint8, shape (n,)
        Output: :data:`FLAG_NONFINITE` (position, velocity or height not finite), :data:`FLAG_GONE`
        (off the usable DTM, cells ``edge .. n-2-edge``, or on a nodata cell: outflow),
        :data:`FLAG_LEAVING` (kept, but its cell along the strip ``axis`` lies outside
        ``[own_lo, own_hi)``), else :data:`FLAG_KEEP`.
    cells : ndarray of int64, shape (n,)
        Output: the global cell index along ``axis`` of each kept particle, −1 for the others.
    hist : ndarray of int64, shape (m,)
        Output (added to): kept particles per global cell index along ``axis`` (the last bin also
        counts the cells beyond it); the solver balances its strips with it.
    x0, y0, dx, dy, nx, ny : DTM origin, spacing and node counts.
    edge : int
    g_wave : float
        ``K g`` of the wave speed ``sqrt(K g h)`` [m/s²].
    axis, own_lo, own_hi : int
        This rank's strip along ``axis`` (0: x, 1: y), in global cell indices.
    footprint, split2, split_idx, area, split_area, ids, split_id_limit : optional
        Kept columns whose longer footprint half-axis exceeds ``sqrt(split2)`` [m], whose area exceeds
        ``split_area`` [m²] (columns sheared long but not thinned are not split) and whose id is below
        ``split_id_limit`` (not yet split ``split_levels`` times, see ``solver.child_ids``) are listed in
        ``split_idx`` (ascending) and counted in the last entry.

    Returns
    -------
    ndarray, shape (15,)
    """
    fin = np.isfinite(pos).all(1) & np.isfinite(vel).all(1) & np.isfinite(height)
    keep = np.empty(len(pos), bool)
    outside_reference(np.where(fin[:, None], pos, np.nan), x0, y0, dx, dy, nx, ny, edge, valid_cell, keep)
    with np.errstate(invalid="ignore"):
        c = np.floor((pos[:, axis] - (x0, y0)[axis]) * (1.0 / (dx, dy)[axis]))
    leaving = keep & ((c < own_lo) | (c >= own_hi))
    hist += np.bincount(np.minimum(c[keep].astype(np.int64), len(hist) - 1), minlength=len(hist))
    cells[:] = np.where(keep, np.nan_to_num(c), -1).astype(np.int64)
    flags[:] = np.where(~fin, FLAG_NONFINITE, np.where(~keep, FLAG_GONE, np.where(leaving, FLAG_LEAVING, FLAG_KEEP)))
    st = column_stats_reference(pos[keep], vel[keep], mass[keep], height[keep], g_wave)
    st[4] = float((~fin).sum())
    gone = fin & ~keep
    n_split = 0
    if footprint is not None and split2 > 0:
        e = np.maximum(footprint[:, 0] ** 2 + footprint[:, 1] ** 2, footprint[:, 2] ** 2 + footprint[:, 3] ** 2)
        big = area > split_area if area is not None else True
        young = ids < split_id_limit if ids is not None else True
        idx = np.flatnonzero(keep & (e > split2) & big & young)
        n_split = len(idx)
        split_idx[:n_split] = idx
    return np.concatenate([st, [float(gone.sum()), float(mass[gone].sum()), float(leaving.sum()), float(n_split)]])


def update_peaks_reference(grid, nodes, slope, thickness, speed, pressure, arrival, *, j0, i0, cell_area, rho,
                           threshold, time):
    """Fold one step's nodal fields into the peak fields of the whole DTM (in place).

    Parameters
    ----------
    grid, nodes : ndarray, shape (ny, nx, 7) and (ny, nx, 4)
        P2G sums and nodal update of the local box starting at DTM node ``(j0, i0)``.
    slope : ndarray, shape (NY, NX, 2)
        Terrain gradient on the global grid: the speed is the one along the surface,
        ``sqrt(|u|² + (∇Z · u)²)`` (AvaFrame's flow velocity), not the horizontal ``|u|``.
    thickness, speed, pressure, arrival : ndarray, shape (NY, NX)
        Peak vertical thickness ``Σ w V / (dx dy)`` [m], speed [m/s], pressure ``ρ V²`` [Pa] and first
        arrival time [s] (inf before). Speed, pressure and arrival count only where the thickness is at
        least ``threshold`` [m]: the velocity of a node that only the far tail of a stencil reaches is not a
        flow speed.
    cell_area, rho, time : float
    """
    ny, nx = grid.shape[:2]
    sl = (slice(j0, j0 + ny), slice(i0, i0 + nx))
    h = grid[..., 5] / cell_area
    s = slope[sl]
    w = nodes[..., 0] * s[..., 0] + nodes[..., 1] * s[..., 1]
    v2 = nodes[..., 0] ** 2 + nodes[..., 1] ** 2 + w * w
    np.maximum(thickness[sl], h, out=thickness[sl])
    wet = h >= threshold
    np.maximum(speed[sl], np.where(wet, np.sqrt(v2), 0.0), out=speed[sl])
    np.maximum(pressure[sl], np.where(wet, rho * v2, 0.0), out=pressure[sl])
    arr = arrival[sl]
    arr[wet & ~np.isfinite(arr)] = time


# --- splitting long columns (solver._split): the plan and the halves ---------------------------------------
#: bits of a column id below which the initial column's index lies; above it the column's place in the
#: binary tree of its splits (0 for a column never split)
ID_BITS = 32


def child_ids(ids, max_levels):
    """Ids of the two halves of split columns: with ``id = i + (h - 1) 2^32`` (``i`` the initial column,
    ``h`` its heap index in the tree of splits, 1 for the initial column), the halves are the heap nodes
    ``2h`` and ``2h + 1``. Returns ``(id_a, id_b, ok)``; ``ok`` is False past ``max_levels`` splits."""
    ids = np.asarray(ids, dtype=np.int64)
    low = ids & ((1 << ID_BITS) - 1)
    h = (ids >> ID_BITS) + 1
    ok = h < (1 << max_levels)
    return low + ((2 * h - 1) << ID_BITS), low + ((2 * h) << ID_BITS), ok


def _usable_reference(xy, x0, y0, dx, dy, nx, ny, edge, valid_cell):
    ci = np.floor((xy[:, 0] - x0) * (1.0 / dx))
    cj = np.floor((xy[:, 1] - y0) * (1.0 / dy))
    ok = np.isfinite(ci) & np.isfinite(cj) & (ci >= edge) & (ci <= nx - 2 - edge) & (cj >= edge) & (cj <= ny - 2 - edge)
    out = np.zeros(len(xy), bool)
    out[ok] = valid_cell[cj[ok].astype(np.int64), ci[ok].astype(np.int64)]
    return out


def _split_axis_reference(footprint):
    """The longer footprint half-axis ``d`` (float32, shape (k, 2)) and whether it is ``r1``."""
    r1, r2 = footprint[:, :2], footprint[:, 2:]
    long1 = np.einsum("ij,ij->i", r1, r1) >= np.einsum("ij,ij->i", r2, r2)
    return np.where(long1[:, None], r1, r2), long1


def limit_split_reach(footprint, idx, reach):
    """Shorten both footprint half-axes of the columns ``idx`` to at most ``reach`` [m] (in place), keeping
    their directions; returns how many half-axes were shortened.

    The first part of :func:`split_plan_reference` (the compiled :func:`split_plan` does it in its own loop
    over the candidates): the halves are then placed at most ``reach / 2`` from their parent. A column sheared long but not thinned is not split (its neighbours
    cover its length: :meth:`~dampm_kratos.dampm.solver.Solver._split_rule`), and its footprint, updated by
    ``(I + dt L)`` every step, keeps growing — on avaAlr to hundreds of cells, since nothing else reads it.
    When such a column later thins and is split, halves at ``x ∓ d/2`` of that footprint would move half of
    its material tens or hundreds of cells in one step (measured before this limit: half the splits of the
    avaAlr runout moved their halves more than 3.5 cells, the largest 418 cells; docs/validation.md (n)).
    With ``reach`` the split length's half (the half-axis at which a split is due) the column is split as
    if when it first grew past the split length. Mass, momentum, volume, centre of mass and kinetic energy
    are kept exactly either way (the halves stay symmetric about the parent).

    ``footprint`` float32, shape (n, 4) (``r1x, r1y, r2x, r2y``); ``idx`` int64, shape (k,).
    """
    if len(idx) == 0:
        return 0
    fp = footprint[idx].astype(np.float64).reshape(-1, 2, 2)
    length = np.sqrt(np.einsum("kai,kai->ka", fp, fp))
    scale = np.where(length > reach, reach / np.maximum(length, 1e-300), 1.0)
    footprint[idx] = (fp * scale[:, :, None]).reshape(-1, 4).astype(np.float32)
    return int(np.count_nonzero(length > reach))


def split_plan_reference(idx, pos, footprint, ids, valid_cell, *, x0, y0, dx, dy, nx, ny, edge, max_levels,
                         reach):
    """Which of the columns ``idx`` (longer than the split length) are split, once both footprint half-axes
    of every one of them are shortened to at most ``reach`` [m] (:func:`limit_split_reach`, in place): both
    halves, at ``x ∓ d/2`` with ``d`` the longer half-axis, inside the usable DTM (cells ``edge .. n-2-edge``,
    valid) and fewer than ``max_levels`` splits so far (ids: :func:`child_ids`). The kept entries are moved
    to the front of ``idx`` (in order); returns how many."""
    limit_split_reach(footprint, idx, reach)
    d, _ = _split_axis_reference(footprint[idx])
    x = pos[idx]
    _, _, ok = child_ids(ids[idx], max_levels)
    ok = ok & _usable_reference(x - 0.5 * d, x0, y0, dx, dy, nx, ny, edge, valid_cell) & \
        _usable_reference(x + 0.5 * d, x0, y0, dx, dy, nx, ny, edge, valid_cell)
    k = int(ok.sum())
    idx[:k] = idx[ok]
    return k


def split_apply_reference(idx, n0, pos, footprint, ids, mass, volume, area, flags, cells, hist, *, x0, y0, dx, dy,
                          axis, own_lo, own_hi):
    """Make the halves of the columns ``idx``, whose copies are the rows ``n0 .. n0 + len(idx)`` (in place).

    Each half gets half the mass, volume and area, the footprint with its longer half-axis ``d`` halved, the
    position ``x ∓ d/2`` and the id of its node in the binary tree of splits (:func:`child_ids`); both
    are flagged against this rank's strip ``[own_lo, own_hi)`` along ``axis`` and counted in ``hist`` (the
    parents' old entries removed) when it has more than one bin. Returns ``(leaving, xmin, xmax, ymin,
    ymax)``: the change in the count of columns beyond the strip and the halves' extent."""
    k = len(idx)
    new = n0 + np.arange(k)
    fp = footprint[idx]
    d, long1 = _split_axis_reference(fp)
    x = pos[idx]
    ida, idb, _ = child_ids(ids[idx], 62)
    was_leaving = int(np.count_nonzero(flags[idx] == FLAG_LEAVING))
    if len(hist) > 1:
        np.add.at(hist, np.minimum(cells[idx], len(hist) - 1), -1)
    half = np.where(long1[:, None], np.column_stack([0.5 * d, fp[:, 2:]]), np.column_stack([fp[:, :2], 0.5 * d]))
    footprint[idx] = half
    footprint[new] = half
    for a in (mass, volume, area):
        a[idx] *= 0.5
        a[new] = a[idx]
    pos[idx] = x - 0.5 * d
    pos[new] = x + 0.5 * d
    ids[idx] = ida
    ids[new] = idb
    both = np.concatenate([idx, new])
    xy = pos[both]
    c = np.floor((xy[:, axis] - (x0, y0)[axis]) * (1.0 / (dx, dy)[axis])).astype(np.int64)
    leaving = (c < own_lo) | (c >= own_hi)
    flags[both] = np.where(leaving, FLAG_LEAVING, FLAG_KEEP)
    cells[both] = c
    if len(hist) > 1:
        np.add.at(hist, np.minimum(c, len(hist) - 1), 1)
    return (int(np.count_nonzero(leaving)) - was_leaving, float(xy[:, 0].min()), float(xy[:, 0].max()),
            float(xy[:, 1].min()), float(xy[:, 1].max()))



# --- dispatch: the compiled kernels (numba is a dependency) -----------------------------------------------------
# built ahead of time where a valid build exists (kernels/aot.py: no numba import), else numba's JIT and cache
from . import aot as _aot  # noqa: E402
from .layout import GRID_STRIDE, TILE_SHIFT  # noqa: E402

_c = _aot.module("mpm_compiled")


def new_grid(ny, nx):
    """Zeroed P2G accumulators for a box of ``ny x nx`` nodes, shape ``(ny, nx, GRID_STRIDE)``: the
    fields of :data:`GRID_FIELDS` and one pad (always 0), one 64-byte line per node — the layout the
    compiled quadratic P2G adds into with one vector per node (``kernels/simd.py``)."""
    return np.zeros((ny, nx, GRID_STRIDE))


def _strided(grid):
    """True when ``grid`` is the compiled quadratic P2G's own layout (:func:`new_grid`)."""
    return grid.shape[-1] == GRID_STRIDE and grid.dtype == np.float64 and grid.flags.c_contiguous


#: nodes per tile side (:data:`~.layout.TILE_SHIFT`): P2G marks the tiles it deposits in, the grid
#: update and the peak fields visit only those
TILE = 1 << TILE_SHIFT


def new_tiles(ny, nx):
    """An unmarked tile mask for a box of ``ny x nx`` nodes (uint8, one entry per :data:`TILE` x TILE)."""
    return np.zeros((-(-ny // TILE), -(-nx // TILE)), dtype=np.uint8)


def all_tiles(grid):
    """Every tile of ``grid``'s box marked (the references' whole-box semantics)."""
    return np.ones_like(new_tiles(grid.shape[0], grid.shape[1]))


#: P2G marks tiles only in boxes with fewer particles than this per node; a denser box is marked whole
#: (then nearly every tile holds material anyway, and the marking would cost ~3 % of the step: RESULTS.md)
SPARSE_BELOW = 1.0


def p2g(pos, vel, mass, volume, area, stress, grid, *, gx0, gy0, dx, dy, order, tiles=None):
    """Compiled :func:`p2g_reference`; marks in ``tiles`` (:func:`new_tiles`, optional) every tile holding a
    node a particle can reach (the quadratic basis: its cell −1 … +2 along each axis, the spread included;
    the linear: the cell's corners) — in a box of fewer than :data:`SPARSE_BELOW` particles per node; a
    denser box has every tile marked.

    ``grid`` is best the padded layout of :func:`new_grid` (the quadratic kernel adds a node as one vector);
    any other ``(ny, nx, >= 7)`` float array (the references' 7 fields, Fortran order) works through a padded
    copy added into it.

    Returns, for the linear basis, the number of runs of consecutive particles in one cell (the kernel
    keeps a run's corner sums in registers; nothing reorders the particles, so this is a diagnostic of
    their order only), None for the quadratic basis.
    """
    if tiles is None:                    # no mask asked for: nothing to mark
        tiles, mark = all_tiles(grid), False
    else:
        mark = len(pos) < SPARSE_BELOW * grid.shape[0] * grid.shape[1]
        if not mark:
            tiles.fill(1)
    if order != 1:
        # another layout (the references' 7 fields, Fortran order) goes through a padded copy
        work = grid if _strided(grid) else new_grid(grid.shape[0], grid.shape[1])
        _c.p2g_o2(pos, vel, mass, volume, area, stress, float(gx0), float(gy0), float(dx), float(dy), work,
                  spread_min_area(dx, dy), tiles, mark)
        if work is not grid:
            k = min(grid.shape[-1], GRID_STRIDE)
            grid[..., :k] += work[..., :k]
        return None
    f = _c.p2g_o1
    return f(pos, vel, mass, volume, area, stress, float(gx0), float(gy0), float(dx), float(dy), grid, tiles, mark)


def grid_update(grid, slope, hessian, nodes, *, j0, i0, dt, g, dx, dy, rho, model, mu, xi, tau_y, eta, n_hb,
                curvature, tiles=None):
    """Compiled :func:`grid_update_reference` on the nodes of the marked ``tiles`` (all of them by default);
    the other nodes of ``nodes`` are left as they were."""
    _c.grid_update(grid, slope, hessian, nodes, int(j0), int(i0), float(dt), float(g), float(rho), int(model),
                   float(mu), float(xi), float(tau_y), float(eta), float(n_hb), bool(curvature), 1.0 / (dx * dy),
                   all_tiles(grid) if tiles is None else tiles)


_NO_CELLS = np.zeros((1, 1), dtype=np.bool_)
_NO_FLAGS = np.zeros(0, dtype=np.uint8)
_NO_HIST = np.zeros(1, dtype=np.int64)
_NO_CELLS_OUT = np.zeros(0, dtype=np.int64)
def g2p(pos, vel, volume, area, height, stress, slope, nodes, *, gx0, gy0, dx, dy, j0, i0, order, dt, flip, rho,
        g, k_earth, k_act=-1.0, k_pass=-1.0, reproject=True, thickness=THICKNESS_PARTICLES, footprint=None):
    """Compiled :func:`g2p_reference`."""
    f = _c.g2p_o1 if order == 1 else _c.g2p_o2
    nodes = np.ascontiguousarray(nodes)     # the quadratic kernel's vector loads (kernels/simd.py)
    if footprint is None:
        footprint = np.zeros((len(pos), 4), np.float32)
    f(pos, vel, volume, volume, area, height, stress, slope, nodes, float(gx0), float(gy0), float(dx),
      float(dy), int(j0), int(i0), float(dt), float(flip), float(rho), float(g), float(k_earth), float(k_act),
      float(k_pass), bool(reproject), int(thickness), footprint, 0.0, 0.0, _NO_CELLS_OUT,
      _NO_CELLS_OUT, 0, False, _NO_CELLS, _NO_FLAGS, _NO_CELLS_OUT, _NO_HIST, 0.0, 0.0, 0, 0, 0, 0.0, 0, 0, 0)


def g2p_accounted(pos, vel, mass, volume, area, height, stress, slope, nodes, valid_cell, flags, cells, hist, *, gx0,
                  gy0, dx, dy, j0, i0, order, dt, flip, rho, g, k_earth, k_act=-1.0, k_pass=-1.0, reproject=True,
                  thickness=THICKNESS_PARTICLES, footprint=None, split2=0.0, split_area=0.0,
                  split_idx=None, ids=None, split_id_limit=2 ** 62, x0, y0, nx, ny, edge, g_wave, axis=0,
                  own_lo=-(2 ** 62), own_hi=2 ** 62):
    """:func:`g2p` followed by :func:`accounting_reference`, in one pass over the particles.

    Returns the accounting array (:data:`STATS`, shape (15,)), writes ``flags``, ``cells`` and the
    indices of the columns to split (``split_idx``, when ``split2 > 0``; ``ids`` below
    ``split_id_limit`` only) and adds into ``hist``.
    """
    if split_idx is None:
        split_idx, split2 = _NO_CELLS_OUT, 0.0
    if ids is None:
        ids, split_id_limit = np.zeros(len(pos), np.int64), 2 ** 62
    if footprint is None:
        footprint, split2 = np.zeros((len(pos), 4), np.float32), 0.0
    f = _c.g2p_o1 if order == 1 else _c.g2p_o2
    nodes = np.ascontiguousarray(nodes)     # the quadratic kernel's vector loads (kernels/simd.py)
    return f(pos, vel, mass, volume, area, height, stress, slope, nodes, float(gx0), float(gy0), float(dx),
             float(dy), int(j0), int(i0), float(dt), float(flip), float(rho), float(g), float(k_earth),
             float(k_act), float(k_pass), bool(reproject), int(thickness), footprint,
             float(split2), float(split_area), split_idx, ids, int(min(split_id_limit, 2 ** 62)), True,
             valid_cell, flags, cells, hist, float(x0), float(y0), int(nx), int(ny),
             int(edge), float(g_wave), int(axis), int(max(own_lo, -(2 ** 62))), int(min(own_hi, 2 ** 62)))


def update_peaks(grid, nodes, slope, thickness, speed, pressure, arrival, *, j0, i0, cell_area, rho, threshold,
                 time, tiles=None):
    """Compiled :func:`update_peaks_reference` from the nodes of the marked ``tiles`` (all by default)."""
    _c.update_peaks(grid, nodes, slope, thickness, speed, pressure, arrival, int(j0), int(i0), float(cell_area),
                    float(rho), float(threshold), float(time), all_tiles(grid) if tiles is None else tiles)


def column_stats(pos, vel, mass, height, g):
    """Compiled :func:`column_stats_reference`."""
    return _c.column_stats(pos, vel, mass, height, float(g))


def split_plan(idx, pos, footprint, ids, valid_cell, *, x0, y0, dx, dy, nx, ny, edge, max_levels, reach):
    """Compiled :func:`split_plan_reference`."""
    return int(_c.split_plan(idx, pos, footprint, ids, valid_cell, float(x0), float(y0), float(dx), float(dy),
                             int(nx), int(ny), int(edge), int(max_levels), float(reach)))


def split_apply(idx, n0, pos, footprint, ids, mass, volume, area, flags, cells, hist, *, x0, y0, dx, dy, axis,
                own_lo, own_hi):
    """Compiled :func:`split_apply_reference`."""
    out = _c.split_apply(idx, int(n0), pos, footprint, ids, mass, volume, area, flags, cells, hist, float(x0),
                         float(y0), float(dx), float(dy), int(axis), int(max(own_lo, -(2 ** 62))),
                         int(min(own_hi, 2 ** 62)))
    return int(out[0]), float(out[1]), float(out[2]), float(out[3]), float(out[4])
