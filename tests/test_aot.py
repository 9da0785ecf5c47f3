"""The runout's kernels built ahead of time (:mod:`dampm_kratos.kernels.aot`) are numba's JIT kernels.

Shown here: a spreading pile stepped with the ahead-of-time build gives bit for bit the state, the peaks and
the time series of the same run on the JIT kernels (both bases, both thickness modes, splits included); a
kernel given argument types that no exported signature has (Fortran order, another dtype, a read-only
array) is run by numba instead, with the same result (never the build on the wrong memory layout); a build
whose stamp is not this process's, or ``DAMPM_AOT=0``, is not used; and ``dampm run`` on a generated case
runs with numba never imported. The build is made by ``python -m dampm_kratos.warmup`` (``./test.sh`` and
``./run.sh`` run it when they install); without one (no C compiler) these tests skip and say so.
"""
from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from dampm_kratos.kernels import aot, mpm
from piles import spreading_pile

BUILT = aot._find() is not None
needs_build = pytest.mark.skipif(not BUILT, reason="no ahead-of-time build of the kernels for this checkout "
                                 "(python -m dampm_kratos.warmup makes it; it needs a C compiler)")


def _jit_everywhere(monkeypatch):
    """This process's kernels from numba's JIT (as DAMPM_AOT=0 gives them)."""
    for name in aot.KERNELS:
        monkeypatch.setitem(aot._loaded, name, importlib.import_module(f"dampm_kratos.kernels.{name}"))
    monkeypatch.setattr(mpm, "_c", aot._loaded["mpm_compiled"])


def _run(order, thickness, steps=150):
    s = spreading_pile(order, thickness, perturb=True)
    rows = [s.advance() for _ in range(steps)]
    return s, rows


@needs_build
@pytest.mark.parametrize("order,thickness", [(2, mpm.THICKNESS_GRID), (1, mpm.THICKNESS_GRID),
                                             (2, mpm.THICKNESS_PARTICLES), (1, mpm.THICKNESS_PARTICLES)])
def test_a_run_on_the_ahead_of_time_kernels_is_the_jit_run_bit_for_bit(order, thickness, monkeypatch):
    assert isinstance(mpm._c, aot._Namespace) and aot.active()
    a, rows_a = _run(order, thickness)
    _jit_everywhere(monkeypatch)
    b, rows_b = _run(order, thickness)
    assert len(a.p) == len(b.p) > 24 * 24          # the columns were split
    for key in a.p.names if hasattr(a.p, "names") else ("position", "velocity", "thickness", "area", "stress",
                                                        "footprint", "id", "mass", "volume"):
        assert np.array_equal(a.p[key], b.p[key]), key
    for key in ("thickness", "speed", "pressure", "arrival"):
        assert np.array_equal(getattr(a.peaks, key), getattr(b.peaks, key)), key
    assert rows_a == rows_b


@needs_build
def test_arguments_of_other_types_are_run_by_numba_with_the_same_result():
    ns = aot.module("mpm_compiled")
    jit = importlib.import_module("dampm_kratos.kernels.mpm_compiled")
    rng = np.random.default_rng(3)
    n = 500
    pos = np.column_stack([rng.uniform(3, 27, n), rng.uniform(3, 17, n)])
    vel = rng.normal(size=(n, 2))
    mass, vol, area = rng.uniform(1, 2, n), rng.uniform(0.5, 1, n), rng.uniform(0.2, 0.4, n)
    stress = rng.normal(size=(n, 3))
    ref = mpm.new_grid(20, 30)
    tiles = mpm.new_tiles(20, 30)
    args = (vel, mass, vol, area, stress, 0.0, 0.0, 1.0, 1.0)
    jit.p2g_o2(pos, *args, ref, 0.1, tiles, False)
    for other in (np.asfortranarray(pos), pos.astype(np.float32), _readonly(pos), pos[::1, :]):
        got, want = np.zeros_like(ref), np.zeros_like(ref)
        ns.p2g_o2(other, *args, got, 0.1, tiles, False)
        jit.p2g_o2(other, *args, want, 0.1, tiles, False)
        assert np.array_equal(got, want)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5 * np.abs(ref).max())
    got = np.zeros_like(ref)
    ns.p2g_o2(pos, *args, got, 0.1, tiles, False)       # the exported signature itself
    assert np.array_equal(got, ref)


