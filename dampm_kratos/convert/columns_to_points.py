"""Columns → 3D points (the reference paper's Algorithm 2, with optional improvements).

For a column ``p`` with footprint position ``(x_p, y_p)``, vertical thickness ``h_p``, mass ``m_p``,
volume ``V_p`` and velocity ``u_p``, and a vertical spacing ``r``:

- terrain elevation ``Z_p`` by the bilinear basis of the solver's grid-to-particle step;
- ``M_p = max(1, floor(h_p / r))`` points;
- elevations, ``placement = 'paper'``: the paper's equation (2), ``z_i = Z_p + (i − 1)/(M_p − 1) h_p``
  (``h_p`` is our thickness; the paper writes the free-surface elevation minus Z_p), so the first point sits
  on the terrain and the last on the free surface; at ``M_p = 1``, where (2) divides by zero, the one point
  is put at mid-height ``Z_p + h_p/2``. ``placement = 'midlayer'``: ``z_i = Z_p + (i − ½) h_p / M_p``,
  each point the centroid of its slice;
- mass and volume ``m_p / M_p``, ``V_p / M_p``;
- horizontal velocity inherited; vertical velocity 0 (``vertical_velocity = 'zero'``, the paper's) or
  following the terrain, ``w = u · ∇Z`` (``'terrain'``); ``profile = 'uniform'`` (default) or
  ``'bagnold'``: ``u(ζ) ∝ 1 − (1 − ζ)^{3/2}`` over the normalised height ζ, scaled so that the discrete
  points carry exactly the column's momentum;
- acceleration: zero (columns do not carry one); compaction: zero (uncompacted);
- stress, geostatic: ``σ_zz = −ρ g (Z_p + h_p − z_i)`` (the overburden above the point),
  ``σ_xx = σ_yy = K0 σ_zz``, shears zero; ``ρ = m_p / V_p``.
"""
from __future__ import annotations

import dataclasses
import math

from ..kernels.jit import numba
import numpy as np

from ..errors import InputError
from ..particles.particleset import ParticleSet
from ..particles.schema import POINTS3D


@dataclasses.dataclass(frozen=True)
class ConvertOptions:
    """Options of Algorithm 2 (see the module docstring)."""

    spacing_z: float
    placement: str = "paper"           # 'paper' | 'midlayer'
    vertical_velocity: str = "zero"    # 'zero' | 'terrain'
    profile: str = "uniform"           # 'uniform' | 'bagnold'
    k0: float = 0.5                    # lateral earth-pressure coefficient at rest
    g: float = 9.81

    def check(self):
        if not (self.spacing_z > 0 and math.isfinite(self.spacing_z)):
            raise InputError(f"the vertical spacing must be positive, got {self.spacing_z}", field="--spacing-z",
                             fix="give --spacing-z 0.1 (metres)")
        for name, val, allowed in (("placement", self.placement, ("paper", "midlayer")),
                                   ("vertical_velocity", self.vertical_velocity, ("zero", "terrain")),
                                   ("profile", self.profile, ("uniform", "bagnold"))):
            if val not in allowed:
                raise InputError(f"'{val}' is not one of {', '.join(allowed)}", field=f"--{name.replace('_', '-')}")


def points_per_column(height, r):
    """``M_p = max(1, floor(h_p / r))`` as int64, shape (n,)."""
    m = np.floor(np.asarray(height) / r)
    return np.maximum(1, m).astype(np.int64)


_PLACE = {"paper": 0, "midlayer": 1}
_PROFILE = {"uniform": 0, "bagnold": 1}


