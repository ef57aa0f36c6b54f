"""Faults a deployed fleet survives, with real processes on 127.0.0.1 (``swarm-sim mission``'s
runner): a whole mission secured, a node server SIGKILLed again and again under systemd-style
supervision, the links of a buoy cut and restored while robots exchange, a node that stops
answering (SIGSTOP) for several visits of a robot, and (``-m slow``) a soak of several
simulated hours with every process's memory sampled."""

from __future__ import annotations

import json
import math
import signal
import statistics
import time
import tomllib
from pathlib import Path

import pytest
from helpers_oracle import RobotExchanges, assert_exactly_once, durable
from helpers_proxy import TcpProxy

from protocol.config import load_mission
from robot_agent.process import step_s
from runtime.security import LoginRefused, open_session_or_explain
from runtime.settings import zenoh_config
from sim.mission import MissionRunner
from sim.mission_cli import format_summary
from sim.mission_procs import free_port
from sim.mission_scenario import Scenario
from sim.mission_summary import robot_records


def _grid(scenario: Scenario):
    return load_mission(scenario.mission_document()).grid


def _same_maps(final_status: dict) -> bool:
    maps = [(tuple(s.map.cells), tuple(s.map.values)) for s in final_status.values()]
    return all(m == maps[0] for m in maps)


# -- a whole mission secured ----------------------------------------------------------------

def test_a_secured_mission_of_several_nodes_on_the_loopback_is_refused_in_one_line():
    with pytest.raises(ValueError, match="secured mission of 4 nodes needs --network netns"):
        Scenario(mission="t-sec", nodes=4, robots=2, secure="mtls")


@pytest.mark.parametrize("auth", ["mtls", "password"])
def test_a_whole_mission_runs_secured(tmp_path, auth):
    """One node on the loopback (several: tests/test_mission_netns.py, each robot linked to the
    node in reach)."""
    scenario = Scenario(mission=f"t-sec-{auth}", width_cells=20, height_cells=20, nodes=1,
                        robots=2, steps=120, law="local", t_back=15.0, targets=2,
                        record_decisions=False, secure=auth)
    refused = []

    def on_step(step, fleet):
        if step == 0:  # the routers take no one without the fleet's credentials
            with pytest.raises(LoginRefused, match="refused the Zenoh session") as exc:
                open_session_or_explain(zenoh_config("client", [], fleet.endpoints[:1]),
                                        "a stranger", connect_timeout_s=1)
            refused.append(str(exc.value))

    runner = MissionRunner(scenario, tmp_path / "m", on_step=on_step)
    s = runner.run()
    assert refused
    config = tomllib.loads((runner.fleet.root / "config" / "robot-r01.toml").read_text())
    assert config["zenoh_config"].endswith("credentials/r01/zenoh-r01.json5")
    assert all(e.startswith("tls/") for e in config["connect"])  # password: over TLS too
    assert s["exchanges_ok"] > 0 and s["steps"] == scenario.steps
    assert s["errors"] == 0 and s["refusals"] == 0 and s["timeouts"] == 0, format_summary(s)
    assert s["converged"] and _same_maps(runner.final_status)
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]
    assert s["scenario"]["secure"] == auth and f"secured ({auth})" in format_summary(s)


# -- a node server SIGKILLed repeatedly, restarted by its supervisor ------------------------

KILL_SCENARIO = Scenario(mission="t-kills", width_cells=16, height_cells=16, nodes=4, robots=4,
                         steps=160, law="local", t_back=8.0, targets=0, record_decisions=False,
                         exchange_timeout_s=1.0)
VICTIM = "n01"
"""The router of the runner and of robot r01: their clients fail over at every kill too."""
KILL_FROM, KILL_EVERY, KILL_UNTIL = 15, 25, 120
"""SIGKILL the victim at the first tick from KILL_FROM at which its incarnation has served an
exchange, then again at least KILL_EVERY ticks later, up to KILL_UNTIL."""
BACK_AFTER = 5
"""Ticks after a kill at which the mission waits for the restarted node: the robots meet it
dead for a few ticks, then serving until the next kill."""


