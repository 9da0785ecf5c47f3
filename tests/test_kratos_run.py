"""KRATOS runs of decks (``dampm kratos-run``), in the installed KRATOS, in a child process.

- a small deck loads and runs a few steps; each point's velocity, mass, volume and position read back
  from KRATOS after start-up equal the 3D set's; OMP_NUM_THREADS reaches KRATOS;
- a small impact case (a water block at 3 m/s against a wall on flat, free-slip ground): no point
  crosses the barrier, the mass is exact except for the points that left the grid (counted), and the
  contact's force on the barrier agrees with the momentum balance's (impulse within 1 %, filtered peak
  within 2 %); the contact never pulls on the wall;
- a crash (a Python error in a process, a signal that kills KRATOS, a broken deck, a timeout) is
  reported with the step, the time and the last lines of the log (the edited decks of these tests run
  with ``allow_edited``; a hand-edited deck is refused otherwise).

Both KRATOS generations, self-contained decks and run folders: tests/test_kratos_generations.py.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from dampm_kratos.cli import main
from dampm_kratos.kratos.deck import DeckOptions, write_deck
from dampm_kratos.kratos.runner import KratosRunError, read_force, run_deck
from dampm_kratos.kratos.synthetic import block_case

sys.path.insert(0, str(Path(__file__).parent))
from kratos_cases import write_inputs  # noqa: E402

pytest.importorskip("KratosMultiphysics.MPMApplication")

WATER = {"model": "water"}


@pytest.fixture
def small_deck(tmp_path):
    pts, dtm, wall, parts, terrain, barrier = write_inputs(tmp_path / "in")
    man = write_deck(pts, dtm, str(wall), tmp_path / "deck", DeckOptions(cell=0.5, rheology=WATER, end_time=0.015))
    return tmp_path / "deck", parts, man


def test_small_deck_runs_and_kratos_has_each_points_state(small_deck, capsys):
    deck, parts, man = small_deck
    assert main(["kratos-run", str(deck), "--json"]) == 0
    cap = capsys.readouterr()
    s = json.loads(cap.out)
    assert "step" in cap.err and "done:" in cap.err
    assert s["steps"] == man["time"]["steps"] >= 5
    assert s["points_start"] == s["points_end"] == len(parts)
    start = np.load(deck / "run" / "start_state.npy")
    order = np.argsort(parts["id"])
    np.testing.assert_array_equal(start["id"], parts["id"][order])
    np.testing.assert_array_equal(start["velocity"], parts["velocity"][order])
    np.testing.assert_array_equal(start["mass"], parts["mass"][order])
    np.testing.assert_allclose(start["volume"], parts["volume"][order], rtol=1e-14)
    np.testing.assert_allclose(start["position"], parts["position"][order], rtol=0, atol=1e-8)
    log = (deck / "run" / "kratos.log").read_text()
    assert "OMP_NUM_THREADS=1" in log and "Maximum number of threads: 1." in log
    assert "set velocity, mass, volume and position of 256 material points" in log or "dampm step 5" in log
    assert s["complete"] and s["ground_projections"] == 0
    import meshio
    m0 = meshio.read(deck / "run" / "points" / "points_0000000.vtu")
    np.testing.assert_allclose(m0.point_data["velocity"], parts["velocity"][order])
    np.testing.assert_allclose(m0.point_data["mass"], parts["mass"][order])
    assert (deck / "run" / "points" / "points.pvd").exists()


def test_threads_reach_kratos(small_deck):
    deck, _, _ = small_deck
    run_deck(deck, threads=2, plot=False)
    log = (deck / "run" / "kratos.log").read_text()
    assert "OMP_NUM_THREADS=2" in log and "Maximum number of threads: 2." in log


# --- the impact case ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def impact(tmp_path_factory):
    root = tmp_path_factory.mktemp("impact")
    parts, terrain, wall = block_case(wall_length=6.0)
    man = write_deck(parts, terrain, wall, root / "deck",
                     DeckOptions(cell=0.5, rheology=WATER, ground="slip", end_time=1.4, output_interval=0.1))
    summary = run_deck(root / "deck")
    return root / "deck", parts, terrain, man, summary


def test_impact_no_point_crosses_the_barrier(impact):
    import meshio
    deck, parts, terrain, man, s = impact
    assert s["points_crossing_barrier"] == 0
    x0, y0 = terrain.x0 - 0.5, terrain.y0 - 0.5
    pvd = (deck / "run" / "points" / "points.pvd").read_text()
    last = pvd.strip().splitlines()[-3].split('file="')[1].split('"')[0]
    m = meshio.read(deck / "run" / "points" / last)
    p = m.points
    assert len(p) == s["points_end"]
    behind_wall = (p[:, 1] > y0 + 7.5) & (p[:, 1] < y0 + 12.5)
    assert (p[behind_wall, 0] < x0 + 10.0).all()        # nobody passed the wall's centre line
    assert p[:, 0].max() > x0 + 8.5                      # the water did reach the wall
    assert man["barrier"]["solid_elements"] > 0


def test_impact_mass_is_exact_except_points_that_left_the_grid(impact):
    deck, parts, _, _, s = impact
    assert s["points_start"] == len(parts)
    assert s["points_start"] - s["points_end"] == s["points_lost"]
    assert math.isclose(s["mass_start"], float(parts["mass"].sum()), rel_tol=1e-14)
    assert abs(s["mass_end"] + s["mass_lost"] - s["mass_start"]) <= 1e-12 * s["mass_start"]
    assert s["mass_balance_error"] <= 1e-12
    if s["points_lost"]:
        assert set(s["lost_where"]) <= {"top", "side", "bottom", "inside"}
        assert sum(s["lost_where"].values()) == s["points_lost"]
        # the mass through each face, booked with the count
        assert set(s["mass_lost_where"]) == set(s["lost_where"])
        assert math.isclose(sum(s["mass_lost_where"].values()), s["mass_lost"], rel_tol=1e-12)
    f = read_force(deck)
    assert (np.diff(f["points"]) <= 0).all()
    assert f["mass"][-1] <= s["mass_start"]


def test_impact_force_from_the_contact_agrees_with_the_momentum_balance(impact):
    """The barrier's force is what the contact applies; the points' momentum balance (M g - dP/dt, less
    the ground's and walls' shares) gives the same impulse and filtered peak."""
    deck, _, _, _, s = impact
    f = read_force(deck)
    dt = s["time_step"]
    I_s = f["barrier_x"].sum() * dt
    I_m = f["barrier_momentum_x"].sum() * dt
    assert I_m > 0.3 * 12000.0                               # the wall took a good part of 12 000 kg m/s
    assert abs(I_s - I_m) <= 0.01 * abs(I_m), (I_s, I_m)
    assert s["peak_force"] > 0
    assert abs(s["peak_force"] - s["peak_force_momentum"]) <= 0.02 * s["peak_force_momentum"]
    # the contact along the face's normal cannot pull on the wall
    assert (f["segment0_normal"] >= 0).all() and s["segments"][0]["tension_fraction"] == 0.0
    w = s["filter"]
    assert w["window"] >= 3 * w["acoustic_period"] > 0 and w["wave_speed"] > 0
    # on free-slip ground with open sides the momentum estimate is -dP_x/dt, independent of stresses
    np.testing.assert_allclose(f["barrier_momentum_x"], f["constraints_momentum_x"], rtol=0, atol=1e-6 * 12000 / dt)
    assert (deck / "run" / "force.png").stat().st_size > 10_000


def test_info_of_a_deck_after_the_run(impact, capsys):
    deck, parts, _, _, s = impact
    assert main(["info", str(deck), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["count"] == len(parts)
    assert math.isclose(info["total_mass"], float(parts["mass"].sum()), rel_tol=1e-14)
    run = info["run"]
    for k in ("end_time", "points_start", "points_end", "mass_start", "mass_end", "points_crossing_barrier",
              "peak_force"):
        assert run[k] is not None, k
    assert run["peak_force"] == s["peak_force"]
    assert math.isclose(run["end_time"], 1.4, abs_tol=2 * s["time_step"])


# --- crashes ------------------------------------------------------------------------------------------

FAILER = '''
import os, signal
import KratosMultiphysics as KM

def Factory(settings, model):
    return Failer(model, settings["Parameters"])

class Failer(KM.Process):
    def __init__(self, model, settings):
        super().__init__()
        self.model = model
        self.step = settings["step"].GetInt()
        self.how = settings["how"].GetString()
    def ExecuteFinalizeSolutionStep(self):
        if self.model["MPM_Material"].ProcessInfo[KM.STEP] == self.step:
            if self.how == "signal":
                os.kill(os.getpid(), signal.SIGABRT)
            raise RuntimeError("synthetic failure of the test")
'''


def _add_failer(deck, how, step):
    (deck / "failer.py").write_text(FAILER)
    pp = json.loads((deck / "ProjectParameters.json").read_text())
    pp["processes"]["list_other_processes"].append({"python_module": "failer",
                                                    "Parameters": {"step": step, "how": how}})
    (deck / "ProjectParameters.json").write_text(json.dumps(pp))


@pytest.mark.parametrize("how, expect", [("python", "exit code 1"), ("signal", "killed by signal SIGABRT")])
def test_a_crash_is_reported_with_step_time_and_log(small_deck, how, expect):
    deck, _, man = small_deck
    _add_failer(deck, how, 3)
    with pytest.raises(KratosRunError) as e:
        run_deck(deck, plot=False, allow_edited=True)
    msg = str(e.value)
    t3 = 3 * man["time"]["time_step"]
    assert "at step 3" in msg and f"t = {t3:.6g} s" in msg and expect in msg
    assert "Last lines of" in msg and "kratos.log" in msg
    if how == "python":
        assert "synthetic failure of the test" in msg


def test_a_broken_deck_and_a_timeout(small_deck, capsys):
    deck, _, _ = small_deck
    with pytest.raises(KratosRunError, match="timed out after"):
        run_deck(deck, end_time=100.0, timeout=1.5, plot=False)
    text = (deck / "grid.mdpa").read_text()
    (deck / "grid.mdpa").write_text(text[: len(text) // 2])
    rc = main(["kratos-run", str(deck)])
    err = capsys.readouterr().err
    assert rc == 2 and "differ from its manifest: grid.mdpa (changed)" in err and "--allow-edited" in err
    rc = main(["kratos-run", str(deck), "--allow-edited"])
    err = capsys.readouterr().err
    assert rc == 2 and "before the first step" in err and "Last lines of" in err


def test_a_bingham_blocks_wall_shear_takes_the_depth_over_each_node(tmp_path):
    """--ground-depth local (the default): the ground contact of a Bingham mud computes the depth of the
    points over each of its nodes every step (TerrainGrid.plan_depth) and scales the viscous wall shear
    3 eta |v| / h with it. A 2 m x 2 m block, 1 m high (4 x 0.25 m points), sliding down a 20 deg plane on
    0.5 m cells: the nodes inside its footprint see its depth, its rim nodes (half their hat over the
    block) about half of it, as the depth-averaged solver's nodal thickness at a flow's edge; "incoming"
    keeps one depth and records none."""
    pts, dtm, wall, *_ = write_inputs(tmp_path / "in", slope_deg=20.0, wall=False, speed=2.0)
    rheo = {"model": "bingham", "tau_y": 50.0, "viscosity": 50.0}
    res = {}
    for rule in ("local", "incoming"):
        man = write_deck(pts, dtm, None, tmp_path / rule, DeckOptions(cell=0.5, rheology=rheo, end_time=0.05,
                                                                          ground_depth=rule))
        fr = man["grid"]["ground"]["friction"]
        assert fr["depth_rule"] == rule and fr["k_visc"] == pytest.approx(3 * 50.0 / fr["depth"])
        res[rule] = run_deck(tmp_path / rule)
    d = res["local"]["points"]["wall_shear_depth"]
    assert res["incoming"]["points"]["wall_shear_depth"] is None
    assert d["reference"] == pytest.approx(fr["depth"]) and d["median_mean"] is not None
    last = d["last"]
    assert last["nodes"] > 20
    assert 0.95 <= last["max"] <= 1.05 and 0.4 <= last["median"] < 0.95 and last["min"] < 0.5
    for r in res.values():
        assert r["complete"] and r["mass_balance_error"] < 1e-12
    # scripts/ground_contact_census.py on the same run: a block on a smooth plane stays on the ground
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from ground_contact_census import census
    rows = census(tmp_path / "local", every=0.0)
    assert len(rows) >= 2 and rows[0]["time"] == 0.0
    first, last = rows[0], rows[-1]
    assert last["mass"] == pytest.approx(first["mass"], rel=1e-12)
    assert first["height_quantiles"][2] == pytest.approx(0.5, abs=0.13)     # 4 layers of 0.25 m: median 0.5 m
    assert last["height_quantiles"][-1] < 1.05 and last["height_quantiles"][0] > 0.0
    # (it settles onto the ground at first: the weakly compressible block takes its weight over ~h / c)
    assert abs(last["normal_velocity_quantiles"][1]) < 0.5 and last["mean_speed"] > 1.5


def test_the_first_snapshot_shows_the_start_stress(tmp_path):
    """The t = 0 ParaView snapshot holds the stress the points start from (a fluid's isotropic pressure of
    its start volume ratio, p0 = -sigma_zz of the hand-over's geostatic stress), not zeros (it showed zeros
    before 2026-12-25, so a census of the start read no pressure)."""
    import meshio

    from dampm_kratos.io.particle_files import write_h5
    parts, terrain, wall = block_case(slope_deg=0.0)
    z_top = parts["position"][:, 2].max() + 0.125
    szz = -1000.0 * 9.81 * (z_top - parts["position"][:, 2])
    stress = np.zeros((len(parts), 6))
    stress[:, 0] = stress[:, 1] = 0.5 * szz
    stress[:, 2] = szz
    parts["stress"][:] = stress
    pts = write_h5(tmp_path / "points.h5", parts, attrs={"crs": terrain.crs})
    from dampm_kratos.io.terrain import write_geotiff
    dtm = tmp_path / "dtm.tif"
    write_geotiff(dtm, terrain, terrain.z, description="elevation")
    write_deck(pts, dtm, None, tmp_path / "deck", DeckOptions(cell=0.5, rheology=WATER, end_time=0.002))
    run_deck(tmp_path / "deck", plot=False)
    m0 = meshio.read(tmp_path / "deck" / "run" / "points" / "points_0000000.vtu")
    order = np.argsort(parts["id"])
    s0 = m0.point_data["stress"]
    p0 = -szz[order]
    assert p0.max() > 5e3
    np.testing.assert_allclose(s0[:, :3], -np.repeat(p0[:, None], 3, axis=1), rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(s0[:, 3:], 0.0, atol=1e-9)
