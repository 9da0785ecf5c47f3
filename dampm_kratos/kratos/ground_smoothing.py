"""The 3D grid's ground from a Gaussian-smoothed DTM, and the points moved with it (``kratos.ground_smoothing``).

Why: the deck's ground is the DTM sampled at the grid's plan nodes, a bilinear surface with a fold at every
node line. On a 5 m DTM at 5 m cells those folds are the raster's own roughness, and mud arriving at
20-30 m/s leaves every convex fold at about ``v sin(Δθ)``: on ``cases/lbarrier_mudflow`` the 3D mud lifts
off the ground within a second of the hand-over (its README). The depth-averaged solver never sees this
(its particles follow the terrain by construction). Smoothing the DTM by a Gaussian of standard deviation
``σ`` before the grid samples it removes the folds shorter than ~``σ``: a wave of length ``λ`` keeps the
fraction ``exp(-2 π² σ² / λ²)`` of its amplitude (``σ`` = 10 m: a 20 m wave 0.7 %, a 100 m valley 82 %).

What moves with the ground, so that the flow sees the same terrain relative to itself:

- every point keeps its height above the ground: ``z' = z + Δ(x, y)``, ``Δ = Z_σ - Z`` (both bilinear
  on the DTM's nodes), and its velocity stays tangent in the same way: ``w' = w + u·∇Δ`` (``u`` the
  horizontal velocity; ``∇`` the DTM's central differences, as the conversion's ``vertical_velocity =
  'terrain'``). Horizontal positions, masses, volumes and horizontal momentum are unchanged;
- a barrier given by its height above the ground keeps that height (the grid's layers follow the
  ground); one given by crest elevations keeps its height above the DTM's ground (its crest moves by Δ);
- the inverse (:func:`to_dtm_frame`) takes a deck's end state back to the DTM's frame before the coupled
  run hands it to the runout or to the next deck.

The smoothing is a normalised convolution over the DTM's valid nodes (``Σ w Z valid / Σ w valid``, the
kernel separable, truncated at 4 σ), so nodata never leaks into the ground; its discrete attenuation of a
sampled sinusoid is the continuous one within ``exp(-2 π² σ² / dx²)`` for ``σ >= dx`` (tests).
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError

#: kernel half-width in standard deviations
TRUNCATE = 4.0


def _smooth_axis(a: np.ndarray, w: np.ndarray, axis: int) -> np.ndarray:
    """``a`` convolved with the symmetric kernel ``w`` (length 2r+1) along ``axis``, zero outside."""
    r = (len(w) - 1) // 2
    a = np.moveaxis(a, axis, -1)
    n = a.shape[-1]
    pad = np.zeros(a.shape[:-1] + (n + 2 * r,))
    pad[..., r:r + n] = a
    out = np.zeros_like(a)
    for k in range(2 * r + 1):
        out += w[k] * pad[..., k:k + n]
    return np.moveaxis(out, -1, axis)


def gaussian_kernel(sigma: float, spacing: float) -> np.ndarray:
    """Normalised sampled Gaussian of standard deviation ``sigma`` [m] on nodes ``spacing`` [m] apart,
    truncated at :data:`TRUNCATE` σ; shape (2r+1,)."""
    r = max(1, int(math.ceil(TRUNCATE * sigma / spacing)))
    s = spacing * np.arange(-r, r + 1)
    w = np.exp(-0.5 * (s / sigma) ** 2)
    return w / w.sum()


def _window_slices(terrain, window, r):
    """``(core, grown)``: index slices of the nodes inside the map rectangle ``window`` and one node
    around it (the core; the whole raster for None), and of the core grown by ``r = (rx, ry)`` nodes (the
    input the kernel needs), both clipped to the raster."""
    if window is None:
        i0, i1, j0, j1 = 0, terrain.nx, 0, terrain.ny
    else:
        x0, y0, x1, y1 = window
        i0 = max(0, int(math.floor((x0 - terrain.x0) / terrain.dx)) - 1)
        i1 = min(terrain.nx, int(math.ceil((x1 - terrain.x0) / terrain.dx)) + 2)
        j0 = max(0, int(math.floor((y0 - terrain.y0) / terrain.dy)) - 1)
        j1 = min(terrain.ny, int(math.ceil((y1 - terrain.y0) / terrain.dy)) + 2)
        if i0 >= i1 or j0 >= j1:
            raise ValueError(f"the smoothing window {window} misses the raster")
    core = (slice(j0, j1), slice(i0, i1))
    grown = (slice(max(0, j0 - r[1]), min(terrain.ny, j1 + r[1])), slice(max(0, i0 - r[0]), min(terrain.nx, i1 + r[0])))
    return core, grown


def smoothed_elevation(terrain, sigma: float, window=None) -> np.ndarray:
    """The DTM's elevation smoothed by a Gaussian of standard deviation ``sigma`` [m].

    Parameters
    ----------
    terrain : Terrain
    sigma : float, m
        > 0.
    window : (xmin, ymin, xmax, ymax), map m, optional
        Smooth only the nodes of this rectangle (and one node around it); the others keep the DTM's
        elevation. Inside it the result is the whole raster's, bit for bit (the kernel's input is taken
        from 4 σ around it), at the cost of the window instead of the raster's.

    Returns
    -------
    ndarray, shape (ny, nx), m
        ``Σ w Z valid / Σ w valid`` over the valid nodes (separable kernel along x and y, each axis with
        its own node spacing); invalid nodes keep their (filled) elevation.
    """
    if not (sigma > 0 and math.isfinite(sigma)):
        raise InputError(f"ground smoothing must be a positive length, got {sigma!r}", field="kratos.ground_smoothing",
                         fix="give e.g. '10 m' (a Gaussian's standard deviation), or 0 for the DTM as it is")
    wx, wy = gaussian_kernel(sigma, terrain.dx), gaussian_kernel(sigma, terrain.dy)
    core, grown = _window_slices(terrain, window, ((len(wx) - 1) // 2, (len(wy) - 1) // 2))
    z, valid_b = terrain.z[grown], terrain.valid[grown]
    valid = valid_b.astype(float)
    # the kernel along x first, then y, on the grown block; then the core's rows and columns of it
    num = _smooth_axis(_smooth_axis(z * valid, wx, 1), wy, 0)
    den = _smooth_axis(_smooth_axis(valid, wx, 1), wy, 0)
    sub = z.copy()
    ok = valid_b & (den > 1e-12)
    sub[ok] = num[ok] / den[ok]
    out = terrain.z.copy()
    (cj, ci), (gj, gi) = core, grown
    out[core] = sub[cj.start - gj.start:cj.stop - gj.start, ci.start - gi.start:ci.stop - gi.start]
    return out


def smoothed_terrain(terrain, sigma: float, window=None):
    """A :class:`~dampm_kratos.io.terrain.Terrain` of the same lattice, CRS, path and valid nodes with
    the elevation of :func:`smoothed_elevation` (and its own gradient)."""
    from ..io.terrain import Terrain
    return Terrain(smoothed_elevation(terrain, sigma, window), terrain.x0, terrain.y0, terrain.dx, terrain.dy,
                   terrain.crs, terrain.path, terrain.valid.copy())


def window_holds(terrain, window, x, y) -> bool:
    """Whether every map point ``(x, y)`` interpolates only nodes of :func:`smoothed_elevation`'s
    ``window`` (and its gradient only nodes one further in)."""
    if window is None:
        return True
    x, y = np.asarray(x, float), np.asarray(y, float)
    x0, y0, x1, y1 = window
    return bool(np.all((x >= x0 + terrain.dx) & (x <= x1 - terrain.dx) & (y >= y0 + terrain.dy) & (y <= y1 - terrain.dy)))


def shift_at(raw, smooth, x, y):
    """``(Δ, ∂Δ/∂x, ∂Δ/∂y)`` at map points: the elevation change ``Z_σ - Z`` [m] (bilinear) and its
    gradient (central differences interpolated bilinearly), each shaped as ``x``."""
    x = np.ascontiguousarray(np.asarray(x, float).ravel())
    y = np.ascontiguousarray(np.asarray(y, float).ravel())
    d = smooth.interpolate(smooth.z, x, y) - raw.interpolate(raw.z, x, y)
    gx = smooth.interpolate(smooth.dzdx, x, y) - raw.interpolate(raw.dzdx, x, y)
    gy = smooth.interpolate(smooth.dzdy, x, y) - raw.interpolate(raw.dzdy, x, y)
    return d, gx, gy


def to_smoothed_frame(position, velocity, raw, smooth, sign: float = 1.0):
    """Points moved with the ground from ``raw`` to ``smooth`` (``sign = -1``: back).

    Parameters
    ----------
    position, velocity : ndarray, shape (n, 3), map m and m/s
    raw, smooth : Terrain
        The DTM and its smoothed copy (:func:`smoothed_terrain`).
    sign : +1 or -1

    Returns
    -------
    position, velocity : ndarray, shape (n, 3)
        New arrays: ``z + sign Δ`` and ``w + sign (u ∂Δ/∂x + v ∂Δ/∂y)``; x, y, u, v unchanged.
    """
    pos = np.array(position, float, copy=True)
    vel = np.array(velocity, float, copy=True)
    if len(pos):
        d, gx, gy = shift_at(raw, smooth, pos[:, 0], pos[:, 1])
        pos[:, 2] += sign * d
        vel[:, 2] += sign * (vel[:, 0] * gx + vel[:, 1] * gy)
    return pos, vel


def points_window(terrain, x, y):
    """The smallest window (map rectangle) within which :func:`window_holds` holds for points ``x, y``."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    return (float(x.min()) - terrain.dx, float(y.min()) - terrain.dy, float(x.max()) + terrain.dx,
            float(y.max()) + terrain.dy)


