"""The agent's exchange against a real node server: refused outside the gate, timed out
while the node is stopped (SIGSTOP), and nothing lost: the next exchange carries every
unacknowledged delta and the node counts each once."""

from __future__ import annotations

import json
import signal

from helpers_agent import agent_with_one_delta
from mcap.reader import make_reader

from adapters.base import PositionFix
from protocol.config import load_document, load_mission
from robot_agent.config import AgentConfig, SimSettings
from robot_agent.ledger import Ledger
from robot_agent.link import Link
from runtime.settings import open_session, zenoh_config
from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-agent", width_cells=10, height_cells=10, nodes=1, robots=1)


def _fix(x_m, y_m) -> PositionFix:
    return PositionFix(x_m=x_m, y_m=y_m, depth_m=0.0, accuracy_m=0.0, time_s=0.0, source="sim")


def test_delta_survives_a_refused_and_a_timed_out_exchange(make_fleet, tmp_path):
    fleet = make_fleet(SCENARIO)
    fleet.start_node("n01")
    swarm = fleet.client()
    swarm.wait_alive("node", ["n01"], timeout_s=20, procs=fleet.procs)
    mission = load_mission(load_document(fleet.mission_file))
    node = json.loads(fleet.mission_file.read_text())["nodes"][0]
    x, y = SCENARIO.start_xy_m()
    config = AgentConfig(robot_id="r01", mission_file=fleet.mission_file,
                         connect=fleet.endpoints, state_dir=tmp_path / "r01",
                         record=tmp_path / "r01.mcap",
                         sim=SimSettings(start_x_m=x, start_y_m=y), exchange_timeout_s=1.0)
    recorder = config.open_recorder(mission.mission)
    with open_session(zenoh_config("client", [], config.connect), "test") as session:
        # a route wait of 1 s: the node stays stopped for less than its 2 s lease
        link = Link(session, mission.mission, "r01", route_wait_s=1.0).open()
        agent = agent_with_one_delta(config, mission, link, recorder, x, y)

        assert agent.exchange("n01", _fix(node["x_m"] + 6.0, node["y_m"])) == "refused"
        assert list(agent.ledger.pending) == [1]

        fleet.procs.freeze("n01")
        try:
            assert agent.exchange("n01", _fix(node["x_m"], node["y_m"])) == "timeout"
        finally:
            fleet.procs.signal("n01", signal.SIGCONT)
        assert list(agent.ledger.pending) == [1]
        # the node answers the agent again before the next exchange
        assert link.wait_route("n01", 15.0), "the agent did not reach the resumed node again"

        agent.deposit((5, 5))
        agent.ledger.seal(1.0)
        # 1 s was for the stopped node; an answer under a loaded machine may take longer
        agent.config = config.model_copy(update={"exchange_timeout_s": 10.0})
        assert agent.exchange("n01", _fix(node["x_m"], node["y_m"] + 4.0)) == "ok"
        assert agent.ledger.pending == {}
        link.close()
    recorder.close()
    status = swarm.status("n01", include_map=True)
    assert status.version == {"r01": [(1, 2)]}
    assert status.map_total == 4.0  # every deposit once, though delta 1 went three times
    with open(config.record, "rb") as f:
        outcomes = [json.loads(m.data)["outcome"]
                    for _s, c, m in make_reader(f).iter_messages() if c.topic.endswith("/exchange")]
    assert outcomes == ["refused", "timeout", "ok"]


def test_the_ledger_numbers_the_steps_of_its_deltas_across_restarts(tmp_path):
    """One step per deposit, kept in ledger.json: a restarted agent carries on from its last
    step, and the deposits it had not sealed yet go into its next delta."""
    path = tmp_path / "ledger.json"
    ledger = Ledger("r01", path, deposit_k=2.0)
    assert ledger.last_step == 0
    for cell in (13, 14, 13):
        ledger.deposited(cell)
    ledger.seal(2.0)
    ledger.deposited(15)  # not sealed when the agent dies
    again = Ledger("r01", path, deposit_k=2.0)
    assert again.last_step == 4
    again.deposited(16)
    again.seal(2.0)
    got = [(d.seq, d.first_step, d.last_step, d.cells, d.values) for d in again.outgoing()]
    assert got == [(1, 1, 3, [13, 14], [4.0, 2.0]), (2, 4, 5, [15, 16], [2.0, 2.0])]
    # a ledger.json of an earlier version (no steps): each delta its deposits' worth
    doc = json.loads(path.read_text())
    for d in doc["pending"]:
        del d["first_step"], d["last_step"]
    del doc["next_step"], doc["unsealed"]
    path.write_text(json.dumps(doc))
    old = Ledger("r01", path, deposit_k=2.0)
    assert [(d.first_step, d.last_step) for d in old.outgoing()] == [(1, 3), (4, 5)]
    assert old.next_step == 6


def test_the_ledger_journal_keeps_each_deposit_and_survives_a_torn_line(tmp_path):
    """Deposits between seals go into ledger.journal, one synced line each: a reader takes
    the consecutive lines after ledger.json's last step, and stops at a torn or stale one."""
    from robot_agent.ledger import journal_path

    path = tmp_path / "ledger.json"
    ledger = Ledger("r01", path)
    for cell in (3, 4, 5):
        ledger.deposited(cell)
    assert json.loads(path.read_text())["unsealed"] == [3]  # the first one opens the journal
    assert Ledger("r01", path).unsealed == [3, 4, 5]
    ledger.seal(1.0)
    assert Ledger("r01", path).unsealed == [] and Ledger("r01", path).last_step == 3
    ledger.deposited(6)
    ledger.deposited(7)
    raw = journal_path(path).read_bytes()
    journal_path(path).write_bytes(raw[:raw.index(b"\n") + 5])  # the second line torn
    again = Ledger("r01", path)
    assert again.unsealed == [6] and again.last_step == 4
    # a journal left from before ledger.json was written (a crash between the two): skipped
    ledger.seal(1.0)
    journal_path(path).write_bytes(raw)
    assert Ledger("r01", path).unsealed == [] and Ledger("r01", path).last_step == 5
    ledger.close()


def test_a_ledger_without_sync_keeps_each_deposit_without_syncing(tmp_path, monkeypatch):
    """``durable_writes = false`` (a simulated mission): every deposit and seal is written to
    the kernel before it returns, so a reader (a restarted agent) finds it, and nothing is
    synced; a ledger with sync syncs each deposit."""
    import os

    synced: list[int] = []
    monkeypatch.setattr(os, "fdatasync", lambda fd: synced.append(fd))
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(fd))
    path = tmp_path / "ledger.json"
    ledger = Ledger("r01", path, sync=False)
    for cell in (3, 4, 5):
        ledger.deposited(cell)
    assert Ledger("r01", path).unsealed == [3, 4, 5]
    ledger.seal(1.0)
    assert Ledger("r01", path).pending[1].cells == [3, 4, 5]
    assert synced == []
    ledger.close()
    durable = Ledger("r02", tmp_path / "durable.json")
    for cell in (3, 4):
        durable.deposited(cell)
    assert len(synced) >= 2
    durable.close()