def fill_points_reference(pos2, h, m, vol, vel2, zb, gx, gy, counts, offsets, placement, profile, wterrain,
                          k0, g, out_pos, out_vol, out_mass, out_vel, out_stress, out_column, col_ids):
    """Fill the 3D points of columns (numpy reference of the compiled kernel; same signature).

    Parameters
    ----------
    pos2, vel2 : ndarray, shape (n, 2)
    h, m, vol, zb, gx, gy : ndarray, shape (n,)
        Thickness, mass, volume, terrain elevation and gradient at each column.
    counts, offsets : ndarray of int64, shape (n,)
        ``M_p`` and the index of the column's first point in the outputs.
    placement, profile : int
        0/1 codes (see ``_PLACE``, ``_PROFILE``).
    wterrain : bool
    out_* : ndarray
        Outputs of length ``counts.sum()`` (positions (k, 3), stress (k, 6), velocity (k, 3)).
    col_ids : ndarray of int64, shape (n,)
    """
    for p in range(len(h)):
        M = counts[p]
        o = offsets[p]
        i = np.arange(M)
        if placement == 0:
            frac = i / (M - 1) if M > 1 else np.full(1, 0.5)
        else:
            frac = (i + 0.5) / M
        z = zb[p] + frac * h[p]
        out_pos[o:o + M, 0] = pos2[p, 0]
        out_pos[o:o + M, 1] = pos2[p, 1]
        out_pos[o:o + M, 2] = z
        out_mass[o:o + M] = m[p] / M
        out_vol[o:o + M] = vol[p] / M
        if profile == 1:
            zeta = (i + 0.5) / M
            w = 1.0 - (1.0 - zeta) ** 1.5
            w = w / w.mean()
        else:
            w = np.ones(M)
        out_vel[o:o + M, 0] = vel2[p, 0] * w
        out_vel[o:o + M, 1] = vel2[p, 1] * w
        out_vel[o:o + M, 2] = (vel2[p, 0] * gx[p] + vel2[p, 1] * gy[p]) * w if wterrain else 0.0
        rho = m[p] / vol[p] if vol[p] > 0 else 0.0
        szz = -rho * g * (zb[p] + h[p] - z)
        out_stress[o:o + M, 0] = k0 * szz
        out_stress[o:o + M, 1] = k0 * szz
        out_stress[o:o + M, 2] = szz
        out_stress[o:o + M, 3:] = 0.0
        out_column[o:o + M] = col_ids[p]


@numba.njit(cache=True, nogil=True)
def _fill_points(pos2, h, m, vol, vel2, zb, gx, gy, counts, offsets, placement, profile, wterrain,
                 k0, g, out_pos, out_vol, out_mass, out_vel, out_stress, out_column, col_ids):
    for p in range(h.shape[0]):
        M = counts[p]
        o = offsets[p]
        hp = h[p]
        mi = m[p] / M
        vi = vol[p] / M
        rho = m[p] / vol[p] if vol[p] > 0 else 0.0
        ux = vel2[p, 0]
        uy = vel2[p, 1]
        uz = ux * gx[p] + uy * gy[p] if wterrain else 0.0
        top = zb[p] + hp
        wsum = 0.0
        if profile == 1:
            for i in range(M):
                zeta = (i + 0.5) / M
                wsum += 1.0 - (1.0 - zeta) ** 1.5
            wsum /= M
        x = pos2[p, 0]
        y = pos2[p, 1]
        cid = col_ids[p]
        for i in range(M):
            if placement == 0:
                frac = i / (M - 1) if M > 1 else 0.5
            else:
                frac = (i + 0.5) / M
            z = zb[p] + frac * hp
            q = o + i
            out_pos[q, 0] = x
            out_pos[q, 1] = y
            out_pos[q, 2] = z
            out_mass[q] = mi
            out_vol[q] = vi
            w = 1.0
            if profile == 1:
                zeta = (i + 0.5) / M
                w = (1.0 - (1.0 - zeta) ** 1.5) / wsum
            out_vel[q, 0] = ux * w
            out_vel[q, 1] = uy * w
            out_vel[q, 2] = uz * w
            szz = -rho * g * (top - z)
            out_stress[q, 0] = k0 * szz
            out_stress[q, 1] = k0 * szz
            out_stress[q, 2] = szz
            out_stress[q, 3] = 0.0
            out_stress[q, 4] = 0.0
            out_stress[q, 5] = 0.0
            out_column[q] = cid


