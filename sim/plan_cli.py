"""``swarm-sim plan``: where to moor the nodes of a mission file (the search is sim/plan.py).

Writes ``DIR/mission.toml`` (the mission file with the planned nodes, everything else as it
was), ``DIR/plan.png`` (the area with the file's and the planned nodes, and a held-out world's
visits under each), ``DIR/report.md`` and ``DIR/plan.json`` (coverage and MSE, mean and
standard error, for the file's nodes, the geometric start and the planned nodes, on seeds the
search did not use).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from protocol.errors import ConfigError
from sim.cli_args import positive_int, t_back

if TYPE_CHECKING:
    from protocol.config import MissionConfig, NodeSpec

DEFAULT_ROBOTS = 10


OBJECTIVE_TEXT = {"coverage": "coverage", "idleness": "minus the mean idleness at the end",
                  "mission-idleness": "minus the mean idleness over the mission"}
"""The search's objectives (``sim.plan.OBJECTIVES``, which imports the simulator) as the
report names them."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    from pheromone.laws import LAWS

    p = sub.add_parser("plan", help="place the communication nodes of a mission file by simulation")
    p.add_argument("--mission", required=True, help="mission file (TOML/JSON): AOI, holes, cell "
                   "size, nodes (fixed ones stay), no_node_areas, law, t_back")
    p.add_argument("--nodes", type=positive_int, required=True, help="how many nodes to place (K)")
    p.add_argument("--robots", type=positive_int, default=None,
                   help=f"fleet size (default: the file's roster, else {DEFAULT_ROBOTS})")
    p.add_argument("--law", choices=list(LAWS), default=None, help="default: the file's")
    p.add_argument("--t-back", type=t_back, default=None, help="default: the file's")
    p.add_argument("--steps", type=positive_int, default=2000)
    p.add_argument("--reps", type=positive_int, default=8,
                   help="worlds per placement in the search (common random numbers)")
    p.add_argument("--eval-reps", type=positive_int, default=20,
                   help="held-out worlds per placement in the report")
    p.add_argument("--max-evaluations", type=positive_int, default=160,
                   help="placements the search may score")
    p.add_argument("--objective", choices=list(OBJECTIVE_TEXT), default="coverage",
                   help="what the search maximises: coverage, or (where every placement covers "
                   "the whole area) the least mean idleness at the last step (idleness) or "
                   "averaged over the mission (mission-idleness)")
    p.add_argument("--accept-se", type=float, default=None, metavar="Z",
                   help="take a move only if it beats the placement by Z standard errors of the "
                   "per-world differences (default 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", help="start X,Y in local metres (default: the file's "
                   "sector_centre_m, else its first node)")
    p.add_argument("--workers", type=positive_int, default=None, help="processes (all cores)")
    p.add_argument("--cluster", help="run the worlds on the Dask scheduler at tcp://HOST:PORT, or "
                   "'local' for a LocalCluster of --workers processes")
    p.add_argument("--out", default="out/plan", help="output directory")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plan)


def _start_cell(mission: MissionConfig, start: str | None) -> tuple[int, int]:
    grid = mission.grid
    if start is not None:
        try:
            x, y = (float(v) for v in start.split(","))
        except ValueError:
            raise ConfigError(f"start={start!r}: expected X,Y in metres") from None
        return grid.require_accessible("start", x, y)
    if mission.sector_centre_m is not None:
        return mission.sector_centre_cell
    return int(mission.node_cells[0][0]), int(mission.node_cells[0][1])


def planned_nodes(mission: MissionConfig, placement: np.ndarray) -> list[NodeSpec]:
    """The planned placement as the mission file's nodes: the fixed ones as they were, then
    the file's other ids in order (new ids ``n<k>`` past them), at the cells' centres."""
    from protocol.config import NodeSpec

    fixed = [n for n in mission.nodes if n.fixed]
    ids = [n.id for n in mission.nodes if not n.fixed]
    used = {n.id for n in mission.nodes}
    k = 1
    while len(ids) < len(placement) - len(fixed):
        if f"n{k}" not in used:
            ids.append(f"n{k}")
        k += 1
    xs, ys = mission.grid.centre_of(placement[len(fixed):, 0], placement[len(fixed):, 1])
    return fixed + [NodeSpec(id=i, x_m=round(float(x), 3), y_m=round(float(y), 3))
                    for i, x, y in zip(ids, xs, ys, strict=False)]


def _metres(v: float) -> str:
    return f"{v:.3f}".rstrip("0").rstrip(".")


def _node_line(node: NodeSpec) -> str:
    fixed = ", fixed = true" if node.fixed else ""
    return (f'    {{ id = "{node.id}", x_m = {_metres(node.x_m)}, y_m = {_metres(node.y_m)}'
            f'{fixed} }},')


