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
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import zenoh
from pydantic import ValidationError

from pheromone.errors import PheromoneError
from pheromone.laws import LAWS
from pheromone.tback import ADAPTIVE
from protocol import keys
from protocol.config import ConfigError, describe_validation_error, load_mission
from protocol.messages import StatusReply, StepDone, Tick, WireError, decode, encode
from runtime.lifecycle import Lifecycle
from sim.cli import parse_xy
from sim.mission_file import file_scenario
from sim.mission_fleet import Fleet
from sim.mission_procs import MissionError, SwarmClient, mission_host
from sim.mission_scenario import Scenario
from sim.mission_summary import summarize
from sim.progress import progress as progress_bar

READY_TIMEOUT_S = 120.0
"""Paper scale starts 66 Python processes on two cores: give them time (this is a ceiling,
not a sleep: the runner proceeds as soon as every liveliness token is there)."""
TICK_RESEND_S = 2.0
STEP_TIMEOUT_S = 120.0


class Progress:
    """The latest step each robot reported (``keys.robot_step``).

    One subscriber per robot, on its concrete key: under the fleet ACL a robot learns only of
    subscriptions within its own keys, and its publisher sends nothing to a wildcard one
    (declared by :meth:`subscribe`, undeclared by :meth:`close`)."""

    def __init__(self, mission: str, robots: list[str]) -> None:
        self.mission = mission
        self.steps = dict.fromkeys(robots, -1)
        self._cond = threading.Condition()
        self._subs: list[Any] = []

    def subscribe(self, session: zenoh.Session) -> None:
        self._subs = [session.declare_subscriber(keys.robot_step(self.mission, r), self._on)
                      for r in self.steps]

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            done = decode(sample.payload.to_bytes(), StepDone)
        except WireError:
            return
        with self._cond:
            if done.robot_id in self.steps and done.step > self.steps[done.robot_id]:
                self.steps[done.robot_id] = done.step
                self._cond.notify_all()

    def wait_all(self, step: int, timeout_s: float) -> bool:
        """True once every robot reported ``step``; False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while min(self.steps.values(), default=step) < step:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def drop(self, robot_id: str) -> int:
        """Stop waiting for a lost robot; the last step it reported."""
        with self._cond:
            last = self.steps.pop(robot_id, -1)
            self._cond.notify_all()
            return last

    def least(self) -> int:
        """The step every robot still running has reported (-1: not all have started)."""
        with self._cond:
            return min(self.steps.values(), default=-1)

    def behind(self, step: int) -> list[str]:
        with self._cond:
            return sorted(r for r, s in self.steps.items() if s < step)

    def close(self) -> None:
        subs, self._subs = self._subs, []
        for sub in subs:
            with suppress(zenoh.ZError):
                sub.undeclare()


class MissionStopped(BaseException):
    """SIGTERM, SIGHUP or SIGINT reached the runner: the mission stops as at its end.

    A BaseException, as KeyboardInterrupt is: raised wherever the main thread happens to be,
    it must not be swallowed by a library's ``except Exception`` (tqdm's, around starting its
    monitor thread, turned a SIGHUP into a warning and the mission ran on)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextmanager
def stop_signals() -> Iterator[None]:
    """Turn the first SIGTERM, SIGHUP or SIGINT into :class:`MissionStopped` (the run's
    ``finally`` then stops every process); later ones are ignored, so that nothing interrupts
    the stopping. Main thread only (Python delivers signals there)."""
    caught = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)

    def handler(signum: int, _frame: object) -> None:
        for s in caught:
            signal.signal(s, signal.SIG_IGN)
        raise MissionStopped(signum)

    previous = {s: signal.signal(s, handler) for s in caught}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def make_fleet(scenario: Scenario, root: Path) -> Fleet:
    """The fleet of a mission runner: on its own loopback address, or (``network`` "netns")
    in network namespaces."""
    if scenario.network == "netns":
        from sim.netns import available  # Linux only
        from sim.netns_fleet import NetnsFleet

        if (why := available()) is not None:
            raise ConfigError(f"--network netns: {why}")
        return NetnsFleet(scenario, root)
    return Fleet(scenario, root, host=mission_host())