def _readonly(a):
    b = a.copy()
    b.flags.writeable = False
    return b


@needs_build
def test_a_build_of_other_sources_or_switched_off_is_not_used(tmp_path, monkeypatch):
    ext, spec = aot._find()
    good = tmp_path / "good"
    stale = tmp_path / "stale"
    for folder, st in ((good, spec["stamp"]), (stale, "0" * 32)):
        folder.mkdir()
        shutil.copy(ext, folder / ext.name)
        (folder / aot.SPEC).write_text(json.dumps(dict(spec, stamp=st)))
    monkeypatch.setattr(aot, "folders", lambda: [stale])
    assert aot._find() is None
    monkeypatch.setattr(aot, "folders", lambda: [stale, good])
    assert aot._find()[0] == good / ext.name
    monkeypatch.setenv("DAMPM_AOT", "0")
    assert aot._find() is None
    # a source of the kernels or of the builder edited: another stamp
    monkeypatch.delenv("DAMPM_AOT")
    real = aot._HERE
    fake = tmp_path / "src"
    shutil.copytree(real, fake, ignore=shutil.ignore_patterns("_aot", "__pycache__"))
    shutil.copy(real.parent / "warmup.py", tmp_path / "warmup.py")      # ../warmup.py of the copy
    monkeypatch.setattr(aot, "_HERE", fake)
    assert aot.stamp() == spec["stamp"]                                  # the copy is the same sources
    with open(tmp_path / "warmup.py", "a") as f:                       # the builder edited
        f.write("\n# edited\n")
    assert aot.stamp() != spec["stamp"]
    shutil.copy(real.parent / "warmup.py", tmp_path / "warmup.py")
    with open(fake / "basal.py", "a") as f:                              # a kernel's source edited
        f.write("\n# edited\n")
    assert aot.stamp() != spec["stamp"]
    assert aot._find() is None


@needs_build
def test_dampm_run_imports_no_numba(tmp_path):
    """The warm-up's own tiny case (its release in its own file), run by the command line."""
    from dampm_kratos.warmup import CASE, RELEASE
    (tmp_path / "release.geojson").write_text(RELEASE)
    (tmp_path / "case.toml").write_text(CASE)
    code = ("import sys\nfrom dampm_kratos import cli\n"
            f"code = cli.main(['run', {str(tmp_path / 'case.toml')!r}, '--out', {str(tmp_path / 'out')!r}, '-q'])\n"
            "print('numba' in sys.modules, code)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split()[-2:] == ["False", "0"], r.stdout + r.stderr[-2000:]
    manifest = json.loads((tmp_path / "out" / "run_manifest.json").read_text())
    assert manifest["segments"][-1]["kernels"] == "ahead-of-time"


def test_a_run_records_which_kernels_ran_it(tmp_path):
    """The run manifest's segment names the kernels: numba's where the build is switched off."""
    from dampm_kratos.warmup import CASE, RELEASE
    (tmp_path / "release.geojson").write_text(RELEASE)
    (tmp_path / "case.toml").write_text(CASE)
    r = subprocess.run([sys.executable, "-m", "dampm_kratos.cli", "run", str(tmp_path / "case.toml"), "--out",
                        str(tmp_path / "out"), "-q"], capture_output=True, text=True,
                       env={**os.environ, "DAMPM_AOT": "0"})
    assert r.returncode == 0, r.stderr[-3000:]
    manifest = json.loads((tmp_path / "out" / "run_manifest.json").read_text())
    assert manifest["segments"][-1]["kernels"] == "numba"
