"""The mission runner of ``swarm-sim mission`` (the command: sim/mission_cli.py): it starts
a simulated swarm's node servers and robot agents, runs them on the stepped or the realtime
clock, deals with the robots lost and the nodes that die, stops every process and summarises
the recordings. ``python -m sim.mission_cli`` runs the command.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path

import zenoh

from protocol import keys
from protocol.config import ConfigError, load_mission
from protocol.messages import StatusReply, Tick, encode
from runtime.lifecycle import Lifecycle
from sim.mission_fleet import Fleet
from sim.mission_procs import MissionError, SwarmClient, mission_host
from sim.mission_scenario import Scenario
from sim.mission_steps import Progress
from sim.mission_summary import summarize
from sim.progress import progress as progress_bar

READY_TIMEOUT_S = 120.0
"""Paper scale starts 66 Python processes on two cores: give them time (this is a ceiling,
not a sleep: the runner proceeds as soon as every liveliness token is there)."""
TICK_RESEND_S = 2.0
STEP_TIMEOUT_S = 120.0
MAX_GRANT_TICKS = 100
"""The most ticks granted at once, even where no robot will exchange (t_back = inf): each
grant must end within ``STEP_TIMEOUT_S``, and the progress bar moves with the grants."""

PAPER_SCALE = {"width_cells": 200, "height_cells": 200, "nodes": 16, "robots": 50,
               "steps": 2000}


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
    """Start, run and stop one simulated mission; ``on_step(step, fleet)`` runs before any
    robot takes step ``step``, for each step (tests use it to kill and restart nodes
    mid-mission).

    A robot process that dies is a lost member of the swarm: the mission goes on without it
    and the summary reports the loss (``lost``), unless ``abort_on_failure``. A node that
    dies ends the mission, unless ``restart_nodes``: then it is restarted as systemd would
    (``Restart=on-failure``). ``quiet``: no progress bar (there is none without a terminal
    either). ``lockstep``: the stepped clock grants one tick at a time, not up to the next
    tick at which a robot may exchange (the same exchanges, in the same order of ticks)."""

    def __init__(self, scenario: Scenario, out_dir: Path,
                 on_step: Callable[[int, Fleet], None] | None = None, *,
                 abort_on_failure: bool = False, restart_nodes: bool = False,
                 station_port: int | None = None, quiet: bool = False,
                 lockstep: bool = False) -> None:
        self.quiet = quiet
        self.lockstep = lockstep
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
        # Each tick granted lets the robots take every tick up to it: up to the next one at
        # which one of them may exchange (Progress.horizon), one tick at a time in lockstep.
        try:
            step = granted = 0
            while True:
                for k in range(granted, step + 1):
                    if self.on_step is not None:
                        self.on_step(k, self.fleet)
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
                if step == self.scenario.steps:
                    break
                granted = step + 1
                step = step + 1 if self.lockstep else min(
                    self.scenario.steps, step + MAX_GRANT_TICKS, progress.horizon(step))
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
