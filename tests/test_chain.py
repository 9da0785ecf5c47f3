"""One case file for the whole chain: the [convert], [kratos] and [couple] sections, their mapping onto the
stage commands' options, and ``dampm chain`` against the stage commands run one by one."""
from __future__ import annotations

import dataclasses
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from dampm_kratos.chain import Chain, deck_options
from dampm_kratos.config.chain import CHAIN_SECTIONS, ChainCase, KratosSection
from dampm_kratos.config.run import RunCase
from dampm_kratos.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
CASES = sorted(p.parent.name for p in (ROOT / "cases").glob("*/case.toml"))
DAMPM = [sys.executable, "-m", "dampm_kratos.cli"]

#: a small sliding wall: the shipped case at 600 columns and a few KRATOS steps
SMALL = ["particles.n=600", "kratos.end_time=0.01", "kratos.check_laws=false", "outputs.png=false"]


def _toml(extra: str, base="sliding_wall"):
    return (ROOT / "cases" / base / "case.toml").read_text() + extra


#: case folders that are scripted studies (a run.py building its inputs in Python), not case files
STUDIES = {"bore_reflection", "impact_convergence", "couple_convergence"}


def test_every_shipped_case_is_one_case_file_its_readme_runs():
    folders = sorted(p.name for p in (ROOT / "cases").iterdir() if p.is_dir())
    assert sorted(set(folders) - STUDIES) == CASES, "every case folder holds one case.toml"
    for name in STUDIES & set(folders):
        assert (ROOT / "cases" / name / "run.py").is_file(), name
    for name in CASES:
        case = ChainCase.load(ROOT / "cases" / name / "case.toml")
        assert case.stages(), name
        tomls = sorted(p.name for p in (ROOT / "cases" / name).glob("*.toml"))
        assert tomls in (["case.toml"], ["case.toml", "couple.toml"]), name
        readme = (ROOT / "cases" / name / "README.md").read_text()
        assert "case.toml" in readme, f"cases/{name}/README.md does not run its case.toml"
        if "couple.toml" in tomls:      # the coupled variant (dampm couple): its README runs it too
            coupled = ChainCase.load(ROOT / "cases" / name / "couple.toml")
            assert coupled.stages()[-1] == "couple" and "couple" not in case.stages(), name
            assert "couple.toml" in readme, f"cases/{name}/README.md does not run its couple.toml"
    assert ChainCase.load(ROOT / "cases/sliding_wall/case.toml").stages() == ["run", "convert", "kratos"]
    assert ChainCase.load(ROOT / "cases/kot_dam/case.toml").stages() == ["run", "convert", "kratos"]


def test_unknown_keys_of_the_later_stages_are_refused_by_every_command(tmp_path):
    case = tmp_path / "case.toml"
    shutil.copy(ROOT / "cases/sliding_wall/release.geojson", tmp_path)
    case.write_text(_toml("", "sliding_wall").replace('barrier = "wall.geojson"', 'barrier = "wall.geojson"\ncel = 0.3'))
    for load in (ChainCase.load, RunCase.load):
        with pytest.raises(InputError) as e:
            load(case)
        assert e.value.field == "kratos.cel" and "did you mean 'kratos.cell'" in str(e.value)
    case.write_text(_toml("").replace("[convert]", "[convrt]"))
    with pytest.raises(InputError, match=r"unknown section \[convrt\].*did you mean 'convert'"):
        ChainCase.load(case)


