"""Streaming results and --resume: a sweep SIGKILLed half-way keeps its worlds, and resuming
it writes exactly what an uninterrupted sweep writes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers_procs import dies_with_us

from sim.cli import main
from sim.study import PAPER_STUDY, apply_overrides, load_study, parse_study
from sim.sweep import ResultLog, run_sweep
from sim.tasks import plan

SWEEP = ["--robots", "3,6", "--t-backs", "20,60,inf", "--reps", "10", "--width", "40", "--height", "40",
         "--nodes", "4", "--steps", "1000", "--no-progress", "--json"]
RUNS = (2 * 2 * 4 + 2) * 10
#: report.md lines that say how this invocation ran, not what the sweep found.
_HOW_RUN = ("- engine:", "- run now:", "- wall time:")


def _tiny_study(**overrides):
    """The paper's study cut down to 3 robots, t_back 20, 20 x 20 cells, 4 nodes, 60 steps."""
    return parse_study(apply_overrides(load_study(PAPER_STUDY).spec, robots=[3], t_backs=[20],
                                       fixed={"width": 20, "height": 20, "nodes": 4, "steps": 60},
                                       **overrides))


def _one_world_logged(tmp_path: Path, study, seed: int):
    """A result log holding the first world of ``study`` at ``seed``, and the results."""
    res = run_sweep(study.settings, 1, seed=seed, workers=1)
    log = ResultLog(tmp_path / ResultLog.NAME)
    with log:
        log.write(res[0])
    return log, res


def _outputs(out: Path) -> dict[str, str]:
    report = [ln for ln in (out / "report.md").read_text().splitlines() if not ln.startswith(_HOW_RUN)]
    return {"runs.csv": (out / "runs.csv").read_text(), "runs.json": (out / "runs.json").read_text(),
            "report.md": "\n".join(report)}


def _rows(results) -> str:
    """Rows as text: NaN (a network map nothing reached) equals itself there."""
    return json.dumps([r.row() for r in results], allow_nan=True)


def _lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def test_killed_sweep_resumes_to_the_uninterrupted_outputs(tmp_path, capsys):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main(["sweep", *SWEEP, "--workers", "1", "--out", str(whole)]) == 0
    capsys.readouterr()

    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "sweep", *SWEEP, "--workers", "2",
                             "--out", str(cut)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True, preexec_fn=dies_with_us())
    try:
        deadline = time.monotonic() + 120
        while _lines(cut / ResultLog.NAME) < 10:  # readiness: worlds on disk
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "the sweep wrote no results"
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    kept = _lines(cut / ResultLog.NAME)
    assert 10 <= kept < RUNS, kept
    assert not (cut / "runs.csv").exists()

    assert main(["sweep", "--resume", str(cut), "--workers", "2", "--no-progress", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["meta"]["run now"] == RUNS - kept
    assert _lines(cut / ResultLog.NAME) == RUNS
    assert _outputs(cut) == _outputs(whole)


def test_torn_last_line_is_dropped_and_rerun(tmp_path):
    study = _tiny_study(reps=3)
    tasks = plan(study.settings, study.reps, study.seed)
    full = run_sweep(study.settings, study.reps, study.seed, workers=1)
    log = ResultLog(tmp_path / ResultLog.NAME)
    with log:
        for r in full[:4]:
            log.write(r)
    torn = log.path.read_text() + json.dumps({"key": "local|3"})[:9]  # killed mid-write
    log.path.write_text(torn)
    done = log.read(tasks)
    assert [(r.setting.key(), r.rep) for r in done] == [(r.setting.key(), r.rep) for r in full[:4]]
    assert log.path.read_text().count("\n") == 4 and log.path.read_text().endswith("}\n")
    assert _rows(done) == _rows(full[:4])
    again = run_sweep(study.settings, study.reps, study.seed, workers=1, done=done)
    assert _rows(again) == _rows(full)
    assert len(tasks) == len(full)


def test_log_of_another_sweep_is_refused(tmp_path):
    study = _tiny_study(reps=1, no_random=True, no_dynamic=True)
    log, _ = _one_world_logged(tmp_path, study, seed=0)
    with pytest.raises(ValueError, match="not one of this sweep's"):  # a log of seed 0
        log.read(plan(study.settings, 1, seed=1))


def test_a_log_from_before_a_metric_reads_back_and_one_missing_a_metric_is_refused(tmp_path):
    """A sweep logged before ``idle_mission`` existed resumes (the metric is NaN there); a
    line that lacks a metric every log has is named, not a traceback."""
    study = _tiny_study(reps=1, no_random=True, no_dynamic=True)
    tasks = plan(study.settings, 1, study.seed)
    log, res = _one_world_logged(tmp_path, study, seed=study.seed)
    doc = json.loads(log.path.read_text())
    old = {k: v for k, v in doc.items() if k != "idle_mission"}
    log.path.write_text(json.dumps(old) + "\n")
    (back,) = log.read(tasks)
    assert back.coverage == res[0].coverage and back.idle_mission != back.idle_mission  # NaN
    log.path.write_text(json.dumps({k: v for k, v in old.items() if k != "coverage"}) + "\n")
    with pytest.raises(ValueError, match=r":1: not a result line \(no coverage\)"):
        log.read(tasks)
