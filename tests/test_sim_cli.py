"""``swarm-sim`` end to end: the files and JSON it writes, and one-line errors for bad input."""

from __future__ import annotations

import csv
import json
import math
import statistics
import subprocess
import sys

import pytest

from sim.cli import main

SMALL = ["--width", "30", "--height", "30", "--nodes", "4", "--steps", "150"]


def test_sweep_writes_runs_plots_and_report(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main(["sweep", "--robots", "3,6", "--t-backs", "20,60,inf", "--reps", "2",
                 "--out", str(out), "--no-progress", "--json", "--workers", "1", *SMALL])
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["meta"]["runs"] == (2 * 2 * 4 + 2) * 2
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert len(rows) == doc["meta"]["runs"]
    assert {r["law"] for r in rows} == {"local", "global", "random"}
    assert {r["t_back"] for r in rows if r["law"] != "random"} == {"20", "60", "inf", "dynamic"}
    assert all(0.0 < float(r["coverage"]) <= 1.0 for r in rows)
    for name in ("figure6_coverage_vs_robots.png", "figure8_local_t_back.png",
                 "figure9_global_t_back.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert "f_global beats f_local" in report and "Where we disagree with the paper" in report
    assert {c["verdict"] for c in doc["claims"]} <= {"supported", "NOT supported", "not tested"}


def test_run_json_is_seeded(capsys):
    argv = ["run", "--law", "local", "--robots", "4", "--t-back", "30", "--reps", "2", "--json",
            "--workers", "1", *SMALL]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert main(argv) == 0
    assert capsys.readouterr().out == first
    assert len(json.loads(first)["runs"]) == 2


def test_run_reports_idleness_mean_and_standard_error_over_reps(capsys):
    """Mean and max idleness at the end of the run, per run and summed up
    over the reps (mean, standard error) like coverage and MSE, in JSON and in text."""
    argv = ["run", "--law", "global", "--robots", "3", "--t-back", "40", "--reps", "3",
            "--workers", "1", *SMALL]
    assert main([*argv, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    runs, summary = doc["runs"], doc["summary"]
    for metric in ("coverage", "mse", "mse_network", "idle_mean", "idle_max", "idle_mission"):
        values = [r[metric] for r in runs]
        assert summary[metric]["mean"] == pytest.approx(statistics.fmean(values))
        assert summary[metric]["sem"] == pytest.approx(statistics.stdev(values) / math.sqrt(3))
    assert doc["coverage_mean"] == summary["coverage"]["mean"]
    for r in runs:  # 30 x 30 is not covered in 150 steps: a never-visited cell idles since 0
        assert r["coverage"] < 1 and r["idle_max"] == 150
        assert 0 < r["idle_mean"] < 150
        assert 0 < r["idle_mission"] < r["idle_mean"]  # idleness grows over the run
    assert len({r["idle_mean"] for r in runs}) > 1  # seeded apart: a real standard error
    assert main(argv) == 0
    text = capsys.readouterr().out
    idle = summary["idle_mean"]
    assert (f"idleness at step 150: mean {idle['mean']:.1f} ({idle['sem']:.1f}) steps, "
            f"max 150.0 (0.0) steps") in text
    mission = summary["idle_mission"]
    assert f"averaged over the run: mean {mission['mean']:.1f} ({mission['sem']:.1f})" in text
    assert f"coverage {summary['coverage']['mean']:.4f} ({summary['coverage']['sem']:.4f})" in text


def test_run_idleness_of_a_covered_world_is_its_oldest_visit(capsys):
    """Every cell visited: the worst idleness is the time since the oldest last visit, below
    the run's length (the never-visited term of the closed form is gone)."""
    assert main(["run", "--law", "local", "--robots", "4", "--t-back", "inf", "--reps", "2",
                 "--workers", "1", "--width", "5", "--height", "5", "--nodes", "1",
                 "--steps", "300", "--json"]) == 0
    for r in json.loads(capsys.readouterr().out)["runs"]:
        assert r["coverage"] == 1.0
        assert 0 <= r["idle_mean"] <= r["idle_max"] < 300


def test_lake_prints_paper_numbers(tmp_path, capsys):
    assert main(["lake", "--reps", "2", "--out", str(tmp_path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["steps"] == 60
    assert doc["laws"]["local"]["paper_coverage"] == 0.88
    assert doc["laws"]["global"]["paper_mse"] == 0.2899
    assert 0 < doc["laws"]["global"]["coverage_mean"] <= 1
    assert (tmp_path / "figure11_lake.png").exists()


@pytest.mark.parametrize(
    ("argv", "names"),
    [
        (["run", "--robots", "0"], "--robots"),
        (["run", "--t-back", "soon"], "t_back"),
        (["run", "--nodes", "5"], "nodes=5"),
        (["run", "--width", "2", "--nodes", "9"], "nodes=9"),
        (["sweep", "--laws", "ants"], "--laws"),
        (["lake", "--cell", "400"], "cell_m=400"),
        (["lake", "--cell", "-1"], "--cell"),
    ],
)
def test_bad_input_is_one_line_exit_2_no_traceback(argv, names):
    proc = subprocess.run([sys.executable, "-m", "sim.cli", *argv], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert names in lines[0] and "Traceback" not in proc.stderr
