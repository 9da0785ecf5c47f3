"""``dampm couple``: the runout and KRATOS over exchange intervals (issue 11, docs/coupling.md).

Small cases: the shipped sliding wall's couple.toml at 300 columns, 3D points 0.5 m apart, a 1 m KRATOS
grid and a few intervals; a flat frictionless channel without a barrier for the pass-through check.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dampm_kratos.config.chain import ChainCase
from dampm_kratos.errors import ConservationError, InputError

ROOT = Path(__file__).resolve().parents[1]
DAMPM = [sys.executable, "-m", "dampm_kratos.cli"]
CASE = ROOT / "cases/sliding_wall/couple.toml"
#: the sliding wall's coupled variant, small: the front enters Ω3D at about 2.48 s, five intervals to 3.55 s; a
#: 1.5 m grid, so that splash reaches its top (and returns to the runout)
SMALL = ["particles.n=300", "convert.spacing_z=0.5", "kratos.cell=1.0", "kratos.check_laws=false",
         "outputs.png=false", "time.end=3.55", "couple.interval=0.25", "kratos.grid_height=1.5"]


def _couple(out, sets=(), *, case=CASE, **kw):
    from dampm_kratos.couple import Couple
    c = ChainCase.load(case, list(SMALL) + list(sets))
    return Couple(c, out, **kw).run()


@pytest.fixture(scope="module")
def coupled(tmp_path_factory):
    """The small coupled sliding wall through the command line (module-wide: KRATOS runs once)."""
    out = tmp_path_factory.mktemp("couple") / "out"
    cmd = DAMPM + ["couple", str(CASE), "--out", str(out), "-q", "--json"] + sum((["--set", s] for s in SMALL), [])
    cp = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT,
                        env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert cp.returncode == 0, cp.stderr[-3000:]
    return out, json.loads(cp.stdout)


def _rows(out):
    a = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    return np.atleast_1d(a)


@pytest.mark.slow
def test_mass_balances_at_every_exchange(coupled):
    """Runout + KRATOS + runout outflow + KRATOS's points that left the grid = the released mass at every
    exchange, to round-off, both in total and per side (each side's mass is what it received minus what
    it gave); the conversions hand mass and horizontal momentum over exactly."""
    out, summary = coupled
    r = _rows(out)
    m0 = 40000.0
    assert len(r) >= 5 and r["exchange"].tolist() == list(range(len(r)))
    total = r["runout_mass"] + r["kratos_mass"] + r["runout_outflow"] + r["kratos_lost"] + r["kratos_removed"]
    np.testing.assert_allclose(total, m0, rtol=1e-13)
    assert r["mass_balance_error"].max() < 1e-13
    assert r["runout_ledger_error"].max() < 1e-13 and r["kratos_ledger_error"].max() < 1e-13
    assert r["to_3d_momentum_error"].max() < 1e-12 and r["to_runout_momentum_error"].max() < 1e-12
    # material actually moved into the 3D model at every exchange but the last
    assert (r["to_3d_mass"][:-1] > 0).all() and r["to_3d_total"][-1] > 0.1 * m0
    np.testing.assert_allclose(np.cumsum(r["to_3d_mass"]), r["to_3d_total"], rtol=1e-13)
    np.testing.assert_allclose(np.cumsum(r["to_runout_mass"]), r["to_runout_total"], rtol=1e-13)
    # the first exchange is the first runout step with a column in Ω3D; the intervals are 0.25 s
    assert r["time"][0] == pytest.approx(summary["couple"]["first_exchange"])
    np.testing.assert_allclose(np.diff(r["time"])[:-1], 0.25, rtol=1e-9)
    assert r["time"][-1] == pytest.approx(3.55)
    assert (r["entry_delay"] >= 0).all() and r["entry_delay"].max() <= 0.25 + 1e-9
    # what reached the top of KRATOS's 2.5 m grid came back to the runout: nothing is lost to the event
    assert r["from_outside_grid"].sum() + r["kratos_top"].sum() > 0 and r["kratos_lost"][-1] == 0.0


@pytest.mark.slow
def test_summary_info_keys_and_outputs(coupled):
    out, summary = coupled
    info = subprocess.run(DAMPM + ["info", str(out), "--json"], capture_output=True, text=True, timeout=120)
    assert info.returncode == 0, info.stderr
    doc = json.loads(info.stdout)
    assert doc["kind"] == "couple" and doc["status"] == "finished"
    cp = doc["couple"]
    for k in ("mass_start", "runout_mass", "kratos_mass", "to_3d_mass", "to_runout_mass", "runout_outflow",
              "kratos_lost", "mass_balance_error", "mass_balance_error_max", "exchanges", "intervals",
              "first_exchange", "interval", "region", "force", "timings"):
        assert k in cp, k
    assert cp["exchanges"] == cp["intervals"] + 1 and cp["mass_balance_error_max"] < 1e-13
    assert cp["timings"]["kratos"] > 0 and cp["timings"]["exchange_share_of_kratos"] is not None
    # the ParaView collection: columns (part 0) and points (part 1) at the same times, every file there
    ents = re.findall(r'timestep="([^"]+)" part="(\d)" file="([^"]+)"', (out / "series.pvd").read_text())
    assert {p for _, p, _ in ents} == {"0", "1"}
    for _, _, f in ents:
        assert (out / f).is_file(), f
    t_cols = {t for t, p, _ in ents if p == "0"}
    t_pts = {t for t, p, _ in ents if p == "1"}
    assert t_pts <= t_cols
    # the force over the whole event: every interval's record at event time, in order
    f = np.genfromtxt(out / "force.csv", delimiter=",", names=True)
    assert (np.diff(f["time"]) > 0).all() and set(np.unique(f["interval"]).astype(int)) <= set(range(cp["intervals"]))
    assert f["time"][0] > cp["first_exchange"] and f["time"][-1] == pytest.approx(3.55, abs=1e-3)
    assert cp["force"]["peak"] > 0 and cp["overtopping"]["mass"] >= 0 and cp["retained"]["mass"] > 0
    for name in ("force.png", "balance.png", "overtopping.csv", "overtopping.png", "runout_timeseries.csv",
                 "peak_thickness.tif"):
        assert (out / name).is_file(), name
    # a checkpoint pair per exchange but the last, each consistent
    pairs = sorted((out / "checkpoints").glob("exchange_*"))
    assert len(pairs) == cp["exchanges"] - 1
    for p in pairs:
        assert {"runout.h5", "points.h5", "state.json"} <= {q.name for q in p.iterdir()}


@pytest.mark.slow
def test_restart_from_the_newest_pair_matches_the_uninterrupted_run(coupled, tmp_path):
    """Stopped after the second exchange's checkpoint, restarted with --restart latest: the same exchanges
    (masses, momenta, what moved each way) and the same final points as the run that went through."""
    out, _ = coupled
    part = tmp_path / "out"
    _couple(part, stop_after=2)
    assert len(list((part / "checkpoints").glob("exchange_*"))) == 2
    cmd = DAMPM + ["couple", str(CASE), "--out", str(part), "-q", "--restart", "latest"] + \
        sum((["--set", s] for s in SMALL), [])
    cp = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert cp.returncode == 0, cp.stderr[-3000:]
    a, b = _rows(out), _rows(part)
    assert len(a) == len(b)
    for name in ("time", "runout_mass", "kratos_mass", "to_3d_mass", "to_runout_mass", "runout_outflow",
                 "kratos_lost", "momentum_x", "momentum_y", "kratos_points", "runout_columns"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    ea = np.load(sorted((out / "kratos").glob("interval_*"))[-1] / "run" / "end_state.npy")
    eb = np.load(sorted((part / "kratos").glob("interval_*"))[-1] / "run" / "end_state.npy")
    np.testing.assert_array_equal(ea, eb)


@pytest.mark.slow
def test_restart_on_two_ranks_continues_a_one_rank_pair(coupled, tmp_path):
    """The runout side restarts on any rank count: a pair written by one rank, continued under
    ``mpiexec -n 2``, gives the uninterrupted one-rank run's exchanges (to the round-off of the ranks'
    sums, far below one column's mass)."""
    import os
    import shutil
    out, _ = coupled
    part = tmp_path / "out"
    _couple(part, stop_after=2)
    launcher = os.environ.get("MPIEXEC") or (str(Path(sys.executable).parent / "mpiexec")
                                              if (Path(sys.executable).parent / "mpiexec").exists()
                                              else shutil.which("mpiexec"))
    assert launcher, "mpiexec not found: pip install 'dampm-kratos[mpich]' or set MPIEXEC"
    cmd = launcher.split() + ["-n", "2"] + DAMPM + ["couple", str(CASE), "--out", str(part), "-q", "--restart",
                                                    "latest"] + sum((["--set", s] for s in SMALL), [])
    cp = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT,
                        env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert cp.returncode == 0, cp.stderr[-3000:]
    assert json.loads((part / "couple.json").read_text())["ranks"] == 2
    a, b = _rows(out), _rows(part)
    assert len(a) == len(b)
    for name in ("time", "runout_mass", "kratos_mass", "to_3d_mass", "to_runout_mass", "kratos_lost"):
        np.testing.assert_allclose(b[name], a[name], rtol=1e-9, atol=1e-9 * 40000, err_msg=name)
    np.testing.assert_allclose(b["momentum_x"], a["momentum_x"], rtol=1e-6)
    assert b["mass_balance_error"].max() < 1e-13