def mission_text(source: Path, doc: dict[str, Any], nodes: list[NodeSpec]) -> str:
    """The mission file ``source`` (parsed: ``doc``) as TOML with ``nodes`` in place of its
    nodes. A TOML file whose nodes are one top-level ``nodes = [...]`` array keeps every other
    line, comments included; any other file is written anew. What is returned always loads,
    with these nodes and everything else as in ``doc``."""
    import tomllib

    import tomli_w

    want = {**doc, "nodes": [n.model_dump(exclude_defaults=True) for n in nodes]}
    block = "nodes = [\n" + "\n".join(_node_line(n) for n in nodes) + "\n]"
    text = source.read_text() if source.suffix != ".json" else ""
    match = re.search(r"^nodes\s*=\s*\[", text, flags=re.MULTILINE)
    if match:
        depth, end = 0, None
        for pos in range(match.end() - 1, len(text)):
            depth += {"[": 1, "]": -1}.get(text[pos], 0)
            if depth == 0:
                end = pos + 1
                break
        if end is not None:
            candidate = text[:match.start()] + block + text[end:]
            try:
                if tomllib.loads(candidate) == want:
                    return candidate
            except tomllib.TOMLDecodeError:
                pass
    from protocol.config import load_mission

    load_mission(want)  # what we write must load
    return tomli_w.dumps(want)


def cmd_plan(args: argparse.Namespace) -> int:
    from protocol.config import load_document, load_mission
    from sim.batch import Setting, World
    from sim.plan import (
        ACCEPT_SE,
        HELD_OUT_SEED_OFFSET,
        VALIDATION_SEED_OFFSET,
        Runner,
        Scorer,
        candidate_cells,
        coarse_start,
        evaluate_plan,
        search,
        select,
    )
    from sim.progress import progress

    source = Path(args.mission)
    doc = load_document(source)
    mission = load_mission(doc)
    grid = mission.grid
    start = _start_cell(mission, args.start)
    fixed = np.array([c for n, c in zip(mission.nodes, mission.node_cells, strict=True) if n.fixed],
                     dtype=np.int64).reshape(-1, 2)
    if len(fixed) > args.nodes:
        raise ConfigError(f"nodes={args.nodes}: the file fixes {len(fixed)} nodes, more than that")
    allowed = candidate_cells(grid.accessible, start, mission.no_node_mask(), fixed)
    if allowed.sum() < args.nodes - len(fixed):
        raise ConfigError(f"nodes={args.nodes}: only {int(allowed.sum())} cells may take a node")
    robots = args.robots or len(mission.robots) or DEFAULT_ROBOTS
    setting = Setting(law=args.law or mission.law, robots=robots,
                      t_back=mission.t_back if args.t_back is None else args.t_back,
                      steps=args.steps, t_back0=mission.t_back0, delta_t=mission.delta_t,
                      reading=mission.reading)
    world = World(grid=grid, node_cells=mission.node_cells, start=start)
    t0 = time.monotonic()
    geo = coarse_start(grid.accessible, allowed, args.nodes, fixed)
    geo_s = time.monotonic() - t0
    quiet = args.json or args.no_progress
    search_scorer = Scorer(setting, world, args.seed, args.reps, args.objective)
    with Runner(search_scorer, args.workers, args.cluster) as runner, \
            progress(args.max_evaluations, "plan", quiet=quiet, unit="placement") as bar:
        last = [1]

        def tick(event: dict[str, Any]) -> None:
            bar.update(event["evaluations"] - last[0])
            last[0] = event["evaluations"]
            bar.set_postfix(step=event["step"], score=f"{event['score']:.4f}")

        starts = {"geometric": geo}
        if len(mission.nodes) == args.nodes and all(allowed[tuple(c)] or n.fixed for n, c in
                                                    zip(mission.nodes, mission.node_cells,
                                                        strict=True)):
            # the file's own placement, fixed nodes first, where it is one the search may take
            order = sorted(range(args.nodes), key=lambda k: not mission.nodes[k].fixed)
            starts["file"] = mission.node_cells[order]
        start_from, _ = select(runner, starts) if len(starts) > 1 else ("geometric", {})
        found = search(runner, starts[start_from], allowed, len(fixed),
                       max_evaluations=args.max_evaluations,
                       accept_se=ACCEPT_SE if args.accept_se is None else args.accept_se,
                       on_round=tick)
        search_s = time.monotonic() - t0 - geo_s
        finalists = {"search": found.placement,
                     **{k: v for k, v in starts.items()
                        if k != start_from and not np.array_equal(v, found.placement)}}
        runner.scorer = Scorer(setting, world, args.seed + VALIDATION_SEED_OFFSET,
                               args.eval_reps, args.objective)
        chosen, validation = select(runner, finalists) if len(finalists) > 1 else ("search", {})
        planned = finalists[chosen]
        validation_s = time.monotonic() - t0 - geo_s - search_s
        held = Scorer(setting, world, args.seed + HELD_OUT_SEED_OFFSET, args.eval_reps,
                      args.objective)
        runner.scorer = held  # the tasks carry their seeds: the same pool or cluster serves
        placements = {"file": mission.node_cells, "geometric": geo, "planned": planned}
        evals = evaluate_plan(runner, placements, baseline="file")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    nodes = planned_nodes(mission, planned)
    mission_path = out / "mission.toml"
    header = (f"# {source.name} with {args.nodes} nodes placed by swarm-sim plan: "
              f"{setting.label}, {args.steps} steps (report.md beside this file)\n")
    mission_path.write_text(header + mission_text(source, doc, nodes))
    report: dict[str, Any] = {
        "mission": str(source), "out": str(mission_path), "nodes": args.nodes,
        "setting": setting.label, "steps": args.steps, "objective": args.objective,
        "search_reps": args.reps,
        "eval_reps": args.eval_reps, "seed": args.seed,
        "held_out_seed": args.seed + HELD_OUT_SEED_OFFSET,
        "search_start": start_from, "evaluations": found.evaluations,
        "chosen": chosen,
        "validation_seed": args.seed + VALIDATION_SEED_OFFSET, "validation": validation,
        "search_score": found.score,
        "start_score": found.start_score,
        "wall_s": {"geometric": round(geo_s, 2), "search": round(search_s, 2),
                   "validation": round(validation_s, 2),
                   "total": round(time.monotonic() - t0, 2)},
        "workers": args.workers, "cluster": args.cluster,
        "placements": {name: {
            "cells": [[int(c[0]), int(c[1])] for c in e.placement],
            "coverage": e.coverage.as_dict(), "mse": e.mse.as_dict(),
            "idle_mean": e.idle_mean.as_dict(), "idle_mission": e.idle_mission.as_dict(),
            "vs_file": None if e.vs_baseline is None else {
                **e.vs_baseline.as_dict(),
                "margin_se": None if math.isnan(e.margin_se) else e.margin_se},
            "coverage_vs_file": None if e.coverage_vs_baseline is None
            else e.coverage_vs_baseline.as_dict(),
        } for name, e in evals.items()},
    }
    png = out / "plan.png"
    _plot(mission, start, allowed, evals, setting, world, png)
    report["png"] = str(png)
    (out / "plan.json").write_text(json.dumps(report, indent=2, allow_nan=True))
    (out / "report.md").write_text(_report_md(report))
    report["report"] = str(out / "report.md")
    if args.json:
        print(json.dumps(report, allow_nan=True))
    else:
        print(_summary(report))
    return 0


