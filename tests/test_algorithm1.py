"""Algorithm 1 (depth-averaged particles from a DTM and a release zone): accuracy and conservation.

(a) Second-order convergence of the total volume against the exact integral, on the paper's Section 4.1
    thickness ``h = 1 + 2 exp(-((x-50)^2 + (y-50)^2)/150)`` evaluated exactly at the particles, over
    release polygons that are not aligned with the lattice; and the triangle quadrature behind
    ``ReleaseZone.exact_volume`` against the closed form on the full box.
(b) Every sampling conserves volume (area x thickness) on a constant-thickness polygon, gives about n
    particles, and a count that does not depend on the DTM resolution; jitter points lie in their cells.
(c) ``equal_mass``: equal masses, conserved total volume.
(d) HDF5 round trip, including fields stored as HDF5 fill values.

The inputs are written into ``tmp_path`` (GeoJSON polygons with a ``crs`` member naming EPSG:32632, the
CRS of the generated terrains); the terrains are generated from expressions.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dampm_kratos.config.cases import ParticlesCase
from dampm_kratos.io.release import build_release, integrate_polygon
from dampm_kratos.io.terrain import load_terrain
from dampm_kratos.particles.generate import generate_columns

GAUSS = "1 + 2*exp(-((x-50)**2 + (y-50)**2)/150)"
EPSG = 32632  # the CRS load_terrain gives a generated terrain


def gauss(x, y):
    return 1.0 + 2.0 * np.exp(-((x - 50.0) ** 2 + (y - 50.0) ** 2) / 150.0)


def gauss_laplacian(x, y):
    r2 = (x - 50.0) ** 2 + (y - 50.0) ** 2
    return 2.0 * np.exp(-r2 / 150.0) * (r2 / 150.0 ** 2 * 4.0 - 4.0 / 150.0)


# --- inputs ------------------------------------------------------------------------------------------

def circle(cx, cy, r, m=128, phase=0.1234):
    t = phase + np.linspace(0.0, 2.0 * np.pi, m, endpoint=False)
    return [(cx + r * math.cos(a), cy + r * math.sin(a)) for a in t]


def rotated_square(cx, cy, half, angle):
    c, s = math.cos(angle), math.sin(angle)
    return [(cx + c * u - s * v, cy + s * u + c * v) for u, v in ((-half, -half), (half, -half), (half, half),
                                                                   (-half, half))]


def write_geojson(path, rings, epsg=EPSG, properties=None):
    feats = []
    for k, ring in enumerate(rings):
        ring = [list(map(float, p)) for p in ring]
        ring.append(ring[0])
        feats.append({"type": "Feature", "properties": (properties or [{}] * len(rings))[k],
                      "geometry": {"type": "Polygon", "coordinates": [ring]}})
    doc = {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": f"EPSG:{epsg}"}},
           "features": feats}
    path.write_text(json.dumps(doc))
    return path


def make_case(release, particles, *, terrain_expr="0*x", cell=1.0, extent=(0, 0, 100, 100), **more):
    data = {"terrain": {"expression": terrain_expr, "extent": list(extent), "cell": cell},
            "release": dict(release), "particles": dict(particles), "outputs": {"formats": ["h5"]}}
    data.update(more)
    return ParticlesCase.from_dict(data)


def run(case):
    terrain = load_terrain(case.terrain, case.release)
    zone = build_release(terrain, case.release)
    parts, report = generate_columns(terrain, zone, case.particles, None)
    return terrain, zone, parts, report


def observed_order(spacings, errors):
    return float(np.polyfit(np.log(spacings), np.log(errors), 1)[0])


# --- (a) convergence -------------------------------------------------------------------------------------

SPACINGS = [2.0, 1.414, 1.0, 0.707, 0.5, 0.354]

POLYGONS = {
    "circle": circle(47.3, 52.1, 13.7),
    "rotated_square": rotated_square(51.1, 48.7, 15.0, 0.37),
    "off_centre_circle": circle(61.7, 43.2, 21.3, m=97),
}


@pytest.mark.parametrize("shape", sorted(POLYGONS))
def test_second_order_convergence_on_unaligned_polygon(tmp_path, shape):
    path = write_geojson(tmp_path / f"{shape}.geojson", [POLYGONS[shape]])
    errors, signed, lap = [], [], None
    for s in SPACINGS:
        case = make_case({"path": str(path), "expression": GAUSS}, {"spacing": s})
        assert case.release.interpolate is False  # evaluated exactly at the particles (the default)
        _, zone, parts, rep = run(case)
        assert rep["sampling"] == "lattice" and rep["boundary_particles"] > 0
        # the thickness is the exact formula at each particle, not an interpolation
        np.testing.assert_allclose(parts["thickness"], gauss(parts["position"][:, 0], parts["position"][:, 1]),
                                   rtol=1e-14)
        np.testing.assert_allclose(np.sum(parts["area"]), zone.polygon.area, rtol=1e-12)
        errors.append(rep["errors"]["volume_vs_exact"])
        signed.append((rep["exact_volume"] - rep["total_volume"]) / rep["exact_volume"])
        if lap is None:
            lap = integrate_polygon(gauss_laplacian, zone.polygon, h=0.5)
            vol = rep["exact_volume"]
    order = observed_order(SPACINGS, errors)
    assert order >= 1.8, f"observed order {order:.3f}, errors {errors}"
    assert order <= 2.6, f"observed order {order:.3f} is suspiciously high, errors {errors}"
    # the leading term is the midpoint rule's: (exact - sum) / V -> s^2/24 * int(Laplacian h) / V
    for s, e in zip(SPACINGS[-3:], signed[-3:]):
        assert e == pytest.approx(s * s / 24.0 * lap / vol, rel=0.1)


def test_exact_volume_quadrature_matches_closed_form_on_the_full_box():
    from scipy.special import erf
    case = make_case({"expression": GAUSS}, {"n": 100})
    terrain = load_terrain(case.terrain, case.release)
    zone = build_release(terrain, case.release)
    assert zone.polygon.bounds == pytest.approx((0.0, 0.0, 100.0, 100.0), abs=1e-12)
    closed = 10000.0 + 2.0 * 150.0 * math.pi * erf(50.0 / math.sqrt(150.0)) ** 2
    assert zone.exact_volume == pytest.approx(closed, rel=1e-10)
    # the same quadrature on an unaligned polygon against an independent (polar) closed form:
    # the disc centred on the bump, int = pi r^2 + 2 * 150 pi (1 - exp(-r^2/150))
    disc = __import__("shapely").Polygon(circle(50.0, 50.0, 20.0, m=4096))
    r_eff = math.sqrt(disc.area / math.pi)  # the 4096-gon's area-equivalent radius
    polar = math.pi * r_eff ** 2 + 300.0 * math.pi * (1.0 - math.exp(-r_eff ** 2 / 150.0))
    assert integrate_polygon(gauss, disc, h=0.5) == pytest.approx(polar, rel=1e-6)



def test_converged_quadrature_stops_early_for_a_smooth_integrand_and_refines_a_kinked_one():
    import shapely
    from dampm_kratos.io.release import integrate_polygon_converged
    box = shapely.box(0.0, 0.0, 100.0, 100.0)
    closed = 10000.0 + 2.0 * 150.0 * math.pi * math.erf(50.0 / math.sqrt(150.0)) ** 2
    calls = []

    def counted(x, y):
        calls.append(len(x))
        return gauss(x, y)
    smooth = integrate_polygon_converged(counted, box, h_min=0.5)
    assert smooth == pytest.approx(closed, rel=1e-13)
    finest = integrate_polygon(gauss, box, h=0.5)
    evaluated = sum(calls)
    calls.clear()
    integrate_polygon(counted, box, h=0.5)
    assert evaluated < 0.1 * sum(calls)          # stopped well before the finest level
    # a kink inside the cells never converges early: the finest level's value, as the fixed rule gives it

    def kinked(x, y):
        return 1.0 + np.abs(x - 50.3)
    assert integrate_polygon_converged(kinked, box, h_min=0.5) == integrate_polygon(kinked, box, h=0.5)
    assert finest == pytest.approx(closed, rel=1e-13)

# --- (b) samplings -------------------------------------------------------------------------------------

SAMPLINGS = ["lattice", "jitter", "halton", "sobol", "gradient"]
THICK = 2.5
N = 4000


@pytest.fixture(scope="module")
def release_polygon(tmp_path_factory):
    """An L-shaped, rotated release (unaligned, non-convex) as GeoJSON, thickness 2.5 m."""
    import shapely
    import shapely.affinity
    ell = shapely.Polygon([(20, 20), (70, 20), (70, 40), (42, 40), (42, 75), (20, 75)])
    ell = shapely.affinity.rotate(ell, 23.0, origin=(50, 50))
    path = tmp_path_factory.mktemp("rel") / "ell.geojson"
    write_geojson(path, [list(ell.exterior.coords)[:-1]], properties=[{"thickness": THICK}])
    return path, ell


# a terrain with steep flanks (slope > 35 deg where |x - 50| > 8.75 m), so that 'gradient' refines
STEEP = "0.04*(x-50)**2"


@pytest.mark.parametrize("sampling", SAMPLINGS)
def test_sampling_conserves_volume_and_gives_about_n(release_polygon, sampling):
    path, ell = release_polygon
    case = make_case({"path": str(path), "direction": "vertical"}, {"n": N, "sampling": sampling, "seed": 3},
                     terrain_expr=STEEP if sampling == "gradient" else "0*x")
    _, zone, parts, rep = run(case)
    n = len(parts)
    area_true = ell.area
    assert zone.polygon.area == pytest.approx(area_true, rel=1e-12)
    np.testing.assert_allclose(parts["thickness"], THICK, rtol=0, atol=1e-15)
    assert np.sum(parts["area"]) == pytest.approx(area_true, rel=1e-9)
    assert np.sum(parts["volume"]) == pytest.approx(area_true * THICK, rel=1e-9)
    assert rep["errors"]["volume_vs_exact"] < 1e-9
    assert np.sum(parts["mass"]) == pytest.approx(1000.0 * area_true * THICK, rel=1e-9)
    assert np.all(parts["area"] > 0)
    if sampling in ("halton", "sobol"):
        assert n == N
    elif sampling == "gradient":
        assert abs(n - N) <= 0.05 * N, n
        assert np.unique(parts["area"].round(12)).size >= 2, "expected refined cells on the steep terrain"
    else:
        assert abs(n - N) <= 0.01 * N, n
    # all particles in the release zone (boundary particles may sit on ∂Ψ)
    import shapely
    assert np.all(shapely.intersects_xy(zone.polygon.buffer(1e-9), parts["position"][:, 0], parts["position"][:, 1]))
    np.testing.assert_array_equal(parts["id"], np.arange(n))


def test_jitter_points_lie_inside_their_cells(release_polygon):
    import shapely
    path, ell = release_polygon
    case = make_case({"path": str(path)}, {"n": N, "sampling": "jitter", "seed": 11})
    _, zone, parts, rep = run(case)
    x, y = parts["position"][:, 0], parts["position"][:, 1]
    assert np.all(shapely.contains_xy(zone.polygon, x, y))
    # one point per lattice cell (stratified), the lattice anchored at the polygon's west / north bounds
    s = rep["spacing"]
    xmin, _, _, ymax = zone.polygon.bounds
    c = np.floor((x - xmin) / s).astype(np.int64)
    r = np.floor((ymax - y) / s).astype(np.int64)
    assert np.unique(r * 10**6 + c).size == len(parts)
    # and each point in its own cell ∩ Ψ: the area of the cell's share of Ψ is the particle's area
    cells = shapely.box(xmin + c * s, ymax - (r + 1) * s, xmin + (c + 1) * s, ymax - r * s)
    np.testing.assert_allclose(shapely.area(shapely.intersection(cells, zone.polygon)), parts["area"], rtol=1e-9)
    # the jitter really moved the points off the cell centres
    assert np.mean(np.hypot(x - (xmin + (c + 0.5) * s), y - (ymax - (r + 0.5) * s))) > 0.1 * s


@pytest.mark.parametrize("sampling", ["lattice", "jitter", "halton"])
def test_count_independent_of_dtm_resolution(release_polygon, sampling):
    path, _ = release_polygon
    counts, pos = {}, {}
    for cell in (1.0, 5.0):
        case = make_case({"path": str(path)}, {"n": N, "sampling": sampling}, cell=cell)
        terrain, _, parts, rep = run(case)
        assert terrain.dx == cell
        counts[cell], pos[cell] = len(parts), parts["position"]
    assert counts[1.0] == counts[5.0], counts
    np.testing.assert_array_equal(pos[1.0], pos[5.0])  # the very same particles
    # the same holds for a thickness interpolated from the nodal release grid
    c2 = {}
    for cell in (1.0, 5.0):
        case = make_case({"path": str(path), "expression": GAUSS, "interpolate": True}, {"n": N, "sampling": sampling},
                         cell=cell)
        c2[cell] = len(run(case)[2])
    assert c2[1.0] == c2[5.0] == counts[1.0]


def test_interpolated_gaussian_converges_to_the_input_data(release_polygon):
    """interpolate = true: bilinear from the 100x100 nodal image; volume close to the input data."""
    path, _ = release_polygon
    case = make_case({"path": str(path), "expression": GAUSS, "interpolate": True}, {"n": 20000})
    _, zone, parts, rep = run(case)
    assert zone.exact is None
    assert rep["errors"]["volume_vs_input"] < 5e-3
    assert rep["errors"]["volume_vs_exact"] < 5e-3


# --- (c) equal mass ----------------------------------------------------------------------------------------

def test_equal_mass_gives_equal_masses_and_conserves_volume(tmp_path):
    path = write_geojson(tmp_path / "c.geojson", [POLYGONS["circle"]])
    ref = run(make_case({"path": str(path), "expression": GAUSS}, {"n": 5000}))[3]
    _, _, parts, rep = run(make_case({"path": str(path), "expression": GAUSS},
                                     {"n": 5000, "mass": "equal_mass", "density": 2000.0}))
    m = parts["mass"]
    np.testing.assert_allclose(m, m.mean(), rtol=1e-12)
    np.testing.assert_allclose(parts["volume"], parts["volume"].mean(), rtol=1e-12)
    # the same total volume as the equal-area set it is derived from, and close to the exact integral
    assert rep["total_volume"] == pytest.approx(ref["total_volume"], rel=1e-12)
    assert rep["total_mass"] == pytest.approx(2000.0 * ref["total_volume"], rel=1e-12)
    assert rep["errors"]["volume_vs_exact"] < 1e-3
    np.testing.assert_allclose(parts["volume"], parts["thickness"] * parts["area"], rtol=1e-12)
    # areas are no longer the cells': thicker columns get smaller footprints
    assert np.corrcoef(parts["thickness"], parts["area"])[0, 1] < -0.9


# --- (d) HDF5 round trip ----------------------------------------------------------------------------------

@pytest.mark.parametrize("velocity", [[0.0, 0.0], [0.75, 0.75], [1.5, -0.25]])
def test_hdf5_round_trip_with_fill_value_fields(tmp_path, velocity):
    """A field whose elements are all equal is stored as an HDF5 fill value (no data blocks); a uniform
    velocity with unequal components is not (a fill value is one scalar per element) but round-trips too."""
    import h5py
    from dampm_kratos.io.particle_files import read_h5, write_h5
    path = write_geojson(tmp_path / "c.geojson", [POLYGONS["rotated_square"]])
    case = make_case({"path": str(path), "expression": GAUSS}, {"n": 3000, "velocity": velocity, "material_id": 4})
    terrain, zone, parts, rep = run(case)
    attrs = {"crs": terrain.crs, "config": case.resolved(), "config_hash": case.hash(), "report": rep,
             "density": case.particles.density}
    out = write_h5(tmp_path / "p.h5", parts, attrs, release=zone)
    back = read_h5(out, kind="columns")
    assert len(back) == len(parts)
    for name, a in parts.items():
        b = back[name]
        assert b.dtype == a.dtype and b.shape == a.shape, name
        np.testing.assert_array_equal(b, a, err_msg=name)
    np.testing.assert_array_equal(back["velocity"], np.tile(velocity, (len(parts), 1)))
    assert np.all(back["material"] == 4)
    assert back.attrs["config_hash"] == case.hash()
    assert back.attrs["crs"] == terrain.crs.to_wkt()
    assert back.attrs["crs_epsg"] == EPSG
    assert back.attrs["config"] == json.loads(json.dumps(case.resolved(), default=str))
    assert back.attrs["report"]["count"] == len(parts)
    assert back.attrs["kind"] == "columns" and back.attrs["format"] == "dampm-kratos"
    import shapely
    assert shapely.from_wkt(back.attrs["release_boundary_wkt"]).equals(zone.polygon)
    with h5py.File(out, "r") as h5:
        g = h5["particles"]
        # uniform fields are HDF5 fill values: no data written for them
        fills = ["material"] + (["velocity"] if velocity[0] == velocity[1] else [])
        for name in fills:
            assert g[name].id.get_storage_size() == 0, name
            assert g[name].fillvalue == parts[name].flat[0]
        # the other fields: their data in checksummed chunks (4 bytes of Fletcher-32 each)
        def stored(name):
            d = g[name]
            assert d.fletcher32 and d.chunks is not None, name
            return parts[name].nbytes + 4 * d.id.get_num_chunks()
        if velocity[0] != velocity[1]:
            assert g["velocity"].id.get_storage_size() == stored("velocity")
        assert g["position"].id.get_storage_size() == stored("position")
        assert g["thickness"].attrs["unit"] == "m"
    # read back a single field
    only = read_h5(out, fields=["thickness"])
    np.testing.assert_array_equal(only["thickness"], parts["thickness"])


# --- (d) conventions of the release thickness and the conservation check's reference ----------------------

def _slope_rectangle(tmp_path, theta_deg=22.0, along=100.0, across=110.0, props=None):
    """A rectangle of ``along`` x ``across`` metres measured on the plane z = -x tan θ (plan length
    along·cos θ), with a thickness attribute of 1 m (AvaFrame-style data)."""
    c = math.cos(math.radians(theta_deg))
    x0, y0 = 30.0, 20.0
    ring = [(x0, y0), (x0 + along * c, y0), (x0 + along * c, y0 + across), (x0, y0 + across)]
    path = tmp_path / "rel.geojson"
    write_geojson(path, [ring], properties=[props or {"thickness": 1.0}])
    return path


def test_attribute_thickness_is_slope_normal_by_default_and_checked_exactly(tmp_path):
    """The issue's example: a 100 m x 110 m (on the slope), 1 m slope-normal release on a 22° plane with
    2.42 m cells carries exactly 11 000 m³; the check compares it with the exact integral (the pixel sum
    is off by the cut pixels along the edges) and passes at the default tolerance."""
    from dampm_kratos.config.cases import CheckSection
    from dampm_kratos.particles.generate import enforce
    path = _slope_rectangle(tmp_path)
    tan = math.tan(math.radians(22.0))
    case = make_case({"path": str(path)}, {"n": 20000}, terrain_expr=f"-{tan!r}*x", cell=2.42,
                     extent=(0, 0, 160, 160))
    _, zone, parts, rep = run(case)
    assert zone.direction == "slope_normal" and rep["direction"] == "slope_normal"
    np.testing.assert_allclose(parts["thickness"], 1.0 / math.cos(math.radians(22.0)), rtol=1e-12)
    assert rep["exact_volume"] == pytest.approx(11000.0, rel=1e-9)
    assert float(parts["volume"].sum()) == pytest.approx(11000.0, rel=1e-9)
    assert rep["reference"] == "exact" and "d / cos" in rep["reference_method"]
    assert rep["errors"]["volume_vs_input"] > 0.005          # the pixel sum is what is off
    enforce(rep, CheckSection())                             # no ConservationError
    # the case may say vertical
    case = make_case({"path": str(path), "direction": "vertical"}, {"n": 20000}, terrain_expr=f"-{tan!r}*x",
                     cell=2.42, extent=(0, 0, 160, 160))
    _, zone, parts, rep = run(case)
    assert zone.direction == "vertical"
    np.testing.assert_allclose(parts["thickness"], 1.0, rtol=1e-12)
    assert rep["exact_volume"] == pytest.approx(11000.0 * math.cos(math.radians(22.0)), rel=1e-9)
    # a constant from the case is vertical under 'auto'
    case = make_case({"path": str(path), "thickness": 1.0}, {"n": 5000}, terrain_expr=f"-{tan!r}*x",
                     cell=2.42, extent=(0, 0, 160, 160))
    assert run(case)[1].direction == "vertical"


def test_conservation_message_names_its_reference(tmp_path):
    """Failing checks say which reference they used: the exact integral for polygons, the pixel sum for
    raster releases."""
    from dampm_kratos.config.cases import CheckSection
    from dampm_kratos.errors import ConservationError
    from dampm_kratos.particles.generate import enforce
    path = _slope_rectangle(tmp_path)
    case = make_case({"path": str(path)}, {"n": 300}, terrain_expr="-0.4*x", cell=2.42, extent=(0, 0, 160, 160))
    rep = run(case)[3]
    rep = dict(rep, errors=dict(rep["errors"], volume_vs_exact=0.05))
    with pytest.raises(ConservationError, match="exact integral"):
        enforce(rep, CheckSection())
    rep = dict(rep, reference="input", reference_method="pixel sum", errors=dict(rep["errors"], volume_vs_input=0.05))
    with pytest.raises(ConservationError, match="input data .pixel sum"):
        enforce(rep, CheckSection())


def test_several_polygons_slope_normal_exact(tmp_path):
    """Two polygons of different attribute thickness on a plane: piecewise thickness at the particles,
    exact volume Σ d_k A_k / cos θ."""
    c = math.cos(math.atan(0.5))
    path = tmp_path / "two.geojson"
    write_geojson(path, [[(10, 10), (40, 10), (40, 40), (10, 40)], [(50, 10), (80, 10), (80, 40), (50, 40)]],
                  properties=[{"thickness": 1.0}, {"thickness": 2.0}])
    case = make_case({"path": str(path)}, {"n": 8000}, terrain_expr="-0.5*x", cell=2.0)
    _, zone, parts, rep = run(case)
    assert rep["exact_volume"] == pytest.approx(900 * 3.0 / c, rel=1e-9)
    left = parts["position"][:, 0] < 45
    np.testing.assert_allclose(parts["thickness"][left], 1.0 / c, rtol=1e-12)
    np.testing.assert_allclose(parts["thickness"][~left], 2.0 / c, rtol=1e-12)
    assert rep["errors"]["volume_vs_exact"] < 1e-9
