"""The two real-terrain impact cases, cheaply: their case files, the deck plans they give (built in
memory from the real runout's points, no KRATOS run), the goals their full runs met (the committed
``figures/results.json``), and a clean exit where ``../shared/data`` is absent.

- ``cases/kot_dam``: the Kontertal avalanche against its dam (avaKot's DAM/dam.shp, crest elevations,
  60 deg sides): ground contact with the runout's Voellmy friction, a grid high above the run-up;
- ``cases/lbarrier_mudflow``: a Bingham mudflow (1300 kg/m3) against a 20 m high L-shaped barrier with
  100 m legs: the grid aligned with both legs, node planes on their faces and at their crest.

The full runs (20-30 minutes each of KRATOS) are not part of the suite: their numbers are in each case's
README and figures/results.json, written by the case's figures.py; the reduced chain of each case is
compared with its regression reference by tests/test_case_references.py.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dampm_kratos.chain import deck_options
from dampm_kratos.config.chain import ChainCase

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
KOT = DATA / "avaKot"
BIN = Path(sys.executable).parent
CASES = ("kot_dam", "lbarrier_mudflow")
needs_data = pytest.mark.skipif(not (KOT / "avaKot.asc").exists(),
                                reason=f"needs the avaKot data in {DATA} (../shared/data beside the repository)")


def _case(name, overrides=()):
    return ChainCase.load(ROOT / "cases" / name / "case.toml", overrides=list(overrides))


def _results(name):
    return json.loads((ROOT / "cases" / name / "figures" / "results.json").read_text())


# --- without the data -------------------------------------------------------------------------------

@pytest.mark.parametrize("name", CASES)
def test_run_sh_exits_2_with_a_message_where_the_data_are_absent(name, tmp_path):
    """run.sh in a clone without ../shared beside it: exit code 2 and a message naming the missing file."""
    repo = tmp_path / "repo"
    (repo / "cases" / name).mkdir(parents=True)
    for f in ("run.sh", "case.toml"):
        shutil.copy(ROOT / "cases" / name / f, repo / "cases" / name / f)
    cp = subprocess.run(["bash", str(repo / "cases" / name / "run.sh"), str(tmp_path / "out")], capture_output=True,
                        text=True, timeout=30, env={"PATH": os.environ.get("PATH", "/usr/bin:/bin")})
    assert cp.returncode == 2, cp.stderr
    assert f"{name}: " in cp.stderr and "avaKot" in cp.stderr and "missing" in cp.stderr
    assert "../shared/data" in cp.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", CASES)
def test_case_file_validates_and_maps_onto_the_deck_options(name):
    """The whole chain in one case.toml; its [kratos] keys give checked deck options (no data needed:
    paths are only resolved, not opened)."""
    case = _case(name)
    assert case.stages() == ["run", "convert", "kratos"]
    k = case.kratos
    assert k.ground == "friction" and k.barrier_contact == "slip"
    assert k.region == case.convert.region              # the grid's plan extent is Ω3D
    opts = deck_options(k)
    opts.check_kratos = False
    opts.check()
    assert opts.ground == "friction"
    if name == "kot_dam":
        assert opts.internal_friction == pytest.approx(30.0)
        assert opts.grid_angle == 0.0
        assert opts.grid_height >= 100.0
        assert k.remove_inside is True
        assert Path(k.barrier_spec(case.base)) == (KOT / "DAM" / "dam.shp").resolve()
    else:
        assert case.run.rheology.model == "bingham"
        assert opts.end_time >= 8.0                     # at least 8 s of 3D (the paper's 30 s -> 38 s)
        assert k.barrier_spec(case.base).startswith("L:")
        assert "height=20" in k.barrier and "leg1=100" in k.barrier and "leg2=100" in k.barrier


def test_an_unknown_kratos_key_is_refused():
    from dampm_kratos.errors import InputError
    with pytest.raises(InputError, match="grid_heigth"):
        _case("lbarrier_mudflow", ["kratos.grid_heigth=60"])


# --- deck plans in memory from the real runout's points -----------------------------------------------

def _points(name, tmp):
    """The case's runout and conversion (its own resolution), the 3D point file."""
    cp = subprocess.run([str(BIN / "dampm"), "chain", str(ROOT / "cases" / name / "case.toml"), "--out", str(tmp),
                         "--stages", "run,convert", "--set", "outputs.png=false", "--set", "outputs.snapshot_interval=0",
                         "-q"], capture_output=True, text=True, timeout=240,
                        env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert cp.returncode == 0, cp.stderr[-3000:]
    return tmp / "points3d.h5"


def _plan(name, points):
    from dampm_kratos.kratos.deck import load_inputs, plan_deck
    case = _case(name)
    k = case.kratos
    opts = deck_options(k)
    opts.check_kratos = False
    opts.check()
    parts, terrain, barrier, inputs, ppath = load_inputs(points, case.terrain.path, k.barrier_spec(case.base), opts,
                                                         crs=k.crs)
    return plan_deck(parts, terrain, barrier, opts, inputs=inputs, ppath=ppath), parts


@pytest.fixture(scope="module")
def kot_plan(tmp_path_factory):
    if not (KOT / "avaKot.asc").exists():
        pytest.skip(f"needs the avaKot data in {DATA}")
    return _plan("kot_dam", _points("kot_dam", tmp_path_factory.mktemp("kot")))


@pytest.fixture(scope="module")
def lb_plan(tmp_path_factory):
    if not (KOT / "avaKot.asc").exists():
        pytest.skip(f"needs the avaKot data in {DATA}")
    return _plan("lbarrier_mudflow", _points("lbarrier_mudflow", tmp_path_factory.mktemp("lb")))


def _ground_contact(plan):
    sets = [c for c in plan.contact.values() if c["kind"] == "ground"]
    assert len(sets) == 1
    return sets[0]


@needs_data
@pytest.mark.shared_data
def test_kot_dam_plan_has_voellmy_ground_friction_and_a_grid_above_the_run_up(kot_plan):
    plan, parts = kot_plan
    g = plan.manifest_parts["grid"]
    # ground contact with the runout's Voellmy friction (voellmy_snow: mu 0.155, xi 4000 m/s2)
    assert g["ground"]["kind"] == "friction"
    assert g["ground"]["friction"]["mu"] == pytest.approx(0.155)
    assert g["ground"]["friction"]["xi"] == pytest.approx(4000.0)
    c = _ground_contact(plan)
    assert np.allclose(c["mu"], 0.155) and np.allclose(c["xi"], 4000.0)
    assert not any(fs["kind"] == "ground" for fs in plan.fixed_sets)      # contact, not fixities
    # the grid: Ω3D exactly, map axes, 100 m high, the incoming flow over 4 layers
    assert g["region_exact"] is True
    assert np.allclose(g["bounds"], _case("kot_dam").kratos.region, atol=1e-6)
    assert g["height"] >= 100.0
    assert g["layers"]["in_incoming_flow"] >= 4
    # the dam: 5 segments from the DAM line, crest elevations above the real ground, its flow classes
    segs = plan.manifest_parts["barrier"]["segments"]
    assert len(segs) == 5
    assert all(5.0 < s["requested_height"] < 15.0 for s in segs)
    assert (plan.columns == 1).any() and (plan.columns == 2).any()
    # the hand-off: the front at the dam, no point inside it beyond the few dropped and reported
    rem = plan.manifest_parts["removed_inside_barrier"]
    assert rem["mass"] <= 1e-3 * float(parts["mass"].sum())
    # the grid is higher than the run-up measured in the full run (README), with room
    res = _results("kot_dam")
    # (the full run's runout ran on 2 ranks, this one on 1: the graded layers follow the incoming depth,
    # which moves with the round-off of the rank count)
    assert res["grid"]["height"] == pytest.approx(g["height"], rel=1e-2)
    assert res["runup_max"] < g["height"]


@needs_data
@pytest.mark.shared_data
def test_lbarrier_plan_aligns_the_grid_with_both_legs_and_snaps_their_faces(lb_plan):
    plan, parts = lb_plan
    man = plan.manifest_parts
    g = man["grid"]
    # mud of 1300 kg/m3 from a ~5.8e3 m3 release (the paper's), Bingham ground resistance
    assert float(np.median(parts["mass"] / parts["volume"])) == pytest.approx(1300.0, rel=1e-9)
    assert g["ground"]["kind"] == "friction"
    assert g["ground"]["friction"]["tau_y"] == pytest.approx(500.0)
    c = _ground_contact(plan)
    assert np.allclose(c["tau"], 500.0)
    # leg 1 runs west: a grid turned by a multiple of 90 deg covers Ω3D exactly, and both legs align
    assert g["angle_deg"] % 90.0 == pytest.approx(0.0, abs=1e-9) or g["angle_deg"] % 90.0 == pytest.approx(90.0)
    assert g["region_exact"] is True
    assert np.allclose(g["bounds"], _case("lbarrier_mudflow").kratos.region, atol=1e-6)
    assert not [w for w in plan.warnings if "not aligned" in w]
    segs = man["barrier"]["segments"]
    assert [s["name"] for s in segs] == ["leg 1", "leg 2"]
    for s in segs:
        assert s["aligned"] is True
        assert s["length"] == pytest.approx(100.0)
        # node planes on the faces and at the crest: the modelled barrier is the requested one
        assert s["modelled_height"] == pytest.approx(s["requested_height"], abs=1e-9)
        assert s["requested_height"] == pytest.approx(20.0)
        assert s["modelled_face_offset_min"] == pytest.approx(s["requested_face_offset"], abs=1e-6)
        assert s["modelled_face_offset_max"] == pytest.approx(s["requested_face_offset"], abs=1e-6)
        assert s["modelled_thickness"] == pytest.approx(4.0, abs=1e-6)
    lv = np.asarray(g["layers"]["levels"])
    assert np.min(np.abs(lv - 20.0)) < 1e-9                 # a node layer at the crest height
    assert g["layers"]["in_incoming_flow"] >= 4
    # the grid is four barrier heights high (the full run's splash still leaves through its top: README)
    assert g["height"] >= 80.0
    assert _results("lbarrier_mudflow")["grid"]["height"] == pytest.approx(g["height"], rel=1e-2)
    # the hand-off: no point inside the barrier
    assert man["removed_inside_barrier"]["count"] == 0


# --- the goals the committed full runs met (README numbers) -------------------------------------------

@pytest.mark.parametrize("name", CASES)
def test_full_run_results_meet_the_cases_goals(name):
    """figures/results.json, written by the case's figures.py from its full run: no point through the
    ground, the mass balance closed, the force per segment there; kot_dam keeps < 1 % of the mass from
    leaving through the top, lbarrier_mudflow ran at least 8 s of 3D."""
    r = _results(name)
    lw = r["lost_where"] or {}
    assert lw.get("bottom", 0) == 0 and lw.get("inside", 0) == 0, lw
    assert r["mass_balance_error"] < 1e-12
    assert r["mass_end"] + r["mass_lost"] == pytest.approx(r["mass_start"], rel=1e-12)
    assert all(math.isfinite(s["peak_normal"]) for s in r["segments"])
    for f in ("force_segments.png", "pressure_profile.png", "runup_overtopping.png", "impact_points.png",
              "peak_thickness.png"):
        p = ROOT / "cases" / name / "figures" / f
        assert 0 < p.stat().st_size < 400_000, p
    # the mass through each face is booked (mass_lost_where): none through the ground
    assert r["mass_lost_where"].get("bottom", 0.0) == 0.0
    assert sum(r["mass_lost_where"].values()) == pytest.approx(r["mass_lost"], rel=1e-12)
    if name == "kot_dam":
        assert r["mass_lost_top_fraction_max"] < 0.01
        assert r["ground_projection_max"] < 0.01
        assert len(r["segments"]) == 5
    else:
        assert r["end_time"] >= 8.0 - 1e-9
        assert [s["name"] for s in r["segments"]] == ["leg 1", "leg 2"]
        assert all(s["peak_normal"] > 0 for s in r["segments"])


@pytest.mark.xfail(strict=True, reason="kot_dam's full run of 2026-12-25 (README, 'Honest doubts'): 4 points of 6989 "
                   "were found inside the dam's cells with the compaction cap (1 without it, on the ground's 'wet' "
                   "rule; 1 on the 'contact' rule; 0 in the run before the splits' reach was limited)")
def test_kot_dam_full_run_keeps_every_point_out_of_the_dam():
    """No 3D point inside the barrier's cells at any check (the contact holds)."""
    assert _results("kot_dam")["points_crossing_barrier"] == 0


@pytest.mark.xfail(strict=True, reason="lbarrier_mudflow's full run (README, 'Honest doubts'): on its ground smoothed "
                   "by 10 m the 3D mud still leaves the ground, more slowly (a quarter of the mass in the bottom layer "
                   "at 2 s), and keeps ~21 m/s where the depth-averaged run slows to 11 m/s; the impact throws it up "
                   "and out of the pocket (25 % of the 3D mass through the 80 m grid's top, 14 % through its sides), "
                   "67 points cross the barrier and one is put back onto the ground from 0.6 m below it")
def test_lbarrier_full_run_keeps_the_mud_in_the_grid_and_on_its_side_of_the_barrier():
    """What the paper's Section 4.4.2 shows (the barrier contains the mudflow) and this case does not yet."""
    r = _results("lbarrier_mudflow")
    assert r["points_crossing_barrier"] == 0
    assert r["ground_projection_max"] < 0.01
    assert r["mass_lost_fraction"] < 0.05


def test_choice_study_table_refilters_each_run_at_the_fixed_windows(tmp_path):
    """cases/choice_study.py table: the peak at a fixed window is the moving average's peak of the run's own
    force record (a boxcar pulse: over a window shorter than the pulse its height, over a longer one its
    height times pulse / window), and the change is against the first folder."""
    sys.path.insert(0, str(ROOT / "cases"))
    import choice_study
    dirs = []
    for name, height in (("a", 2e6), ("b", 3e6)):
        d = tmp_path / name
        (d / "deck" / "run").mkdir(parents=True)
        (d / "figures").mkdir()
        t = np.arange(1, 3001) * 1e-3
        fx = np.where((t > 1.0) & (t <= 1.4), height, 0.0)
        cols = ["time", "barrier_x", "barrier_y", "barrier_z"]
        np.savetxt(d / "deck" / "run" / "force.csv", np.column_stack([t, fx, 0 * t, 0 * t]), delimiter=",",
                   header=",".join(cols), comments="")
        res = {"points": 10, "grid": {"cell": 6.0}, "wave_speed": 250.0, "filter_window": 0.2,
               "peak_force": height, "mass_behind_fraction": 0.1, "runup_99": 20.0, "mass_lost_fraction": 0.01,
               "points_crossing_barrier": 0, "segments": [{"peak_normal": height}]}
        (d / "figures" / "results.json").write_text(json.dumps(res))
        dirs.append(d)
    assert choice_study.peak_at(dirs[0] / "deck", 0.2) == pytest.approx(2e6, rel=1e-9)
    assert choice_study.peak_at(dirs[0] / "deck", 0.8) == pytest.approx(2e6 * 0.4 / 0.8, rel=1e-2)
    text = choice_study.table(dirs, [0.2, 0.8])
    lines = text.splitlines()
    assert len(lines) == 4 and "at 0.8 s" in lines[0]
    assert "| +50.0 % |" in lines[3] and "| 2.00 (0.2) | 2.00 | 1.00 |" in lines[2]
    assert "| +0.0 % | 0.80 |" in lines[2] and "| +50.0 % | 1.20 |" in lines[3]      # impulses: 2 / 3 MN x 0.4 s
