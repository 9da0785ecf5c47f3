"""The 3D grid's ground from a Gaussian-smoothed DTM (``kratos.ground_smoothing``, kratos/ground_smoothing.py).

- The smoothing against its analytic answer: a sampled sinusoid keeps ``exp(-2 π² σ² / λ²)`` of its
  amplitude, a plane is kept exactly away from the DTM's edges, nodata never leaks into valid nodes.
- The points move with the ground: their height above it, their tangency, masses, volumes and horizontal
  momentum are kept, and the move back (the coupled run's hand-back) is its exact inverse.
- The deck: the grid's ground is the smoothed DTM at its nodes, the points sit on it as they sat on the
  DTM, the manifest records σ and the change; the key and the flag are validated.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from dampm_kratos.errors import InputError
from dampm_kratos.io.terrain import Terrain
from dampm_kratos.kratos import ground_smoothing as gs
from dampm_kratos.kratos.deck import DeckOptions, load_inputs, plan_deck
from dampm_kratos.kratos.synthetic import block_case


def _wave(amp, lam, dx=1.0, n=(200, 40), tilt=0.0):
    return Terrain.from_function(lambda X, Y: 1000.0 + tilt * X + amp * np.sin(2 * np.pi * X / lam) + 0.0 * Y,
                                 nx=n[0], ny=n[1], dx=dx)


@pytest.mark.parametrize("sigma, lam", [(1.0, 8.0), (2.0, 20.0), (3.0, 12.0), (5.0, 60.0)])
def test_a_sinusoid_keeps_the_analytic_fraction_of_its_amplitude(sigma, lam):
    t = _wave(2.0, lam)
    zs = gs.smoothed_elevation(t, sigma)
    r = int(math.ceil(gs.TRUNCATE * sigma / t.dx)) + 1
    inner = (slice(r, -r), slice(r, -r))      # away from the edges, where the kernel is whole
    ratio = (zs - 1000.0)[inner] / (t.z - 1000.0)[inner]
    keep = np.abs((t.z - 1000.0)[inner]) > 0.5
    expected = math.exp(-2 * math.pi ** 2 * sigma ** 2 / lam ** 2)
    # the kernel's truncation at 4 sigma (tail 6e-5) is the only difference from the continuous answer
    assert np.allclose(ratio[keep], expected, rtol=0, atol=2e-4)


def test_a_plane_is_kept_and_nodata_never_leaks():
    t = _wave(0.0, 10.0, tilt=-0.3)
    zs = gs.smoothed_elevation(t, 4.0)
    assert np.allclose(zs[17:-17, 17:-17], t.z[17:-17, 17:-17], rtol=0, atol=1e-9)
    # nodata: invalid nodes' (filled) values must not matter to the valid ones
    valid = np.ones(t.shape, bool)
    valid[:, 120:] = False
    a = Terrain(t.z.copy(), t.x0, t.y0, t.dx, t.dy, t.crs, None, valid)
    z2 = t.z.copy()
    z2[:, 120:] = 1e6
    b = Terrain(z2, t.x0, t.y0, t.dx, t.dy, t.crs, None, valid)
    za, zb = gs.smoothed_elevation(a, 3.0), gs.smoothed_elevation(b, 3.0)
    assert np.array_equal(za[:, :120], zb[:, :120])
    assert np.array_equal(zb[:, 120:], z2[:, 120:])           # invalid nodes keep their value
    with pytest.raises(InputError, match="positive length"):
        gs.smoothed_elevation(t, 0.0)


def test_points_keep_their_height_and_tangency_and_the_move_back_is_exact():
    raw = _wave(1.5, 16.0, tilt=-0.4)
    smooth = gs.smoothed_terrain(raw, 2.0)
    rng = np.random.default_rng(3)
    n = 500
    x = rng.uniform(30.0, 170.0, n)
    y = rng.uniform(10.0, 30.0, n)
    hgt = rng.uniform(0.0, 3.0, n)
    u = rng.normal(0.0, 5.0, (n, 2))
    gx, gy = raw.interpolate(raw.dzdx, x, y), raw.interpolate(raw.dzdy, x, y)
    pos = np.column_stack([x, y, raw.interpolate(raw.z, x, y) + hgt])
    vel = np.column_stack([u, u[:, 0] * gx + u[:, 1] * gy])            # tangent to the DTM
    p2, v2 = gs.to_smoothed_frame(pos, vel, raw, smooth)
    assert np.array_equal(p2[:, :2], pos[:, :2]) and np.array_equal(v2[:, :2], vel[:, :2])
    assert np.allclose(p2[:, 2] - smooth.interpolate(smooth.z, x, y), hgt, rtol=0, atol=1e-9)
    sx, sy = smooth.interpolate(smooth.dzdx, x, y), smooth.interpolate(smooth.dzdy, x, y)
    assert np.allclose(v2[:, 2], u[:, 0] * sx + u[:, 1] * sy, rtol=0, atol=1e-9)
    assert np.abs(p2[:, 2] - pos[:, 2]).max() > 0.3                    # it did move them
    # the deck's end state back onto the DTM (couple/run.py): the exact inverse
    state = np.zeros(n, [("id", "i8"), ("position", "f8", 3), ("velocity", "f8", 3), ("mass", "f8")])
    state["position"], state["velocity"], state["mass"] = p2, v2, 1.0
    back = gs.to_dtm_frame(state, raw, 2.0)
    assert np.allclose(back["position"], pos, rtol=0, atol=1e-9)
    assert np.allclose(back["velocity"], vel, rtol=0, atol=1e-9)
    assert np.array_equal(back["mass"], state["mass"])
    assert gs.to_dtm_frame(state, raw, 0.0) is state


def _bumpy_block(amp=0.4, lam=4.0, dtm_size=(30, 12)):
    """block_case's block on a plane with a sinusoid of ``amp`` and wavelength ``lam`` along x."""
    parts, plane, wall = block_case(wall_x=14.0, dtm_size=dtm_size, speed=4.0)
    z = plane.z + amp * np.sin(2 * np.pi * (plane.x[None, :] - plane.x0) / lam)
    terrain = Terrain(z, plane.x0, plane.y0, plane.dx, plane.dy, plane.crs)
    p = parts["position"]
    hgt = p[:, 2] - plane.interpolate(plane.z, p[:, 0], p[:, 1])
    p[:, 2] = terrain.interpolate(terrain.z, p[:, 0], p[:, 1]) + hgt
    v = parts["velocity"]
    v[:, 2] = v[:, 0] * terrain.interpolate(terrain.dzdx, p[:, 0], p[:, 1])
    return parts, terrain, wall, hgt


