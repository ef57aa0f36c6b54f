"""``swarm-sim mission``: a whole simulated swarm on this machine, as separate processes.

K ``node-server`` and N ``robot-agent`` processes (sim adapter) over real Zenoh on loopback:
the nodes start first and the robots once every node holds its liveliness token; the robots
run once every robot holds its own. With the stepped clock (default) the runner publishes
tick t and waits until every robot has finished it, one cell per tick, the batch simulator's
semantics; with the realtime clock the vehicles drive at ``speed_m_s`` times ``time_scale``
and the runner waits until each has taken ``steps`` steps. Then SIGTERM to all, and a summary
computed from the recordings.

``--mission FILE`` rehearses a mission file unchanged: its AOI and islands, its nodes at their
positions, its law, t_back, limits, origin and roster; the robots start where the file or
``--start`` says (docs/MISSIONS.md). Each process's settings are written as a deployment's
(``config/robot-<id>.toml``, ``node-<id>.toml``, ``fleet.toml``).

``--secure mtls`` (or ``password``) runs the mission's Zenoh as a deployed fleet's
(docs/DEPLOY.md): credentials for every robot, node and the runner in OUT/credentials, mutual
TLS or logins, and the fleet ACL enforced by every node's router.

``--network netns`` (Linux, root) puts every process in its own network namespace, and a
robot's link to a node is up only while it is within ``--link-range-m`` of it (sim/netns.py).

SIGTERM, SIGHUP and Ctrl-C stop the mission and every process; a robot that dies is reported
lost and the mission goes on (``--abort-on-failure``: it ends); ``--restart-nodes`` restarts
a node that dies.

A progress bar with ETA on stderr follows the mission's steps (the slowest robot's, with the
simulated time under the realtime clock); none under ``--json`` or without a terminal.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from pheromone.errors import PheromoneError
from pheromone.laws import LAWS
from pheromone.tback import ADAPTIVE
from protocol.config import ConfigError, describe_validation_error, load_mission
from sim.cli_args import parse_xy
from sim.mission import PAPER_SCALE, MissionRunner
from sim.mission_file import file_scenario
from sim.mission_procs import MissionError
from sim.mission_scenario import Scenario
from sim.mission_signals import MissionStopped, stop_signals


def add_parser(subparsers) -> None:
    """Add ``mission`` to ``swarm-sim``'s subcommands."""
    p = subparsers.add_parser("mission", help="run a multiprocess simulated mission over Zenoh",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    _arguments(p)
    p.set_defaults(func=run)


def _arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mission", dest="mission_file", type=Path, metavar="FILE",
                   help="rehearse this mission file (TOML/JSON) unchanged: its AOI and holes, "
                        "nodes, law, t_back, limits, origin, roster, start and targets "
                        "(docs/MISSIONS.md)")
    p.add_argument("--start", metavar="X,Y",
                   help="with --mission: every robot starts here, local metres (default: a "
                        "robot's own start in the file, the file's start_m, the first node)")
    p.add_argument("--paper-scale", action="store_true",
                   help="50 robots, 16 nodes, 200 x 200 cells, 2000 steps")
    for name in ("width_cells", "height_cells", "nodes", "robots", "steps", "targets", "seed"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, dest=name)
    for name in ("cell_m", "gate_radius_m", "time_scale", "speed_m_s", "sensor_range_m",
                 "link_range_m"):
        p.add_argument(f"--{name.replace('_', '-')}", type=float, dest=name)
    p.add_argument("--law", choices=list(LAWS))
    p.add_argument("--t-back", dest="t_back",
                   help="steps, inf, dynamic, swarm (t_back on the history the nodes keep), "
                        "or stale (the search until the map is stale)")
    p.add_argument("--clock", choices=["stepped", "realtime"])
    p.add_argument("--vehicle", choices=["sim", "mavlink"],
                   help="mavlink: one sim.mavlink_vehicle per robot, driven through the "
                        "MAVLink adapter (on the realtime clock, chosen for it)")
    p.add_argument("--secure", choices=["off", "mtls", "password"],
                   help="authenticate every process as a deployed fleet does (swarm-fleet "
                        "credentials in OUT/credentials, the fleet ACL); default off")
    p.add_argument("--network", choices=["loopback", "netns"],
                   help="netns (Linux, root): every process in its own network namespace, "
                        "the nodes on one bridge, each robot's link to a node up only within "
                        "link_range_m of it; default loopback")
    p.add_argument("--abort-on-failure", action="store_true",
                   help="end the mission when any robot process dies (default: go on without "
                        "it and report the loss)")
    p.add_argument("--restart-nodes", action="store_true",
                   help="restart a node server that dies, as systemd does in the field")
    p.add_argument("--no-decisions", dest="record_decisions", action="store_const", const=False,
                   help="do not record every law decision (smaller logs)")
    p.add_argument("--durable-writes", action="store_const", const=True,
                   help="sync ledgers, node stores and recordings to disk at every write, as "
                        "the field does (slower; default: written, not synced)")
    p.add_argument("--no-prefork", dest="prefork", action="store_const", const=False,
                   help="start every process afresh, as systemd does in the field, not forked "
                        "from a warmed parent (slower to start)")
    p.add_argument("--out", type=Path, default=Path("runs/mission"),
                   help="directory for configs, stores, recordings and logs")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--station", nargs="?", const=8765, type=int, metavar="PORT",
                   help="also run swarm-station, the live mission for Foxglove, on "
                        "ws://127.0.0.1:PORT (default 8765)")


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    fields: dict[str, Any] = dict(PAPER_SCALE) if args.paper_scale else {}
    for name in Scenario.model_fields:
        v = getattr(args, name, None)
        if v is not None:
            fields[name] = v
    if isinstance(fields.get("t_back"), str) and fields["t_back"] not in ADAPTIVE:
        try:
            fields["t_back"] = float(fields["t_back"])
        except ValueError:
            raise ConfigError(f"--t-back={fields['t_back']!r}: steps, inf, dynamic, "
                              f"swarm or stale") from None
    if fields.get("vehicle") == "mavlink":
        if fields.get("clock") == "stepped":
            raise ConfigError("--clock stepped: a MAVLink vehicle runs on the realtime clock "
                              "(its autopilot keeps its own time)")
        fields["clock"] = "realtime"
    start = parse_xy("start", args.start) if args.start else None
    try:
        if args.mission_file is not None:
            if args.paper_scale:
                raise ConfigError("--paper-scale: the mission file sets the mission")
            scenario: Scenario = file_scenario(args.mission_file, fields, start)
        elif start is not None:
            raise ConfigError("--start: needs --mission (the rectangle starts at its centre)")
        else:
            scenario = Scenario.model_validate(fields)
        load_mission(scenario.mission_document())
    except ValidationError as exc:
        raise ConfigError(describe_validation_error(exc)) from None
    except PheromoneError as exc:
        raise ConfigError(str(exc)) from None
    return scenario