def test_set_reaches_every_section_with_units():
    case = ChainCase.load(ROOT / "cases/sliding_wall/case.toml",
                          ["convert.spacing_z=\"10 cm\"", "kratos.cell=0.5", "kratos.grid_angle=\"30 deg\"",
                           "kratos.parameters={ YOUNG_MODULUS = 2e7 }", "couple.region=[10, 0, 22, 5]",
                           "couple.interval=\"0.1 s\""])
    assert case.convert.spacing_z == pytest.approx(0.1)
    assert case.kratos.cell == 0.5 and case.kratos.grid_angle == pytest.approx(math.pi / 6)
    assert case.couple.interval == pytest.approx(0.1) and case.couple.region == [10.0, 0.0, 22.0, 5.0]
    opts = deck_options(case.kratos)
    assert opts.grid_angle == pytest.approx(30.0) and opts.parameters == {"YOUNG_MODULUS": 2e7}
    with pytest.raises(InputError, match="out of range"):
        ChainCase.load(ROOT / "cases/sliding_wall/case.toml", ["kratos.cfl=2"])
    with pytest.raises(InputError) as e:
        ChainCase.load(ROOT / "cases/sliding_wall/case.toml", ["kratos.generation=8"])
    assert e.value.field == "kratos.generation"


def test_the_later_sections_do_not_enter_the_runout_hash():
    a = RunCase.load(ROOT / "cases/sliding_wall/case.toml")
    b = RunCase.load(ROOT / "cases/sliding_wall/case.toml", ["kratos.cell=0.5", "convert.spacing_z=0.2"])
    assert a.hash() == b.hash() and "kratos" not in a.resolved()


def test_output_section_is_now_outputs(tmp_path):
    case = tmp_path / "case.toml"
    case.write_text((ROOT / "cases/gaussian_bump/case.toml").read_text().replace("[outputs]", "[output]"))
    from dampm_kratos.config.cases import ParticlesCase
    with pytest.raises(InputError, match=r"rename \[output\] to \[outputs\]"):
        ParticlesCase.load(case)


@pytest.mark.parametrize("bad,field,words", [
    ("region = [22, 0, 10, 5]\ninterval = 0.1", "couple.region", "xmin < xmax"),
    ("region = [10, 0, 22, 5]", "couple.interval", "missing required key"),
    ("region = [10, 0, 22, 5]\ninterval = 0", "couple.interval", "must be > 0"),
    ("region = 5\ninterval = 0.1", "couple.region", "a box"),
])
def test_couple_section_is_validated(tmp_path, bad, field, words):
    case = tmp_path / "case.toml"
    case.write_text(_toml(f"\n[couple]\n{bad}\n"))
    with pytest.raises(InputError) as e:
        ChainCase.load(case)
    assert e.value.field == field and words in str(e.value)


def test_a_case_with_couple_is_the_coupled_run(tmp_path):
    """dampm couple exists: the command line's dampm chain runs a [couple] case as dampm couple does;
    the Chain class (the one-way stages) refuses it and names dampm couple."""
    from dampm_kratos.cli import build_parser
    assert "couple" in build_parser()._subparsers._group_actions[0].choices
    case = tmp_path / "case.toml"
    case.write_text(_toml("\n[couple]\nregion = [10, 0, 22, 5]\ninterval = \"0.1 s\"\n"))
    c = ChainCase.load(case)
    assert c.stages()[-1] == "couple"
    with pytest.raises(InputError, match="coupled run.*dampm couple") as e:
        Chain(c, tmp_path / "out")
    assert e.value.field == "couple"
    # the command line: dampm chain on it is dampm couple (which refuses convert.region != couple.region)
    cp = subprocess.run(DAMPM + ["chain", str(case), "--out", str(tmp_path / "out"), "-q"], capture_output=True,
                        text=True, timeout=120)
    assert cp.returncode == 2 and "convert.region differs from couple.region" in cp.stderr, cp.stderr


def test_stage_inputs_are_checked_on_loading(tmp_path):
    case = tmp_path / "case.toml"
    case.write_text("[convert]\nspacing_z = 0.1\n")
    with pytest.raises(InputError) as e:
        ChainCase.load(case)
    assert e.value.field == "convert.source"
    case.write_text("[kratos]\nbarrier = \"none\"\n")
    with pytest.raises(InputError) as e:
        ChainCase.load(case)
    assert e.value.field == "kratos.points"