def test_node_killed_repeatedly_under_supervision_loses_and_repeats_nothing(tmp_path):
    kills: list[tuple[int, int, set]] = []  # (tick, time_ns, store right after the kill)
    restarts: list[int] = []
    clients = []

    def on_step(step, fleet):
        if step == 0:
            fleet.procs.supervise(VICTIM)  # Restart=on-failure, as node-server@.service
            clients.append(fleet.client())
        swarm = clients[0]
        last = kills[-1][0] if kills else -KILL_EVERY
        if step == last + BACK_AFTER:  # the new incarnation serves (its token is back)
            swarm.wait_alive("node", [VICTIM], timeout_s=30, procs=fleet.procs)
        if (KILL_FROM <= step <= KILL_UNTIL and step >= last + KILL_EVERY
                and swarm.status(VICTIM).exchanges > 0):
            killed = time.monotonic()
            fleet.procs.kill(VICTIM)  # SIGKILL, reaped; the supervisor restarts it
            kills.append((step, time.time_ns(), set(durable(fleet.node_state_dir(VICTIM)))))
            swarm.wait_gone("node", [VICTIM], timeout_s=10, since=killed)
        if step == KILL_SCENARIO.steps:
            restarts.append(fleet.procs.restarts[VICTIM])

    runner = MissionRunner(KILL_SCENARIO, tmp_path / "m", on_step=on_step)
    summary = runner.run()
    assert len(kills) >= 3 and restarts == [len(kills)], [k[0] for k in kills]
    assert summary["converged"], summary["nodes"]
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]

    log = RobotExchanges.read(runner.fleet.recordings())
    # Durable: whatever the victim acknowledged before a SIGKILL was in its store right after.
    acked_before = [log.acked(VICTIM, before_ns=kill_ns) for _tick, kill_ns, _stored in kills]
    for (_tick, _kill_ns, stored), acked in zip(kills, acked_before, strict=True):
        assert acked <= stored
    # Each incarnation acknowledged something before it was killed (the schedule waits for an
    # exchange; the robots record theirs before they finish the tick).
    assert all(b - a for a, b in zip([set(), *acked_before[:-1]], acked_before, strict=True)), \
        [len(a) for a in acked_before]
    assert_exactly_once(runner.final_status, _grid(KILL_SCENARIO), log, must_hold=log.acked())


# -- a buoy's links cut and restored while the robots exchange ------------------------------

CUT_SCENARIO = Scenario(mission="t-cut", width_cells=16, height_cells=16, nodes=4, robots=2,
                        steps=140, law="local", t_back=10.0, targets=0, record_decisions=False,
                        exchange_timeout_s=0.5)
CUT_AT, HEAL_AT = 30, 100


def test_buoy_cut_off_mid_mission_catches_up_after_the_link_heals(tmp_path):
    """The nodes' ring n01-n02-n03-n04-n01: n03's two links (to n02, from n04) go through
    proxies; cutting both isolates n03 while the robots, the runner and their routers stay
    with the others. What the others applied meanwhile reaches n03 only after the heal."""
    proxies: list[TcpProxy] = []
    clients = []
    marks: dict[str, int] = {}

    def on_step(step, fleet):
        if step == 0:
            clients.append(fleet.client())
        swarm = clients[0]
        if step == CUT_AT:
            for p in proxies:
                p.cut()
            swarm.wait_gone("node", ["n03"], timeout_s=10)
            marks["cut"] = time.time_ns()
        elif step == HEAL_AT:
            marks["heal"] = time.time_ns()
            for p in proxies:
                p.heal()
            swarm.wait_alive("node", ["n03"], timeout_s=30, procs=fleet.procs)

    runner = MissionRunner(CUT_SCENARIO, tmp_path / "m", on_step=on_step)
    fleet = runner.fleet
    try:
        for n in ("n02", "n03"):  # the links n03 -> n02 and n04 -> n03
            proxies.append(TcpProxy(free_port(host=fleet.host), fleet.node_ports[n], fleet.host))
            fleet.link_ports[n] = proxies[-1].listen_port
        summary = runner.run()
    finally:
        for p in proxies:
            p.close()
    assert summary["converged"], summary["nodes"]
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    log = RobotExchanges.read(fleet.recordings())
    # New deltas the other nodes acknowledged while n03 was cut off (the robots idle between
    # ticks, so no exchange straddles the cut) reached n03 only after the heal.
    sent_before = {i for e in log.exchanges if e.log_ns < marks["cut"] for i in e.sent}
    during_cut = {i for e in log.exchanges if marks["cut"] < e.log_ns < marks["heal"]
                  for i in e.acked} - sent_before
    assert during_cut, "no robot delta was applied while n03 was cut off"
    stored = durable(fleet.node_state_dir("n03"))
    assert all(stored[i] * 1e9 >= marks["heal"] for i in during_cut)
    assert_exactly_once(runner.final_status, _grid(CUT_SCENARIO), log, must_hold=log.acked())
    assert _same_maps(runner.final_status)


# -- a robot whose node stops answering for several visits ----------------------------------

STOP_SCENARIO = Scenario(mission="t-stop", width_cells=21, height_cells=21, nodes=9, robots=1,
                         steps=90, law="local", t_back=3.0, targets=0, record_decisions=False,
                         exchange_timeout_s=0.5)
