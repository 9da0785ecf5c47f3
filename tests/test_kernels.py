"""The compiled (numba) kernels agree with their numpy references to round-off, on random inputs.

Covers :func:`dampm_kratos.kernels.interp.bilinear` (points inside and outside the node hull, cells
with dx != dy, strided coordinate views),
:func:`~dampm_kratos.kernels.columns.lattice_columns` (fused positions / areas / bilinear heights) and
:func:`~dampm_kratos.kernels.columns.column_state`.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dampm_kratos.kernels import columns as kc
from dampm_kratos.kernels import interp as ki

ROOT = Path(__file__).resolve().parents[1]

import numba  # noqa: E402,F401  (loaded: the dispatchers take the compiled kernels, kernels.interp.use_compiled)

SEEDS = [0, 1, 2, 3]
RTOL = 1e-12


@pytest.fixture(autouse=True)
def _compiled_at_every_size(monkeypatch):
    """The dispatchers take the compiled kernels here at every size (small sets take the numpy paths,
    kernels.columns.COMPILED_MIN): these tests compare the compiled kernels with the references."""
    monkeypatch.setattr(kc, "COMPILED_MIN", 0)


def _grid(rng, ny=None, nx=None):
    """A random nodal field on a grid with rectangular cells and an arbitrary origin."""
    ny = ny or int(rng.integers(2, 40))
    nx = nx or int(rng.integers(2, 40))
    field = rng.normal(size=(ny, nx)) * rng.uniform(0.1, 10.0)
    x0, y0 = rng.uniform(-1e3, 1e3, 2)
    dx, dy = rng.uniform(0.05, 12.0), rng.uniform(0.05, 12.0)
    while abs(dx - dy) < 0.1 * max(dx, dy):  # really rectangular cells
        dy = rng.uniform(0.05, 12.0)
    return field, x0, y0, dx, dy


def _points(rng, field, x0, y0, dx, dy, n=5000, margin=0.5):
    """Points over the node hull grown by ``margin`` of its size on each side, plus nodes and hull edges."""
    ny, nx = field.shape
    wx, wy = (nx - 1) * dx, (ny - 1) * dy
    x = rng.uniform(x0 - margin * wx - dx, x0 + (1 + margin) * wx + dx, n)
    y = rng.uniform(y0 - margin * wy - dy, y0 + (1 + margin) * wy + dy, n)
    # exact nodes (including the last row / column, where the cell index is clamped to n - 2)
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny))
    x = np.concatenate([x, x0 + ii.ravel() * dx, [x0 + wx, x0, x0 + wx, x0 - 3 * dx]])
    y = np.concatenate([y, y0 + jj.ravel() * dy, [y0 + wy, y0 + wy, y0, y0 + (ny + 5) * dy]])
    return x, y


def _close(a, b, scale):
    np.testing.assert_allclose(a, b, rtol=RTOL, atol=RTOL * scale)


# --- bilinear --------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", SEEDS)
def test_bilinear_matches_reference_inside_and_outside_the_hull(seed):
    rng = np.random.default_rng(seed)
    field, x0, y0, dx, dy = _grid(rng)
    x, y = _points(rng, field, x0, y0, dx, dy)
    ref = ki.bilinear_reference(field, x, y, x0=x0, y0=y0, dx=dx, dy=dy)
    got = ki.bilinear(field, x, y, x0=x0, y0=y0, dx=dx, dy=dy)
    scale = np.abs(field).max()
    _close(got, ref, scale)
    # a sizeable share of the points is outside the hull, where the clamp (constant extrapolation) acts
    ny, nx = field.shape
    outside = (x < x0) | (x > x0 + (nx - 1) * dx) | (y < y0) | (y > y0 + (ny - 1) * dy)
    assert outside.mean() > 0.3
    # outside the hull the value is that of the nearest hull point
    xc = np.clip(x[outside], x0, x0 + (nx - 1) * dx)
    yc = np.clip(y[outside], y0, y0 + (ny - 1) * dy)
    _close(got[outside], ki.bilinear_reference(field, xc, yc, x0=x0, y0=y0, dx=dx, dy=dy), scale)


@pytest.mark.parametrize("seed", SEEDS)
def test_bilinear_with_out_buffer_and_strided_views(seed):
    rng = np.random.default_rng(100 + seed)
    field, x0, y0, dx, dy = _grid(rng)
    x, y = _points(rng, field, x0, y0, dx, dy, n=3000)
    pos = np.column_stack([x, y])                      # pos[:, 0] is a strided view
    out = np.full(len(x), np.nan)
    res = ki.bilinear(field, pos[:, 0], pos[:, 1], x0=x0, y0=y0, dx=dx, dy=dy, out=out)
    assert res is out
    ref = np.empty(len(x))
    ki.bilinear_reference(field, pos[:, 0], pos[:, 1], x0=x0, y0=y0, dx=dx, dy=dy, out=ref)
    _close(out, ref, np.abs(field).max())
    # a Fortran-ordered (non-contiguous) field gives the same values
    _close(ki.bilinear(np.asfortranarray(field), x, y, x0=x0, y0=y0, dx=dx, dy=dy), ref, np.abs(field).max())


@pytest.mark.parametrize("seed", SEEDS)
def test_bilinear_is_exact_on_nodes_and_for_bilinear_functions(seed):
    rng = np.random.default_rng(200 + seed)
    field, x0, y0, dx, dy = _grid(rng)
    ny, nx = field.shape
    X, Y = np.meshgrid(x0 + dx * np.arange(nx), y0 + dy * np.arange(ny))
    # at the nodes: the nodal values
    _close(ki.bilinear(field, X.ravel(), Y.ravel(), x0=x0, y0=y0, dx=dx, dy=dy), field.ravel(), np.abs(field).max())
    # a + b x + c y + d x y is reproduced everywhere inside the hull
    a, b, c, d = rng.normal(size=4)
    f = lambda x, y: a + b * (x - x0) + c * (y - y0) + d * (x - x0) * (y - y0)  # noqa: E731
    x = rng.uniform(x0, x0 + (nx - 1) * dx, 2000)
    y = rng.uniform(y0, y0 + (ny - 1) * dy, 2000)
    ref = f(x, y)
    got = ki.bilinear(f(X, Y), x, y, x0=x0, y0=y0, dx=dx, dy=dy)
    _close(got, ref, np.abs(f(X, Y)).max())


def test_bilinear_minimal_grid_and_empty_input():
    field = np.array([[1.0, 2.0], [3.0, 5.0]])
    x = np.array([-1.0, 0.0, 0.5, 1.0, 2.0])
    y = np.array([0.5, 0.0, 0.5, 1.0, -3.0])
    ref = ki.bilinear_reference(field, x, y, x0=0.0, y0=0.0, dx=1.0, dy=1.0)
    np.testing.assert_allclose(ki.bilinear(field, x, y, x0=0.0, y0=0.0, dx=1.0, dy=1.0), ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ref, [2.0, 1.0, 2.75, 5.0, 2.0], rtol=0, atol=1e-15)
    assert ki.bilinear(field, np.empty(0), np.empty(0), x0=0.0, y0=0.0, dx=1.0, dy=1.0).shape == (0,)


# --- lattice ----------------------------------------------------------------------------------------

def _mask(rng, rows, cols, p):
    m = (rng.random((rows, cols)) < p).astype(np.uint8)
    m[0, 0] = 1
    return m


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("interpolate", [True, False])
def test_lattice_columns_match_reference(seed, interpolate):
    rng = np.random.default_rng(400 + seed)
    field, gx0, gy0, gdx, gdy = _grid(rng)
    ny, nx = field.shape
    # a lattice that overhangs the release grid's node hull on every side (clamped interpolation there)
    wx, wy = (nx - 1) * gdx, (ny - 1) * gdy
    s = rng.uniform(0.02, 0.3) * min(wx, wy) + 1e-3
    xmin, ymax = gx0 - 0.3 * wx, gy0 + 1.3 * wy
    cols, rows = int(1.6 * wx / s) + 1, int(1.6 * wy / s) + 1
    mask = _mask(rng, rows, cols, rng.uniform(0.2, 1.0))
    n = int(mask.sum())
    out = {}
    for name, fn in (("numba", kc.lattice_columns), ("ref", kc.lattice_columns_reference)):
        pos, area, height = np.full((n, 2), np.nan), np.full(n, np.nan), np.full(n, -7.0)
        fn(mask, xmin, ymax, s, field, gx0, gy0, gdx, gdy, interpolate, pos, area, height)
        out[name] = pos, area, height
    (pg, ag, hg), (pr, ar, hr) = out["numba"], out["ref"]
    _close(pg, pr, abs(xmin) + abs(ymax) + s * (rows + cols))
    np.testing.assert_allclose(ag, ar, rtol=RTOL)
    np.testing.assert_allclose(ag, s * s, rtol=RTOL)
    if interpolate:
        _close(hg, hr, np.abs(field).max())
        # the fused pass equals the stand-alone bilinear kernel at the same positions
        _close(hg, ki.bilinear(field, pg[:, 0], pg[:, 1], x0=gx0, y0=gy0, dx=gdx, dy=gdy), np.abs(field).max())
    else:
        assert np.all(hg == -7.0) and np.all(hr == -7.0)  # untouched


def test_lattice_columns_accept_a_non_contiguous_mask_and_field():
    rng = np.random.default_rng(7)
    field, gx0, gy0, gdx, gdy = _grid(rng, 9, 13)
    big = _mask(rng, 30, 40, 0.6)
    mask = big[::2, ::3]                          # strided view
    n = int(mask.sum())
    a = [np.empty((n, 2)), np.empty(n), np.empty(n)]
    b = [np.empty((n, 2)), np.empty(n), np.empty(n)]
    kc.lattice_columns(mask, gx0, gy0 + 9 * gdy, 0.7 * gdx, np.asfortranarray(field), gx0, gy0, gdx, gdy, True, *a)
    kc.lattice_columns_reference(mask, gx0, gy0 + 9 * gdy, 0.7 * gdx, field, gx0, gy0, gdx, gdy, True, *b)
    for u, v in zip(a, b):
        _close(u, v, 1e3)


# --- column state -------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", SEEDS)
def test_column_state_matches_reference(seed):
    rng = np.random.default_rng(500 + seed)
    n = int(rng.integers(1, 150000))
    height = rng.uniform(0.0, 30.0, n)
    area = rng.uniform(0.01, 25.0, n)
    density, k_earth, g = rng.uniform(500, 3000), rng.uniform(0.3, 2.0), rng.uniform(9.7, 9.9)
    id0, mat_id = int(rng.integers(0, 10**9)), int(rng.integers(0, 100))
    res = {}
    for name, fn in (("numba", kc.column_state), ("ref", kc.column_state_reference), ("numpy", kc.column_state_numpy)):
        mass, volume, stress = np.full(n, np.nan), np.full(n, np.nan), np.full((n, 3), np.nan)
        ids, material = np.full(n, -1, np.int64), np.full(n, -1, np.int32)
        fn(height, area, density, k_earth, g, mass, volume, stress, ids, id0, material, mat_id)
        res[name] = mass, volume, stress, ids, material
    # the blocked numpy path of a process without numba (dampm particles) is the compiled kernel, exactly
    for u, v in zip(res["numpy"], res["numba"]):
        np.testing.assert_array_equal(u, v)
    (mg, vg, sg, ig, tg), (mr, vr, sr, ir, tr) = res["numba"], res["ref"]
    np.testing.assert_allclose(vg, vr, rtol=RTOL, atol=0)
    np.testing.assert_allclose(mg, mr, rtol=RTOL, atol=0)
    np.testing.assert_allclose(sg, sr, rtol=RTOL, atol=0)
    np.testing.assert_array_equal(ig, ir)
    np.testing.assert_array_equal(ig, id0 + np.arange(n))
    np.testing.assert_array_equal(tg, tr)
    assert np.all(tg == mat_id)
    # the physics the references specify: V = h A, m = rho V, sxx = syy = -K rho g h^2 / 2, sxy = 0
    np.testing.assert_allclose(vg, height * area, rtol=RTOL)
    np.testing.assert_allclose(mg, density * height * area, rtol=RTOL)
    np.testing.assert_allclose(sg[:, 0], -0.5 * k_earth * density * g * height ** 2, rtol=RTOL)
    assert np.array_equal(sg[:, 0], sg[:, 1]) and np.all(sg[:, 2] == 0.0)


@pytest.mark.parametrize("seed", SEEDS)
def test_lattice_numpy_path_is_the_compiled_kernel_bit_for_bit(seed):
    """A process without numba (dampm particles) fills the lattice with numpy: the same numbers, exactly."""
    from dampm_kratos.kernels.columns_compiled import _lattice_columns
    rng = np.random.default_rng(900 + seed)
    field, gx0, gy0, gdx, gdy = _grid(rng)
    ny, nx = field.shape
    wx, wy = (nx - 1) * gdx, (ny - 1) * gdy
    s = rng.uniform(0.02, 0.3) * min(wx, wy) + 1e-3
    xmin, ymax = gx0 - 0.3 * wx, gy0 + 1.3 * wy
    cols, rows = int(1.6 * wx / s) + 1, int(1.6 * wy / s) + 1
    mask = _mask(rng, rows, cols, rng.uniform(0.2, 1.0))
    n = int(mask.sum())
    a = [np.full((n, 2), np.nan), np.full(n, np.nan), np.full(n, -7.0)]
    b = [np.full((n, 2), np.nan), np.full(n, np.nan), np.full(n, -7.0)]
    _lattice_columns(np.ascontiguousarray(mask), float(xmin), float(ymax), float(s), field, float(gx0), float(gy0),
                     float(gdx), float(gdy), True, *a)
    kc.lattice_columns_numpy(mask, xmin, ymax, s, field, gx0, gy0, gdx, gdy, True, *b, block_rows=7)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


# --- raster filters (kernels/filters.py): scipy.ndimage's results without its import -------------------------
@pytest.mark.parametrize("shape,sigma", [((91, 47), (2.0, 2.0)), ((50, 7), (3.3, 0.4)), ((5, 40), (10.0, 1.5)),
                                         ((30, 30), (0.0, 2.0)), ((12, 9), (0.2, 0.1))])
def test_gaussian_smooth_is_scipys_gaussian_filter_bit_for_bit(shape, sigma):
    from scipy.ndimage import gaussian_filter

    from dampm_kratos.kernels.filters import gaussian_smooth
    a = np.random.default_rng(sum(shape)).normal(size=shape) * 100.0
    ref = gaussian_filter(a, sigma, mode="reflect", truncate=3.0)
    got = gaussian_smooth(a, sigma, truncate=3.0)
    assert got.shape == a.shape and got.dtype == np.float64
    np.testing.assert_array_equal(got, ref)
    assert np.isclose(got.sum(), a.sum(), rtol=0.2) or sigma == (10.0, 1.5)   # a smoothing, not a rescale


def _masks():
    rng = np.random.default_rng(7)
    out = []
    for shape, samp, frac in [((60, 80), (2.0, 3.0), 0.9), ((60, 80), (1.0, 1.0), 0.02),
                              ((80, 50), (5.0, 5.0), 0.995), ((7, 3), (1.0, 1.0), 0.5), ((1, 9), (1.0, 1.0), 0.5),
                              ((9, 1), (1.0, 2.0), 0.7), ((40, 40), (1.0, 1.0), 0.0)]:
        v = rng.random(shape) > frac
        v.flat[rng.integers(v.size)] = True
        out.append((v, samp))
    v = np.zeros((120, 70), bool)        # a DTM's valid core with a hole and a nodata border, as in avaAlr
    v[10:100, 8:60] = True
    v[40:60, 20:35] = False
    out += [(v, (5.0, 5.0)), (v.T.copy(), (5.0, 2.0))]
    return out


@pytest.mark.parametrize("k", range(9))
def test_nearest_valid_index_is_exactly_nearest(k):
    from scipy.ndimage import distance_transform_edt

    from dampm_kratos.kernels.filters import nearest_valid_index
    v, samp = _masks()[k]
    rows, cols = nearest_valid_index(v, samp)
    assert rows.shape == v.shape and cols.shape == v.shape
    assert v[rows, cols].all()                                   # every node points at a valid node
    J, I = np.indices(v.shape)
    assert (rows[v] == J[v]).all() and (cols[v] == I[v]).all()   # a valid node is its own nearest
    d = np.hypot((J - rows) * samp[0], (I - cols) * samp[1])
    np.testing.assert_array_equal(d, distance_transform_edt(~v, sampling=samp))   # and no other node is nearer
    # brute force on the small ones: the distance is the minimum over all valid nodes
    if v.size <= 5000:
        vj, vi = np.nonzero(v)
        brute = np.sqrt(((J[..., None] - vj) * samp[0]) ** 2 + ((I[..., None] - vi) * samp[1]) ** 2).min(-1)
        np.testing.assert_array_equal(d, brute)


@pytest.mark.parametrize("k", range(9))
def test_compiled_nearest_valid_index_is_the_numpy_one_exactly(k, monkeypatch):
    """filters_compiled.py: the same rows and columns as the numpy sweeps, ties included (the nodata fill
    and the release's extension must not move with the process's kernels)."""
    from dampm_kratos.kernels import filters, filters_compiled
    v, samp = _masks()[k]
    monkeypatch.setattr(filters, "_compiled", lambda: filters_compiled)
    fast = filters.nearest_valid_index(v, samp)
    monkeypatch.setattr(filters, "_compiled", lambda: None)
    slow = filters.nearest_valid_index(v, samp)
    for a, b in zip(fast, slow):
        assert a.dtype == b.dtype == np.int64 and a.flags.c_contiguous
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("shape,sigma", [((91, 47), (2.0, 2.0)), ((50, 7), (3.3, 0.4)), ((5, 40), (10.0, 1.5)),
                                         ((30, 30), (0.0, 2.0)), ((3, 2), (5.0, 7.0))])
def test_compiled_gaussian_smooth_is_the_numpy_one_bit_for_bit(shape, sigma, monkeypatch):
    """Kernels wider than the grid too (the reflection repeats, as numpy.pad's 'symmetric' does)."""
    from dampm_kratos.kernels import filters, filters_compiled
    a = np.random.default_rng(sum(shape) + 1).normal(size=shape) * 100.0
    monkeypatch.setattr(filters, "_compiled", lambda: filters_compiled)
    fast = filters.gaussian_smooth(a, sigma)
    monkeypatch.setattr(filters, "_compiled", lambda: None)
    np.testing.assert_array_equal(fast, filters.gaussian_smooth(a, sigma))


def test_the_filters_are_compiled_only_where_the_process_runs_compiled_kernels():
    """``dampm particles`` (no numba, no ahead-of-time kernels loaded) keeps the numpy paths."""
    code = ("import sys; from dampm_kratos.kernels import filters; import numpy as np; "
            "assert filters._compiled() is None; filters.nearest_valid_index(np.eye(4, dtype=bool)); "
            "assert 'numba' not in sys.modules; from dampm_kratos.kernels import mpm; "
            "assert filters._compiled() is not None; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_nearest_valid_index_refuses_an_empty_grid():
    from dampm_kratos.kernels.filters import nearest_valid_index
    with pytest.raises(ValueError, match="no valid node"):
        nearest_valid_index(np.zeros((3, 4), bool))


def test_numba_is_loaded_without_importing_scipy_linalg():
    """kernels/jit.py: numba's BLAS probe (scipy.linalg, 0.13-0.26 s) is not run; scipy.linalg imports normally
    afterwards, and a compiled np.dot still works (numba's own check finds the BLAS when it types one)."""
    import subprocess
    import sys
    code = ("import sys\nfrom dampm_kratos.kernels.interp import bilinear\nimport dampm_kratos.kernels.mpm_compiled\n"
            "import numpy as np\nbilinear(np.zeros((3, 3)), np.zeros(2), np.zeros(2), x0=0, y0=0, dx=1, dy=1)\n"
            "assert 'scipy.linalg' not in sys.modules and 'scipy.ndimage' not in sys.modules, 'probed'\n"
            "assert 'scipy.linalg.cython_blas' not in sys.modules\n"
            "import scipy.linalg\nfrom dampm_kratos.kernels.jit import numba\n"
            "f = numba.njit(lambda a, b: np.dot(a, b))\nassert f(np.ones(3), np.ones(3)) == 3.0\nprint('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