def fill_points(*args):
    """Compiled :func:`fill_points_reference`."""
    return _fill_points(*args)


def check_columns(cols, *, file=None):
    """Refuse columns with negative or non-finite height (reported by count and position)."""
    h = cols["thickness"]
    bad = h < 0
    if bad.any():
        k = int(np.argmax(bad))
        x, y = cols["position"][k]
        raise InputError(f"{int(bad.sum())} columns have a negative height (min {h.min():.4g} m, first id "
                         f"{int(cols['id'][k])} at x={x:.2f}, y={y:.2f})", file=file, field="thickness",
                         fix="the column file is damaged or not depth-averaged; regenerate it")


def nonfinite_columns(cols):
    """Boolean mask of columns with NaN/Inf in any field used by the conversion."""
    bad = ~np.isfinite(cols["thickness"]) | ~np.isfinite(cols["mass"]) | ~np.isfinite(cols["volume"])
    bad |= ~np.isfinite(cols["position"]).all(1) | ~np.isfinite(cols["velocity"]).all(1)
    return bad


def convert_columns(cols: ParticleSet, terrain, opts: ConvertOptions, *, id0: int = 0, out=None) -> ParticleSet:
    """Algorithm 2 on a set of columns (one rank's chunk).

    Parameters
    ----------
    cols : ParticleSet of kind 'columns'
        Finite, non-negative heights (see :func:`check_columns`, :func:`nonfinite_columns`).
    terrain : Terrain
    opts : ConvertOptions
    id0 : int
        Global id of this chunk's first point (prefix sum over the ranks before).
    out : dict of preallocated arrays, optional
        Buffers for the point fields (e.g. memory-mapped file regions).

    Returns
    -------
    ParticleSet of kind 'points3d', ordered column by column, bottom to top.
    """
    opts.check()
    n = len(cols)
    pos2 = cols["position"]
    zb = terrain.interpolate(terrain.z, pos2[:, 0], pos2[:, 1])
    if opts.vertical_velocity == "terrain":
        gx = terrain.interpolate(terrain.dzdx, pos2[:, 0], pos2[:, 1])
        gy = terrain.interpolate(terrain.dzdy, pos2[:, 0], pos2[:, 1])
    else:
        gx = gy = np.zeros(n)
    counts = points_per_column(cols["thickness"], opts.spacing_z)
    offsets = np.zeros(n, dtype=np.int64)
    if n:
        np.cumsum(counts[:-1], out=offsets[1:])
    k = int(counts.sum())
    o = out or {}
    arrays = {
        "position": o.get("position", np.empty((k, 3))), "volume": o.get("volume", np.empty(k)),
        "mass": o.get("mass", np.empty(k)), "velocity": o.get("velocity", np.empty((k, 3))),
        "stress": o.get("stress", np.empty((k, 6))), "column": o.get("column", np.empty(k, np.int64)),
    }
    fill_points(np.ascontiguousarray(pos2), np.ascontiguousarray(cols["thickness"]), np.ascontiguousarray(cols["mass"]),
                np.ascontiguousarray(cols["volume"]), np.ascontiguousarray(cols["velocity"]), zb, gx, gy, counts,
                offsets, _PLACE[opts.placement], _PROFILE[opts.profile], opts.vertical_velocity == "terrain",
                float(opts.k0), float(opts.g), arrays["position"], arrays["volume"], arrays["mass"],
                arrays["velocity"], arrays["stress"], arrays["column"], np.ascontiguousarray(cols["id"]))
    ids = o.get("id", np.empty(k, np.int64))
    ids[:] = np.arange(id0, id0 + k, dtype=np.int64)
    arrays["id"] = ids
    acc = o.get("acceleration", np.zeros((k, 3)))
    arrays["acceleration"] = acc
    arrays["compaction"] = o.get("compaction", np.zeros(k))      # a new point is uncompacted
    mat = o.get("material", np.empty(k, np.int32))
    if n:
        mat[:] = np.repeat(cols["material"], counts)
    arrays["material"] = mat
    return ParticleSet(POINTS3D, arrays)
