"""The mission runner never leaves processes behind, and a swarm survives losing members
(real processes over Zenoh): SIGTERM and SIGHUP stop ``swarm-sim mission`` as Ctrl-C does; a
runner SIGKILLed takes its children with it (PR_SET_PDEATHSIG); a robot process that dies is
reported lost while the mission goes on; a node that dies is restarted with
``--restart-nodes``; several missions started at once do not collide on ports."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol.errors import ConfigError
from sim.mission import MissionRunner
from sim.mission_cli import format_summary
from sim.mission_procs import MissionError, free_port, mission_host
from sim.mission_scenario import Scenario

SMALL = ["--width-cells", "12", "--height-cells", "12", "--nodes", "1", "--robots", "2",
         "--targets", "0", "--no-decisions"]


def processes_under(root: Path) -> list[int]:
    """Pids of live processes whose command line names a file under ``root`` (the node
    servers and robot agents of a mission started there: ``--config root/...``)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            state = (proc / "stat").read_text().split()[2]
        except OSError:
            continue
        if str(root) in cmdline and "--config" in cmdline and state != "Z":
            pids.append(int(proc.name))
    return pids


def wait_none_under(root: Path, timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while (left := processes_under(root)) and time.monotonic() < deadline:
        time.sleep(0.2)  # polling /proc for the children to be gone
    return left


def start_runner(out: Path, *flags: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sim.mission_cli", *SMALL, "--out", str(out),
                             *flags], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_running(runner: subprocess.Popen) -> str:
    """The runner's "... running" line (stderr): every node and robot holds its token."""
    assert runner.stderr is not None
    for line in runner.stderr:
        if " running " in line:
            return line
    raise AssertionError(f"the runner ended before running: {runner.wait()}")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_stop_the_mission_and_every_process(tmp_path, sig):
    runner = start_runner(tmp_path, "--steps", "100000")
    try:
        wait_running(runner)
        assert len(processes_under(tmp_path)) == 3
        runner.send_signal(sig)
        assert runner.wait(timeout=60) == 128 + sig
        assert runner.stderr is not None
        err = runner.stderr.read().strip()
        assert err == f"swarm-sim mission: stopped by {sig.name}; every process stopped", err
        assert processes_under(tmp_path) == []
        assert len(list(tmp_path.glob("**/*.mcap"))) == 3  # each stopped cleanly and recorded
    finally:
        runner.kill()
        runner.wait()


def test_a_runner_killed_hard_takes_its_children_with_it(tmp_path):
    runner = start_runner(tmp_path, "--steps", "100000")
    try:
        wait_running(runner)
        children = processes_under(tmp_path)
        assert len(children) == 3
        runner.kill()  # SIGKILL: no handler runs, only the kernel's PR_SET_PDEATHSIG
        runner.wait()
        assert wait_none_under(tmp_path, timeout_s=30) == []
    finally:
        for pid in processes_under(tmp_path):  # only if the test failed
            os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
def test_missions_started_at_once_do_not_collide(tmp_path):
    runners = [start_runner(tmp_path / f"m{k}", "--nodes", "4", "--steps", "30")
               for k in range(3)]
    try:
        for r in runners:
            out, err = r.communicate(timeout=240)
            assert r.returncode == 0, err
            assert "coverage" in out
    finally:
        for r in runners:
            r.kill()
            r.wait()


def test_a_directory_holding_another_missions_recordings_is_refused(tmp_path):
    """The summary reads every recording under the mission's directory: two missions in one
    would be summed as one (as a bench run twice with the same ``--out`` once was)."""
    earlier = tmp_path / "m" / "robots" / "r01" / "r01.mcap"
    earlier.parent.mkdir(parents=True)
    earlier.write_bytes(b"")
    with pytest.raises(ConfigError, match=r"holds another mission's recordings .*r01\.mcap"):
        MissionRunner(Scenario(mission="t-reuse", nodes=1, robots=1, steps=5), tmp_path / "m").run()
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["m", "r01", "r01.mcap", "robots"]


def test_no_port_is_handed_out_twice_in_a_process():
    """A mission's routers' ports come from ``free_port`` on its host, and the hosts of one
    process repeat (``mission_host``): a port handed out but not yet listened on must not be
    handed out again. 600 draws from the ~16k ports below the ephemeral range would repeat
    one with probability 1 - 1e-5 if each draw checked only that the port binds."""
    host = mission_host()
    ports = [free_port(host=host) for _ in range(600)]
    assert len(set(ports)) == len(ports)


def seal_one_unsent(ledger: Path) -> dict:
    """Make the dead robot's ledger hold one more sealed delta, unacknowledged, as the agent
    writes it when it dies between sealing a delta and its node's reply (the kill at a step's
    boundary finds every exchange answered). Returns that delta."""
    doc = json.loads(ledger.read_text())
    delta = {"robot_id": "r02", "seq": doc["next_seq"], "first_step": doc["next_step"],
             "last_step": doc["next_step"], "cells": [20, 21], "values": [1.0, 1.0]}
    doc.update(next_seq=doc["next_seq"] + 1, next_step=doc["next_step"] + 1,
               pending=[*doc["pending"], delta])
    ledger.write_text(json.dumps(doc))
    return delta


LOSS = Scenario(mission="t-loss", width_cells=16, height_cells=16, nodes=4, robots=3, steps=80,
                law="local", t_back=8.0, targets=0, record_decisions=False,
                exchange_timeout_s=1.0)
KILL_ROBOT_AT, KILL_NODE_AT = 30, 45


def test_the_swarm_goes_on_without_a_lost_robot_and_a_node_is_restarted(tmp_path):
    sealed_unsent: dict = {}

    def on_step(step, fleet):
        if step == KILL_ROBOT_AT:
            fleet.procs.signal("r02", signal.SIGKILL)  # the runner has to notice by itself
            fleet.procs.children["r02"].popen.wait()
            sealed_unsent.update(seal_one_unsent(fleet.root / "robots" / "r02" / "ledger.json"))
        if step == KILL_NODE_AT:
            fleet.procs.signal("n02", signal.SIGKILL)

    runner = MissionRunner(LOSS, tmp_path / "m", on_step=on_step, restart_nodes=True)
    s = runner.run()
    assert s["steps"] == LOSS.steps and s["converged"]
    assert [x["robot_id"] for x in s["lost"]] == ["r02"], s["lost"]
    lost = s["lost"][0]
    assert lost["exit_code"] == -signal.SIGKILL
    # killed before anyone took step KILL_ROBOT_AT, at the last tick granted before it
    assert 0 < lost["last_step"] < KILL_ROBOT_AT, lost
    # What the lost robot's ledger still held is reported undelivered; with what the nodes hold
    # of it, that is every delta it sealed: nothing it made is lost unaccounted.
    assert lost["undelivered_deltas"] == [sealed_unsent["seq"]], lost
    assert lost["undelivered_cells"] == len(sealed_unsent["cells"]), lost
    held = {seq for lo, hi in runner.final_status["n01"].version.get("r02", [])
            for seq in range(lo, hi + 1)}
    assert held | {sealed_unsent["seq"]} == set(range(1, sealed_unsent["seq"] + 1)), held
    assert s["robots_remaining"] == 2 and s["node_restarts"] == {
        "n01": 0, "n02": 1, "n03": 0, "n04": 0}
    assert s["exit_codes"]["r02"] == -signal.SIGKILL
    assert all(c == 0 for n, c in s["exit_codes"].items() if n != "r02"), s["exit_codes"]
    assert "lost r02 after step" in format_summary(s)
    assert s["coverage"] > 0.2


def test_abort_on_failure_ends_the_mission_when_a_robot_dies(tmp_path):
    scenario = LOSS.model_copy(update={"mission": "t-abort", "robots": 2, "nodes": 1})

    def on_step(step, fleet):
        if step == 5:
            fleet.procs.signal("r01", signal.SIGKILL)

    runner = MissionRunner(scenario, tmp_path / "m", on_step=on_step, abort_on_failure=True)
    with pytest.raises(MissionError, match="r01 exited with code -9"):
        runner.run()
    assert processes_under(runner.fleet.root) == []
