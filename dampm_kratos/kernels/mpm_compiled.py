"""Compiled (numba) versions of the DAMPM kernels of :mod:`dampm_kratos.kernels.mpm`.

Each kernel has two specialisations, linear (``_o1``, 2 x 2 stencil) and quadratic B-spline (``_o2``,
3 x 3), written with scalar locals only (no per-call scratch arrays the compiler must assume aliased)
so that the stencil loops unroll and the weights stay in registers; the quadratic kernels' 3 x 3 node
loops are vector instructions (:mod:`~dampm_kratos.kernels.simd`). The grid is one interleaved block
(:data:`~dampm_kratos.kernels.mpm.GRID_FIELDS` on the last axis, padded to
:data:`~dampm_kratos.kernels.layout.GRID_STRIDE`: one cache line per node) and the
terrain gradient another (``slope[..., 0:2]``). G2P optionally ends with the step's accounting (outflow
test, strip test, reductions, the histogram of particles per cell along the strip axis) on the values
it just wrote, so a step reads the particles twice, not
four times. Call them through :mod:`~dampm_kratos.kernels.mpm`, whose numpy references define them.

``FASTMATH`` allows reassociation and contraction but not ``nnan``/``ninf``: the finiteness tests of
the accounting must not be optimised away.
"""
from __future__ import annotations

import math

import numpy as np

from .basal import COULOMB, FRICTIONLESS, H_DRY, VOELLMY, resist
from .jit import numba
from .layout import GRID_STRIDE, TILE_SHIFT
from .simd import g2p_stencil, p2g_stencil

FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
_resist = numba.njit(cache=True, inline="always")(resist)
_jit = numba.njit(cache=True, nogil=True, fastmath=FASTMATH)
_inline = numba.njit(cache=True, inline="always", fastmath=FASTMATH)


@_inline
def _grad_clamped(slope, x, y, X0, Y0, idx, idy):
    """Bilinear ∇Z at ``(x, y)`` on the global grid (origin ``X0, Y0``), clamped to the node hull."""
    ny, nx = slope.shape[0], slope.shape[1]
    fx = min(max((x - X0) * idx, 0.0), nx - 1.0)
    fy = min(max((y - Y0) * idy, 0.0), ny - 1.0)
    i = np.uint64(min(fx, nx - 2.0))    # fx, fy >= 0 after the clamp: unsigned, no wrap-around tests
    j = np.uint64(min(fy, ny - 2.0))
    i1 = i + np.uint64(1)
    j1 = j + np.uint64(1)
    tx = fx - i
    ty = fy - j
    gx = ((1 - tx) * (1 - ty) * slope[j, i, 0] + tx * (1 - ty) * slope[j, i1, 0]
          + (1 - tx) * ty * slope[j1, i, 0] + tx * ty * slope[j1, i1, 0])
    gy = ((1 - tx) * (1 - ty) * slope[j, i, 1] + tx * (1 - ty) * slope[j, i1, 1]
          + (1 - tx) * ty * slope[j1, i, 1] + tx * ty * slope[j1, i1, 1])
    return gx, gy


@_inline
def _classify(x, y, ux, uy, h, valid_cell, x0, y0, dx, dy, nx, ny, edge, axis, own_lo, own_hi):
    """Flag of a particle after its update and its cell along ``axis`` (see ``mpm.accounting_reference``)."""
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(ux) and math.isfinite(uy)
            and math.isfinite(h)):
        return 2, 0
    ci = math.floor((x - x0) * (1.0 / dx))      # the cell rule of mpm.outside_reference
    cj = math.floor((y - y0) * (1.0 / dy))
    if ci < edge or ci > nx - 2 - edge or cj < edge or cj > ny - 2 - edge:
        return 1, 0
    if not valid_cell[int(cj), int(ci)]:
        return 1, 0
    c = ci if axis == 0 else cj
    if c < own_lo or c >= own_hi:
        return 3, c
    return 0, c


@_inline
def _w2(f):
    """Base node (unsigned: f >= 1.5 inside the local box), weights and derivatives of the quadratic B-spline."""
    b = math.floor(f - 0.5)
    d = f - b
    return (np.uint64(b), (0.5 * (1.5 - d) ** 2, 0.75 - (d - 1.0) ** 2, 0.5 * (d - 0.5) ** 2),
            (-(1.5 - d), -2.0 * (d - 1.0), d - 0.5))


# --- P2G ---------------------------------------------------------------------------------------------------
@_inline
def _mark(tiles, jlo, jhi, ilo, ihi):
    """Mark the tiles of the node rectangle ``[jlo, jhi] x [ilo, ihi]`` (unsigned; at most 2 x 2 tiles)."""
    sh = np.uint64(TILE_SHIFT)
    tj0 = jlo >> sh
    tj1 = min(jhi >> sh, np.uint64(tiles.shape[0] - 1))
    ti0 = ilo >> sh
    ti1 = min(ihi >> sh, np.uint64(tiles.shape[1] - 1))
    tiles[tj0, ti0] = 1
    tiles[tj0, ti1] = 1
    tiles[tj1, ti0] = 1
    tiles[tj1, ti1] = 1