def _plan(parts, terrain, wall, **kw):
    opts = DeckOptions(check_kratos=False, rheology={"model": "bingham", "tau_y": 500.0, "viscosity": 50.0},
                       cell=0.5, **kw)
    opts.check()
    parts, terrain, barrier, inputs, ppath = load_inputs(parts, terrain, wall, opts)
    return plan_deck(parts, terrain, barrier, opts, inputs=inputs, ppath=ppath)


def test_the_deck_stands_on_the_smoothed_ground_and_records_it():
    parts, terrain, wall, hgt = _bumpy_block()
    raw = _plan(parts, terrain, wall)
    sm = _plan(parts, terrain, wall, ground_smoothing=1.0)
    smooth = gs.smoothed_terrain(terrain, 1.0)
    g = sm.grid
    I, J = np.meshgrid(np.arange(g.nx + 1), np.arange(g.ny + 1))
    local = np.column_stack([g.xs[I.ravel()], g.ys[J.ravel()]])
    mxy = g.to_map(local)
    assert np.allclose(g.zb.ravel(), smooth.interpolate(smooth.z, mxy[:, 0], mxy[:, 1]), rtol=0, atol=1e-9)
    assert np.allclose(raw.grid.zb.ravel(), terrain.interpolate(terrain.z, mxy[:, 0], mxy[:, 1]), rtol=0, atol=1e-9)
    # the amplitude of the 4 m wave: exp(-2 pi^2 / 16) = 0.29 of 0.4 m left
    assert np.ptp(g.zb - raw.grid.zb) > 0.4
    # points: same ids, masses, volumes, plan positions and horizontal momentum; heights above the ground kept
    P, R = sm.points, raw.points
    assert np.array_equal(P["id"], R["id"]) and np.array_equal(P["mass"], R["mass"])
    assert np.array_equal(P["volume"], R["volume"]) and np.array_equal(P["position"][:, :2], R["position"][:, :2])
    assert np.array_equal(P["velocity"][:, :2], R["velocity"][:, :2])
    x, y = P["position"][:, 0], P["position"][:, 1]
    order = np.argsort(parts["id"])
    assert np.allclose(P["position"][:, 2] - smooth.interpolate(smooth.z, x, y), hgt[order][np.searchsorted(parts["id"][order], P["id"])],
                       rtol=0, atol=1e-9)
    assert np.allclose(P["velocity"][:, 2], P["velocity"][:, 0] * smooth.interpolate(smooth.dzdx, x, y), rtol=0, atol=1e-9)
    info = sm.manifest_parts["grid"]["ground"]["smoothing"]
    assert info["sigma"] == 1.0 and info["change_at_nodes"]["max"] > 0.1 and info["change_at_barrier_foot"] is not None
    assert raw.manifest_parts["grid"]["ground"]["smoothing"] is None
    assert sm.manifest_parts["totals"]["total_mass"] == raw.manifest_parts["totals"]["total_mass"]