CHOSEN_TEXT = {"search": "the search's result", "file": "the file's nodes",
               "geometric": "the geometric start"}


def _difference(d: dict[str, Any]) -> str:
    """A paired difference to the file's nodes: mean (SE; in SEs), or that it is none at all
    (the same placement: every world gives the same result)."""
    if d["margin_se"] is None:
        return "none (the same results on every world)" if d["mean"] == 0 else f"{d['mean']:+.4f}"
    return f"{d['mean']:+.4f} ({d['sem']:.4f}; {d['margin_se']:+.1f} SE)"


def _summary(report: dict[str, Any]) -> str:
    lines = [f"plan: {report['nodes']} nodes, {report['setting']}, {report['steps']} steps; "
             f"{report['evaluations']} placements x {report['search_reps']} worlds searched in "
             f"{report['wall_s']['total']:.1f} s; the plan is {CHOSEN_TEXT[report['chosen']]}",
             f"held out ({report['eval_reps']} worlds each, seed {report['held_out_seed']}):"]
    for name, p in report["placements"].items():
        line = (f"  {name:9} coverage {p['coverage']['mean']:.4f} ({p['coverage']['sem']:.4f})  "
                f"mse {p['mse']['mean']:.3f} ({p['mse']['sem']:.3f})  "
                f"idle {p['idle_mean']['mean']:.0f} ({p['idle_mean']['sem']:.0f}), "
                f"over the mission {p['idle_mission']['mean']:.0f} ({p['idle_mission']['sem']:.0f})")
        if p["vs_file"] is not None:
            line += f"  {report['objective']} vs file {_difference(p['vs_file'])}"
        lines.append(line)
    lines.append(f"wrote {report['out']}, {report['png']}")
    return "\n".join(lines)


def _choice(report: dict[str, Any]) -> str:
    """How the plan was chosen between the search's result and the start it did not take."""
    v = report["validation"]
    if not v:
        return "The plan is the search's result (no other start to weigh it against)."
    means = ", ".join(f"{CHOSEN_TEXT[k]} {m:.4f}" for k, m in v.items())
    return (f"The plan is {CHOSEN_TEXT[report['chosen']]}: the better of the search's result "
            f"and the start it did not take on {report['eval_reps']} more worlds (seed "
            f"{report['validation_seed']}; the objective's means: {means}).")