@numba.njit(cache=True, nogil=True, fastmath=FASTMATH)   # a call per cell change (numba cannot inline 31 args)
def _flush_o1(grid, j, i, idx, idy, m00, m10, m01, m11, u00, u10, u01, u11, v00, v10, v01, v11, o00, o10, o01, o11,
              a00, a10, a01, a11, sxx_0, sxx_1, sxy_0, sxy_1, sxy0_, sxy1_, syy_0, syy_1):
    """Add one cell's accumulated run into its four nodes (see :func:`p2g_o1`); ``j, i`` unsigned."""
    j1 = j + np.uint64(1)
    i1 = i + np.uint64(1)
    grid[j, i, 0] += m00
    grid[j, i1, 0] += m10
    grid[j1, i, 0] += m01
    grid[j1, i1, 0] += m11
    grid[j, i, 1] += u00
    grid[j, i1, 1] += u10
    grid[j1, i, 1] += u01
    grid[j1, i1, 1] += u11
    grid[j, i, 2] += v00
    grid[j, i1, 2] += v10
    grid[j1, i, 2] += v01
    grid[j1, i1, 2] += v11
    # f = -Σ A σ·∇w with ∂w/∂x = ∓(1-ty | ty)/dx, ∂w/∂y = ∓(1-tx | tx)/dy at the four corners
    grid[j, i, 3] += sxx_0 * idx + sxy_0 * idy
    grid[j, i1, 3] += -sxx_0 * idx + sxy_1 * idy
    grid[j1, i, 3] += sxx_1 * idx - sxy_0 * idy
    grid[j1, i1, 3] += -sxx_1 * idx - sxy_1 * idy
    grid[j, i, 4] += sxy0_ * idx + syy_0 * idy
    grid[j, i1, 4] += -sxy0_ * idx + syy_1 * idy
    grid[j1, i, 4] += sxy1_ * idx - syy_0 * idy
    grid[j1, i1, 4] += -sxy1_ * idx - syy_1 * idy
    grid[j, i, 5] += o00
    grid[j, i1, 5] += o10
    grid[j1, i, 5] += o01
    grid[j1, i1, 5] += o11
    grid[j, i, 6] += a00
    grid[j, i1, 6] += a10
    grid[j1, i, 6] += a01
    grid[j1, i1, 6] += a11


@_jit
def p2g_o1(pos, vel, mass, volume, area, stress, gx0, gy0, dx, dy, grid, tiles, mark):
    """Linear P2G, accumulating runs of consecutive particles in one cell in registers.

    The four corner sums of the 7 fields of a cell are kept in scalars while the particles stay in that
    cell and added to the grid when the cell changes: a particle of a run costs 28 register additions
    instead of 28 read-modify-writes of memory. Particles generated on a lattice keep runs of about ten
    along a row through a whole runout; sorting by cell gives runs of hundreds, but one step later they
    are back to about ten (measured on avaAlr), so the solver does not sort. Returns the number of runs.
    """
    idx = 1.0 / dx
    idy = 1.0 / dy
    n = pos.shape[0]
    ci = np.uint64(0)       # unsigned cell indices (no wrap-around tests, see g2p_o1)
    cj = np.uint64(0)
    have = False
    m00 = m10 = m01 = m11 = u00 = u10 = u01 = u11 = v00 = v10 = v01 = v11 = 0.0
    o00 = o10 = o01 = o11 = a00 = a10 = a01 = a11 = 0.0
    sxx_0 = sxx_1 = sxy_0 = sxy_1 = sxy0_ = sxy1_ = syy_0 = syy_1 = 0.0
    runs = 0
    for p in range(n):
        fx = (pos[p, 0] - gx0) * idx
        fy = (pos[p, 1] - gy0) * idy
        bi = np.uint64(fx)      # fx, fy >= 0: the particles lie inside the local box
        bj = np.uint64(fy)
        if bi != ci or bj != cj or not have:
            if have:
                _flush_o1(grid, cj, ci, idx, idy, m00, m10, m01, m11, u00, u10, u01, u11, v00, v10, v01, v11,
                          o00, o10, o01, o11, a00, a10, a01, a11, sxx_0, sxx_1, sxy_0, sxy_1, sxy0_, sxy1_, syy_0,
                          syy_1)
            m00 = m10 = m01 = m11 = u00 = u10 = u01 = u11 = v00 = v10 = v01 = v11 = 0.0
            o00 = o10 = o01 = o11 = a00 = a10 = a01 = a11 = 0.0
            sxx_0 = sxx_1 = sxy_0 = sxy_1 = sxy0_ = sxy1_ = syy_0 = syy_1 = 0.0
            ci = bi
            cj = bj
            have = True
            runs += 1
            if mark:
                _mark(tiles, bj, bj + np.uint64(1), bi, bi + np.uint64(1))
        tx = fx - bi
        ty = fy - bj
        w00 = (1.0 - tx) * (1.0 - ty)
        w10 = tx * (1.0 - ty)
        w01 = (1.0 - tx) * ty
        w11 = tx * ty
        m = mass[p]
        mvx = m * vel[p, 0]
        mvy = m * vel[p, 1]
        vol = volume[p]
        a = area[p]
        sxx = a * stress[p, 0]
        syy = a * stress[p, 1]
        sxy = a * stress[p, 2]
        m00 += w00 * m
        m10 += w10 * m
        m01 += w01 * m
        m11 += w11 * m
        u00 += w00 * mvx
        u10 += w10 * mvx
        u01 += w01 * mvx
        u11 += w11 * mvx
        v00 += w00 * mvy
        v10 += w10 * mvy
        v01 += w01 * mvy
        v11 += w11 * mvy
        o00 += w00 * vol
        o10 += w10 * vol
        o01 += w01 * vol
        o11 += w11 * vol
        a00 += w00 * a
        a10 += w10 * a
        a01 += w01 * a
        a11 += w11 * a
        sxx_0 += sxx * (1.0 - ty)
        sxx_1 += sxx * ty
        sxy_0 += sxy * (1.0 - tx)
        sxy_1 += sxy * tx
        sxy0_ += sxy * (1.0 - ty)
        sxy1_ += sxy * ty
        syy_0 += syy * (1.0 - tx)
        syy_1 += syy * tx
    if have:
        _flush_o1(grid, cj, ci, idx, idy, m00, m10, m01, m11, u00, u10, u01, u11, v00, v10, v01, v11,
                  o00, o10, o01, o11, a00, a10, a01, a11, sxx_0, sxx_1, sxy_0, sxy_1, sxy0_, sxy1_, syy_0, syy_1)
    return runs