def test_restart_needs_a_consistent_pair(tmp_path):
    with pytest.raises(InputError, match="no coupled run to restart"):
        _couple(tmp_path / "none", restart="latest")


@pytest.mark.slow
def test_one_interval_is_the_one_way_chain(tmp_path):
    """Δt_c → ∞: a coupled run whose one interval starts at the chain's switch time is the chain (runout
    to the switch, the columns in Ω3D converted, KRATOS to the end): the same 3D points, the same KRATOS
    run (force and end state)."""
    from dampm_kratos.chain import Chain
    common = ["outputs.snapshot_interval=0", "kratos.region=[20, -4, 36, 9]", "kratos.time_step=0.0005",
              "kratos.end_time=0.2", "outputs.png=false"]
    couple = _couple(tmp_path / "couple", common + ["couple.start=2.9", "time.end=3.1", "couple.interval=0.2"])
    assert couple["couple"]["intervals"] == 1 and couple["couple"]["first_exchange"] == pytest.approx(2.9)
    c = ChainCase.load(CASE, list(SMALL) + common + ["time.end=2.9", "convert.region=[24, -1.5, 34, 6.5]"])
    c.couple = None
    Chain(c, tmp_path / "chain").run()
    deck_a, deck_b = tmp_path / "couple/kratos/interval_0000", tmp_path / "chain/deck"
    sa, sb = np.load(deck_a / "state/points.npy"), np.load(deck_b / "state/points.npy")
    assert len(sa) > 10
    for name in sa.dtype.names:
        np.testing.assert_allclose(sa[name], sb[name], rtol=1e-12, atol=1e-12, err_msg=name)
    ea, eb = np.load(deck_a / "run/end_state.npy"), np.load(deck_b / "run/end_state.npy")
    for name in ("id", "position", "velocity", "mass", "volume"):
        np.testing.assert_allclose(ea[name], eb[name], rtol=1e-9, atol=1e-9, err_msg=name)
    fa = np.genfromtxt(deck_a / "run/force.csv", delimiter=",", names=True)
    fb = np.genfromtxt(deck_b / "run/force.csv", delimiter=",", names=True)
    assert len(fa) == len(fb) == 400
    np.testing.assert_allclose(fa["barrier_x"], fb["barrier_x"], rtol=1e-7, atol=1e-6 * np.abs(fb["barrier_x"]).max())
    # and the coupled run's totals: the chain's runout mass outside Ω3D + its 3D points
    r = _rows(tmp_path / "couple")
    conv = json.loads((tmp_path / "chain/chain.json").read_text())["convert"]
    assert r["to_3d_mass"][0] == pytest.approx(conv["totals_points"]["mass"], rel=1e-12)


