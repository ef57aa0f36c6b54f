"""``swarm-sim``: batch runs, the paper's sweep, the lake scenario, and simulated missions."""

from __future__ import annotations

import os

# Before anything imports numpy: nothing here calls BLAS, and OpenBLAS's one pool thread spins
# about 0.1 s of CPU after each start of a process (this one and each worker of a sweep).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import TYPE_CHECKING  # noqa: E402

from pheromone.errors import PheromoneError  # noqa: E402
from protocol.errors import ConfigError  # noqa: E402
from sim.cli_args import (  # noqa: E402
    int_list,
    parse_xy,
    positive_float,
    positive_int,
    t_back,
    t_back_list,
)

if TYPE_CHECKING:
    from distributed import Client

    from sim.batch import RunResult
    from sim.study import Study


_WORLD_FIELDS = ("width", "height", "nodes", "steps", "t_back0", "delta_t", "reading")


def _add_world_flags(p: argparse.ArgumentParser, study: bool = False) -> None:
    """The world's Setting fields; under ``sweep`` (``study=True``) they default to the study's."""
    g = p.add_argument_group("world (docs/SPEC.md simulation semantics)" + (
        "; default: the study's, for every world" if study else ""))

    def add(flag: str, kind, default, text: str) -> None:
        g.add_argument(flag, type=kind, default=None if study else default, help=f"{text} ({default:g})")

    add("--width", positive_int, 200, "interior cells along x")
    add("--height", positive_int, 200, "interior cells along y")
    add("--nodes", positive_int, 16, "nodes on a sqrt(K) x sqrt(K) grid")
    add("--steps", positive_int, 2000, "steps per run")
    add("--t-back0", positive_float, 50.0, "dynamic t_back(0)")
    add("--delta-t", positive_float, 50.0, "dynamic Delta_t")
    _add_reading_flag(g, default=None if study else "normative")


def _add_reading_flag(p, default: str | None = "normative") -> None:
    from pheromone.readings import READINGS
    p.add_argument("--reading", type=_reading, default=default,
                   help=f"a reading of the paper: {', '.join(READINGS)}, or a+b (normative)")


def _reading(text: str) -> str:
    from pheromone.errors import InvalidGrid
    from pheromone.readings import reading
    try:
        reading(text)
    except InvalidGrid as exc:
        raise argparse.ArgumentTypeError(exc.reason) from None
    return text


def _world(args: argparse.Namespace) -> dict:
    return {f: getattr(args, f) for f in _WORLD_FIELDS}


def _mission_world(path: str, start: str | None):
    """The world of a mission file: its AOI grid (Algorithm 1), its nodes, and a start cell
    (``--start X,Y`` in local metres; default the file's ``start_m``, else the first node)."""
    from protocol.config import load_document, load_mission
    from sim.batch import World

    mission = load_mission(load_document(Path(path)))
    x, y = mission.rehearsal_start_m() if start is None else parse_xy("start", start)
    start_cell = mission.start_cell("start", x, y)
    return World(grid=mission.grid, node_cells=mission.node_cells, start=start_cell,
                 nodes_water=mission.water)


def cmd_run(args: argparse.Namespace) -> int:
    from sim.batch import Setting
    from sim.progress import progress
    from sim.sweep import run_sweep

    world = _mission_world(args.mission, args.start) if args.mission else None
    if args.start and not args.mission:
        raise ConfigError("start: --start needs --mission (the rectangle starts at its centre)")
    setting = Setting(law=args.law, robots=args.robots, t_back=args.t_back, **_world(args))
    with progress(args.reps, "run", quiet=args.json or args.reps < 2) as bar:
        results = run_sweep([setting], args.reps, seed=args.seed, workers=args.workers, world=world,
                            on_result=lambda _r: bar.update())
    rows = [r.row() for r in results]
    summary = _run_summary(results)
    if args.json:
        print(json.dumps({"setting": setting.label, "runs": rows,
                          "coverage_mean": summary["coverage"]["mean"], "summary": summary},
                         allow_nan=True))
    else:
        for r in results:
            print(f"{setting.label} rep {r.rep}: coverage {r.coverage:.4f}  mse {r.mse:.4f}  "
                  f"idle {r.idle_mean:.0f}/{r.idle_max:.0f}  reports {r.reports}  "
                  f"t_back {r.t_back_final_mean:.0f}")
        print(_format_run_summary(summary, len(results), setting.steps))
    return 0


RUN_METRICS = ("coverage", "mse", "mse_network", "idle_mean", "idle_max", "idle_mission")
"""What ``swarm-sim run`` sums up over its repetitions (RunResult fields). ``idle_mean`` and
``idle_max`` are the persistent-monitoring metrics: at the last step, how long each cell
has waited since its last visit, a never-visited cell since step 0 (pheromone.metrics);
``idle_mission`` is that mean averaged over every step of the run."""