@_inline
def _w2pair(f, e):
    """Quadratic B-spline weights averaged over ``f ∓ e`` (cells, ``0 <= e <= 0.5``): the base node
    (unsigned), the four weights from it and how many nodes they span (3 when both points share a
    stencil, else 4); see ``mpm._spread_weights_reference``."""
    b1 = math.floor(f - e - 0.5)
    b2 = math.floor(f + e - 0.5)
    d1 = f - e - b1
    d2 = f + e - b2
    a0 = 0.25 * (1.5 - d1) ** 2
    a1 = 0.5 * (0.75 - (d1 - 1.0) ** 2)
    a2 = 0.25 * (d1 - 0.5) ** 2
    c0 = 0.25 * (1.5 - d2) ** 2
    c1 = 0.5 * (0.75 - (d2 - 1.0) ** 2)
    c2 = 0.25 * (d2 - 0.5) ** 2
    if b2 == b1:
        return np.uint64(b1), (a0 + c0, a1 + c1, a2 + c2, 0.0), 3
    return np.uint64(b1), (a0, a1 + c0, a2 + c1, c2), 4


@_jit
def p2g_o2(pos, vel, mass, volume, area, stress, gx0, gy0, dx, dy, grid, spread_min_area, tiles, mark):
    """Quadratic P2G: mass, momentum and forces at the particle, volume and area averaged over the four
    points ``x ± ex dx ± ey dy`` of the column's extent (``mpm.spread_half_width``).

    When both points of an axis lie in the particle's own stencil piece (no knot between them: most
    particles, all but ``2 e`` of them per axis), the average of the quadratic pieces is exact as
    ``w + ½ e² w''`` with ``w'' = (1, −2, 1)``: the volume then goes to the same 3 x 3 nodes in the same
    pass; otherwise a second pass spreads it over the (at most 4 x 4) nodes the two points reach.
    Columns of area below ``spread_min_area`` [m²] are point-sampled (``mpm.SPREAD_MIN``). The tiles of
    the nodes a particle can reach (its cell -1 to +2, the spread included; marked as its base node -1 to
    +3) are marked in ``tiles`` when ``mark``, once per run of particles with one base node.

    ``grid`` has :data:`~.layout.GRID_STRIDE` doubles per node (C order; the pad stays 0)."""
    if grid.shape[2] != GRID_STRIDE:
        raise ValueError("p2g_o2: the grid needs GRID_STRIDE (8) doubles per node")
    idx = 1.0 / dx
    idy = 1.0 / dy
    nxg = np.uint64(grid.shape[1])
    S8 = np.uint64(GRID_STRIDE)
    row = S8 * nxg
    U0 = np.uint64(0)
    U1 = np.uint64(1)
    U3 = np.uint64(3)
    li = lj = U0
    have = False
    for p in range(pos.shape[0]):
        fx = (pos[p, 0] - gx0) * idx
        fy = (pos[p, 1] - gy0) * idy
        bi, wx, dwx = _w2(fx)
        bj, wy, dwy = _w2(fy)
        if mark and (bi != li or bj != lj or not have):
            # a particle reaches the nodes cell - 1 ... cell + 2 (the stencil from its base node, cell - 1 or
            # cell; the spread's _w2pair from floor(f - e - 0.5) >= cell - 1 to at most cell + 2), within
            # base - 1 ... base + 3 (one node more than needed for every base: no cell to compute)
            _mark(tiles, bj - U1 if bj > U0 else bj, bj + U3, bi - U1 if bi > U0 else bi, bi + U3)
            li = bi
            lj = bj
            have = True
        m = mass[p]
        mvx = m * vel[p, 0]
        mvy = m * vel[p, 1]
        vol = volume[p]
        a = area[p]
        sxx = a * stress[p, 0]
        syy = a * stress[p, 1]
        sxy = a * stress[p, 2]
        ex = ey = 0.0
        inside = True
        vx_ = wx
        vy_ = wy
        if a >= spread_min_area:        # smaller columns are point-sampled (mpm.spread_half_width)
            side = 0.25 * math.sqrt(a)
            ex = min(side * idx, 0.5)
            ey = min(side * idy, 0.5)
            dx_ = fx - bi        # position in the stencil piece, [0.5, 1.5)
            dy_ = fy - bj
            inside = dx_ - ex >= 0.5 and dx_ + ex < 1.5 and dy_ - ey >= 0.5 and dy_ + ey < 1.5
            hx = 0.5 * ex * ex
            hy = 0.5 * ey * ey
            if inside:
                vx_ = (wx[0] + hx, wx[1] - 2.0 * hx, wx[2] + hx)
                vy_ = (wy[0] + hy, wy[1] - 2.0 * hy, wy[2] + hy)
            else:
                vx_ = (0.0, 0.0, 0.0)
                vy_ = (0.0, 0.0, 0.0)
        # the 3 x 3 nodes, one 8-lane vector each (kernels/simd.py): w A + gwx B + gwy C + ws D
        p2g_stencil(grid, (bj * nxg + bi) * S8, row, wy, wx, (dwy[0] * idy, dwy[1] * idy, dwy[2] * idy),
                    (dwx[0] * idx, dwx[1] * idx, dwx[2] * idx), vy_, vx_,
                    (m, mvx, mvy, 0.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, -sxx, -sxy, 0.0, 0.0, 0.0),
                    (0.0, 0.0, 0.0, -sxy, -syy, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0, 0.0, vol, a, 0.0))
        if not inside:
            si, sx, nx = _w2pair(fx, ex)
            sj, sy, ny = _w2pair(fy, ey)
            for aa in range(ny):
                j = sj + np.uint64(aa)
                for bb in range(nx):
                    i = si + np.uint64(bb)
                    w = sy[aa] * sx[bb]
                    grid[j, i, 5] += w * vol
                    grid[j, i, 6] += w * a