# --- bad input ---------------------------------------------------------------------------------------------
def _load(sets):
    return ChainCase.load(CASE, list(SMALL) + list(sets))


@pytest.mark.parametrize("sets, field, words", [
    (["couple.region=[100, 0, 110, 5]"], "couple.region", "outside the terrain"),
    (["couple.region=[30, -1.5, 40, 6.5]"], "couple.region", "beyond the terrain"),
    (["couple.interval=\"4 s\""], "couple.interval", "longer than the run"),
    (["kratos.time_step=0.01", "couple.interval=0.005"], "couple.interval", "shorter than KRATOS's time step"),
    (["couple.region=[24, -1.5, 29, 6.5]"], "kratos.barrier", "not inside Ω3D"),
    (["kratos.material_model=\"kratos\""], "kratos.material_model", "stress state"),
    (["kratos.region=[25, -1.5, 34, 6.5]"], "kratos.region", "does not hold Ω3D"),
    (["convert.region=[10, -1.5, 31.5, 6.5]"], "convert.region", "differs from couple.region"),
])
def test_bad_input_names_the_key(tmp_path, sets, field, words):
    with pytest.raises(InputError) as e:
        _couple(tmp_path / "out", sets)
    assert e.value.field == field and words in str(e.value), str(e.value)
    assert e.value.fix