def _report_md(report: dict[str, Any]) -> str:
    objective = OBJECTIVE_TEXT[report["objective"]]
    rows = [f"| nodes | coverage (SE) | MSE (SE) | mean idleness at the end (SE) | mean idleness "
            f"over the mission (SE) | {objective} vs the file's (SE of the difference) |",
            "|---|---|---|---|---|---|"]
    for name, p in report["placements"].items():
        vs = "-" if p["vs_file"] is None else _difference(p["vs_file"])
        rows.append(f"| {name} | {p['coverage']['mean']:.4f} ({p['coverage']['sem']:.4f}) | "
                    f"{p['mse']['mean']:.3f} ({p['mse']['sem']:.3f}) | "
                    f"{p['idle_mean']['mean']:.1f} ({p['idle_mean']['sem']:.1f}) | "
                    f"{p['idle_mission']['mean']:.1f} ({p['idle_mission']['sem']:.1f}) | {vs} |")
    return "\n".join([
        f"# Node plan for {report['mission']}", "",
        f"{report['nodes']} nodes; {report['setting']}, {report['steps']} steps. The search "
        f"maximised {objective} from the {report['search_start']} placement (the better of "
        "the geometric start and the file's nodes on its worlds) and scored "
        f"{report['evaluations']} placements on {report['search_reps']} worlds each (seed "
        f"{report['seed']}, common random numbers). {_choice(report)} The table is on "
        f"{report['eval_reps']} other worlds (seed {report['held_out_seed']}), the same worlds "
        "for each row, so the last column is the mean and standard error of the per-world "
        "differences.", "",
        *rows, "",
        f"Wall time: geometric start {report['wall_s']['geometric']} s, search "
        f"{report['wall_s']['search']} s, choice {report['wall_s']['validation']} s, in all "
        f"{report['wall_s']['total']} s.", "",
        f"Planned mission file: `{report['out']}`; picture: `{report.get('png', '')}`.", ""])


def _plot(mission: MissionConfig, start: tuple[int, int], allowed: np.ndarray, evals: dict,
          setting: Any, world: Any, path: Path) -> None:
    from matplotlib.colors import LogNorm

    from sim.figures import pyplot, save_png
    from sim.plan import Scorer, run_placement

    plt = pyplot()
    grid = mission.grid
    m, n = grid.shape
    extent = (grid.origin_x_m, grid.origin_x_m + m * grid.cell_m,
              grid.origin_y_m, grid.origin_y_m + n * grid.cell_m)
    fig, axes = plt.subplots(1, 3, figsize=(15, 5), constrained_layout=True)
    area = np.where(grid.accessible, np.where(allowed, 1.0, 0.6), 0.0)
    axes[0].imshow(area.T, origin="lower", extent=extent, cmap="Blues", vmin=0, vmax=1.6)
    axes[0].set_title("area (pale: no node), file's nodes (o), planned (*)")

    def centres(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return grid.centre_of(cells[:, 0], cells[:, 1])

    for ax in axes:
        fx, fy = centres(evals["file"].placement)
        px, py = centres(evals["planned"].placement)
        sx, sy = grid.centre_of(start[0], start[1])
        ax.plot(fx, fy, "o", mfc="none", mec="tab:red", ms=10, label="file")
        ax.plot(px, py, "*", color="tab:orange", ms=14, label="planned")
        ax.plot([sx], [sy], "k^", ms=8, label="start")
        ax.set_xlabel("east, m")
        ax.set_ylabel("north, m")
    axes[0].legend(loc="upper right", fontsize=8)
    scorer = Scorer(setting, world, 0, 1)
    for ax, name in zip(axes[1:], ("file", "planned"), strict=True):
        e = evals[name]
        r0 = e.results[0]
        res = run_placement(scorer, e.placement, 0, r0.seed, keep_maps=True)
        assert res.visits is not None  # keep_maps
        visits = np.where(grid.accessible, np.maximum(res.visits, 0.5), np.nan)
        cmap = plt.get_cmap("viridis").with_extremes(under="tab:red")  # never visited
        im = ax.imshow(visits.T, origin="lower", extent=extent, cmap=cmap,
                       norm=LogNorm(vmin=1, vmax=max(float(np.nanmax(visits)), 2.0)))
        ax.set_title(f"{name}: visits in a held-out world, red never (coverage "
                     f"{res.coverage:.3f}; mean {e.coverage.mean:.3f})", fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.suptitle(f"{mission.mission}: {setting.label}, {setting.steps} steps")
    save_png(fig, path, dpi=90)