def test_kratos_keys_keep_the_deck_options_meaning():
    """Every [kratos] key maps onto the DeckOptions field (or run_deck argument) it names, with the deck's
    default where the key has one of its own."""
    from dampm_kratos.kratos.options import DeckOptions
    deck = {f.name: f for f in dataclasses.fields(DeckOptions)}
    renamed = {"generation": "kratos", "vtk": "kratos_vtk", "energy": "kratos_energy", "check_laws": "check_kratos"}
    run_keys = {"run", "python", "threads", "timeout", "plot"}
    not_options = {"barrier", "dtm", "crs", "points", "mu", "xi", "tau_y", "viscosity"}   # inputs; rheology's parts
    for name, f in KratosSection.keys().items():
        if name in run_keys | not_options:
            continue
        target = renamed.get(name, name)
        assert target in deck, f"kratos.{name} names no DeckOptions field"
        d = deck[target]
        ours = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        theirs = d.default_factory() if d.default_factory is not dataclasses.MISSING else d.default
        if ours is not None and target != "rheology":
            assert ours == theirs, f"kratos.{name} default {ours!r} != DeckOptions.{target} {theirs!r}"
    import inspect
    from dampm_kratos.kratos.runner import run_deck
    params = inspect.signature(run_deck).parameters
    for name in run_keys - {"run", "python"}:
        assert name in params
    assert "kratos_python" in params


def test_case_gives_the_options_the_stage_flags_give(tmp_path, monkeypatch):
    """The sliding wall's [kratos] section and the kratos-deck flags its old run.sh passed build the same
    DeckOptions (kratos-deck's own handler, its write_deck replaced by a recorder)."""
    from dampm_kratos.cli import build_parser
    import dampm_kratos.kratos.deck as deckmod
    got = {}

    class Recorded(Exception):
        pass

    def record(points, dtm, barrier, out, opts, **kw):
        got.update(opts=opts, barrier=barrier)
        raise Recorded
    monkeypatch.setattr(deckmod, "write_deck", record)
    a = build_parser().parse_args(["kratos-deck", "p.h5", "--dtm", "t.tif", "--barrier", "wall.geojson", "--rheology", "water",
                                   "--region", "10,-1.5,31.5,6.5", "--cell", "0.5", "--grid-height", "7",
                                   "--end-time", "3.0", "-o", "deck"])
    with pytest.raises(Recorded):
        a.func(a)
    case = ChainCase.load(ROOT / "cases/sliding_wall/case.toml")
    mine, theirs = deck_options(case.kratos), got["opts"]
    mine.check()
    theirs.check()              # as write_deck does: --kratos '10' becomes the generation 10
    assert mine.to_dict() == theirs.to_dict()
    assert Path(case.kratos.barrier_spec(case.base)) == ROOT / "cases/sliding_wall/wall.geojson"


@pytest.fixture(scope="module")
def small_chain(tmp_path_factory):
    """The shipped sliding wall, small, through ``dampm chain`` (module-wide: KRATOS runs once)."""
    out = tmp_path_factory.mktemp("chain") / "out"
    cmd = DAMPM + ["chain", str(ROOT / "cases/sliding_wall/case.toml"), "--out", str(out), "-q", "--json"]
    for s in SMALL:
        cmd += ["--set", s]
    cp = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert cp.returncode == 0, cp.stderr[-3000:]
    return out, json.loads(cp.stdout)


@pytest.mark.slow
def test_chain_runs_every_stage_and_checks_the_handover(small_chain):
    out, summary = small_chain
    assert summary["stages"] == ["run", "convert", "kratos"] and summary["exit_code"] == 0
    doc = json.loads((out / "chain.json").read_text())
    assert doc["format"] == "dampm-kratos" and doc["kind"] == "chain-summary"
    assert doc["config"]["kratos"]["cell"] == 0.5 and doc["config"]["particles"]["n"] == 600
    for stage in ("convert", "kratos"):
        for k, v in doc[stage]["checks"].items():
            assert v <= 1e-9, (stage, k, v)
    assert set(doc["convert"]["checks"]) >= {"columns_vs_runout_mass", "points_vs_columns_mass"}
    assert set(doc["kratos"]["checks"]) == {"deck_vs_points_mass", "kratos_start_vs_deck_mass"}
    run = doc["kratos"]["run"]
    assert run["mass_balance_error"] < 1e-12 and run["end_time"] == pytest.approx(0.01, abs=1e-3)
    assert (out / "runout" / "run_manifest.json").is_file() and (out / "deck" / "run" / "summary.json").is_file()