def test_a_region_the_flow_never_reaches_says_where_the_flow_went(tmp_path):
    with pytest.raises(InputError) as e:
        _couple(tmp_path / "out", ["time.end=1.0"])
    assert e.value.field == "couple.region" and "no column entered" in str(e.value)
    assert re.search(r"the flow covered \[-?\d", str(e.value))


def test_an_interval_below_the_kratos_time_step_is_refused_before_kratos_runs(tmp_path):
    with pytest.raises(InputError) as e:
        _couple(tmp_path / "out", ["couple.interval=0.00001"])
    assert e.value.field == "couple.interval" and "shorter than KRATOS's time step" in str(e.value)
    assert not list((tmp_path / "out").glob("kratos/*/run"))


@pytest.mark.slow
def test_kratos_failing_in_interval_k_keeps_k_minus_1_and_restarts(tmp_path, monkeypatch):
    """KRATOS fails in interval 1: the error names interval 1, couple.json says failed, the pair of
    exchange 1 (the state after interval 0) is there, and --restart latest finishes the run."""
    import dampm_kratos.kratos.runner as runner
    real = runner.run_deck
    calls = []

    def flaky(deck, *a, **kw):
        calls.append(deck)
        if len(calls) == 2:
            raise runner.KratosRunError("KRATOS stopped at step 3: killed by signal 9 (SIGKILL)")
        return real(deck, *a, **kw)
    monkeypatch.setattr(runner, "run_deck", flaky)
    sets = ["time.end=3.0"]
    with pytest.raises(runner.KratosRunError) as e:
        _couple(tmp_path / "out", sets)
    msg = str(e.value)
    assert "interval 1" in msg and "--restart latest" in msg and "exchange_00001" in msg
    doc = json.loads((tmp_path / "out/couple.json").read_text())
    assert doc["couple"]["status"] == "failed" and doc["couple"]["exchanges"] == 2
    assert (tmp_path / "out/checkpoints/exchange_00001/state.json").is_file()
    monkeypatch.setattr(runner, "run_deck", real)
    s = _couple(tmp_path / "out", sets, restart="latest")
    assert s["couple"]["status"] == "finished" and s["couple"]["mass_balance_error_max"] < 1e-13


def test_the_folder_of_another_run_is_not_replaced(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="something other than a coupled run"):
        _couple(tmp_path / "out")
    assert (tmp_path / "out" / "notes.txt").read_text() == "mine"


@pytest.mark.slow
def test_a_flow_passes_through_omega3d_without_artefacts(tmp_path):
    """No barrier, flat frictionless channel (cases/couple_passthrough, small): downstream of Ω3D the
    coupled run's thickness (the mass over the window: its mean) and speed are the depth-averaged run's
    within 5 %; the thickness profile in 2 m slices within 12 % L1 (the depth-averaged run's own noise
    between 800 and 1600 columns is 7.5 %, docs/coupling.md); 800 columns (at 400 the window mass scattered by 5 %)."""
    import importlib.util
    from dampm_kratos.config.run import RunCase
    from dampm_kratos.dampm.run import Run
    folder = ROOT / "cases/couple_passthrough"
    small = ["particles.n=800", "convert.spacing_z=0.25", "couple.interval=0.25", "kratos.check_laws=false"]
    from dampm_kratos.couple import Couple
    s = Couple(ChainCase.load(folder / "couple.toml", small), tmp_path / "couple").run()
    assert s["couple"]["mass_balance_error_max"] < 1e-13 and s["couple"]["to_runout_mass"] > 0.5 * 15000
    Run(RunCase.load(folder / "case.toml", ["particles.n=800"]), tmp_path / "runout").run()
    spec = importlib.util.spec_from_file_location("passthrough_compare", folder / "compare.py")
    cmp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cmp)
    cmp.DX = 2.0
    res = cmp.compare(tmp_path / "couple", tmp_path / "runout", (17.0, 38.0))
    assert res["mass_runout"] > 0.5 * 15000 * 3 / 5          # most of the slab's strip is downstream by then
    assert res["mass_rel"] < 0.05, res["mass_rel"]
    assert res["speed_rel"] < 0.05, res["speed_rel"]
    assert res["thickness_l1"] < 0.12, res["thickness_l1"]