def _run_summary(results: list[RunResult]) -> dict[str, dict[str, float]]:
    """Mean and standard error over the repetitions of each of :data:`RUN_METRICS`."""
    from sim.report import MetricCell

    cells = {m: MetricCell(tuple(float(getattr(r, m)) for r in results)) for m in RUN_METRICS}
    return {m: {"mean": c.mean, "sem": c.sem} for m, c in cells.items()}


def _format_run_summary(summary: dict[str, dict[str, float]], reps: int, steps: int) -> str:
    def ms(metric: str, fmt: str) -> str:
        s = summary[metric]
        return f"{s['mean']:{fmt}} ({s['sem']:{fmt}})"

    return "\n".join([
        f"over {reps} runs, mean (standard error):",
        f"  coverage {ms('coverage', '.4f')}  mse {ms('mse', '.4f')}  "
        f"network mse {ms('mse_network', '.4f')}",
        f"  idleness at step {steps}: mean {ms('idle_mean', '.1f')} steps, "
        f"max {ms('idle_max', '.1f')} steps; averaged over the run: mean "
        f"{ms('idle_mission', '.1f')} steps",
    ])


_STUDY_FLAGS = ("study", "robots", "t_backs", "laws", "readings", "axis", "reps", "seed", *_WORLD_FIELDS)


def _axis(text: str) -> tuple[str, list]:
    """``NAME=V1,V2,...``: numbers where they parse as numbers, else text (the study checks)."""
    name, sep, values = text.partition("=")
    if not sep or not name or not values:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=V1,V2,...")

    def value(v: str) -> int | float | str:
        for kind in (int, float):
            try:
                return kind(v)
            except ValueError:
                pass
        return v

    return name, [value(v) for v in values.split(",") if v]


def _sweep_study(args: argparse.Namespace) -> Study:
    """The study a sweep runs: ``--study`` (default the paper's) with the flags applied, or
    the one saved in the ``--resume`` directory."""
    from sim.study import (
        PAPER_STUDY,
        StudyError,
        apply_overrides,
        load_study_document,
        parse_study,
        study_path,
    )

    if args.resume:
        given = [f"--{f.replace('_', '-')}" for f in _STUDY_FLAGS if getattr(args, f) is not None]
        given += [f for f, on in (("--no-dynamic", args.no_dynamic), ("--no-random", args.no_random)) if on]
        if given:
            raise StudyError(f"resume: {given[0]} cannot change the study of a sweep being resumed "
                             f"(it is {Path(args.resume) / 'study.json'})")
        path = Path(args.resume) / "study.json"
        try:
            doc = json.loads(path.read_text())
        except OSError:
            raise StudyError(f"resume={args.resume}: no study.json (not a sweep's output directory)"
                             ) from None
        except ValueError:
            raise StudyError(f"{path}: not valid JSON") from None
        return parse_study(doc, str(path))
    path = study_path(args.study or PAPER_STUDY)
    doc = load_study_document(path)
    parse_study(doc, str(path))  # the file as written, before the flags change it
    fixed = {f: getattr(args, f) for f in _WORLD_FIELDS if getattr(args, f) is not None}
    axes = dict(args.axis or [])
    if args.readings is not None:
        axes["reading"] = args.readings
    doc = apply_overrides(doc, robots=args.robots, t_backs=args.t_backs, laws=args.laws,
                          no_dynamic=args.no_dynamic, no_random=args.no_random, fixed=fixed,
                          axes=axes, reps=args.reps, seed=args.seed)
    return parse_study(doc, f"{path} with the command's flags")


def cmd_sweep(args: argparse.Namespace) -> int:
    study = _sweep_study(args)
    with contextlib.ExitStack() as stack:
        client = None
        if args.cluster:  # connect first: an unreachable scheduler must not touch the outputs
            from sim.cluster import dask_client

            client = stack.enter_context(dask_client(args.cluster, args.workers, args.connect_timeout))
        return _sweep(args, study, client)