@pytest.mark.slow
def test_chain_gives_the_files_of_the_stage_commands(small_chain, tmp_path):
    """The runout and the conversion of ``dampm chain`` are the ones of ``dampm run`` + ``dampm convert`` with
    the flags the case's sections stand for; the deck's files are those of ``dampm kratos-deck``."""
    out, _ = small_chain
    case = ROOT / "cases/sliding_wall/case.toml"
    sets = []
    for s in SMALL:
        sets += ["--set", s]
    run = subprocess.run(DAMPM + ["run", str(case), "--out", str(tmp_path / "runout"), "-q"] + sets,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    conv = subprocess.run(DAMPM + ["convert", str(tmp_path / "runout"), "--spacing-z", "0.2", "--region", "10,-1.5,31.5,6.5",
                                   "--placement", "midlayer", "-o", str(tmp_path / "points3d.h5"), "-q"],
                          capture_output=True, text=True, timeout=300)
    assert conv.returncode == 0, conv.stderr[-2000:]
    with h5py.File(out / "points3d.h5") as a, h5py.File(tmp_path / "points3d.h5") as b:
        for name in a["particles"]:
            np.testing.assert_array_equal(a["particles"][name][()], b["particles"][name][()], err_msg=name)
    deck = subprocess.run(DAMPM + ["kratos-deck", str(tmp_path / "points3d.h5"), "--dtm", str(tmp_path / "runout/terrain.tif"),
                                   "--barrier", str(ROOT / "cases/sliding_wall/wall.geojson"), "--rheology", "water",
                                   "--region", "10,-1.5,31.5,6.5", "--cell", "0.5", "--grid-height", "7",
                                   "--end-time", "0.01", "--no-kratos-check", "-o",
                                   str(tmp_path / "deck"), "-q"], capture_output=True, text=True, timeout=300)
    assert deck.returncode == 0, deck.stderr[-2000:]
    def body(path):             # the header names the input files' sha256 (the files' own attributes differ)
        return [ln for ln in path.read_text().splitlines() if not ln.startswith("//")]
    for name in ("body.mdpa", "grid.mdpa", "ProjectParameters.json", "materials.json"):
        assert body(out / "deck" / name) == body(tmp_path / "deck" / name), name


@pytest.mark.slow
def test_chain_stages_reuse_what_the_earlier_ones_left(small_chain, tmp_path):
    """--stages convert reruns the conversion on the runout already in DIR (with a new spacing), and the
    hand-over check reads the runout's run.json there; a rerun of the runout is refused without --overwrite."""
    out, _ = small_chain
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    cp = subprocess.run(DAMPM + ["chain", str(ROOT / "cases/sliding_wall/case.toml"), "--out", str(copy), "-q", "--json",
                                 "--stages", "convert", "--set", "convert.spacing_z=0.1"] + sum((["--set", s] for s in SMALL), []),
                        capture_output=True, text=True, timeout=300)
    assert cp.returncode == 0, cp.stderr[-2000:]
    doc = json.loads(cp.stdout)
    assert doc["stages"] == ["convert"] and doc["convert"]["checks"]["columns_vs_runout_mass"] < 1e-9
    assert doc["convert"]["points"] > json.loads((out / "chain.json").read_text())["convert"]["points"]
    again = subprocess.run(DAMPM + ["chain", str(ROOT / "cases/sliding_wall/case.toml"), "--out", str(copy), "-q",
                                    "--stages", "run"] + sum((["--set", s] for s in SMALL), []),
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "--overwrite" in again.stderr


def test_stage_errors_name_the_case_key(tmp_path):
    """A flag-level error of a stage (dampm convert's --region) names the case key that set it."""
    from dampm_kratos.chain import _as_case_error
    case = ChainCase.load(ROOT / "cases/sliding_wall/case.toml")
    e = _as_case_error(InputError("the 3D region contains no column", field="--region", fix="give --region over it"),
                       "convert", case)
    assert e.field == "convert.region" and e.file == str(case.source) and "convert.region over it" in e.fix
    e = _as_case_error(InputError("no", field="--kratos-vtk"), "kratos", case)
    assert e.field == "kratos.vtk"
    assert set(CHAIN_SECTIONS) == {"convert", "kratos", "couple"}


@pytest.mark.slow
def test_points_dropped_inside_the_barrier_are_part_of_the_handover(small_chain, tmp_path):
    """Before: kratos.remove_inside dropped the points inside a barrier (reported in the manifest) and the
    chain's deck-vs-points check then failed on the reported mass (kot_dam: 9.7e-5)."""
    out, _ = small_chain
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    case = tmp_path / "case" / "case.toml"
    shutil.copytree(ROOT / "cases/sliding_wall", case.parent, ignore=shutil.ignore_patterns("out", "figures"))
    text = case.read_text().replace('barrier = "wall.geojson"',
                                    'barrier = "L:x=20,y=2.5,height=3,leg1=3,leg2=2,thickness=1"\nremove_inside = true')
    case.write_text(text)
    cp = subprocess.run(DAMPM + ["chain", str(case), "--out", str(copy), "-q", "--json", "--stages", "convert,kratos",
                                 "--set", "kratos.run=false"] + sum((["--set", s] for s in SMALL), []),
                        capture_output=True, text=True, timeout=300)
    assert cp.returncode == 0, cp.stderr[-2000:]
    doc = json.loads(cp.stdout)["kratos"]
    removed = doc["removed_inside_barrier"]
    assert removed["count"] > 0 and removed["mass"] > 0
    assert doc["checks"]["deck_vs_points_mass"] <= 1e-12


def test_material_model_keys_reach_the_deck_options():
    """Before: kratos.cohesion, kratos.bulk_viscosity and kratos.smagorinsky did not exist (only the flags)."""
    case = ChainCase.load(ROOT / "cases/sliding_wall/case.toml",
                          ["kratos.cohesion=2 kPa", "kratos.bulk_viscosity=0", "kratos.smagorinsky=0.1"])
    opts = deck_options(case.kratos)
    assert (opts.cohesion, opts.bulk_viscosity, opts.smagorinsky) == (2000.0, 0.0, 0.1)
    with pytest.raises(InputError) as e:
        ChainCase.load(ROOT / "cases/sliding_wall/case.toml", ["kratos.smagorinsky=-1"])
    assert e.value.field == "kratos.smagorinsky"


def test_the_kratos_sections_choices_are_the_decks():
    """config/ may not import the kratos room (docs/architecture.md), so [kratos]'s choice lists repeat the
    deck options' (and [convert]'s the converter's): they must hold the same values, or a key the deck
    accepts would be refused by the case file (or the reverse)."""
    import dampm_kratos.config.chain as cfg
    import dampm_kratos.convert.columns_to_points as conv
    import dampm_kratos.kratos.options as deck
    for name in ("CONTACTS", "GROUNDS", "GROUND_DEPTHS", "GROUND_SHEARS", "MATERIAL_MODELS"):
        assert set(getattr(cfg, name)) == set(getattr(deck, name)), name
    for field, values in (("placement", cfg.PLACEMENTS), ("vertical_velocity", cfg.VERTICAL_VELOCITIES),
                          ("profile", cfg.PROFILES)):
        for v in values:                                   # every value the case file accepts, the converter does
            conv.ConvertOptions(0.5, **{field: v}).check()
        with pytest.raises(InputError):
            conv.ConvertOptions(0.5, **{field: "nonsense"}).check()
    assert set(cfg.PLACEMENTS) == set(conv._PLACE) and set(cfg.PROFILES) == set(conv._PROFILE)