#: the sliding wall's coupled variant at a resolution where the force is resolved (cases/couple_convergence at
#: full resolution: 2 989 columns, 0.5 m cells): 1 000 columns, 3D points 0.3 m apart, 0.75 m cells, a 3 m grid
MEDIUM = ["particles.n=1000", "convert.spacing_z=0.3", "kratos.cell=0.75", "kratos.check_laws=false",
          "outputs.png=false", "time.end=4.5", "kratos.grid_height=3"]


@pytest.mark.slow
def test_interval_convergence_of_the_force_over_the_event(tmp_path):
    """Issue 11: the barrier's filtered peak force and horizontal impulse over the whole event change by at
    most 5 % between Δt_c and Δt_c / 2 (0.1 s and 0.05 s; measured 0.9 % and 0.1 %), with every exchange
    balanced; the 3D phase holds most of the event (the peak inside it, the mass through the wall)."""
    from dampm_kratos.couple import Couple
    res = {}
    for iv in (0.1, 0.05):
        case = ChainCase.load(CASE, MEDIUM + [f"couple.interval={iv}"])
        s = Couple(case, tmp_path / f"iv{iv}").run()["couple"]
        assert s["status"] == "finished" and s["mass_balance_error_max"] < 1e-13
        assert s["intervals"] >= round((4.5 - s["first_exchange"]) / iv) - 1
        f = s["force"]
        assert f["peak_time"] < 4.4 and s["to_3d_mass"] > 0.5 * 40000
        assert f["peak_momentum"] == pytest.approx(f["peak"], rel=0.05)    # the two force estimates agree
        res[iv] = f["peak"], f["impulse"][0]
    (p1, i1), (p2, i2) = res[0.1], res[0.05]
    assert 50e3 < p2 < 200e3 and i2 > 50e3
    assert abs(p1 - p2) / p2 <= 0.05, (p1, p2)
    assert abs(i1 - i2) / i2 <= 0.05, (i1, i2)


KOT = ROOT / "cases/kot_dam/couple.toml"
KOT_DATA = (ROOT / "cases/kot_dam" / "../../../shared/data/avaKot/avaKot.asc").resolve()


@pytest.mark.skipif(not KOT_DATA.exists(), reason="needs ../shared/data/avaKot (not shipped with the repository)")
def test_kot_dam_coupled_variant_holds_the_whole_dam(tmp_path):
    """cases/kot_dam/couple.toml: a coupled case whose Ω3D lies on the avaKot DTM and holds the whole DAM
    line (the checks dampm couple makes before its runout starts)."""
    from dampm_kratos.couple import Couple
    from dampm_kratos.io.terrain import load_terrain
    case = ChainCase.load(KOT)
    assert case.stages() == ["run", "convert", "kratos", "couple"] and case.couple.start == pytest.approx(31.0)
    c = Couple(case, tmp_path / "out")
    from dampm_kratos.kratos.plan import terrain_ground
    t = load_terrain(case.run.terrain, case.run.release)
    c._setup_common(t)
    assert c.barrier is not None and c.region.polygon.contains(
        c.barrier.footprint(lambda x, y: terrain_ground(t, x, y)).buffer(-1e-3))
    with pytest.raises(InputError, match="not inside Ω3D"):
        bad = ChainCase.load(KOT, ["couple.region=[178250, 377480, 178460, 377900]"])   # the chain's: the south only
        Couple(bad, tmp_path / "bad")._setup_common(load_terrain(bad.run.terrain, bad.run.release))