def to_dtm_frame(state: np.ndarray, terrain, sigma: float) -> np.ndarray:
    """A deck's end (or lost) state (``run/end_state.npy``, fields ``position`` and ``velocity``, map
    frame) back on the DTM's ground: the inverse of the move of :func:`to_smoothed_frame` (smoothed around
    the points only: the same values there as the whole raster's). A copy; ``sigma`` 0 or None returns
    ``state`` itself."""
    if not sigma or state is None or not len(state):
        return state
    p = state["position"]
    smooth = smoothed_terrain(terrain, sigma, points_window(terrain, p[:, 0], p[:, 1]))
    out = state.copy()
    out["position"], out["velocity"] = to_smoothed_frame(state["position"], state["velocity"], terrain, smooth, -1.0)
    return out


def summary(raw, smooth, sigma, node_x, node_y, points_xy, foot_xy=None) -> dict:
    """The manifest's ``grid.ground.smoothing``: σ and the elevation change Δ at the grid's plan nodes,
    the points and (where given) the barrier's footprint vertices [m]."""
    def stats(x, y):
        if x is None or not np.size(x):
            return None
        d = shift_at(raw, smooth, x, y)[0]
        return {"min": float(d.min()), "max": float(d.max()), "rms": float(np.sqrt(np.mean(d * d)))}
    return {"sigma": float(sigma), "kernel": f"Gaussian, truncated at {TRUNCATE:g} sigma, normalised over valid DTM nodes",
            "change_at_nodes": stats(node_x, node_y),
            "change_at_points": stats(points_xy[:, 0], points_xy[:, 1]) if len(points_xy) else None,
            "change_at_barrier_foot": stats(*foot_xy) if foot_xy is not None else None,
            "rule": "points keep their height above the ground (z + dZ) and their velocity its tangency (w + u.grad dZ); "
                    "run/end_state.npy is in this frame (couple moves it back)"}
