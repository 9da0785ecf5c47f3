"""Peak rasters in the conventions of AvaFrame's users: vertical thickness and slope-normal flow thickness
(pft), flow speed along the surface (pfv), pressure in kPa (ppr), units in the GeoTIFF band metadata and
the PNG labels taken from the same table (dampm/peaks.py)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import rasterio

from dampm_kratos.checkpoint import list_checkpoints, read_checkpoint
from dampm_kratos.cli import main
from dampm_kratos.io.terrain import read_terrain


def _case(root):
    ring = [[10, 10], [30, 10], [30, 30], [10, 30], [10, 10]]
    (root / "release.geojson").write_text(json.dumps({
        "type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "EPSG:32632"}},
        "features": [{"type": "Feature", "properties": {"thickness": 1.5},
                      "geometry": {"type": "Polygon", "coordinates": [ring]}}]}))
    path = root / "case.toml"
    path.write_text("""
[terrain]
expression = "10*log(1 + exp((60 - x)/20))"
extent = [0, 0, 120, 40]
cell = 2.0
crs = "EPSG:32632"
[release]
path = "release.geojson"
[particles]
n = 600
density = 300
[time]
end = 3.0
[rheology]
model = "coulomb"
mu = 0.3
[outputs]
png = true
""")
    return path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("peaks")
    case = _case(root)
    out = root / "run"
    assert main(["run", str(case), "--out", str(out), "-q"]) == 0
    return out


def _read(path):
    with rasterio.open(path) as src:
        return src.read(1)[::-1], src.units[0], src.descriptions[0], src.tags(1)


def test_peak_rasters_units_and_conventions(run_dir):
    _, _, peaks, _ = read_checkpoint(list_checkpoints(run_dir)[-1])
    terrain = read_terrain(run_dir / "terrain.tif")
    cos_t = 1.0 / np.sqrt(1.0 + terrain.dzdx ** 2 + terrain.dzdy ** 2)
    want = {"peak_thickness": ("m", peaks["thickness"]),
            "peak_flow_thickness": ("m", peaks["thickness"] * cos_t),
            "peak_speed": ("m/s", peaks["speed"]),
            "peak_pressure": ("kPa", peaks["pressure"] / 1e3),
            "arrival_time": ("s", np.where(np.isfinite(peaks["arrival"]), peaks["arrival"], -1.0))}
    for name, (unit, values) in want.items():
        data, units, desc, tags = _read(run_dir / f"{name}.tif")
        assert units == unit and tags["units"] == unit, (name, units)
        assert f"[{unit}]" in desc, desc
        np.testing.assert_allclose(data, values, rtol=1e-12, atol=0)
        assert (run_dir / f"{name}.png").exists()
    # the slope-normal flow thickness is thinner than the vertical one where the terrain slopes
    pft = _read(run_dir / "peak_flow_thickness.tif")[0]
    pt = _read(run_dir / "peak_thickness.tif")[0]
    wet = pt > 0.05
    assert np.all(pft[wet] <= pt[wet]) and np.any(pft[wet] < 0.95 * pt[wet])
    # pressure = rho V^2 of the peak speed (density 300 kg/m3), in kPa
    ppr, pfv = _read(run_dir / "peak_pressure.tif")[0], _read(run_dir / "peak_speed.tif")[0]
    np.testing.assert_allclose(ppr[wet], 300.0 * pfv[wet] ** 2 / 1e3, rtol=1e-9)
    assert pfv.max() > 1.0


def test_peak_maps_drawn_beside_the_geotiffs_and_their_error_reaches_the_caller(
        tmp_path, monkeypatch, run_dir, capsys):
    """write_peaks draws the PNG maps in a worker thread while the GeoTIFFs are written: both sets are there
    after a run (above), and a failure of the maps is the run's failure (raised from the thread into the
    caller: a disk-full error is exit code 4 with its message, no traceback), not lost; the GeoTIFFs are
    written all the same."""
    assert sorted(p.name for p in run_dir.glob("peak_*.png")) == sorted(
        p.with_suffix(".png").name for p in run_dir.glob("peak_*.tif"))
    import dampm_kratos.plots as plots

    def broken(*a, **k):
        raise OSError(28, "No space left on device (test)")
    monkeypatch.setattr(plots, "peak_maps", broken)
    out = tmp_path / "run"
    assert main(["run", str(_case(tmp_path)), "--out", str(out), "-q"]) == 4     # EXIT_OUTPUT, no traceback
    err = capsys.readouterr().err
    assert "No space left on device" in err and "Traceback" not in err
    assert len(list(out.glob("peak_*.tif"))) == len(list(run_dir.glob("peak_*.tif")))
    assert not list(out.glob("peak_*.png"))