# --- nodal update ------------------------------------------------------------------------------------------
@_jit
def tile_stretches(tiles, ny, nx):
    """The marked tiles of a box of ``ny x nx`` nodes as stretches of nodes, one per run of marked tiles
    along a row of tiles: rows ``(j_lo, j_hi, i_lo, i_hi)``, half-open, uint64 (unsigned node indices give no
    negative-index wrap-around test per access, see g2p_o1)."""
    t = 1 << TILE_SHIFT
    ntj, nti = tiles.shape[0], tiles.shape[1]
    out = np.empty((ntj * ((nti + 1) // 2), 4), np.uint64)
    k = 0
    for tj in range(ntj):
        ti = 0
        while ti < nti:
            if tiles[tj, ti] == 0:
                ti += 1
                continue
            te = ti + 1
            while te < nti and tiles[tj, te] != 0:
                te += 1
            out[k, 0] = tj * t
            out[k, 1] = min(tj * t + t, ny)
            out[k, 2] = ti * t
            out[k, 3] = min(te * t, nx)
            k += 1
            ti = te
    return out[:k]


# (the node loops of grid_update and update_peaks are written out: a helper inlined per node made them 10x
# slower, its arrays reference-counted per call)
@_jit
def grid_update(grid, slope, hessian, nodes, j0, i0, dt, g, rho, model, mu, xi, tau_y, eta, n_hb, curvature,
                inv_cell, tiles):
    """The nodal update of every node of the marked tiles (``tiles[tj, ti] != 0``, see :data:`TILE_SHIFT`);
    the nodes of other tiles are not written."""
    j0u = np.uint64(j0)
    i0u = np.uint64(i0)
    stretches = tile_stretches(tiles, grid.shape[0], grid.shape[1])
    for r in range(stretches.shape[0]):
        for j in range(stretches[r, 0], stretches[r, 1]):
            for i in range(stretches[r, 2], stretches[r, 3]):
                m = grid[j, i, 0]
                if m <= 0.0:
                    for k in range(5):
                        nodes[j, i, k] = 0.0
                    continue
                nodes[j, i, 4] = grid[j, i, 5] * inv_cell
                vx0 = grid[j, i, 1] / m
                vy0 = grid[j, i, 2] / m
                sx = slope[j0u + j, i0u + i, 0]
                sy = slope[j0u + j, i0u + i, 1]
                inv = 1.0 / (1.0 + sx * sx + sy * sy)
                kappa = 0.0
                if curvature:
                    kappa = (vx0 * vx0 * hessian[j0u + j, i0u + i, 0] + 2 * vx0 * vy0 * hessian[j0u + j, i0u + i, 1]
                             + vy0 * vy0 * hessian[j0u + j, i0u + i, 2])
                gn = max(g + kappa, 0.0)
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
                    hn = grid[j, i, 5] / ga * cos_t if ga > 0.0 else 0.0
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
                nodes[j, i, 0] = ux
                nodes[j, i, 1] = uy
                nodes[j, i, 2] = ux - vx0
                nodes[j, i, 3] = uy - vy0


# --- G2P (+ accounting) ------------------------------------------------------------------------------------
@_inline
def _finish(p, ux, uy, gox, goy, l00, l01, l10, l11, gnx, gny, vel, volume, area, height, stress,
            dt, half_rg, k_earth, k_act, k_pass, reproject, hg, footprint):
    """The particle's reprojection, area, thickness, stress and footprint once its stencil sums are known."""
    # the footprint's half-axes follow the flow: r ← (I + dt L) r. Unconditional and first: a branch
    # around it (tracking only the columns that could be split) made the linear G2P 25-40 % slower
    # (benchmarks/RESULTS.md), leaving it out entirely saves only ~3 %
    r1x = footprint[p, 0]
    r1y = footprint[p, 1]
    r2x = footprint[p, 2]
    r2y = footprint[p, 3]
    footprint[p, 0] = r1x + dt * (l00 * r1x + l01 * r1y)
    footprint[p, 1] = r1y + dt * (l10 * r1x + l11 * r1y)
    footprint[p, 2] = r2x + dt * (l00 * r2x + l01 * r2y)
    footprint[p, 3] = r2y + dt * (l10 * r2x + l11 * r2y)
    s2 = ux * ux + uy * uy
    if reproject and s2 > 0.0:
        # the 3D velocity (u, ∇Z_old·u) projected onto the new tangent plane, its speed kept
        wo = ux * gox + uy * goy
        d = (wo - (ux * gnx + uy * gny)) / (1.0 + gnx * gnx + gny * gny)
        px = ux + d * gnx
        py = uy + d * gny
        wn = px * gnx + py * gny
        n2 = px * px + py * py + wn * wn
        if n2 > 0.0:
            f = math.sqrt((s2 + wo * wo) / n2)
            ux = px * f
            uy = py * f
    vel[p, 0] = ux
    vel[p, 1] = uy
    J = (1.0 + dt * l00) * (1.0 + dt * l11) - dt * dt * l01 * l10
    vol = volume[p]
    if hg > 0.0:        # thickness = 'grid': the grid's thickness at the particle, carried through J
        a = vol * J / hg
    else:
        a = area[p] * J
    area[p] = a
    # h = V / A and P = ½ K ρ g h² / (1 + |∇Z|²) with one division, ∇Z the bilinear DTM gradient at the
    # old position (known early: taking the new one, which waits for the position update, costs ~4 %)
    q = 1.0 + gox * gox + goy * goy
    inv = 1.0 / (a * a * q)
    h = vol * a * q * inv
    height[p] = h
    if k_act < 0.0:
        K = k_earth
    elif l00 + l11 > 0.0:
        K = k_act
    else:
        K = k_pass
    P = half_rg * K * vol * vol * inv
    stress[p, 0] = -P
    stress[p, 1] = -P
    stress[p, 2] = 0.0
    return ux, uy, h


@_jit
def g2p_o1(pos, vel, mass, volume, area, height, stress, slope, nodes, gx0, gy0, dx, dy, j0, i0, dt, flip, rho, g,
           k_earth, k_act, k_pass, reproject, thickness, footprint, split2, split_area, split_idx, ids,
           split_id_limit, account, valid_cell, flags, cells, hist, x0, y0, nx, ny, edge, g_wave, axis, own_lo,
           own_hi):
    idx = 1.0 / dx
    # unsigned indices: numba then emits no negative-index wrap-around test per array access (-7 % here)
    U1 = np.uint64(1)
    j0u = np.uint64(j0)
    i0u = np.uint64(i0)
    idy = 1.0 / dy
    half_rg = 0.5 * rho * g
    X0 = gx0 - i0 * dx
    Y0 = gy0 - j0 * dy
    s_m = s_ke = s_mx = s_my = 0.0
    n_bad = n_gone = n_leave = n_split = 0
    m_gone = 0.0
    v2_max = c2_max = 0.0
    xmin = ymin = np.inf
    xmax = ymax = -np.inf
    n_hist = hist.shape[0]
    for p in range(pos.shape[0]):
        fx = (pos[p, 0] - gx0) * idx
        fy = (pos[p, 1] - gy0) * idy
        bi = np.uint64(fx)          # fx, fy >= 0: the particles lie inside the local box
        bj = np.uint64(fy)
        bi1 = bi + U1
        bj1 = bj + U1
        tx = fx - bi
        ty = fy - bj
        w00 = (1.0 - tx) * (1.0 - ty)
        w10 = tx * (1.0 - ty)
        w01 = (1.0 - tx) * ty
        w11 = tx * ty
        vpx = w00 * nodes[bj, bi, 0] + w10 * nodes[bj, bi1, 0] + w01 * nodes[bj1, bi, 0] + w11 * nodes[bj1, bi1, 0]
        vpy = w00 * nodes[bj, bi, 1] + w10 * nodes[bj, bi1, 1] + w01 * nodes[bj1, bi, 1] + w11 * nodes[bj1, bi1, 1]
        dvx = w00 * nodes[bj, bi, 2] + w10 * nodes[bj, bi1, 2] + w01 * nodes[bj1, bi, 2] + w11 * nodes[bj1, bi1, 2]
        dvy = w00 * nodes[bj, bi, 3] + w10 * nodes[bj, bi1, 3] + w01 * nodes[bj1, bi, 3] + w11 * nodes[bj1, bi1, 3]
        hg = 0.0
        if thickness == 1:
            hg = w00 * nodes[bj, bi, 4] + w10 * nodes[bj, bi1, 4] + w01 * nodes[bj1, bi, 4] + w11 * nodes[bj1, bi1, 4]
        # velocity gradient: the tent derivatives along each axis, weighted by the other axis
        l00 = ((1.0 - ty) * (nodes[bj, bi1, 0] - nodes[bj, bi, 0])
               + ty * (nodes[bj1, bi1, 0] - nodes[bj1, bi, 0])) * idx
        l01 = ((1.0 - tx) * (nodes[bj1, bi, 0] - nodes[bj, bi, 0])
               + tx * (nodes[bj1, bi1, 0] - nodes[bj, bi1, 0])) * idy
        l10 = ((1.0 - ty) * (nodes[bj, bi1, 1] - nodes[bj, bi, 1])
               + ty * (nodes[bj1, bi1, 1] - nodes[bj1, bi, 1])) * idx
        l11 = ((1.0 - tx) * (nodes[bj1, bi, 1] - nodes[bj, bi, 1])
               + tx * (nodes[bj1, bi1, 1] - nodes[bj, bi1, 1])) * idy
        J0 = j0u + bj
        I0 = i0u + bi
        J01 = J0 + U1
        I01 = I0 + U1
        sx00 = slope[J0, I0, 0]
        sx10 = slope[J0, I01, 0]
        sx01 = slope[J01, I0, 0]
        sx11 = slope[J01, I01, 0]
        sy00 = slope[J0, I0, 1]
        sy10 = slope[J0, I01, 1]
        sy01 = slope[J01, I0, 1]
        sy11 = slope[J01, I01, 1]
        # with the linear basis the stencil weights give the bilinear terrain gradient at the particle
        gox = w00 * sx00 + w10 * sx10 + w01 * sx01 + w11 * sx11
        goy = w00 * sy00 + w10 * sy10 + w01 * sy01 + w11 * sy11
        ux = flip * (vel[p, 0] + dvx) + (1.0 - flip) * vpx
        uy = flip * (vel[p, 1] + dvy) + (1.0 - flip) * vpy
        x = pos[p, 0] + dt * (vpx - 0.5 * dvx)
        y = pos[p, 1] + dt * (vpy - 0.5 * dvy)
        pos[p, 0] = x
        pos[p, 1] = y
        # terrain gradient at the new position: the same cell's corners when it stayed in its cell
        nfx = (x - gx0) * idx
        nfy = (y - gy0) * idy
        if math.floor(nfx) == np.int64(bi) and math.floor(nfy) == np.int64(bj):
            ntx = nfx - bi
            nty = nfy - bj
            gnx = (1.0 - nty) * ((1.0 - ntx) * sx00 + ntx * sx10) + nty * ((1.0 - ntx) * sx01 + ntx * sx11)
            gny = (1.0 - nty) * ((1.0 - ntx) * sy00 + ntx * sy10) + nty * ((1.0 - ntx) * sy01 + ntx * sy11)
        else:
            gnx, gny = _grad_clamped(slope, x, y, X0, Y0, idx, idy)
        ux, uy, h = _finish(p, ux, uy, gox, goy, l00, l01, l10, l11, gnx, gny, vel, volume, area, height, stress,
                            dt, half_rg, k_earth, k_act, k_pass, reproject, hg, footprint)
        if account:
            fl, c = _classify(x, y, ux, uy, h, valid_cell, x0, y0, dx, dy, nx, ny, edge, axis, own_lo, own_hi)
            flags[p] = fl
            cells[p] = c if fl == 0 or fl == 3 else -1
            if fl == 2:
                n_bad += 1
            elif fl == 1:
                n_gone += 1
                m_gone += mass[p]
            else:
                if fl == 3:
                    n_leave += 1
                if split2 > 0.0 and area[p] > split_area and ids[p] < split_id_limit:
                    e1 = footprint[p, 0] * footprint[p, 0] + footprint[p, 1] * footprint[p, 1]
                    e2 = footprint[p, 2] * footprint[p, 2] + footprint[p, 3] * footprint[p, 3]
                    if max(e1, e2) > split2:
                        split_idx[n_split] = p
                        n_split += 1
                hist[min(c, n_hist - 1)] += 1
                m = mass[p]
                s2 = ux * ux + uy * uy
                s_m += m
                s_ke += 0.5 * m * s2
                s_mx += m * x
                s_my += m * y
                v2_max = max(v2_max, s2)
                # (|v| + sqrt(g h))² with one square root
                gh = g_wave * max(h, 0.0)
                c2_max = max(c2_max, s2 + gh + 2.0 * math.sqrt(s2 * gh))
                xmin = min(xmin, x)
                xmax = max(xmax, x)
                ymin = min(ymin, y)
                ymax = max(ymax, y)
    return np.array([s_m, s_ke, s_mx, s_my, n_bad, math.sqrt(v2_max), math.sqrt(c2_max), xmin, xmax, ymin, ymax, n_gone, m_gone, n_leave,
                     n_split], dtype=np.float64)


@_jit
def g2p_o2(pos, vel, mass, volume, area, height, stress, slope, nodes, gx0, gy0, dx, dy, j0, i0, dt, flip, rho, g,
           k_earth, k_act, k_pass, reproject, thickness, footprint, split2, split_area, split_idx, ids,
           split_id_limit, account, valid_cell, flags, cells, hist, x0, y0, nx, ny, edge, g_wave, axis, own_lo,
           own_hi):
    idx = 1.0 / dx
    U1 = np.uint64(1)      # unsigned indices, see g2p_o1
    j0u = np.uint64(j0)
    i0u = np.uint64(i0)
    idy = 1.0 / dy
    half_rg = 0.5 * rho * g
    X0 = gx0 - i0 * dx
    Y0 = gy0 - j0 * dy
    s_m = s_ke = s_mx = s_my = 0.0
    n_bad = n_gone = n_leave = n_split = 0
    m_gone = 0.0
    v2_max = c2_max = 0.0
    xmin = ymin = np.inf
    xmax = ymax = -np.inf
    n_hist = hist.shape[0]
    if nodes.shape[2] < (5 if thickness == 1 else 4):     # the vector loads read fields 0-3 (and 4)
        raise ValueError("g2p_o2: the nodes lack fields of NODE_FIELDS")
    nxn = np.uint64(nodes.shape[1])
    nfn = np.uint64(nodes.shape[2])
    for p in range(pos.shape[0]):
        fx = (pos[p, 0] - gx0) * idx
        fy = (pos[p, 1] - gy0) * idy
        bi, wx, dwx = _w2(fx)
        bj, wy, dwy = _w2(fy)
        # the stencil's sums, a 4-lane vector per node (kernels/simd.py)
        vpx, vpy, dvx, dvy, l00, l10, l01, l11, hg = g2p_stencil(
            nodes, (bj * nxn + bi) * nfn, nxn * nfn, nfn, wy, wx, (dwy[0] * idy, dwy[1] * idy, dwy[2] * idy),
            (dwx[0] * idx, dwx[1] * idx, dwx[2] * idx), np.uint8(thickness == 1))
        # bilinear terrain gradient at the old position (its DTM cell lies inside the 3 x 3 stencil)
        ci = np.uint64(fx)
        cj = np.uint64(fy)
        tx = fx - ci
        ty = fy - cj
        J0 = j0u + cj
        I0 = i0u + ci
        J01 = J0 + U1
        I01 = I0 + U1
        sx00 = slope[J0, I0, 0]
        sx10 = slope[J0, I01, 0]
        sx01 = slope[J01, I0, 0]
        sx11 = slope[J01, I01, 0]
        sy00 = slope[J0, I0, 1]
        sy10 = slope[J0, I01, 1]
        sy01 = slope[J01, I0, 1]
        sy11 = slope[J01, I01, 1]
        gox = (1.0 - ty) * ((1.0 - tx) * sx00 + tx * sx10) + ty * ((1.0 - tx) * sx01 + tx * sx11)
        goy = (1.0 - ty) * ((1.0 - tx) * sy00 + tx * sy10) + ty * ((1.0 - tx) * sy01 + tx * sy11)
        ux = flip * (vel[p, 0] + dvx) + (1.0 - flip) * vpx
        uy = flip * (vel[p, 1] + dvy) + (1.0 - flip) * vpy
        x = pos[p, 0] + dt * (vpx - 0.5 * dvx)
        y = pos[p, 1] + dt * (vpy - 0.5 * dvy)
        pos[p, 0] = x
        pos[p, 1] = y
        nfx = (x - gx0) * idx
        nfy = (y - gy0) * idy
        if math.floor(nfx) == np.int64(ci) and math.floor(nfy) == np.int64(cj):
            ntx = nfx - ci
            nty = nfy - cj
            gnx = (1.0 - nty) * ((1.0 - ntx) * sx00 + ntx * sx10) + nty * ((1.0 - ntx) * sx01 + ntx * sx11)
            gny = (1.0 - nty) * ((1.0 - ntx) * sy00 + ntx * sy10) + nty * ((1.0 - ntx) * sy01 + ntx * sy11)
        else:
            gnx, gny = _grad_clamped(slope, x, y, X0, Y0, idx, idy)
        ux, uy, h = _finish(p, ux, uy, gox, goy, l00, l01, l10, l11, gnx, gny, vel, volume, area, height, stress,
                            dt, half_rg, k_earth, k_act, k_pass, reproject, hg, footprint)
        if account:
            fl, c = _classify(x, y, ux, uy, h, valid_cell, x0, y0, dx, dy, nx, ny, edge, axis, own_lo, own_hi)
            flags[p] = fl
            cells[p] = c if fl == 0 or fl == 3 else -1
            if fl == 2:
                n_bad += 1
            elif fl == 1:
                n_gone += 1
                m_gone += mass[p]
            else:
                if fl == 3:
                    n_leave += 1
                if split2 > 0.0 and area[p] > split_area and ids[p] < split_id_limit:
                    e1 = footprint[p, 0] * footprint[p, 0] + footprint[p, 1] * footprint[p, 1]
                    e2 = footprint[p, 2] * footprint[p, 2] + footprint[p, 3] * footprint[p, 3]
                    if max(e1, e2) > split2:
                        split_idx[n_split] = p
                        n_split += 1
                hist[min(c, n_hist - 1)] += 1
                m = mass[p]
                s2 = ux * ux + uy * uy
                s_m += m
                s_ke += 0.5 * m * s2
                s_mx += m * x
                s_my += m * y
                v2_max = max(v2_max, s2)
                # (|v| + sqrt(g h))² with one square root
                gh = g_wave * max(h, 0.0)
                c2_max = max(c2_max, s2 + gh + 2.0 * math.sqrt(s2 * gh))
                xmin = min(xmin, x)
                xmax = max(xmax, x)
                ymin = min(ymin, y)
                ymax = max(ymax, y)
    return np.array([s_m, s_ke, s_mx, s_my, n_bad, math.sqrt(v2_max), math.sqrt(c2_max), xmin, xmax, ymin, ymax, n_gone, m_gone, n_leave,
                     n_split], dtype=np.float64)


# --- peak fields -------------------------------------------------------------------------------------------
@_jit
def update_peaks(grid, nodes, slope, thickness, speed, pressure, arrival, j0, i0, cell_area, rho, threshold, time,
                 tiles):
    """The peak fields' update from the nodes of the marked tiles (see :func:`grid_update`)."""
    j0u = np.uint64(j0)
    i0u = np.uint64(i0)
    stretches = tile_stretches(tiles, grid.shape[0], grid.shape[1])
    for r in range(stretches.shape[0]):
        for j in range(stretches[r, 0], stretches[r, 1]):
            for i in range(stretches[r, 2], stretches[r, 3]):
                vol = grid[j, i, 5]
                if vol <= 0.0:        # no material: neither peak nor arrival can change
                    continue
                h = vol / cell_area
                J = j0u + j
                I = i0u + i
                if h > thickness[J, I]:
                    thickness[J, I] = h
                if h >= threshold:
                    ux = nodes[j, i, 0]
                    uy = nodes[j, i, 1]
                    w = ux * slope[J, I, 0] + uy * slope[J, I, 1]     # along the surface
                    v2 = ux * ux + uy * uy + w * w
                    v = math.sqrt(v2)
                    if v > speed[J, I]:
                        speed[J, I] = v
                    if rho * v2 > pressure[J, I]:
                        pressure[J, I] = rho * v2
                    if not math.isfinite(arrival[J, I]):
                        arrival[J, I] = time


# --- reductions without a G2P (first step, restart) ----------------------------------
@numba.njit(cache=True, nogil=True)
def column_stats(pos, vel, mass, height, g):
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
        out[5] = max(out[5], s)
        out[6] = max(out[6], s + math.sqrt(g * max(h, 0.0)))
        out[7] = min(out[7], x)
        out[8] = max(out[8], x)
        out[9] = min(out[9], y)
        out[10] = max(out[10], y)
    return out


# --- splitting long columns (mpm.split_plan_reference, mpm.split_apply_reference) -------------------------
# Exact arithmetic of the references (no fastmath: the float32 footprint lengths decide which axis is split).
_exact = numba.njit(cache=True, nogil=True)


@numba.njit(cache=True, nogil=True, inline="always")
def _usable(x, y, x0, y0, dx, dy, nx, ny, edge, valid_cell):
    ci = math.floor((x - x0) * (1.0 / dx))
    cj = math.floor((y - y0) * (1.0 / dy))
    if not (math.isfinite(ci) and math.isfinite(cj)):
        return False
    if ci < edge or ci > nx - 2 - edge or cj < edge or cj > ny - 2 - edge:
        return False
    return valid_cell[int(cj), int(ci)]


@numba.njit(cache=True, nogil=True, inline="always")
def _split_axis(footprint, q):
    r1x, r1y, r2x, r2y = footprint[q, 0], footprint[q, 1], footprint[q, 2], footprint[q, 3]
    if r1x * r1x + r1y * r1y >= r2x * r2x + r2y * r2y:     # float32, as the reference's einsum
        return True, r1x, r1y
    return False, r2x, r2y


@_exact
def split_plan(idx, pos, footprint, ids, valid_cell, x0, y0, dx, dy, nx, ny, edge, max_levels, reach):
    k = 0
    lim = np.int64(1) << max_levels
    for m in range(idx.shape[0]):
        q = idx[m]
        # both half-axes at most ``reach`` (mpm.limit_split_reach: float64 lengths, float32 stored)
        for a in (0, 2):
            rx = np.float64(footprint[q, a])
            ry = np.float64(footprint[q, a + 1])
            length = math.sqrt(rx * rx + ry * ry)
            if length > reach:
                s = reach / length
                footprint[q, a] = np.float32(rx * s)
                footprint[q, a + 1] = np.float32(ry * s)
        if (ids[q] >> 32) + 1 >= lim:
            continue
        _, ddx, ddy = _split_axis(footprint, q)
        hx = np.float64(np.float32(0.5) * ddx)
        hy = np.float64(np.float32(0.5) * ddy)
        x, y = pos[q, 0], pos[q, 1]
        if (_usable(x - hx, y - hy, x0, y0, dx, dy, nx, ny, edge, valid_cell)
                and _usable(x + hx, y + hy, x0, y0, dx, dy, nx, ny, edge, valid_cell)):
            idx[k] = q
            k += 1
    return k


@_exact
def split_apply(idx, n0, pos, footprint, ids, mass, volume, area, flags, cells, hist, x0, y0, dx, dy, axis,
                own_lo, own_hi):
    nh = hist.shape[0]
    o = x0 if axis == 0 else y0
    inv = 1.0 / (dx if axis == 0 else dy)
    leave = 0
    xmin = ymin = np.inf
    xmax = ymax = -np.inf
    lowmask = (np.int64(1) << 32) - 1
    for m in range(idx.shape[0]):
        q = idx[m]
        r = n0 + m
        if flags[q] == 3:
            leave -= 1
        if nh > 1:
            hist[min(cells[q], nh - 1)] -= 1
        long1, ddx, ddy = _split_axis(footprint, q)
        hx32 = np.float32(0.5) * ddx
        hy32 = np.float32(0.5) * ddy
        if long1:
            footprint[q, 0] = hx32
            footprint[q, 1] = hy32
        else:
            footprint[q, 2] = hx32
            footprint[q, 3] = hy32
        for k in range(4):
            footprint[r, k] = footprint[q, k]
        mass[q] *= 0.5
        mass[r] = mass[q]
        volume[q] *= 0.5
        volume[r] = volume[q]
        area[q] *= 0.5
        area[r] = area[q]
        hx = np.float64(hx32)
        hy = np.float64(hy32)
        x, y = pos[q, 0], pos[q, 1]
        pos[q, 0] = x - hx
        pos[q, 1] = y - hy
        pos[r, 0] = x + hx
        pos[r, 1] = y + hy
        low = ids[q] & lowmask
        h = (ids[q] >> 32) + 1
        ids[q] = low + ((2 * h - 1) << 32)
        ids[r] = low + ((2 * h) << 32)
        for s in (q, r):
            c = np.int64(math.floor((pos[s, axis] - o) * inv))
            if c < own_lo or c >= own_hi:
                flags[s] = 3
                leave += 1
            else:
                flags[s] = 0
            cells[s] = c
            if nh > 1:
                hist[min(c, nh - 1)] += 1
            xmin = min(xmin, pos[s, 0])
            xmax = max(xmax, pos[s, 0])
            ymin = min(ymin, pos[s, 1])
            ymax = max(ymax, pos[s, 1])
    return np.array([leave, xmin, xmax, ymin, ymax], dtype=np.float64)
