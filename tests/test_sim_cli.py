"""``swarm-sim`` end to end: the files and JSON it writes, and one-line errors for bad input."""

from __future__ import annotations

import csv
import json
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