def runner_from_args(args: argparse.Namespace) -> MissionRunner:
    scenario = scenario_from_args(args)
    out = args.out / time.strftime("%Y%m%d-%H%M%S")
    return MissionRunner(scenario, out, abort_on_failure=args.abort_on_failure,
                         restart_nodes=args.restart_nodes, station_port=args.station,
                         quiet=args.json)


def run(args: argparse.Namespace) -> int:
    try:
        with stop_signals():
            runner = runner_from_args(args)
            summary = runner.run()
    except ConfigError as exc:
        print(f"swarm-sim mission: {exc}", file=sys.stderr)
        return 2
    except MissionError as exc:
        print(f"swarm-sim mission: {exc}", file=sys.stderr)
        return 1
    except MissionStopped as exc:
        print(f"swarm-sim mission: stopped by {exc}; every process stopped", file=sys.stderr)
        return 128 + exc.signum
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(format_summary(summary))
    return 0


def format_summary(s: dict) -> str:
    sc = s["scenario"]
    found = ", ".join(f"{t}@{v['step']}" for t, v in s["targets_found"].items()) or "none"
    return "\n".join([
        f"mission {sc['mission']}: {sc['robots']} robots, {sc['nodes']} nodes, "
        f"{sc['width_cells']}x{sc['height_cells']} cells, {s['steps']} steps, {sc['clock']} clock,"
        f" law {sc['law']}, t_back {sc['t_back']}"
        + (f", secured ({sc['secure']})" if sc.get("secure", "off") != "off" else ""),
        f"coverage {s['coverage']:.3f}",
        f"exchanges {s['exchanges']} (ok {s['exchanges_ok']}, refused {s['refusals']}, "
        f"errors {s['errors']}, timeouts {s['timeouts']})",
        f"bytes per exchange: up {s['bytes_up_mean']:.0f}, down {s['bytes_down_mean']:.0f}",
        f"exchange latency p50 {s['latency_p50_s'] * 1e3:.1f} ms, "
        f"p99 {s['latency_p99_s'] * 1e3:.1f} ms",
        f"targets found {len(s['targets_found'])}/{sc['targets']}: {found}",
        f"idleness over the mission: average {s['idleness_mean_steps']:.1f} steps, "
        f"worst {s['idleness_max_steps']:.0f} steps",
        f"node map versions {sorted({v['map_version'] for v in s['nodes'].values()})}",
        *(f"lost {x['robot_id']} after step {x['last_step']} ({x['at_s']:.1f} s into the run, "
          f"exit {x['exit_code']}): {len(x['undelivered_deltas'])} deltas "
          f"({x['undelivered_cells']} cells) undelivered" for x in s["lost"]),
        *([f"links: {sum(s['network']['link_ups'].values())} came up, "
           f"{sum(s['network']['reconnects'].values())} reconnections"] if "network" in s else []),
        f"wall {s['wall_s']:.1f} s (run {s['run_s']:.1f} s); recordings in {s['out_dir']}",
    ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="swarm-sim mission", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    _arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