def _sweep(args: argparse.Namespace, study: Study, client: Client | None) -> int:
    """Run ``study`` (on ``client``'s cluster if given) into ``--out`` or ``--resume``."""
    from sim import report
    from sim.figures import pyplot
    from sim.progress import progress
    from sim.sweep import ResultLog, run_sweep
    from sim.tasks import plan

    out = Path(args.resume or args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = plan(study.settings, study.reps, study.seed)
    log = ResultLog(out / ResultLog.NAME)
    if args.resume:
        done = log.read(tasks)
    else:
        done = []
        log.path.unlink(missing_ok=True)
        (out / "study.json").write_text(json.dumps(study.spec, indent=1))
    started = time.perf_counter()

    with progress(len(tasks), "sweep", quiet=args.json or args.no_progress, initial=len(done)) as bar, log:
        def on_result(res) -> None:
            log.write(res)
            bar.update()

        # matplotlib's import (0.4-0.5 s of CPU) while the workers run the worlds, not after
        results = run_sweep(study.settings, study.reps, seed=study.seed, workers=args.workers,
                            on_result=on_result, cluster=client, done=done,
                            meanwhile=pyplot)
    wall_s = time.perf_counter() - started
    engine = f"dask {args.cluster}" if args.cluster else f"{args.workers or os.cpu_count()} process(es)"
    meta = {"study": study.name, "settings": len(study.settings), "repetitions": study.reps,
            "runs": len(results), "seed": study.seed, "axes": ", ".join(study.axes),
            **report.fixed_fields(study.settings),
            "engine": engine,
            "run now": len(results) - len(done), "wall time": f"{wall_s:.1f} s"}
    files, claims = report.write_outputs(study, results, meta, out,
                                         workers=args.workers or os.cpu_count() or 1)
    if args.json:
        print(json.dumps({"meta": meta, "wall_s": wall_s, "files": [str(p) for p in files],
                          "claims": [{"claim": c.text, "verdict": c.verdict(), "evidence": c.evidence,
                                      **({} if r is None else {"reading": r})} for r, c in claims]}))
    else:
        print(f"{len(results) - len(done)} runs in {wall_s:.1f} s"
              + (f" ({len(done)} already done)" if done else ""))
        for r, c in claims:
            print(f"[{c.verdict()}] {c.text}" + ("" if r is None else f" (reading {r})"))
        print("wrote " + ", ".join(str(p) for p in files))
    return 0


def cmd_lake(args: argparse.Namespace) -> int:
    from sim.lake import PAPER_LAKE, LakeScenario, plot_lake, run_lake
    from sim.progress import progress

    scenario = LakeScenario(side_m=args.side, cell_m=args.cell, border_m=args.border,
                            robots=args.robots, speed_m_s=args.speed, minutes=args.minutes)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, first, worlds = {}, {}, []
    with progress(2 * args.reps, "lake", quiet=args.json) as bar:
        runs = {law: run_lake(scenario, law, args.reps, args.seed, reading=args.reading,
                              on_result=lambda _r: bar.update())
                for law in ("local", "global")}
    for law, (world, results) in runs.items():
        worlds.append(world)
        cov = [r.coverage for r in results]
        mse = [r.mse for r in results]
        paper_cov, paper_mse = PAPER_LAKE[law]
        rows[law] = {"coverage_mean": sum(cov) / len(cov), "coverage_min": min(cov),
                     "coverage_max": max(cov), "mse_mean": sum(mse) / len(mse),
                     "paper_coverage": paper_cov, "paper_mse": paper_mse, "runs": len(results)}
        first[law] = results[0]
    png = plot_lake(worlds[0], first, out / "figure11_lake.png")
    if args.json:
        print(json.dumps({"steps": scenario.steps, "laws": rows, "png": str(png)}))
    else:
        print(f"lake: {scenario.side_m:g} m square, {scenario.cell_m:g} m cells, {scenario.robots} USVs, "
              f"{scenario.minutes:g} min at {scenario.speed_m_s:g} m/s = {scenario.steps} steps, "
              f"dynamic t_back, {args.reps} trials per law")
        print(f"{'law':8} {'coverage':>16} {'paper':>7} {'MSE':>8} {'paper':>7}")
        for law, r in rows.items():
            print(f"f_{law:6} {r['coverage_mean']:7.1%} [{r['coverage_min']:.0%}-{r['coverage_max']:.0%}]"
                  f" {r['paper_coverage']:7.0%} {r['mse_mean']:8.4f} {r['paper_mse']:7.4f}")
        print(f"MSE: mean over AOI cells of (p / mean(p) - 1)^2 of the deposits (docs/SPEC.md); wrote {png}")
    return 0


class OneLineParser(argparse.ArgumentParser):
    """Usage errors as one line (and exit code 2), not the whole usage block."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser(with_mission: bool = True) -> argparse.ArgumentParser:
    from pheromone.laws import LAWS

    parser = OneLineParser(prog="swarm-sim", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)

    p = sub.add_parser("run", help="repetitions of one setting")
    p.add_argument("--law", default="global", choices=list(LAWS))
    p.add_argument("--robots", type=positive_int, default=20)
    p.add_argument("--t-back", type=t_back, default="dynamic",
                   help="steps, inf, dynamic, swarm or stale")
    p.add_argument("--reps", type=positive_int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=positive_int, default=None, help="processes (all cores)")
    p.add_argument("--mission", help="mission file (TOML/JSON): its AOI, cell size and nodes "
                   "replace --width/--height/--nodes")
    p.add_argument("--start", help="start X,Y in local metres (with --mission; default: first node)")
    p.add_argument("--json", action="store_true")
    _add_world_flags(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("sweep", help="a study (default: the paper's Figures 6, 8, 9) over settings x reps")
    p.add_argument("--study", help="study file (TOML), or the name of a shipped study: paper "
                   "(the default, Section 6.1), laws")
    p.add_argument("--resume", metavar="DIR", help="finish the sweep whose output directory is DIR: "
                   "run only the worlds missing from DIR/runs.jsonl, then write every output")
    p.add_argument("--cluster", help="run the worlds on the Dask scheduler at tcp://HOST:PORT, or on a "
                   "LocalCluster of --workers processes with 'local' (default: a process pool)")
    g = p.add_argument_group("overrides of the study")
    g.add_argument("--robots", type=int_list, default=None, help="every robots axis (paper: 10,20,30,40,50)")
    g.add_argument("--t-backs", type=t_back_list, default=None,
                   help="the fixed t_backs of every non-random group (paper: 50,150,...,750,inf)")
    g.add_argument("--laws", type=lambda s: s.split(","), default=None,
                   help="the non-random laws of every law axis (paper: local,global)")
    g.add_argument("--readings", type=lambda s: [x for x in s.split(",") if x], default=None,
                   help="a reading axis in every group (Setting.reading), e.g. normative,matlab")
    g.add_argument("--axis", type=_axis, action="append", default=None, metavar="FIELD=V1,V2",
                   help="make a Setting field an axis of every group (repeatable), e.g. delta_t=25,50")
    g.add_argument("--no-dynamic", action="store_true", help="skip dynamic t_back")
    g.add_argument("--no-random", action="store_true", help="skip f_random")
    g.add_argument("--reps", type=positive_int, default=None, help="repetitions (paper: 10)")
    g.add_argument("--seed", type=int, default=None, help="sweep seed (paper: 0)")
    p.add_argument("--connect-timeout", type=positive_float, default=10.0, metavar="S",
                   help="seconds to wait for the --cluster scheduler (10)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="processes, or LocalCluster workers with --cluster local (all cores)")
    p.add_argument("--out", default="out/sweep", help="directory for runs.jsonl, CSV, JSON, PNG, report.md")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true")
    _add_world_flags(p, study=True)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("lake", help="the Section 6.2 lake scenario for both laws")
    p.add_argument("--reps", type=positive_int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--side", type=positive_float, default=150.0, help="AOI side, m")
    p.add_argument("--cell", type=positive_float, default=30.0, help="cell size, m")
    p.add_argument("--border", type=positive_float, default=30.0, help="border width, m")
    p.add_argument("--robots", type=positive_int, default=2)
    p.add_argument("--speed", type=positive_float, default=1.5, help="cruise speed, m/s")
    p.add_argument("--minutes", type=positive_float, default=20.0)
    p.add_argument("--out", default="out/lake")
    _add_reading_flag(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_lake)

    if with_mission:
        import importlib
        from types import ModuleType

        mission: ModuleType | None
        try:
            mission = importlib.import_module("sim.mission_cli")
        except ImportError:
            mission = None
        if mission is not None and hasattr(mission, "add_parser"):
            mission.add_parser(sub)
    from sim import plan_cli

    plan_cli.add_parser(sub)
    return parser


BATCH_COMMANDS = ("run", "sweep", "lake")
"""Commands of the batch simulator alone: their parser leaves out ``mission``, whose module
imports Zenoh, pydantic and the process plumbing (a third of a tiny run's start)."""


def main(argv: list[str] | None = None) -> int:
    given = sys.argv[1:] if argv is None else argv
    parser = build_parser(with_mission=not (given and given[0] in BATCH_COMMANDS))
    args = parser.parse_args(argv)
    if getattr(args, "laws", None) is not None:
        from pheromone.laws import LAWS

        allowed = sorted(law for law in LAWS if law != "random")
        bad = [x for x in args.laws if x not in allowed]
        if bad or not args.laws:
            parser.error(f"--laws={','.join(args.laws)}: each must be one of {', '.join(allowed)}")
    try:
        return args.func(args)
    except (PheromoneError, ConfigError) as exc:
        print(f"swarm-sim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("swarm-sim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