"""The robot starts on the centre node n05 and, 3 steps of search at a time, never gets
nearer another: n05 is its node. Its Zenoh client and the runner use n01's router."""
STOP_AT, CONT_AT = 20, 50


def test_robot_keeps_monitoring_while_its_node_hangs_and_delivers_later(tmp_path):
    marks: dict[str, int] = {}

    def on_step(step, fleet):
        if step == STOP_AT:
            fleet.procs.freeze("n05")
            marks["stop"] = time.time_ns()
        elif step == CONT_AT:
            fleet.procs.signal("n05", signal.SIGCONT)
            marks["cont"] = time.time_ns()

    runner = MissionRunner(STOP_SCENARIO, tmp_path / "m", on_step=on_step)
    summary = runner.run()
    assert summary["converged"], summary["nodes"]
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    assert summary["errors"] == 0 and summary["refusals"] == 0

    log = RobotExchanges.read(runner.fleet.recordings())
    assert {e.node_id for e in log.exchanges} == {"n05"}
    timed_out = [e for e in log.exchanges if e.outcome == "timeout"]
    assert len(timed_out) >= 3, [(e.outcome, e.log_ns) for e in log.exchanges]
    assert all(marks["stop"] < e.log_ns for e in timed_out)
    # Monitoring went on: a step and a deposit every tick, through the whole mission.
    deposits = [rec["step"] for path in runner.fleet.recordings()
                for _k, rec, _t in robot_records(path, {"deposit"})]
    assert sorted(deposits) == list(range(1, STOP_SCENARIO.steps + 1))
    # Delivered at a later visit: the first exchange after SIGCONT that got through
    # acknowledged every delta the timed-out ones carried.
    later = next(e for e in log.exchanges if e.outcome == "ok" and e.log_ns > marks["cont"])
    assert set().union(*(e.sent for e in timed_out)) <= later.acked
    # And exactly once in the network map, at every node.
    assert_exactly_once(runner.final_status, _grid(STOP_SCENARIO), log,
                        must_hold=set(log.deltas))


# -- soak -----------------------------------------------------------------------------------

SOAK_HOURS = 24.0
SOAK_SAMPLE_EVERY = 50
"""Ticks between two memory samples of every process."""


def memory_mb(pid: int) -> dict[str, float]:
    """VmRSS and RssShmem of a process, from /proc/<pid>/status (kB)."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name, _, value = line.partition(":")
        if name in ("VmRSS", "RssShmem"):
            fields[name] = int(value.split()[0]) / 1024
    return fields


@pytest.mark.slow
def test_soak_memory_stays_flat(tmp_path):
    """Every process's memory over a long stepped mission: the last quarter's median within
    +15 % or +30 MB of the second quarter's. Flatness is judged on private memory, VmRSS less
    RssShmem: pheronet turns Zenoh's shared memory off (``runtime.settings.zenoh_config``), but
    an operator's base config may turn it on, and then VmRSS counts each 16 MB pool once its
    pages are touched, a bounded step per peer that a deployment (one process per machine)
    never sees; both are reported."""
    base = Scenario(mission="t-soak", record_decisions=True)
    tick_s = step_s(load_mission(base.mission_document()), base.speed_m_s)
    scenario = base.model_copy(update={"steps": math.ceil(SOAK_HOURS * 3600 / tick_s)})
    samples: dict[str, list[dict[str, float]]] = {}

    def on_step(step, fleet):
        if step % SOAK_SAMPLE_EVERY == 0:
            for name, child in fleet.procs.children.items():
                samples.setdefault(name, []).append(memory_mb(child.popen.pid))

    summary = MissionRunner(scenario, tmp_path / "m", on_step=on_step).run()
    assert summary["converged"] and summary["errors"] == 0
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    report = {"simulated_h": scenario.steps * tick_s / 3600, "steps": scenario.steps,
              "wall_s": summary["wall_s"], "run_s": summary["run_s"], "mb": {}}
    grew = []
    for name, series in sorted(samples.items()):
        row = {}
        for kind, xs in (("rss", [m["VmRSS"] for m in series]),
                         ("private", [m["VmRSS"] - m["RssShmem"] for m in series])):
            q = len(xs) // 4
            mid, end = statistics.median(xs[q:2 * q]), statistics.median(xs[3 * q:])
            row[kind] = {"start": xs[0], "mid": mid, "end": end, "max": max(xs)}
            if kind == "private" and end > mid + max(0.15 * mid, 30.0):
                grew.append(name)
        report["mb"][name] = row
    print(json.dumps(report, indent=1))
    (tmp_path / "soak.json").write_text(json.dumps({**report, "samples_mb": samples}, indent=1))
    assert not grew, report
