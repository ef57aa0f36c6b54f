"""The report follows the study's axes: a table per metric with mean and standard error, and
the paper's claims with one column per reading when readings are an axis
(``Setting.reading``; here a Setting with that field stands in for it)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import pytest

from sim.batch import Setting
from sim.figures import draw_all
from sim.report import metric_table, write_outputs
from sim.study import Study
from sim.sweep import paper_settings, run_sweep

SMALL = {"width": 30, "height": 30, "nodes": 4, "steps": 150}


@dataclass(frozen=True, kw_only=True)
class ReadingSetting(Setting):
    reading: str = "normative"


def _study(settings, axes, reps=2, metrics=("coverage", "mse")) -> Study:
    return Study(name="t", description="a test study", reps=reps, seed=0, metrics=metrics, axes=axes,
                 settings=tuple(settings), spec={})


def test_metric_table_is_mean_and_standard_error_over_the_axes():
    settings = paper_settings(robots=[3, 6], t_backs=[20, math.inf], laws=["local"], dynamic=False,
                              random=False, **SMALL)
    results = run_sweep(settings, reps=3, workers=1)
    study = _study(settings, ("law", "robots", "t_back"), reps=3)
    row_axes, rows, cols, cells = metric_table(study, results, "coverage")
    assert row_axes == ["law", "robots"] and rows == [("local", "3"), ("local", "6")]
    assert cols == ["20", "inf"]
    cell = cells[(("local", "6"), "inf")]
    values = [r.coverage for r in results if r.setting.robots == 6 and math.isinf(r.setting.t_back)]
    assert cell.values == tuple(values)
    mean = sum(values) / 3
    assert math.isclose(cell.mean, mean)
    assert math.isclose(cell.sem, math.sqrt(sum((v - mean) ** 2 for v in values) / 2 / 3))


def test_claims_get_one_column_per_reading(tmp_path):
    base = paper_settings(robots=[3, 6], t_backs=[20, 60, math.inf], **SMALL)
    results = run_sweep(base, reps=2, workers=1)
    both, settings = [], []
    for reading in ("normative", "matlab"):
        for s in base:
            settings.append(ReadingSetting(**{**dataclasses.asdict(s), "reading": reading}))
        for r in results:
            setting = ReadingSetting(**{**dataclasses.asdict(r.setting), "reading": reading})
            # The "matlab" reading: f_local a lot better, so the claims differ between columns.
            bonus = 0.5 if reading == "matlab" and r.setting.law == "local" else 0.0
            both.append(dataclasses.replace(r, setting=setting, coverage=r.coverage + bonus))
    study = _study(settings, ("reading", "law", "robots", "t_back"))
    files, claims = write_outputs(study, both, {"runs": len(both)}, tmp_path)
    names = {p.name for p in files}
    assert {"figure6_coverage_vs_robots_normative.png", "figure6_coverage_vs_robots_matlab.png",
            "figure8_local_t_back_matlab.png", "coverage.png", "mse.png", "report.md"} <= names
    report = (tmp_path / "report.md").read_text()
    assert "| claim | reading normative | reading matlab |" in report
    line = next(ln for ln in report.splitlines() if ln.startswith("| f_local beats f_random"))
    assert line.count("**supported**") == 2
    line = next(ln for ln in report.splitlines() if ln.startswith("| f_global beats f_local"))
    assert line.split(" | ")[2].startswith("**NOT supported**")  # matlab: local is far ahead
    assert {r for r, _ in claims} == {"normative", "matlab"}
    assert "| reading | law | robots | t_back=20 | t_back=60 | t_back=inf | t_back=dynamic |" in report

    # Drawn by two processes at once: the same files, in the same order, byte for byte.
    (tmp_path / "two").mkdir()
    files2, _ = write_outputs(study, both, {"runs": len(both)}, tmp_path / "two", workers=2)
    assert [p.name for p in files2] == [p.name for p in files]
    for a, b in zip(files, files2, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name


def _figure_that_fails(path: Path) -> Path:
    raise ValueError(f"no data for {path.name}")


def test_a_figure_that_fails_in_a_worker_fails_the_drawing(tmp_path):
    figures = [(_figure_that_fails, (tmp_path / f"{k}.png",)) for k in range(3)]
    with pytest.raises(ValueError, match=r"no data for 0\.png"):
        draw_all(figures, workers=2)


def test_a_study_off_the_paper_axes_has_no_claims(tmp_path):
    world = {k: v for k, v in SMALL.items() if k != "steps"}
    settings = [Setting(law="global", robots=3, t_back="dynamic", steps=n, **world) for n in (50, 100)]
    results = run_sweep(settings, reps=2, workers=1)
    files, claims = write_outputs(_study(settings, ("steps",), metrics=("idle_mean",)), results, {}, tmp_path)
    assert claims == [] and [p.name for p in files] == ["runs.csv", "runs.json", "idle_mean.png", "report.md"]
    report = (tmp_path / "report.md").read_text()
    assert "| steps=50 | steps=100 |" in report and "Claims" not in report
