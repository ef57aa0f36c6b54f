"""Study files (sim/study.py): parsing, expansion, the paper's study, one-line errors."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import pytest

from sim.cli import main
from sim.study import (
    PAPER_STUDY,
    SHIPPED_STUDY_DIRS,
    StudyError,
    apply_overrides,
    load_study,
    parse_study,
)
from sim.sweep import paper_settings, run_sweep

SMALL = {"width": 30, "height": 30, "nodes": 4, "steps": 150}
SMALL_FLAGS = ["--width", "30", "--height", "30", "--nodes", "4", "--steps", "150"]


def _doc(**over) -> dict:
    doc = {"name": "t", "reps": 2, "seed": 3, "base": dict(SMALL),
           "group": [{"law": ["local", "global"], "robots": [3, 5], "t_back": [40, "inf", "dynamic"]}]}
    doc.update(over)
    return doc


def test_paper_study_is_todays_default_sweep():
    study = load_study(PAPER_STUDY)
    assert study.name == "paper" and study.reps == 10 and study.seed == 0
    assert study.axes == ("law", "robots", "t_back")
    assert list(study.settings) == paper_settings()
    assert [s.key() for s in study.settings] == [s.key() for s in paper_settings()]
    assert study.runs == 1050


def test_shipped_studies_are_found_by_name_or_as_files():
    assert load_study("laws").name == "laws"
    assert load_study("tback").runs == 1300  # t_back schemes, stale among them
    assert load_study("tback-400").runs == 660
    assert load_study(SHIPPED_STUDY_DIRS[0] / "paper.toml").settings == load_study(PAPER_STUDY).settings
    with pytest.raises(StudyError, match="'nonesuch': neither a file nor a shipped study"):
        load_study("nonesuch")


def test_groups_expand_in_file_order_with_base_and_inf():
    study = parse_study(_doc(group=[{"robots": [3, 5], "t_back": [40, "inf"]}],
                             base={**SMALL, "law": "local"}))
    assert [(s.robots, s.t_back) for s in study.settings] == [
        (3, 40.0), (3, math.inf), (5, 40.0), (5, math.inf)]
    assert all(s.law == "local" and s.width == 30 for s in study.settings)
    assert study.axes == ("robots", "t_back")


def test_axes_are_setting_fields_found_by_introspection():
    # delta_t is no special case: any Setting field is an axis.
    study = parse_study(_doc(group=[{"law": ["local"], "robots": [3], "t_back": ["dynamic"],
                                     "delta_t": [25, 75]}]))
    assert [s.delta_t for s in study.settings] == [25.0, 75.0]


@pytest.mark.parametrize(
    ("change", "names"),
    [
        ({"group": [{"law": ["local"], "robots": [3], "t_back": [40], "speed": [1]}]}, "group 1: speed"),
        ({"base": {"colour": 1}, "group": [{"law": ["local"], "robots": [3], "t_back": [40]}]},
         "base.colour"),
        ({"group": [{"law": ["ants"], "robots": [3], "t_back": [40]}]}, "law='ants'"),
        ({"group": [{"law": ["local"], "robots": [0], "t_back": [40]}]}, "robots=0"),
        ({"group": [{"law": ["local"], "robots": [3.5], "t_back": [40]}]}, "robots=3.5"),
        ({"group": [{"law": ["local"], "robots": [3], "t_back": ["soon"]}]}, "t_back='soon'"),
        ({"group": [{"law": ["local"], "robots": [3], "t_back": [-1]}]}, "t_back=-1"),
        ({"group": [{"law": ["local"], "robots": [3], "t_back": [40], "nodes": [5]}], "base": {}}, "nodes=5"),
        ({"group": [{"law": ["local"], "robots": [3]}]}, "t_back: missing"),
        ({"group": [{"law": ["local"], "robots": [], "t_back": [40]}]}, "robots: an axis needs"),
        ({"group": [{"law": ["local"], "robots": [3], "t_back": [40], "width": [20]}]}, "width: both"),
        ({"metrics": ["speed"]}, "metrics='speed'"),
        ({"reps": 0}, "reps"),
        ({"colour": "red"}, "colour"),
        ({"group": [{"law": ["local"], "robots": [3], "t_back": [40]},
                    {"law": ["local"], "robots": [3], "t_back": [40]}]}, "repeats a setting of group 1"),
    ],
)
def test_bad_study_names_the_field(change, names):
    with pytest.raises(StudyError) as err:
        parse_study(_doc(**change), "s.toml")
    assert names in str(err.value) and str(err.value).startswith("s.toml")


def test_overrides_act_like_the_old_sweep_flags():
    doc = apply_overrides(load_study(PAPER_STUDY).spec, robots=[3, 6], t_backs=[20, 60, math.inf],
                          fixed=SMALL, reps=2, seed=5)
    study = parse_study(doc)
    assert list(study.settings) == paper_settings(robots=[3, 6], t_backs=[20, 60, math.inf], **SMALL)
    assert (study.reps, study.seed) == (2, 5)
    no = parse_study(apply_overrides(doc, laws=["global"], no_dynamic=True, no_random=True))
    assert list(no.settings) == paper_settings(robots=[3, 6], t_backs=[20, 60, math.inf], laws=["global"],
                                               dynamic=False, random=False, **SMALL)


def test_default_study_gives_todays_numbers(tmp_path, capsys):
    """`swarm-sim sweep` runs deploy/studies/paper.toml; on a reduced case it gives the same
    worlds and numbers as the sweep of the commit before study files (pinned below)."""
    out = tmp_path / "sweep"
    assert main(["sweep", "--robots", "3,6", "--t-backs", "20,60,inf", "--reps", "2", "--out", str(out),
                 "--no-progress", "--json", "--workers", "1", *SMALL_FLAGS]) == 0
    assert json.loads(capsys.readouterr().out)["meta"]["study"] == "paper"
    rows = list(csv.DictReader((out / "runs.csv").open()))
    direct = run_sweep(paper_settings(robots=[3, 6], t_backs=[20, 60, math.inf], **SMALL), reps=2, workers=1)
    assert [(r["law"], r["robots"], r["t_back"], int(r["rep"]), int(r["seed"]), float(r["coverage"]))
            for r in rows] == [(d.setting.law, str(d.setting.robots), rows[i]["t_back"], d.rep, d.seed,
                                d.coverage) for i, d in enumerate(direct)]
    # Today's numbers (commit 596c3f7, `swarm-sim sweep` with the same flags).
    assert len(rows) == 36
    assert math.fsum(float(r["coverage"]) for r in rows) == 17.59888888888889
    assert math.fsum(float(r["mse"]) for r in rows) == 77.59777777777778
    pinned = {0: ("local", "3", "20", "0", "4137001778541093229", 0.3688888888888889, 3.7288888888888887),
              7: ("local", "3", "dynamic", "1", "5119321142728175215", 0.39222222222222225, 2.04),
              21: ("global", "3", "inf", "1", "5891902786139751691", 0.3933333333333333, 1.8888888888888888),
              35: ("random", "6", "inf", "1", "5381453787963702448", 0.39222222222222225, 3.451111111111111)}
    for i, (law, n, tb, rep, seed, cov, mse) in pinned.items():
        r = rows[i]
        assert (r["law"], r["robots"], r["t_back"], r["rep"], r["seed"]) == (law, n, tb, rep, seed)
        assert (float(r["coverage"]), float(r["mse"])) == (cov, mse)


def test_study_file_sweep_reports_its_axes(tmp_path, capsys):
    study = tmp_path / "steps.toml"
    study.write_text('name = "steps"\nreps = 2\nmetrics = ["coverage", "idle_mean"]\n'
                     '[base]\nwidth = 30\nheight = 30\nnodes = 4\nlaw = "global"\nt_back = "dynamic"\n'
                     '[[group]]\nrobots = [3, 6]\nsteps = [50, 100]\n')
    out = tmp_path / "out"
    assert main(["sweep", "--study", str(study), "--out", str(out), "--json", "--workers", "1"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["meta"]["runs"] == 8 and doc["claims"] == []
    report = (out / "report.md").read_text()
    assert "## coverage: mean (standard error)" in report and "## idle_mean" in report
    assert "| robots | steps=50 | steps=100 |" in report
    assert "Claims" not in report
    for name in ("coverage.png", "idle_mean.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "names"),
    [
        (["--study", "/nonexistent/s.toml"], "/nonexistent/s.toml"),
        (["--study", "nonesuch"], "shipped: laws, paper"),
        (["--study", "STUDY", "--robots", "0"], "--robots"),
        (["--study", "BAD_AXIS"], "speed"),
        (["--study", "BAD_VALUE"], "robots=0"),
        (["--resume", "/nonexistent/dir"], "resume"),
        (["--resume", "OUT", "--robots", "3"], "--robots"),
    ],
)
def test_bad_sweep_input_is_one_line_exit_2(tmp_path, argv, names, capsys):
    files = {"STUDY": "", "BAD_AXIS": "speed = [1]\n", "BAD_VALUE": "robots = [0]\n"}
    for name, extra in files.items():
        (tmp_path / f"{name}.toml").write_text(
            'name = "x"\n[[group]]\nlaw = ["local"]\nt_back = [40]\n' + (extra or "robots = [3]\n"))
    (tmp_path / "OUT").mkdir()
    argv = [str(tmp_path / f"{a}.toml") if a in files else str(tmp_path / a) if a == "OUT" else a
            for a in argv]
    try:
        code = main(["sweep", "--out", str(tmp_path / "o"), *argv])
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    assert code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and names in lines[0], lines
    assert not (tmp_path / "o").exists()


def test_bad_study_from_the_shell_is_one_line(tmp_path):
    (tmp_path / "s.toml").write_text('name = "x"\nrobots = 3\n[[group]]\nlaw = ["local"]\nt_back = [40]\n')
    proc = subprocess.run([sys.executable, "-m", "sim.cli", "sweep", "--study", str(tmp_path / "s.toml")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "robots" in lines[0] and "Traceback" not in proc.stderr, proc.stderr


def test_axis_flag_adds_an_axis_to_every_group(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["sweep", "--robots", "3", "--t-backs", "20", "--no-random", "--reps", "1", "--axis",
                 "delta_t=25,75", "--out", str(out), "--json", "--workers", "1", *SMALL_FLAGS]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["meta"]["axes"] == "law, robots, t_back, delta_t" and doc["meta"]["runs"] == 2 * 2 * 2
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert sorted({r["delta_t"] for r in rows}) == ["25.0", "75.0"]
    assert main(["sweep", "--axis", "colour=1,2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "colour: not a Setting field" in err[0]
