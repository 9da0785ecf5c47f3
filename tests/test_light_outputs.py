"""The outputs written without a plotting library or a mesh library: the particles' preview PNG (numpy only)
and the raw VTU of snapshots and particle files, read back by this package and by matplotlib."""
from __future__ import annotations

import numpy as np
import pytest

from dampm_kratos.io.png import encode_png, particles_preview, viridis
from dampm_kratos.io.particle_files import read_vtu_points, write_vtu_points


def test_colour_tables_are_matplotlibs():
    """io/colormaps.py is generated from matplotlib's tables (python -m dampm_kratos.io.colormaps)."""
    import matplotlib
    from dampm_kratos.io.colormaps import _HEX, lut
    t = np.linspace(0, 1, 256)
    for name in _HEX:
        want = (matplotlib.colormaps[name](t)[:, :3] * 255 + 0.5).astype(np.uint8)
        np.testing.assert_array_equal(lut(name), want, err_msg=name)
    assert np.abs(viridis(t) - matplotlib.colormaps["viridis"](t)[:, :3]).max() <= 0.5 / 255 + 1e-12


def test_png_decodes_to_its_pixels(tmp_path):
    import matplotlib.image
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    path = tmp_path / "a.png"
    path.write_bytes(encode_png(rgb, {"Software": "dampm-kratos test"}))
    back = (matplotlib.image.imread(path)[:, :, :3] * 255 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(back, rgb)


def test_preview_colours_the_particles_by_their_mean(tmp_path):
    from dampm_kratos.io.terrain import Terrain
    t = Terrain.from_function(lambda x, y: 0 * x, nx=11, ny=11, dx=1.0, dy=1.0, x0=0.0, y0=0.0, crs="EPSG:32632")
    pos = np.array([[2.5, 2.5], [2.5, 2.5], [8.5, 8.5]])           # pixel centres
    img, (lo, hi) = particles_preview(t, pos, np.array([1.0, 3.0, 5.0]), extent=(0, 0, 10, 10), size=10)
    assert (lo, hi) == (1.0, 5.0) and img.shape[:2] == (10, 10 + 110)
    # pixel (x 2, y 2) holds the mean 2 m: a quarter of the range; (8, 8) the top of it
    np.testing.assert_allclose(img[7, 2] / 255, viridis(0.25), atol=1 / 255)
    np.testing.assert_allclose(img[1, 8] / 255, viridis(1.0), atol=1 / 255)
    assert np.all(img[5, 5] == img[5, 5, 0])          # no particle: the grey background


@pytest.mark.parametrize("n", [0, 1, 1000])
def test_raw_vtu_round_trip(tmp_path, n):
    rng = np.random.default_rng(n)
    pts = rng.random((n, 3))
    data = {"mass": rng.random(n), "id": np.arange(n, dtype=np.int64), "velocity": rng.random((n, 3)),
            "footprint": rng.random((n, 4)).astype(np.float32), "material": np.zeros(n, np.int32)}
    write_vtu_points(tmp_path / "p.vtu", pts, data)
    got, back = read_vtu_points(tmp_path / "p.vtu")
    np.testing.assert_array_equal(got, pts)
    assert set(back) == set(data)
    for k, a in data.items():
        np.testing.assert_array_equal(back[k].reshape(a.shape), a)
        assert back[k].dtype == a.dtype
    from dampm_kratos.io.provenance import toolkit_file
    assert toolkit_file(tmp_path / "p.vtu")


def _bump_case():
    from dampm_kratos.config.cases import ParticlesCase
    return ParticlesCase.from_dict({"terrain": {"expression": "0*x", "extent": [0, 0, 20, 20], "cell": 1.0},
                                    "release": {"expression": "1 + 0*x"}, "particles": {"n": 400},
                                    "outputs": {"formats": ["h5", "png"]}})


def test_particles_preview_drawn_beside_the_hdf5_write_is_the_same_png(tmp_path):
    from dampm_kratos.io.png import write_png_bytes
    from dampm_kratos.pipeline import run_particles
    from dampm_kratos.plots import particles_figure
    case = _bump_case()
    parts, report = run_particles(case, output=tmp_path / "p.h5", progress=lambda m: None)
    assert [p.rsplit("/", 1)[-1] for p in report["written"]] == ["p.h5", "p.png"]
    from dampm_kratos.io.release import build_release
    from dampm_kratos.io.terrain import load_terrain
    terrain = load_terrain(case.terrain, case.release)
    zone = build_release(terrain, case.release)
    particles_figure(tmp_path / "q.png", terrain, parts, zone.polygon, title=zone.source)
    assert (tmp_path / "p.png").read_bytes() == (tmp_path / "q.png").read_bytes()
    assert write_png_bytes(tmp_path / "r.png", b"x") == tmp_path / "r.png"


def test_particles_errors_of_the_preview_and_of_the_write_reach_the_caller(tmp_path, monkeypatch):
    import dampm_kratos.pipeline as pl
    import dampm_kratos.plots as plots
    case = _bump_case()

    def broken_preview(*a, **k):
        raise RuntimeError("preview failed")
    monkeypatch.setattr(plots, "particles_figure_bytes", broken_preview)
    with pytest.raises(RuntimeError, match="preview failed"):
        pl.run_particles(case, output=tmp_path / "a.h5", progress=lambda m: None)
    assert (tmp_path / "a.h5").exists() and not (tmp_path / "a.png").exists()   # the HDF5 file stands
    monkeypatch.undo()

    def broken_write(*a, **k):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(pl, "write_h5", broken_write)
    with pytest.raises(OSError, match="No space"):
        pl.run_particles(case, output=tmp_path / "b.h5", progress=lambda m: None)
    assert not (tmp_path / "b.png").exists()          # no preview of a file that was not written


@pytest.mark.parametrize("opts", [{}, {"BIGTIFF": "YES"}, {"BIGTIFF": "YES", "TILED": "YES"}, {"ENDIANNESS": "BIG"}])
@pytest.mark.parametrize("software", [None, "x", "some other software 1.2", "dampm-kratos 0.1.0"])
def test_tiff_software_tag_read_without_gdal_is_what_gdal_reads(tmp_path, opts, software):
    """The output guard reads a GeoTIFF's Software tag with a few bytes of struct (io.provenance._tiff_software):
    classic and BigTIFF, tiled, either byte order, tag absent, short (inline) and long values — each as GDAL
    reads it, so toolkit_file decides as before."""
    import rasterio

    from dampm_kratos.io.provenance import FORMAT, _tiff_software, toolkit_file
    p = tmp_path / "f.tif"
    with rasterio.open(p, "w", driver="GTiff", width=5, height=4, count=1, dtype="float32", crs="EPSG:32632",
                       transform=rasterio.Affine(1.0, 0.0, 0.0, 0.0, -1.0, 4.0), **opts) as dst:
        dst.write(np.zeros((1, 4, 5), "float32"))
        if software:
            dst.update_tags(TIFFTAG_SOFTWARE=software)
    with rasterio.open(p) as src:
        ref = src.tags().get("TIFFTAG_SOFTWARE", "")
    assert _tiff_software(p) == ref == (software or "")
    assert toolkit_file(p) == ref.startswith(FORMAT)
    (tmp_path / "g.tif").write_bytes(b"not a tiff at all")
    assert _tiff_software(tmp_path / "g.tif") is None and not toolkit_file(tmp_path / "g.tif")