def test_the_exchange_functions_hand_over_mass_and_momentum_exactly():
    """Pure functions of the exchange: columns -> points (Algorithm 2) and points -> columns (the inverse on
    a fixed lattice) keep mass and horizontal momentum to round-off, give fresh ids, and the KRATOS end
    state joins the points it started from by id."""
    from dampm_kratos.convert.columns_to_points import ConvertOptions
    from dampm_kratos.couple import exchange as ex
    from dampm_kratos.couple.region import Region3D
    from dampm_kratos.io.terrain import Terrain
    from dampm_kratos.particles.particleset import ParticleSet
    rng = np.random.default_rng(3)
    n = 50
    cols = ParticleSet("columns", {"id": np.arange(n) + 7, "position": rng.uniform(0, 10, (n, 2)),
                                   "area": np.full(n, 0.25), "thickness": rng.uniform(0.2, 1.0, n),
                                   "velocity": rng.normal(0, 3, (n, 2))})
    cols["volume"][:] = cols["area"] * cols["thickness"]
    cols["mass"][:] = 1000.0 * cols["volume"]
    region = Region3D([2.0, 2.0, 8.0, 8.0])
    inside, outside = ex.split_columns(cols, region)
    assert len(inside) + len(outside) == n and region.contains(inside["position"]).all()
    assert not region.contains(outside["position"]).any()
    x = np.arange(0.0, 12.01, 0.5)
    terrain = Terrain(z=np.add.outer(0.1 * x, 0.05 * x), x0=0.0, y0=0.0, dx=0.5, dy=0.5, crs=None)
    pts = ex.columns_to_new_points(inside, terrain, ConvertOptions(0.1), 1000)
    a, b = ex.totals(inside), ex.totals(pts)
    assert b["mass"] == pytest.approx(a["mass"], rel=1e-14)
    np.testing.assert_allclose(b["momentum"][:2], a["momentum"][:2], rtol=1e-13)
    assert pts["id"][0] == 1000 and len(np.unique(pts["id"])) == len(pts)
    back = ex.points_to_new_columns(pts, 0.5, (0.0, 0.0), ex.next_column_id(cols))
    c = ex.totals(back)
    assert c["mass"] == pytest.approx(b["mass"], rel=1e-14) and c["volume"] == pytest.approx(b["volume"], rel=1e-14)
    np.testing.assert_allclose(c["momentum"][:2], b["momentum"][:2], rtol=1e-13)
    assert back["id"].min() == n + 7 and not np.isin(back["id"], cols["id"]).any()
    # the end state of a KRATOS interval, shuffled, with one point gone: joined by id, sorted
    from dampm_kratos.kratos.processes.point_output import END_STATE_DTYPE
    keep = rng.permutation(len(pts))[:-1]
    end = np.zeros(len(keep), END_STATE_DTYPE)
    for f in ("id", "position", "velocity", "mass", "volume", "stress", "material"):
        end[f] = pts[f][keep]
    got = ex.points_from_end_state(end, pts)
    assert (np.diff(got["id"]) > 0).all() and len(got) == len(pts) - 1
    order = np.argsort(pts["id"][keep])
    np.testing.assert_array_equal(got["column"], pts["column"][keep][order])


@pytest.mark.slow
def test_a_smoothed_ground_hands_the_points_back_in_the_dtms_frame(tmp_path):
    """kratos.ground_smoothing in a coupled run: every deck moves the points onto its smoothed ground and
    the run moves KRATOS's end state back onto the DTM's before the exchange, so the next deck starts each
    point that stayed exactly where the last one left it (moved twice, it would be off by the smoothing's
    change ΔZ), and the mass balances as without it."""
    _couple(tmp_path / "out", ["kratos.ground_smoothing=1 m"])
    r = _rows(tmp_path / "out")
    total = r["runout_mass"] + r["kratos_mass"] + r["runout_outflow"] + r["kratos_lost"] + r["kratos_removed"]
    np.testing.assert_allclose(total, 40000.0, rtol=1e-13)
    decks = sorted((tmp_path / "out" / "kratos").glob("interval_*"))
    assert len(decks) >= 2
    man = json.loads((decks[0] / "manifest.json").read_text())
    sm = man["grid"]["ground"]["smoothing"]
    assert sm["sigma"] == 1.0 and max(-sm["change_at_points"]["min"], sm["change_at_points"]["max"]) > 0.02
    n_common = 0
    for a, b in zip(decks[:-1], decks[1:]):
        end = np.load(a / "run/end_state.npy")
        nxt = np.load(b / "state/points.npy")
        common, ia, ib = np.intersect1d(end["id"], nxt["id"], return_indices=True)
        n_common += len(common)
        np.testing.assert_allclose(nxt["position"][ib], end["position"][ia], rtol=0, atol=1e-9)
        np.testing.assert_allclose(nxt["velocity"][ib], end["velocity"][ia], rtol=0, atol=1e-9)
    assert n_common > 30