class MissionRunner:
    """Start, run and stop one simulated mission; ``on_step(step, fleet)`` runs before each
    tick (tests use it to kill and restart nodes mid-mission).

    A robot process that dies is a lost member of the swarm: the mission goes on without it
    and the summary reports the loss (``lost``), unless ``abort_on_failure``. A node that
    dies ends the mission, unless ``restart_nodes``: then it is restarted as systemd would
    (``Restart=on-failure``). ``quiet``: no progress bar (there is none without a terminal
    either)."""

    def __init__(self, scenario: Scenario, out_dir: Path,
                 on_step: Callable[[int, Fleet], None] | None = None, *,
                 abort_on_failure: bool = False, restart_nodes: bool = False,
                 station_port: int | None = None, quiet: bool = False) -> None:
        self.quiet = quiet
        self.station_port = station_port  # swarm-station on this port (None: none)
        self.scenario = scenario
        self.fleet = make_fleet(scenario, out_dir)
        self.on_step = on_step
        self.abort_on_failure = abort_on_failure
        self.restart_nodes = restart_nodes
        self.grid = load_mission(scenario.mission_document()).grid
        self.final_status: dict = {}
        self.lost: list[dict] = []
        self._t_run = time.monotonic()

    def run(self) -> dict:
        sc, fleet = self.scenario, self.fleet
        t0 = time.monotonic()
        root = MissionRoot(self)
        try:
            root.configure()
            root.activate()
            swarm, progress = root.swarm, root.progress
            self._t_run = time.monotonic()
            if sc.clock == "stepped":
                self._stepped(root.clock, progress)
            else:
                self._realtime(progress)
            run_s = time.monotonic() - self._t_run
            progress.close()
            self._watch(progress)
            swarm.wait_alive("node", sc.node_ids, READY_TIMEOUT_S, fleet.procs)  # restarted ones
            converged = self._converge(swarm)
            nodes = self.final_status = {n: _status(swarm, n) for n in sc.node_ids}
        finally:
            restarts = dict(fleet.procs.restarts)
            root.shutdown()
        codes = root.exit_codes
        summary = summarize(fleet.recordings(), self.grid, sc.start_cell())
        summary.update({
            "scenario": sc.model_dump(), "wall_s": time.monotonic() - t0, "run_s": run_s,
            "exit_codes": codes, "converged": converged, "lost": self.lost,
            "robots_remaining": sc.robots - len(self.lost),
            "node_restarts": restarts,
            "nodes": {n: {"map_version": s.map_version, "robots_seen": len(s.robots_seen),
                          "targets": len(s.targets)} for n, s in nodes.items()},
            "registry": [t.model_dump() for t in next(iter(nodes.values())).targets],
            "out_dir": str(fleet.root),
        })
        summary.update(fleet.link_summary())
        return summary

    def _watch(self, progress: Progress) -> None:
        """Deal with the processes that died: a robot is lost (or ends the mission, with
        ``abort_on_failure``), a node ends it (a supervised one is being restarted)."""
        for child in self.fleet.procs.reap():
            rc = child.popen.returncode
            if child.name not in self.scenario.robot_ids or self.abort_on_failure:
                raise MissionError(f"{child.name} exited with code {rc}: {child.tail()}")
            self.lost.append(self._loss(child.name, rc, progress.drop(child.name)))

    def _loss(self, robot_id: str, exit_code: int, last_step: int) -> dict:
        """When and how a robot was lost, and what it never delivered: the deltas its
        ledger still held (``robot_agent.ledger``: sealed, unacknowledged)."""
        pending: list[dict] = []
        ledger = self.fleet.root / "robots" / robot_id / "ledger.json"
        with suppress(OSError, ValueError, KeyError):
            pending = json.loads(ledger.read_text())["pending"]
        return {"robot_id": robot_id, "exit_code": exit_code, "last_step": last_step,
                "at_s": round(time.monotonic() - self._t_run, 3),
                "undelivered_deltas": [d["seq"] for d in pending],
                "undelivered_cells": sum(len(d["cells"]) for d in pending)}

    def _converge(self, swarm: SwarmClient, timeout_s: float = 30.0) -> bool:
        """Wait until every node reports the same version (replication and anti-entropy
        done); False if they still differ after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                versions = [swarm.status(n).version for n in self.scenario.node_ids]
                if all(v == versions[0] for v in versions):
                    return True
            except MissionError:  # a reply lost while a link (re)forms: ask again
                pass
            if time.monotonic() > deadline:
                return False
            time.sleep(0.2)  # polling the nodes' status: the signal itself, not a readiness sleep

    def _stepped(self, pub: zenoh.Publisher | None, progress: Progress) -> None:
        assert pub is not None
        # Tick 0 places the robots at the start; ticks 1..steps are the steps the bar counts.
        bar = progress_bar(self.scenario.steps, "mission", quiet=self.quiet, unit="step")
        try:
            for step in range(self.scenario.steps + 1):
                if self.on_step is not None:
                    self.on_step(step, self.fleet)
                deadline = time.monotonic() + STEP_TIMEOUT_S
                while True:
                    pub.put(encode(Tick(step=step)))
                    if progress.wait_all(step, TICK_RESEND_S):
                        break
                    self._watch(progress)
                    if time.monotonic() > deadline:
                        raise MissionError(f"robots {progress.behind(step)} stuck before "
                                           f"step {step}")
                bar.update(step - bar.n)
        finally:
            bar.close()

    def _realtime(self, progress: Progress) -> None:
        sc = self.scenario
        step_wall_s = 1.5 * sc.cell_m / sc.speed_m_s / sc.time_scale
        budget_s = STEP_TIMEOUT_S + 3 * step_wall_s * sc.steps
        deadline = time.monotonic() + budget_s
        # Over the slowest robot's steps (mission time), with the vehicles' simulated seconds
        # (wall time x time_scale): the robots report steps, not their clocks.
        with progress_bar(sc.steps, "mission", quiet=self.quiet, unit="step") as bar:
            while not progress.wait_all(sc.steps, 1.0):
                self._watch(progress)
                bar.set_postfix_str(f"sim {(time.monotonic() - self._t_run) * sc.time_scale:.0f} s",
                                    refresh=False)
                bar.update(min(max(0, progress.least()), sc.steps) - bar.n)
                if time.monotonic() > deadline:
                    raise MissionError(f"robots {progress.behind(sc.steps)} did not take "
                                       f"{sc.steps} steps in {budget_s:.0f} s")
            bar.set_postfix_str(f"sim {(time.monotonic() - self._t_run) * sc.time_scale:.0f} s",
                                refresh=False)
            bar.update(sc.steps - bar.n)


class MissionRoot(Lifecycle):
    """The runner's composition root: the fleet's process group (nodes, the station, then the
    robots), the runner's Zenoh clients, the robots' step subscribers and the stepped clock's
    publisher, opened in that order and closed in reverse: the clock and the subscribers
    before the clients' sessions, the robots stopped before the nodes (``Fleet.close``). The
    mission itself runs on the runner's main thread (signals end it there), between
    :meth:`activate` and :meth:`shutdown`."""

    name = "swarm-sim mission"

    def __init__(self, runner: MissionRunner) -> None:
        super().__init__(threading.Event())
        self.runner = runner
        self.exit_codes: dict[str, int] = {}
        sc = runner.scenario
        self.progress = Progress(sc.mission, sc.robot_ids)
        self.clock: zenoh.Publisher | None = None

    def on_configure(self) -> None:
        r, sc, fleet = self.runner, self.runner.scenario, self.runner.fleet
        fleet.open()
        self.parts.callback(self._close_fleet)
        for n in sc.node_ids:
            fleet.start_node(n)
            if r.restart_nodes:
                fleet.procs.supervise(n)
        self.swarm = fleet.client()
        self.swarm.wait_alive("node", sc.node_ids, READY_TIMEOUT_S, fleet.procs)
        if r.station_port is not None:  # stopped with the fleet
            start_station(fleet, r.station_port)

    def on_activate(self) -> None:
        sc, fleet = self.runner.scenario, self.runner.fleet
        self.control = fleet.control()
        extra = {"max_steps": sc.steps} if sc.clock == "realtime" else {}
        for r in sc.robot_ids:
            fleet.start_robot(r, **extra)
        self.progress.subscribe(self.control.session)
        self.parts.callback(self.progress.close)
        self.control.wait_alive("robot", sc.robot_ids, READY_TIMEOUT_S, fleet.procs)
        if sc.clock == "stepped":
            self.clock = self.control.session.declare_publisher(
                keys.clock(sc.mission), congestion_control=zenoh.CongestionControl.BLOCK)
            self.parts.callback(self.clock.undeclare)
        print(f"swarm-sim mission: {sc.nodes} nodes and {sc.robots} robots running "
              f"({sc.network} network); out {fleet.root}", file=sys.stderr, flush=True)

    def _close_fleet(self) -> None:
        self.exit_codes = self.runner.fleet.close()


def _status(swarm: SwarmClient, node_id: str, attempts: int = 3) -> StatusReply:
    """The node's status with its map; a reply lost once is asked for again."""
    for k in range(attempts):
        try:
            return swarm.status(node_id, include_map=True)
        except MissionError:
            if k == attempts - 1:
                raise
    raise AssertionError("unreachable")


# -- command line ---------------------------------------------------------------------------

PAPER_SCALE = {"width_cells": 200, "height_cells": 200, "nodes": 16, "robots": 50,
               "steps": 2000}


def start_station(fleet: Fleet, port: int) -> None:
    """``swarm-station`` on ``port`` watching the fleet (as operator "runner" when secured),
    recording to ``<out>/station/``; its output goes to ``<out>/logs/station.log``."""
    args = ["--mission-file", str(fleet.mission_file), "--port", str(port),
            "--record-dir", str(fleet.root / "station")]
    for ep in fleet.endpoints:
        args += ["--connect", ep]
    if (base := fleet.zenoh_base("runner")) is not None:
        args += ["--zenoh-config", str(base)]
    fleet.procs.start("station", "station", args)
    print(f"swarm-sim mission: station on ws://127.0.0.1:{port} (open it in Foxglove)",
          file=sys.stderr, flush=True)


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
