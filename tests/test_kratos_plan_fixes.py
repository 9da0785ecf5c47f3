"""Deck-plan decisions found wrong on the real-terrain cases (kot_dam, lbarrier_mudflow), tested in memory.

- A 3D region given in map coordinates is covered exactly by a grid rotated by a multiple of 90 degrees
  (an L whose leg 1 runs east-west turns the grid by 90 degrees): no "not aligned" warning, region
  edges keep their priority for the node planes.
- The barrier's flow classes (run-up band, behind) of a dam given by crest elevations (PolyLineZ, as
  avaKot's DAM/dam.shp) use the real ground: with a zero ground its footprint covered the whole grid,
  and the run-up and the mass behind the dam were always 0.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from dampm_kratos.kratos.barrier import Barrier, BarrierPart
from dampm_kratos.kratos.deck import DeckOptions, load_inputs, plan_deck
from dampm_kratos.kratos.synthetic import block_case

WATER = {"model": "water"}


def _plan(parts, terrain, barrier, **kw):
    opts = DeckOptions(check_kratos=False, rheology=kw.pop("rheology", WATER), **kw)
    opts.check()
    parts, terrain, barrier, inputs, ppath = load_inputs(parts, terrain, barrier, opts)
    return plan_deck(parts, terrain, barrier, opts, inputs=inputs, ppath=ppath)


@pytest.mark.parametrize("angle", [90.0, 180.0, -90.0])
def test_region_is_exact_for_a_grid_turned_by_a_multiple_of_90_degrees(angle):
    parts, terrain, wall = block_case(wall_x=10.0, dtm_size=(24, 12))
    x0, y0 = terrain.x0 - 0.5, terrain.y0 - 0.5
    region = (x0 + 2.0, y0 + 1.0, x0 + 16.0, y0 + 11.0)
    plan = _plan(parts, terrain, wall, cell=0.5, region=region, grid_angle=angle)
    g = plan.manifest_parts["grid"]
    assert g["region_exact"] is True
    assert not [w for w in plan.warnings if "not aligned with the grid" in w]
    b = g["bounds"]
    assert np.allclose(b, region, atol=1e-6)


def test_region_turned_by_45_degrees_is_still_reported_as_not_exact():
    parts, terrain, wall = block_case(wall_x=10.0, dtm_size=(40, 30))
    x0, y0 = terrain.x0 - 0.5, terrain.y0 - 0.5
    region = (x0 + 8.0, y0 + 8.0, x0 + 22.0, y0 + 22.0)
    plan = _plan(parts, terrain, wall, cell=0.5, region=region, grid_angle=45.0)
    assert plan.manifest_parts["grid"]["region_exact"] is False
    assert [w for w in plan.warnings if "not aligned with the grid" in w]


def test_flow_classes_of_a_dam_given_by_crest_elevations():
    import shapely
    parts, terrain, _ = block_case(wall_x=14.0, dtm_size=(30, 12), z0=1000.0)
    x0, y0 = terrain.x0 - 0.5, terrain.y0 - 0.5
    xd = x0 + 14.0
    line = shapely.LineString([(xd, y0 + 1.0), (xd, y0 + 11.0)])
    # a dam 5 m high above the flat DTM at 1000 m, given as crest elevations (PolyLineZ), 60 deg sides
    dam = Barrier([BarrierPart(line, None, 2.0, 60.0, np.array([1005.0, 1005.0]))], "dam", "file", terrain.crs)
    plan = _plan(parts, terrain, dam, cell=0.5, grid_height=8.0)
    cls = plan.columns
    g = plan.grid
    cx = 0.5 * (g.xs[1:] + g.xs[:-1])
    cy = 0.5 * (g.ys[1:] + g.ys[:-1])
    X = np.broadcast_to(cx[None, :] + plan.origin[0], cls.shape)
    Y = np.broadcast_to(cy[:, None] + plan.origin[1], cls.shape)
    along = (Y > y0 + 1.0) & (Y < y0 + 11.0)
    reach = 1.0 + 5.0 / math.tan(math.radians(60.0))            # crest half-width + the face's plan width
    band = cls == 1
    behind = cls == 2
    assert band.any() and behind.any()
    # the band: the impacted face of the dam (over its footprint, upstream of the crest) and two cells before it
    assert X[band].min() >= xd - reach - 2 * 0.5 - 0.5 - 1e-6 and X[band].max() <= xd - 1.0 + 1e-6
    assert (X[band] < xd - reach).any() and (X[band] > xd - reach).any()
    # behind: beyond the back edge of the crest (the lee face counts: that material has overtopped)
    assert X[behind].min() >= xd + 1.0 - 0.5 and (X[behind] < xd + reach).any()
    # the crest and the far upstream stay unclassified
    crest = (np.abs(X - xd) < 0.9) & along
    assert (cls[crest] == 0).all()
    assert (cls[~along] != 1).all() and (cls[~along] != 2).all()   # beyond its ends: around (3) or nothing
    assert (cls[X < xd - reach - 2.0] == 0).all()


def test_bingham_ground_carries_the_runouts_viscous_wall_shear():
    """A Bingham mud's ground contact resists with tau_y + 3 eta |v_t| / h (the runout's basal law at the
    incoming depth h), not with the yield stress alone: on the avaKot slope the mud otherwise accelerated
    from 26 to 38 m/s (mass-weighted mean) in 3 s of 3D while the depth-averaged one slowed down."""
    from dampm_kratos.kratos.materials import basal_resistance
    parts, terrain, wall = block_case(wall_x=14.0, dtm_size=(30, 12))
    rheo = {"model": "bingham", "tau_y": 500.0, "viscosity": 150.0}
    plan = _plan(parts, terrain, wall, cell=0.5, rheology=rheo)
    fr = plan.manifest_parts["grid"]["ground"]["friction"]
    h = fr["depth"]
    assert h == pytest.approx(plan.manifest_parts["grid"]["layers"]["incoming_depth"])
    assert 0.9 < h < 1.2                                       # the block: 4 points of 0.25 m
    assert fr["tau_y"] == 500.0 and fr["k_visc"] == pytest.approx(3 * 150.0 / h) and fr["n_visc"] == 1.0
    c = plan.contact["ground"]
    assert np.allclose(c["k_visc"], 3 * 150.0 / h) and np.allclose(c["tau"], 500.0)
    assert "k_visc" not in plan.contact.get("barrier", {}) or not np.any(plan.contact["barrier"]["k_visc"])
    # by default the depth is the local one: k_visc is the coefficient at the reference depth h, which the
    # contact rescales every step; "incoming" keeps the one depth for the whole ground
    assert fr["depth_rule"] == "local" and np.allclose(c["depth"], h)
    fixed = _plan(parts, terrain, wall, cell=0.5, rheology=rheo, ground_depth="incoming")
    assert fixed.manifest_parts["grid"]["ground"]["friction"]["depth_rule"] == "incoming"
    assert np.all(fixed.contact["ground"]["depth"] == 0.0)
    assert np.array_equal(fixed.contact["ground"]["k_visc"], c["k_visc"])
    # Herschel-Bulkley: k ((2n+1) |v| / (n h))^n; Voellmy and water: none
    hb = basal_resistance({"model": "herschel_bulkley", "tau_y": 100.0, "consistency": 20.0, "exponent": 0.5}, 2.0)
    assert hb["k_visc"] == pytest.approx(20.0 * (2.0 / (0.5 * 2.0)) ** 0.5) and hb["n_visc"] == 0.5
    for r in ({"model": "voellmy", "mu": 0.2, "xi": 1000.0}, {"model": "water"}):
        assert basal_resistance(r, 2.0)["k_visc"] == 0.0


def test_plan_depth_is_the_nodal_thickness_of_the_points():
    """TerrainGrid.plan_depth: a uniform layer of depth H sampled on a lattice gives H at every node it
    covers (interior and edge nodes: the hat weights' midpoint sums are exact), the volume is kept on a
    graded plan, and a point's volume goes to its cell's four nodes bilinearly."""
    from dampm_kratos.kratos.processes.terrain_grid import TerrainGrid
    g = TerrainGrid(x0=0.0, y0=0.0, h=2.0, dz=0.5, nx=5, ny=3, nz=4, zb=np.zeros((4, 6)))
    m, H = 4, 1.7                                   # 4 x 4 columns a cell, each of volume (h/4)^2 H
    xs = (np.arange(5 * m) + 0.5) * (2.0 / m)
    ys = (np.arange(3 * m) + 0.5) * (2.0 / m)
    X, Y = np.meshgrid(xs, ys)
    V = np.full(X.size, (2.0 / m) ** 2 * H)
    d = g.plan_depth(X.ravel(), Y.ravel(), V)
    assert d.shape == (4, 6) and np.allclose(d, H, rtol=1e-12)
    # graded plan lines: the volume is kept, and one point splits bilinearly
    gg = TerrainGrid(x0=0.0, y0=0.0, h=1.0, dz=0.5, nx=3, ny=2, nz=2, zb=np.zeros((3, 4)),
                     xs=np.array([0.0, 1.0, 3.0, 6.0]), ys=np.array([0.0, 2.0, 2.5]))
    rng = np.random.default_rng(3)
    x, y, v = rng.uniform(0, 6, 50), rng.uniform(0, 2.5, 50), rng.uniform(0.1, 1.0, 50)
    assert np.sum(gg.plan_depth(x, y, v) * gg.node_plan_areas()) == pytest.approx(v.sum(), rel=1e-13)
    one = gg.plan_depth([2.0], [0.5], [1.0]) * gg.node_plan_areas()
    assert one[0, 1] == pytest.approx(0.5 * 0.75) and one[0, 2] == pytest.approx(0.5 * 0.75)
    assert one[1, 1] == pytest.approx(0.5 * 0.25) and one[1, 2] == pytest.approx(0.5 * 0.25)
    assert np.count_nonzero(one) == 4
    assert gg.node_plan_areas().sum() == pytest.approx(6.0 * 2.5)


def test_local_wall_shear_follows_the_depth():
    """k = k_ref (h_ref / h)^n: the Bingham wall shear 3 eta |v| / h at the local depth; rows without a
    reference depth keep their coefficient."""
    pytest.importorskip("KratosMultiphysics")
    from dampm_kratos.kratos.processes.contact import local_wall_shear
    eta, h_ref = 150.0, 2.27
    k_ref = np.full(4, 3 * eta / h_ref)
    h = np.array([0.5, 2.27, 4.0, 1.0])
    dref = np.array([h_ref, h_ref, h_ref, 0.0])
    k = local_wall_shear(k_ref, np.ones(4), dref, h)
    assert np.allclose(k[:3], 3 * eta / h[:3]) and k[3] == k_ref[3]
    # Herschel-Bulkley: K ((2n+1) / (n h))^n at the local depth
    n, K = 0.5, 20.0
    kh = local_wall_shear(np.array([K * ((2 * n + 1) / (n * 2.0)) ** n]), np.array([n]), np.array([2.0]), np.array([0.3]))
    assert kh[0] == pytest.approx(K * ((2 * n + 1) / (n * 0.3)) ** n)


def test_contact_increment_applies_the_viscous_wall_shear_and_never_reverses():
    pytest.importorskip("KratosMultiphysics")
    from dampm_kratos.kratos.processes.contact import contact_increment
    n = np.array([[0.0, 0.0, 1.0]] * 3)
    m = np.array([10.0, 10.0, 10.0])
    v = np.array([[4.0, 0.0, -0.1], [4.0, 0.0, -0.1], [0.01, 0.0, -0.1]])     # all pressing on the ground
    p, f = m[:, None] * v, np.zeros((3, 3))
    zero, one = np.zeros(3), np.ones(3)
    area, dt = np.full(3, 0.5), 1e-3
    kv = np.array([0.0, 200.0, 2e6])
    dp, df = contact_increment(p, f, m, n, zero, np.full(3, np.inf), np.full(3, 50.0), area, 1000.0, 9.81, dt, 0.5,
                               k_visc=kv, n_visc=one)
    dv = df * dt / m[:, None]
    # normal: the inward component removed; tangential: (tau + k |v_t|) A dt / m
    assert np.allclose(dv[:, 2], 0.1)
    assert dv[0, 0] == pytest.approx(-50.0 * 0.5 * dt / 10.0)
    assert dv[1, 0] == pytest.approx(-(50.0 + 200.0 * 4.0) * 0.5 * dt / 10.0)
    assert dv[2, 0] == pytest.approx(-0.01)                    # capped at the tangential speed: stops, no reversal
    assert np.allclose(dp, 0.5 * dt * df)
    # without the viscous arrays: the old law, bit for bit
    dp0, df0 = contact_increment(p, f, m, n, zero, np.full(3, np.inf), np.full(3, 50.0), area, 1000.0, 9.81, dt, 0.5)
    assert np.array_equal(df0[0], df[0])


def test_a_wet_ground_resists_also_where_the_material_moves_away():
    """--ground-shear wet (the default): the drag, yield stress and viscous wall shear act at every ground
    node under material, also where its normal velocity points away this step (it flickers around zero
    under a flowing layer); Coulomb friction still needs the normal impulse; 'contact' keeps the old rule,
    and a node without material is never touched."""
    pytest.importorskip("KratosMultiphysics")
    from dampm_kratos.kratos.processes.contact import contact_increment
    n = np.array([[0.0, 0.0, 1.0]] * 3)
    m = np.array([10.0, 10.0, 0.0])
    v = np.array([[4.0, 0.0, 0.05], [4.0, 0.0, 0.05], [4.0, 0.0, 0.05]])     # all moving away from the ground
    p, f = m[:, None] * v, np.zeros((3, 3))
    one, area, dt = np.ones(3), np.full(3, 0.5), 1e-3
    mu = np.array([0.0, 0.5, 0.0])
    args = (p, f, m, n, mu, np.full(3, np.inf), np.full(3, 50.0), area, 1000.0, 9.81, dt, 0.5)
    _, df_c = contact_increment(*args, k_visc=np.full(3, 200.0), n_visc=one)
    _, df_w = contact_increment(*args, k_visc=np.full(3, 200.0), n_visc=one, wet=np.ones(3, bool))
    assert not np.any(df_c)                                           # contact: nothing while it separates
    dv = df_w * dt / np.where(m > 0, m, 1.0)[:, None]
    expect = -(50.0 + 200.0 * 4.0) * 0.5 * dt / 10.0
    assert dv[0, 0] == pytest.approx(expect) and dv[1, 0] == pytest.approx(expect)   # Coulomb adds nothing
    assert np.all(dv[:, 2] == 0.0) and not np.any(df_w[2])            # no normal change; a dry node untouched
