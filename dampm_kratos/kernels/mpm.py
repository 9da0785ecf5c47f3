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

from .interp import numba

# rheology model ids (see dampm_kratos/dampm/rheology.py)
FRICTIONLESS, COULOMB, VOELLMY, BINGHAM, HERSCHEL_BULKLEY = 0, 1, 2, 3, 4
#: nodal thickness below which a node is treated as dry (no resistance terms divided by h)
H_DRY = 1e-6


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


def p2g_reference(pos, vel, mass, volume, area, stress, *, gx0, gy0, dx, dy, order,
                  grid_mass, grid_px, grid_py, grid_fx, grid_fy, grid_vol, grid_area=None):
    """Particle-to-grid: scatter mass, momentum, volume, area and internal force (adds into the grid arrays).

    Parameters
    ----------
    pos, vel : ndarray, shape (n, 2)
    mass, volume, area : ndarray, shape (n,)
    stress : ndarray, shape (n, 3), N/m
        Depth-integrated stress (xx, yy, xy).
    gx0, gy0, dx, dy : float
        Local grid origin and spacing.
    order : {1, 2}
    grid_* : ndarray, shape (ny, nx)
        Accumulators (not zeroed here); ``grid_area`` (``Σ w A``, the plan area the particles cover at a
        node) is optional.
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
            np.add.at(grid_mass, (j, i), w * mass)
            np.add.at(grid_px, (j, i), w * mass * vel[:, 0])
            np.add.at(grid_py, (j, i), w * mass * vel[:, 1])
            np.add.at(grid_vol, (j, i), w * volume)
            if grid_area is not None:
                np.add.at(grid_area, (j, i), w * area)
            # f_i = -sum_p A_p sigma_p . grad w
            np.add.at(grid_fx, (j, i), -area * (stress[:, 0] * gwx + stress[:, 2] * gwy))
            np.add.at(grid_fy, (j, i), -area * (stress[:, 2] * gwx + stress[:, 1] * gwy))


def _resist(V, dt, a0, model, xi, eta, n_hb, rho, hn, g):
    """Speed after an implicit step of basal resistance from trial speed ``V`` (never below 0)."""
    R = V - dt * a0
    if R <= 0.0:
        return 0.0
    if model == VOELLMY:
        c = dt * g / (xi * hn)
        return 2.0 * R / (1.0 + math.sqrt(1.0 + 4.0 * c * R))
    if model == BINGHAM:
        return R / (1.0 + dt * 3.0 * eta / (rho * hn * hn))
    if model == HERSCHEL_BULKLEY:
        # V + dt * k ((2n+1) V / (n hn))^n / (rho hn) = R, Newton from V = R (monotone, concave for n<1)
        c = dt * eta * ((2.0 * n_hb + 1.0) / (n_hb * hn)) ** n_hb / (rho * hn)
        U = R
        for _ in range(30):
            fU = U + c * U ** n_hb - R
            dU = 1.0 + c * n_hb * U ** (n_hb - 1.0) if U > 0 else 1e30
            Un = U - fU / dU
            if Un <= 0.0:
                Un = 0.5 * U
            if abs(Un - U) <= 1e-14 * (1.0 + R):
                U = Un
                break
            U = Un
        return U
    return R


def grid_update_reference(grid_mass, grid_px, grid_py, grid_fx, grid_fy, grid_vol, dzdx, dzdy, hxx, hxy, hyy,
                          *, j0, i0, dt, g, dx, dy, rho, model, mu, xi, tau_y, eta, n_hb, curvature,
                          out_vx, out_vy, out_dvx, out_dvy, grid_area=None):
    """Nodal update with gravity along the terrain, the surface constraint and basal resistance.

    Parameters
    ----------
    grid_* : ndarray, shape (ny, nx)
        Summed P2G results (mass, momentum, internal force, volume) of the local box.
    grid_area : ndarray, shape (ny, nx), optional
        Summed ``Σ w A``; the rheology's thickness at a node is ``grid_vol / grid_area`` (the mean column
        thickness there). Without it, ``grid_vol / (dx dy)`` (thinner than the columns at the margins).
    dzdx, dzdy, hxx, hxy, hyy : ndarray, shape (NY, NX)
        Terrain gradient and Hessian on the global DTM grid; the box starts at node ``(j0, i0)``.
    dt, g, dx, dy, rho : float
    model : int
        Rheology id; ``mu`` [-], ``xi`` [m/s²], ``tau_y`` [Pa], ``eta`` [Pa s] (or consistency
        k [Pa sⁿ]), ``n_hb`` [-] its parameters.
    curvature : bool
        Add the centrifugal term ``uᵀ H u`` to the basal normal stress.
    out_vx, out_vy : new nodal velocity; out_dvx, out_dvy : its change (for FLIP).
    """
    if grid_area is None:
        grid_area = np.full(grid_mass.shape, dx * dy)
    ny, nx = grid_mass.shape
    for j in range(ny):
        for i in range(nx):
            m = grid_mass[j, i]
            if m <= 0.0:
                out_vx[j, i] = out_vy[j, i] = out_dvx[j, i] = out_dvy[j, i] = 0.0
                continue
            vx0 = grid_px[j, i] / m
            vy0 = grid_py[j, i] / m
            sx = dzdx[j0 + j, i0 + i]
            sy = dzdy[j0 + j, i0 + i]
            s2 = sx * sx + sy * sy
            inv = 1.0 / (1.0 + s2)
            kappa = 0.0
            if curvature:
                kappa = vx0 * vx0 * hxx[j0 + j, i0 + i] + 2 * vx0 * vy0 * hxy[j0 + j, i0 + i] + vy0 * vy0 * hyy[j0 + j, i0 + i]
            gn = max(g + kappa, 0.0)            # normal reaction per unit mass / cos(theta)
            ax = grid_fx[j, i] / m
            ay = grid_fy[j, i] / m
            adz = ax * sx + ay * sy
            ax = ax - (adz + g) * sx * inv
            ay = ay - (adz + g) * sy * inv
            ux = vx0 + dt * ax
            uy = vy0 + dt * ay
            if model != FRICTIONLESS:
                cos_t = math.sqrt(inv)
                hn = grid_vol[j, i] / grid_area[j, i] * cos_t if grid_area[j, i] > 0.0 else 0.0  # slope-normal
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
            out_vx[j, i] = ux
            out_vy[j, i] = uy
            out_dvx[j, i] = ux - vx0
            out_dvy[j, i] = uy - vy0


def g2p_reference(pos, vel, volume, area, height, stress, dzdx, dzdy, gvx, gvy, gdvx, gdvy,
                  *, gx0, gy0, dx, dy, j0, i0, order, dt, flip, rho, g, k_earth, k_act, k_pass):
    """Grid-to-particle: velocity (PIC/FLIP blend), position, area, thickness and stress (in place).

    ``k_earth`` is used when ``k_act < 0`` (constant earth pressure); else the Savage–Hutter
    coefficient is ``k_act`` where the flow expands (∇·v > 0) and ``k_pass`` where it contracts.
    The terrain slope at the particle (for ``cos²θ`` in ``P``) is interpolated with the same basis.
    """
    fx = (pos[:, 0] - gx0) / dx
    fy = (pos[:, 1] - gy0) / dy
    bi, wx, dwx = _weights_reference(fx, order)
    bj, wy, dwy = _weights_reference(fy, order)
    n = len(pos)
    v_pic = np.zeros((n, 2))
    dv = np.zeros((n, 2))
    L = np.zeros((n, 2, 2))
    sl = np.zeros((n, 2))
    for a in range(order + 1):
        for b in range(order + 1):
            j = bj + a
            i = bi + b
            w = wy[:, a] * wx[:, b]
            gwx = wy[:, a] * dwx[:, b] / dx
            gwy = dwy[:, a] * wx[:, b] / dy
            v_pic[:, 0] += w * gvx[j, i]
            v_pic[:, 1] += w * gvy[j, i]
            dv[:, 0] += w * gdvx[j, i]
            dv[:, 1] += w * gdvy[j, i]
            L[:, 0, 0] += gvx[j, i] * gwx
            L[:, 0, 1] += gvx[j, i] * gwy
            L[:, 1, 0] += gvy[j, i] * gwx
            L[:, 1, 1] += gvy[j, i] * gwy
            sl[:, 0] += w * dzdx[j0 + j, i0 + i]
            sl[:, 1] += w * dzdy[j0 + j, i0 + i]
    vel[:] = flip * (vel + dv) + (1 - flip) * v_pic
    X0, Y0 = gx0 - i0 * dx, gy0 - j0 * dy
    go = _grad_bilinear_reference(dzdx, dzdy, pos, X0, Y0, dx, dy)
    pos += dt * (v_pic - 0.5 * dv)      # trapezoidal in time: exact for a uniform acceleration
    gn = _grad_bilinear_reference(dzdx, dzdy, pos, X0, Y0, dx, dy)
    vel *= _reprojection_factor(vel, go, gn)[:, None]
    J = (1 + dt * L[:, 0, 0]) * (1 + dt * L[:, 1, 1]) - dt * dt * L[:, 0, 1] * L[:, 1, 0]
    area *= J
    height[:] = volume / area
    cos2 = 1.0 / (1.0 + sl[:, 0] ** 2 + sl[:, 1] ** 2)
    if k_act < 0:
        K = np.full(n, k_earth)
    else:
        K = np.where(L[:, 0, 0] + L[:, 1, 1] > 0, k_act, k_pass)
    P = 0.5 * K * rho * g * cos2 * height ** 2
    stress[:, 0] = -P
    stress[:, 1] = -P
    stress[:, 2] = 0.0


def _grad_bilinear_reference(dzdx, dzdy, pos, X0, Y0, dx, dy):
    """∇Z at points by the bilinear basis of the global DTM grid (origin ``X0, Y0``), shape (n, 2)."""
    from .interp import bilinear_reference
    return np.column_stack([bilinear_reference(dzdx, pos[:, 0], pos[:, 1], x0=X0, y0=Y0, dx=dx, dy=dy),
                            bilinear_reference(dzdy, pos[:, 0], pos[:, 1], x0=X0, y0=Y0, dx=dx, dy=dy)])


def _reprojection_factor(vel, g_old, g_new):
    """Factor on the horizontal velocity that keeps the surface-tangent (3D) speed when a particle moves
    from a point of terrain gradient ``g_old`` to one of ``g_new``: ``sqrt((1 + (û·g_old)²) / (1 + (û·g_new)²))``."""
    s2 = vel[:, 0] ** 2 + vel[:, 1] ** 2
    safe = np.where(s2 > 0, s2, 1.0)
    ao = (vel[:, 0] * g_old[:, 0] + vel[:, 1] * g_old[:, 1]) ** 2 / safe
    an = (vel[:, 0] * g_new[:, 0] + vel[:, 1] * g_new[:, 1]) ** 2 / safe
    return np.where(s2 > 0, np.sqrt((1 + ao) / (1 + an)), 1.0)


def stress_reference(pos, height, stress, dzdx, dzdy, *, gx0, gy0, dx, dy, j0, i0, order, rho, g, k_earth):
    """Depth-integrated stress ``σ = −P I``, ``P = ½ K ρ g cos²θ h²`` at the particles (in place)."""
    fx = (pos[:, 0] - gx0) / dx
    fy = (pos[:, 1] - gy0) / dy
    bi, wx, _ = _weights_reference(fx, order)
    bj, wy, _ = _weights_reference(fy, order)
    sl = np.zeros((len(pos), 2))
    for a in range(order + 1):
        for b in range(order + 1):
            w = wy[:, a] * wx[:, b]
            sl[:, 0] += w * dzdx[j0 + bj + a, i0 + bi + b]
            sl[:, 1] += w * dzdy[j0 + bj + a, i0 + bi + b]
    P = 0.5 * k_earth * rho * g * height ** 2 / (1.0 + sl[:, 0] ** 2 + sl[:, 1] ** 2)
    stress[:, 0] = -P
    stress[:, 1] = -P
    stress[:, 2] = 0.0


# --------------------------------------------------------------------------------------------------
if numba is not None:
    _resist_nb = numba.njit(cache=True, inline="always")(_resist)

    @numba.njit(cache=True, inline="always")
    def _grad_bl(dzdx, dzdy, x, y, X0, Y0, dx, dy):
        ny, nx = dzdx.shape
        fx = min(max((x - X0) / dx, 0.0), nx - 1.0)
        fy = min(max((y - Y0) / dy, 0.0), ny - 1.0)
        i = min(int(fx), nx - 2)
        j = min(int(fy), ny - 2)
        tx = fx - i
        ty = fy - j
        w00 = (1 - tx) * (1 - ty)
        w10 = tx * (1 - ty)
        w01 = (1 - tx) * ty
        w11 = tx * ty
        gx = w00 * dzdx[j, i] + w10 * dzdx[j, i + 1] + w01 * dzdx[j + 1, i] + w11 * dzdx[j + 1, i + 1]
        gy = w00 * dzdy[j, i] + w10 * dzdy[j, i + 1] + w01 * dzdy[j + 1, i] + w11 * dzdy[j + 1, i + 1]
        return gx, gy

    @numba.njit(cache=True, inline="always")
    def _w1(f):
        b = math.floor(f)
        t = f - b
        return int(b), 1.0 - t, t, 0.0, -1.0, 1.0, 0.0

    @numba.njit(cache=True, inline="always")
    def _w2(f):
        b = math.floor(f - 0.5)
        d = f - b
        return (int(b), 0.5 * (1.5 - d) ** 2, 0.75 - (d - 1.0) ** 2, 0.5 * (d - 0.5) ** 2,
                -(1.5 - d), -2.0 * (d - 1.0), d - 0.5)

    # Two specialisations per kernel (2 x 2 and 3 x 3 stencils) so that the stencil loops have
    # constant trip counts and are unrolled by the compiler.
    @numba.njit(cache=True, nogil=True, fastmath=True)
    def _p2g_o1(pos, vel, mass, volume, area, stress, gx0, gy0, dx, dy,
             grid_mass, grid_px, grid_py, grid_fx, grid_fy, grid_vol, grid_area):
        idx = 1.0 / dx
        idy = 1.0 / dy
        wx = np.empty(3)
        wy = np.empty(3)
        dwx = np.empty(3)
        dwy = np.empty(3)
        for p in range(pos.shape[0]):
            fx = (pos[p, 0] - gx0) * idx
            fy = (pos[p, 1] - gy0) * idy
            bi, wx[0], wx[1], wx[2], dwx[0], dwx[1], dwx[2] = _w1(fx)
            bj, wy[0], wy[1], wy[2], dwy[0], dwy[1], dwy[2] = _w1(fy)
            m = mass[p]
            mvx = m * vel[p, 0]
            mvy = m * vel[p, 1]
            vol = volume[p]
            a = area[p]
            sxx = a * stress[p, 0]
            syy = a * stress[p, 1]
            sxy = a * stress[p, 2]
            for aa in range(2):
                j = bj + aa
                for bb in range(2):
                    i = bi + bb
                    w = wy[aa] * wx[bb]
                    gwx = wy[aa] * dwx[bb] * idx
                    gwy = dwy[aa] * wx[bb] * idy
                    grid_mass[j, i] += w * m
                    grid_px[j, i] += w * mvx
                    grid_py[j, i] += w * mvy
                    grid_vol[j, i] += w * vol
                    grid_area[j, i] += w * a
                    grid_fx[j, i] -= sxx * gwx + sxy * gwy
                    grid_fy[j, i] -= sxy * gwx + syy * gwy

    @numba.njit(cache=True, nogil=True, fastmath=True)
    def _p2g_o2(pos, vel, mass, volume, area, stress, gx0, gy0, dx, dy,
             grid_mass, grid_px, grid_py, grid_fx, grid_fy, grid_vol, grid_area):
        idx = 1.0 / dx
        idy = 1.0 / dy
        wx = np.empty(3)
        wy = np.empty(3)
        dwx = np.empty(3)
        dwy = np.empty(3)
        for p in range(pos.shape[0]):
            fx = (pos[p, 0] - gx0) * idx
            fy = (pos[p, 1] - gy0) * idy
            bi, wx[0], wx[1], wx[2], dwx[0], dwx[1], dwx[2] = _w2(fx)
            bj, wy[0], wy[1], wy[2], dwy[0], dwy[1], dwy[2] = _w2(fy)
            m = mass[p]
            mvx = m * vel[p, 0]
            mvy = m * vel[p, 1]
            vol = volume[p]
            a = area[p]
            sxx = a * stress[p, 0]
            syy = a * stress[p, 1]
            sxy = a * stress[p, 2]
            for aa in range(3):
                j = bj + aa
                for bb in range(3):
                    i = bi + bb
                    w = wy[aa] * wx[bb]
                    gwx = wy[aa] * dwx[bb] * idx
                    gwy = dwy[aa] * wx[bb] * idy
                    grid_mass[j, i] += w * m
                    grid_px[j, i] += w * mvx
                    grid_py[j, i] += w * mvy
                    grid_vol[j, i] += w * vol
                    grid_area[j, i] += w * a
                    grid_fx[j, i] -= sxx * gwx + sxy * gwy
                    grid_fy[j, i] -= sxy * gwx + syy * gwy

    @numba.njit(cache=True, nogil=True, fastmath=True)
    def _grid_update(grid_mass, grid_px, grid_py, grid_fx, grid_fy, grid_vol, grid_area, dzdx, dzdy, hxx, hxy, hyy,
                     j0, i0, dt, g, dx, dy, rho, model, mu, xi, tau_y, eta, n_hb, curvature,
                     out_vx, out_vy, out_dvx, out_dvy):
        ny, nx = grid_mass.shape
        for j in range(ny):
            for i in range(nx):
                m = grid_mass[j, i]
                if m <= 0.0:
                    out_vx[j, i] = 0.0
                    out_vy[j, i] = 0.0
                    out_dvx[j, i] = 0.0
                    out_dvy[j, i] = 0.0
                    continue
                vx0 = grid_px[j, i] / m
                vy0 = grid_py[j, i] / m
                sx = dzdx[j0 + j, i0 + i]
                sy = dzdy[j0 + j, i0 + i]
                s2 = sx * sx + sy * sy
                inv = 1.0 / (1.0 + s2)
                kappa = 0.0
                if curvature:
                    kappa = (vx0 * vx0 * hxx[j0 + j, i0 + i] + 2 * vx0 * vy0 * hxy[j0 + j, i0 + i]
                             + vy0 * vy0 * hyy[j0 + j, i0 + i])
                gn = max(g + kappa, 0.0)
                ax = grid_fx[j, i] / m
                ay = grid_fy[j, i] / m
                adz = ax * sx + ay * sy
                ax = ax - (adz + g) * sx * inv
                ay = ay - (adz + g) * sy * inv
                ux = vx0 + dt * ax
                uy = vy0 + dt * ay
                if model != FRICTIONLESS:
                    cos_t = math.sqrt(inv)
                    ga = grid_area[j, i]
                    hn = grid_vol[j, i] / ga * cos_t if ga > 0.0 else 0.0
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
                            Vn = _resist_nb(V, dt, a0, model, xi, eta, n_hb, rho, max(hn, H_DRY), g)
                        ux *= Vn / V
                        uy *= Vn / V
                out_vx[j, i] = ux
                out_vy[j, i] = uy
                out_dvx[j, i] = ux - vx0
                out_dvy[j, i] = uy - vy0

    @numba.njit(cache=True, nogil=True, fastmath=True)
    def _g2p_o1(pos, vel, volume, area, height, stress, dzdx, dzdy, gvx, gvy, gdvx, gdvy,
             gx0, gy0, dx, dy, j0, i0, dt, flip, rho, g, k_earth, k_act, k_pass):
        idx = 1.0 / dx
        idy = 1.0 / dy
        wx = np.empty(3)
        wy = np.empty(3)
        dwx = np.empty(3)
        dwy = np.empty(3)
        half_rg = 0.5 * rho * g
        for p in range(pos.shape[0]):
            fx = (pos[p, 0] - gx0) * idx
            fy = (pos[p, 1] - gy0) * idy
            bi, wx[0], wx[1], wx[2], dwx[0], dwx[1], dwx[2] = _w1(fx)
            bj, wy[0], wy[1], wy[2], dwy[0], dwy[1], dwy[2] = _w1(fy)
            vpx = 0.0
            vpy = 0.0
            dvx = 0.0
            dvy = 0.0
            l00 = 0.0
            l01 = 0.0
            l10 = 0.0
            l11 = 0.0
            slx = 0.0
            sly = 0.0
            for aa in range(2):
                j = bj + aa
                for bb in range(2):
                    i = bi + bb
                    w = wy[aa] * wx[bb]
                    gwx = wy[aa] * dwx[bb] * idx
                    gwy = dwy[aa] * wx[bb] * idy
                    vx = gvx[j, i]
                    vy = gvy[j, i]
                    vpx += w * vx
                    vpy += w * vy
                    dvx += w * gdvx[j, i]
                    dvy += w * gdvy[j, i]
                    l00 += vx * gwx
                    l01 += vx * gwy
                    l10 += vy * gwx
                    l11 += vy * gwy
                    slx += w * dzdx[j0 + j, i0 + i]
                    sly += w * dzdy[j0 + j, i0 + i]
            ux = flip * (vel[p, 0] + dvx) + (1.0 - flip) * vpx
            uy = flip * (vel[p, 1] + dvy) + (1.0 - flip) * vpy
            X0 = gx0 - i0 * dx
            Y0 = gy0 - j0 * dy
            gox, goy = slx, sly   # with the linear basis the stencil value is the bilinear gradient
            pos[p, 0] += dt * (vpx - 0.5 * dvx)
            pos[p, 1] += dt * (vpy - 0.5 * dvy)
            # keep the surface-tangent speed across the change of slope (reprojection)
            s2 = ux * ux + uy * uy
            if s2 > 0.0:
                gnx, gny = _grad_bl(dzdx, dzdy, pos[p, 0], pos[p, 1], X0, Y0, dx, dy)
                ao = (ux * gox + uy * goy) ** 2 / s2
                an = (ux * gnx + uy * gny) ** 2 / s2
                f = math.sqrt((1.0 + ao) / (1.0 + an))
                ux *= f
                uy *= f
            vel[p, 0] = ux
            vel[p, 1] = uy
            J = (1.0 + dt * l00) * (1.0 + dt * l11) - dt * dt * l01 * l10
            a = area[p] * J
            area[p] = a
            h = volume[p] / a
            height[p] = h
            if k_act < 0.0:
                K = k_earth
            elif l00 + l11 > 0.0:
                K = k_act
            else:
                K = k_pass
            P = half_rg * K * h * h / (1.0 + slx * slx + sly * sly)
            stress[p, 0] = -P
            stress[p, 1] = -P
            stress[p, 2] = 0.0


    @numba.njit(cache=True, nogil=True, fastmath=True)
    def _g2p_o2(pos, vel, volume, area, height, stress, dzdx, dzdy, gvx, gvy, gdvx, gdvy,
             gx0, gy0, dx, dy, j0, i0, dt, flip, rho, g, k_earth, k_act, k_pass):
        idx = 1.0 / dx
        idy = 1.0 / dy
        wx = np.empty(3)
        wy = np.empty(3)
        dwx = np.empty(3)
        dwy = np.empty(3)
        half_rg = 0.5 * rho * g
        for p in range(pos.shape[0]):
            fx = (pos[p, 0] - gx0) * idx
            fy = (pos[p, 1] - gy0) * idy
            bi, wx[0], wx[1], wx[2], dwx[0], dwx[1], dwx[2] = _w2(fx)
            bj, wy[0], wy[1], wy[2], dwy[0], dwy[1], dwy[2] = _w2(fy)
            vpx = 0.0
            vpy = 0.0
            dvx = 0.0
            dvy = 0.0
            l00 = 0.0
            l01 = 0.0
            l10 = 0.0
            l11 = 0.0
            slx = 0.0
            sly = 0.0
            for aa in range(3):
                j = bj + aa
                for bb in range(3):
                    i = bi + bb
                    w = wy[aa] * wx[bb]
                    gwx = wy[aa] * dwx[bb] * idx
                    gwy = dwy[aa] * wx[bb] * idy
                    vx = gvx[j, i]
                    vy = gvy[j, i]
                    vpx += w * vx
                    vpy += w * vy
                    dvx += w * gdvx[j, i]
                    dvy += w * gdvy[j, i]
                    l00 += vx * gwx
                    l01 += vx * gwy
                    l10 += vy * gwx
                    l11 += vy * gwy
                    slx += w * dzdx[j0 + j, i0 + i]
                    sly += w * dzdy[j0 + j, i0 + i]
            ux = flip * (vel[p, 0] + dvx) + (1.0 - flip) * vpx
            uy = flip * (vel[p, 1] + dvy) + (1.0 - flip) * vpy
            X0 = gx0 - i0 * dx
            Y0 = gy0 - j0 * dy
            gox, goy = _grad_bl(dzdx, dzdy, pos[p, 0], pos[p, 1], X0, Y0, dx, dy)
            pos[p, 0] += dt * (vpx - 0.5 * dvx)
            pos[p, 1] += dt * (vpy - 0.5 * dvy)
            # keep the surface-tangent speed across the change of slope (reprojection)
            s2 = ux * ux + uy * uy
            if s2 > 0.0:
                gnx, gny = _grad_bl(dzdx, dzdy, pos[p, 0], pos[p, 1], X0, Y0, dx, dy)
                ao = (ux * gox + uy * goy) ** 2 / s2
                an = (ux * gnx + uy * gny) ** 2 / s2
                f = math.sqrt((1.0 + ao) / (1.0 + an))
                ux *= f
                uy *= f
            vel[p, 0] = ux
            vel[p, 1] = uy
            J = (1.0 + dt * l00) * (1.0 + dt * l11) - dt * dt * l01 * l10
            a = area[p] * J
            area[p] = a
            h = volume[p] / a
            height[p] = h
            if k_act < 0.0:
                K = k_earth
            elif l00 + l11 > 0.0:
                K = k_act
            else:
                K = k_pass
            P = half_rg * K * h * h / (1.0 + slx * slx + sly * sly)
            stress[p, 0] = -P
            stress[p, 1] = -P
            stress[p, 2] = 0.0


def p2g(pos, vel, mass, volume, area, stress, *, gx0, gy0, dx, dy, order,
        grid_mass, grid_px, grid_py, grid_fx, grid_fy, grid_vol, grid_area=None):
    """Compiled :func:`p2g_reference`."""
    if numba is None:
        return p2g_reference(pos, vel, mass, volume, area, stress, gx0=gx0, gy0=gy0, dx=dx, dy=dy, order=order,
                             grid_mass=grid_mass, grid_px=grid_px, grid_py=grid_py, grid_fx=grid_fx,
                             grid_fy=grid_fy, grid_vol=grid_vol, grid_area=grid_area)
    if grid_area is None:
        grid_area = np.zeros_like(grid_mass)
    f = _p2g_o1 if order == 1 else _p2g_o2
    f(pos, vel, mass, volume, area, stress, float(gx0), float(gy0), float(dx), float(dy),
      grid_mass, grid_px, grid_py, grid_fx, grid_fy, grid_vol, grid_area)


def grid_update(grid_mass, grid_px, grid_py, grid_fx, grid_fy, grid_vol, dzdx, dzdy, hxx, hxy, hyy,
                *, j0, i0, dt, g, dx, dy, rho, model, mu, xi, tau_y, eta, n_hb, curvature,
                out_vx, out_vy, out_dvx, out_dvy, grid_area=None):
    """Compiled :func:`grid_update_reference`."""
    if grid_area is None:
        grid_area = np.full(grid_mass.shape, float(dx) * float(dy))
    if numba is None:
        return grid_update_reference(
            grid_mass, grid_px, grid_py, grid_fx, grid_fy, grid_vol, dzdx, dzdy, hxx, hxy, hyy, j0=j0, i0=i0,
            dt=dt, g=g, dx=dx, dy=dy, rho=rho, model=model, mu=mu, xi=xi, tau_y=tau_y, eta=eta, n_hb=n_hb,
            curvature=curvature, out_vx=out_vx, out_vy=out_vy, out_dvx=out_dvx, out_dvy=out_dvy,
            grid_area=grid_area)
    _grid_update(grid_mass, grid_px, grid_py, grid_fx, grid_fy, grid_vol, grid_area, dzdx, dzdy, hxx, hxy, hyy,
                 int(j0), int(i0), float(dt), float(g), float(dx), float(dy), float(rho), int(model), float(mu),
                 float(xi), float(tau_y), float(eta), float(n_hb), bool(curvature), out_vx, out_vy, out_dvx, out_dvy)


def g2p(pos, vel, volume, area, height, stress, dzdx, dzdy, gvx, gvy, gdvx, gdvy,
        *, gx0, gy0, dx, dy, j0, i0, order, dt, flip, rho, g, k_earth, k_act=-1.0, k_pass=-1.0):
    """Compiled :func:`g2p_reference`."""
    if numba is None:
        return g2p_reference(pos, vel, volume, area, height, stress, dzdx, dzdy, gvx, gvy, gdvx, gdvy,
                             gx0=gx0, gy0=gy0, dx=dx, dy=dy, j0=j0, i0=i0, order=order, dt=dt, flip=flip,
                             rho=rho, g=g, k_earth=k_earth, k_act=k_act, k_pass=k_pass)
    f = _g2p_o1 if order == 1 else _g2p_o2
    f(pos, vel, volume, area, height, stress, dzdx, dzdy, gvx, gvy, gdvx, gdvy,
      float(gx0), float(gy0), float(dx), float(dy), int(j0), int(i0), float(dt), float(flip),
      float(rho), float(g), float(k_earth), float(k_act), float(k_pass))


# --- per-step reductions and the outflow test, one pass each ------------------------------------------
def column_stats_reference(pos, vel, mass, height, g):
    """Per-rank sums and extrema of a column set, in one array.

    Returns
    -------
    ndarray, shape (11,)
        ``[mass, kinetic energy, m x, m y, non-finite count, max |v|, max(|v| + sqrt(g h)),
        min x, max x, min y, max y]`` (extrema ±inf on an empty set).
    """
    if not len(pos):
        return np.array([0, 0, 0, 0, 0, 0, 0, np.inf, -np.inf, np.inf, -np.inf], float)
    sp = np.hypot(vel[:, 0], vel[:, 1])
    bad = ~(np.isfinite(pos).all(1) & np.isfinite(vel).all(1) & np.isfinite(height))
    return np.array([mass.sum(), 0.5 * float(mass @ sp ** 2), float(mass @ pos[:, 0]), float(mass @ pos[:, 1]),
                     float(bad.sum()), sp.max(), (sp + np.sqrt(g * np.maximum(height, 0))).max(),
                     pos[:, 0].min(), pos[:, 0].max(), pos[:, 1].min(), pos[:, 1].max()])


def outside_reference(pos, x0, y0, dx, dy, nx, ny, edge, valid_cell, keep):
    """Mark in ``keep`` the particles inside the usable DTM (cells ``edge .. n-2-edge``, valid).

    Returns ``(removed, nonfinite)``: how many are not kept, and how many of those have a non-finite
    position (a fault, never booked as outflow).
    """
    ci = np.floor((pos[:, 0] - x0) / dx)
    cj = np.floor((pos[:, 1] - y0) / dy)
    fin = np.isfinite(ci) & np.isfinite(cj)
    ok = fin & (ci >= edge) & (ci <= nx - 2 - edge) & (cj >= edge) & (cj <= ny - 2 - edge)
    k = ok.copy()
    k[ok] = valid_cell[cj[ok].astype(np.int64), ci[ok].astype(np.int64)]
    keep[:] = k
    return int((~k).sum()), int((~fin).sum())


if numba is not None:
    @numba.njit(cache=True, nogil=True)
    def _column_stats(pos, vel, mass, height, g):
        out = np.zeros(11)
        out[7] = np.inf
        out[8] = -np.inf
        out[9] = np.inf
        out[10] = -np.inf
        for p in range(pos.shape[0]):
            x = pos[p, 0]
            y = pos[p, 1]
            vx = vel[p, 0]
            vy = vel[p, 1]
            h = height[p]
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(vx) and math.isfinite(vy)
                    and math.isfinite(h)):
                out[4] += 1.0
                continue
            m = mass[p]
            s2 = vx * vx + vy * vy
            s = math.sqrt(s2)
            out[0] += m
            out[1] += 0.5 * m * s2
            out[2] += m * x
            out[3] += m * y
            if s > out[5]:
                out[5] = s
            c = s + math.sqrt(g * max(h, 0.0))
            if c > out[6]:
                out[6] = c
            out[7] = min(out[7], x)
            out[8] = max(out[8], x)
            out[9] = min(out[9], y)
            out[10] = max(out[10], y)
        return out

    @numba.njit(cache=True, nogil=True)
    def _outside(pos, x0, y0, dx, dy, nx, ny, edge, valid_cell, keep):
        gone = 0
        bad = 0
        for p in range(pos.shape[0]):
            fx = (pos[p, 0] - x0) / dx
            fy = (pos[p, 1] - y0) / dy
            ok = False
            if not (math.isfinite(fx) and math.isfinite(fy)):
                bad += 1
            else:
                ci = math.floor(fx)
                cj = math.floor(fy)
                if ci >= edge and ci <= nx - 2 - edge and cj >= edge and cj <= ny - 2 - edge:
                    ok = valid_cell[int(cj), int(ci)]
            keep[p] = ok
            if not ok:
                gone += 1
        return gone, bad


def column_stats(pos, vel, mass, height, g):
    """Compiled :func:`column_stats_reference`."""
    if numba is None:
        return column_stats_reference(pos, vel, mass, height, g)
    return _column_stats(pos, vel, mass, height, float(g))


def outside(pos, x0, y0, dx, dy, nx, ny, edge, valid_cell, keep):
    """Compiled :func:`outside_reference`."""
    if numba is None:
        return outside_reference(pos, x0, y0, dx, dy, nx, ny, edge, valid_cell, keep)
    return _outside(pos, float(x0), float(y0), float(dx), float(dy), int(nx), int(ny), int(edge),
                    valid_cell, keep)