def test_the_key_and_the_flag_are_validated():
    from pathlib import Path

    from dampm_kratos.chain import deck_options
    from dampm_kratos.cli import build_parser
    from dampm_kratos.config.chain import ChainCase
    with pytest.raises(InputError, match="ground smoothing"):
        DeckOptions(ground_smoothing=-1.0).check()
    case = Path(__file__).resolve().parents[1] / "cases" / "sliding_wall" / "case.toml"
    c = ChainCase.load(case, overrides=["kratos.ground_smoothing=10 m"])
    assert c.kratos.ground_smoothing == 10.0 and deck_options(c.kratos).ground_smoothing == 10.0
    assert ChainCase.load(case).kratos.ground_smoothing == 0.0
    with pytest.raises(InputError, match="ground_smoothing"):
        ChainCase.load(case, overrides=["kratos.ground_smoothing=-2 m"])
    a = build_parser().parse_args(["kratos-deck", "p.h5", "--dtm", "d.tif", "--barrier", "none", "-o", "o",
                                   "--ground-smoothing", "10"])
    assert a.ground_smoothing == 10.0


def test_a_window_gives_the_whole_rasters_values_inside_it_and_the_dtm_outside():
    rng = np.random.default_rng(7)
    t = _wave(1.0, 13.0, tilt=-0.2)
    t = Terrain(t.z + rng.normal(0.0, 0.3, t.shape), t.x0, t.y0, t.dx, t.dy, t.crs)
    full = gs.smoothed_elevation(t, 2.5)
    win = (60.0, 8.0, 110.0, 30.0)
    part = gs.smoothed_elevation(t, 2.5, win)
    X, Y = np.meshgrid(t.x, t.y)
    inside = (X >= win[0]) & (X <= win[2]) & (Y >= win[1]) & (Y <= win[3])
    assert np.array_equal(part[inside], full[inside])
    far = (X < win[0] - 2 * t.dx) | (X > win[2] + 2 * t.dx) | (Y < win[1] - 2 * t.dx) | (Y > win[3] + 2 * t.dx)
    assert np.array_equal(part[far], t.z[far])
    assert gs.window_holds(t, win, [70.0, 100.0], [10.0, 28.0])
    assert not gs.window_holds(t, win, [70.0, 112.0], [10.0, 28.0])


def _record_windows(monkeypatch):
    """Record the ``window`` of every ``smoothed_terrain`` call (the list returned); the calls still run."""
    windows = []
    real = gs.smoothed_terrain

    def spy(t, sigma, window=None):
        windows.append(window)
        return real(t, sigma, window)
    monkeypatch.setattr(gs, "smoothed_terrain", spy)
    return windows


def test_the_deck_smooths_only_where_its_grid_reaches_and_gets_the_same_ground(monkeypatch):
    parts, terrain, wall, _ = _bumpy_block(dtm_size=(120, 12))
    real = gs.smoothed_terrain
    windows = _record_windows(monkeypatch)
    sm = _plan(parts, terrain, wall, ground_smoothing=1.0)
    assert len(windows) == 1 and windows[0] is not None          # one windowed smoothing, no fallback
    x0, _, x1, _ = terrain.footprint
    assert windows[0][2] - windows[0][0] < 0.5 * (x1 - x0)        # it left most of the raster alone
    smooth = real(terrain, 1.0)                                     # the whole raster's
    g = sm.grid
    I, J = np.meshgrid(np.arange(g.nx + 1), np.arange(g.ny + 1))
    mxy = g.to_map(np.column_stack([g.xs[I.ravel()], g.ys[J.ravel()]]))
    assert np.array_equal(g.zb.ravel(), smooth.interpolate(smooth.z, mxy[:, 0], mxy[:, 1]))


def test_a_grid_beyond_the_window_falls_back_to_the_whole_raster(monkeypatch):
    """Where the grid's nodes would reach beyond the smoothed window (here forced: a window around the
    block alone), the deck smooths the whole raster instead, and gets the same ground as ever."""
    from dampm_kratos.kratos import plan as plan_mod
    parts, terrain, wall, _ = _bumpy_block(dtm_size=(120, 12))
    ref = _plan(parts, terrain, wall, ground_smoothing=1.0)
    p = parts["position"]
    monkeypatch.setattr(plan_mod, "_smoothing_window", lambda P, b, o, t: gs.points_window(t, p[:, 0], p[:, 1]))
    windows = _record_windows(monkeypatch)
    sm = _plan(parts, terrain, wall, ground_smoothing=1.0)
    assert len(windows) == 2 and windows[0] is not None and windows[1] is None
    assert np.array_equal(sm.grid.zb, ref.grid.zb)
    assert np.array_equal(sm.points["position"], ref.points["position"])
