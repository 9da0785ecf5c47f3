"""The ``dampm`` command: help with examples, a run from flags alone, ``dampm info --json``, ``--set``
overrides recorded in the outputs, and atomic writes. Inputs are written at test time (``conftest.py``).
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

from dampm_kratos.cli import main
from dampm_kratos.io import h5group

STABLE_KEYS = ("kind", "count", "total_mass", "total_volume", "momentum", "centroid", "bbox", "crs",
               "input_volume", "input_mass", "errors")


def dampm(*args, cwd=None):
    """Run the console script (or ``python -m dampm_kratos`` where it is not installed)."""
    script = Path(sys.executable).with_name("dampm")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "dampm_kratos"]
    return subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, cwd=cwd, timeout=120)


@pytest.mark.parametrize("args, expect", [
    ((), ["start here:", "dampm particles cases/alr_release/case.toml", "dampm info out/particles.h5 --json"]),
    (("particles",), ["examples:", "dampm particles --dtm", "--release", "--set", "exit codes:"]),
    (("info",), ["examples:", "dampm info out/particles.h5 --json", "total_mass"]),
])
def test_help_shows_examples(args, expect):
    p = dampm(*args, "--help")
    assert p.returncode == 0, p.stderr
    assert p.stderr == ""
    for e in expect:
        assert e in p.stdout, f"{e!r} not in the help of dampm {' '.join(args)}"


def test_particles_from_flags_then_info_json(gis):
    dtm, rel = gis.dtm(), gis.shp()           # 100 m x 100 m DTM; a 40 m x 40 m polygon with thickness = 2 m
    p = dampm("particles", "--dtm", dtm, "--release", rel, "--n", 2000, "-o", "out.h5", cwd=gis.root)
    assert p.returncode == 0, p.stderr
    assert (gis.root / "out.h5").exists()
    assert "wrote" in p.stderr                 # progress goes to stderr

    p = dampm("info", "out.h5", "--json", cwd=gis.root)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    for k in STABLE_KEYS:
        assert k in s, f"dampm info --json lacks '{k}'"
    assert s["kind"] == "columns"
    assert abs(s["count"] - 2000) <= 0.05 * 2000
    assert s["crs"] == "EPSG:31287"
    volume = 40 * 40 * 2.0 * math.sqrt(1 + 0.3 ** 2 + 0.1 ** 2)   # the attribute is slope-normal (AvaFrame's convention)
    assert math.isclose(s["input_volume"], volume, rel_tol=1e-12)
    assert math.isclose(s["input_mass"], 1000.0 * volume, rel_tol=1e-12)
    assert math.isclose(s["total_volume"], s["input_volume"], rel_tol=1e-6)
    assert math.isclose(s["total_mass"], s["input_mass"], rel_tol=1e-6)
    assert s["errors"]["volume_vs_input"] < 1e-6 and s["errors"]["mass_vs_input"] < 1e-6
    assert s["momentum"] == [0.0, 0.0]
    cx, cy = gis.box(30, 30, 70, 70).centroid.coords[0]
    assert math.isclose(s["centroid"][0], cx, abs_tol=0.5) and math.isclose(s["centroid"][1], cy, abs_tol=0.5)
    x0, y0, x1, y1 = gis.box(30, 30, 70, 70).bounds
    bx0, by0, bx1, by1 = s["bbox"]
    assert x0 <= bx0 < bx1 <= x1 and y0 <= by0 < by1 <= y1


def test_set_overrides_the_case_file_and_is_recorded(gis, capsys):
    case = gis.case(gis.case_dict(gis.dtm(), gis.shp(), n=1000))
    out = gis.root / "out.h5"
    assert main(["particles", str(case), "--set", "particles.n=3000", "-q", "-o", str(out)]) == 0
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert "particles.n=3000" in s["overrides"]
    assert abs(s["count"] - 3000) <= 0.05 * 3000
    with h5py.File(out) as h5:
        config = json.loads(h5.attrs["config"])
        assert config["particles"]["n"] == 3000
        assert "particles.n=3000" in json.loads(h5.attrs["overrides"])


def test_flag_error_exits_2(gis, capsys):
    rc = main(["particles", "--dtm", str(gis.dtm()), "--release", str(gis.shp()), "--n", "1e13",
               "-o", str(gis.root / "out.h5")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "dampm particles: error: [particles.n] 1e+13 particles need about" in err
    assert "GiB" in err and "Fix: ask for at most" in err
    assert not (gis.root / "out.h5").exists()


@pytest.mark.parametrize("crash, rc", [(RuntimeError("disk on fire"), None), (KeyboardInterrupt(), 130)])
def test_writes_are_atomic(gis, monkeypatch, capsys, crash, rc):
    case = gis.case(gis.case_dict(gis.dtm(), gis.shp(), n=500))
    out = gis.root / "out" / "particles.h5"
    assert main(["particles", str(case), "-q", "-o", str(out)]) == 0
    before = out.read_bytes()
    files_before = sorted(p.name for p in out.parent.iterdir())

    calls = {"n": 0}
    real = h5group._create

    def create_dataset(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:                    # crash in the middle of writing the particle datasets
            raise crash
        return real(*a, **k)

    monkeypatch.setattr(h5group, "_create", create_dataset)
    argv = ["particles", str(case), "--set", "particles.n=800", "-q", "-o", str(out)]
    if rc is None:
        with pytest.raises(RuntimeError, match="disk on fire"):
            main(argv)
    else:
        assert main(argv) == rc
    assert calls["n"] == 3
    assert out.read_bytes() == before, "the previous output was changed by a failed write"
    assert sorted(p.name for p in out.parent.iterdir()) == files_before, "a temporary file was left behind"
    assert not list(out.parent.glob("*.tmp"))


def test_garbage_collector_off_over_the_start_up_of_the_dampm_process_only(tmp_path):
    """memory.start_up / started: the dampm process (main() without arguments) runs its start-up without the
    cyclic garbage collector and turns it back on, with the start-up's objects frozen, when the run's time
    loop begins; main([...]) called from Python (tests, scripts) leaves the collector alone."""
    import gc

    from dampm_kratos import memory
    case = Path(__file__).resolve().parents[1] / "cases" / "sliding_wall" / "case.toml"
    small = ["--set", "particles.n=300", "--set", "time.end=0.2", "--set", "outputs.snapshot_interval=0",
             "--set", "outputs.png=false"]
    code = ("import gc, sys\nimport dampm_kratos.memory as m\nseen = []\n_started = m.started\n"
            "def started():\n    seen.append(gc.isenabled())\n    _started()\n    seen.append(gc.isenabled())\n"
            "m.started = started\nimport dampm_kratos.dampm.run as r\nr.started = started\n"
            f"sys.argv = ['dampm', 'run', {str(case)!r}, '--out', {str(tmp_path / 'run')!r}, '-q', *{small!r}]\n"
            "from dampm_kratos.cli import main\nrc = main()\n"
            "print(rc, seen, gc.isenabled(), gc.get_freeze_count() > 0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split("\n")[-2] == "0 [False, True] True True", r.stdout
    # from Python: nothing changes
    before = (gc.isenabled(), gc.get_freeze_count())
    assert main(["run", str(case), "--out", str(tmp_path / "run2"), "-q", *small]) == 0
    assert (gc.isenabled(), gc.get_freeze_count()) == before
    memory.started()                                   # without start_up: does nothing
    assert (gc.isenabled(), gc.get_freeze_count()) == before
