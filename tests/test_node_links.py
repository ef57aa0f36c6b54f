"""Node servers whose links misbehave, over real Zenoh through TCP forwarders on 127.0.0.1:

- three nodes, one peer link stalled (the forwarder stops reading: the sending router's
  queue to that peer fills up): robots at the other nodes keep exchanging (replication is
  published with congestion control DROP, apart from the exchange); their latency p50/p99 is
  printed, not asserted; once the link flows again anti-entropy repairs the stalled node;
- a long partition that leaves more than one sync chunk to repair, at two of three nodes:
  the repair asks for each chunk once per lagging node (plus the periodic rounds), not
  geometrically.
"""

from __future__ import annotations

import json
import math
import statistics
import threading
import time

import numpy as np
from helpers_proxy import TcpProxy
from helpers_wire import wire_delta

from protocol import keys
from protocol.config import load_mission
from protocol.messages import ExchangeReply, ExchangeRequest, Fix, decode, encode
from sim.mission_fleet import Fleet
from sim.mission_procs import SwarmClient, endpoint, free_port
from sim.mission_scenario import Scenario


class StallingProxy(TcpProxy):
    """A forwarder that can stop forwarding without closing anything (``stall``), as a radio
    link that fades does, and ``flow`` again."""

    def __init__(self, listen_port: int, target_port: int) -> None:
        self.flowing = threading.Event()
        self.flowing.set()
        super().__init__(listen_port, target_port)

    def stall(self) -> None:
        self.flowing.clear()

    def flow(self) -> None:
        self.flowing.set()

    def _pump(self, src, dst) -> None:  # type: ignore[override]
        import contextlib
        import socket
        try:
            while data := src.recv(65536):
                self.flowing.wait()
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)


def with_limits(fleet: Fleet, **limits) -> dict:
    doc = json.loads(fleet.mission_file.read_text())
    doc["limits"] = limits
    fleet.mission_file.write_text(json.dumps(doc))
    return doc


def interior_cells(doc: dict) -> np.ndarray:
    return np.flatnonzero(load_mission(doc).grid.accessible.ravel())


class Robot:
    """A test robot: exchanges at one node, a new delta of ``cells`` each time."""

    def __init__(self, swarm: SwarmClient, mission: str, robot_id: str, node: dict,
                 cells: np.ndarray) -> None:
        self.swarm, self.mission, self.robot_id, self.node = swarm, mission, robot_id, node
        self.cells = cells
        self.seq = 0
        self.latencies_s: list[float] = []

    def exchange(self, n_cells: int) -> ExchangeReply:
        self.seq += 1
        rng = np.random.default_rng(self.seq)
        cells = np.sort(rng.choice(self.cells, size=min(n_cells, self.cells.size), replace=False))
        req = ExchangeRequest(
            mission=self.mission, robot_id=self.robot_id, exchange_id=f"x{self.seq}",
            fix=Fix(x_m=self.node["x_m"], y_m=self.node["y_m"], age_s=0.0),
            have={self.robot_id: [(1, self.seq)]},
            deltas=[wire_delta(self.robot_id, self.seq, cells.tolist(),
                              values=[1.0] * cells.size)])
        t0 = time.monotonic()
        raw = self.swarm.query(keys.exchange(self.mission, self.node["id"], self.robot_id),
                               encode(req), timeout_s=5)
        self.latencies_s.append(time.monotonic() - t0)
        assert raw is not None, f"{self.robot_id}: no reply at {self.node['id']}"
        return decode(raw, ExchangeReply)


def p(values: list[float], q: float) -> float:
    xs = sorted(values)
    return xs[min(len(xs) - 1, math.ceil(q * len(xs)) - 1)]


def wait_same_version(swarms: list[tuple[SwarmClient, str]], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        versions = [s.status(n).version for s, n in swarms]
        if all(v == versions[0] for v in versions):
            return
        assert time.monotonic() < deadline, versions
        time.sleep(0.1)  # polling status replies until they agree


def test_a_stalled_peer_link_does_not_stall_the_other_nodes(make_fleet):
    # a 2 x 2 lattice of nodes, of which three run (the fourth's peers ask it in vain)
    sc = Scenario(mission="t-stall", width_cells=40, height_cells=40, nodes=4, robots=2)
    fleet = make_fleet(sc)
    doc = with_limits(fleet)
    nodes = {n["id"]: n for n in doc["nodes"]}
    cells = interior_cells(doc)
    proxy = StallingProxy(free_port(), fleet.ports["n01"])
    try:
        fleet.start_node("n01", connect=[])
        fleet.start_node("n02", connect=[endpoint(fleet.ports["n01"])])
        fleet.start_node("n03", connect=[endpoint(proxy.listen_port)], anti_entropy_s=0.5)
        swarm = fleet.client([endpoint(fleet.ports["n01"])])
        far = fleet.client([endpoint(fleet.ports["n03"])])
        swarm.wait_alive("node", ["n01", "n02", "n03"], timeout_s=20, procs=fleet.procs)
        robots = [Robot(swarm, sc.mission, "r01", nodes["n01"], cells),
                  Robot(swarm, sc.mission, "r02", nodes["n02"], cells)]
        for r in robots:
            assert r.exchange(200).outcome == "ok"
        proxy.stall()
        stalled_s = time.monotonic()
        rounds = 0
        while time.monotonic() - stalled_s < 6.0:  # long enough to fill the stalled queue
            for r in robots:
                rep = r.exchange(800)
                assert rep.outcome == "ok", rep
            rounds += 1
        lat = [x for r in robots for x in r.latencies_s[1:]]
        print(f"\nstalled link n03-n01: {rounds} rounds, {len(lat)} exchanges at n01/n02; "
              f"latency p50 {statistics.median(lat) * 1e3:.1f} ms, p99 {p(lat, 0.99) * 1e3:.1f} ms, "
              f"max {max(lat) * 1e3:.1f} ms")
        fleet.procs.check_running()
        proxy.flow()
        wait_same_version([(swarm, "n01"), (swarm, "n02"), (far, "n03")], timeout_s=40)
    finally:
        proxy.close()


def test_a_long_partition_is_repaired_chunk_by_chunk(make_fleet):
    """Three nodes, so that a re-broadcast could amplify: n01 holds 30 deltas that n02 and
    n03 (linked to each other, each cut from n01) lack. The repair asks for each chunk once
    per lagging node at most, plus the periodic rounds: never geometrically."""
    sc = Scenario(mission="t-chunks", width_cells=20, height_cells=20, nodes=4, robots=1)
    fleet = make_fleet(sc)
    doc = with_limits(fleet, sync_max_cells=100)
    nodes = {n["id"]: n for n in doc["nodes"]}
    cells = interior_cells(doc)
    proxies = [TcpProxy(free_port(), fleet.ports["n01"]) for _ in range(2)]
    period_s = 1.0
    try:
        fleet.start_node("n01", connect=[], anti_entropy_s=period_s)
        fleet.start_node("n02", connect=[endpoint(proxies[0].listen_port)],
                         anti_entropy_s=period_s)
        fleet.start_node("n03", connect=[endpoint(proxies[1].listen_port),
                                         endpoint(fleet.ports["n02"])], anti_entropy_s=period_s)
        clients = {n: fleet.client([endpoint(fleet.ports[n])]) for n in ("n01", "n02", "n03")}
        a = clients["n01"]
        a.wait_alive("node", ["n01", "n02", "n03"], timeout_s=20, procs=fleet.procs)
        for proxy in proxies:
            proxy.cut()
        a.wait_gone("node", ["n02", "n03"], timeout_s=15)
        robot = Robot(a, sc.mission, "r01", nodes["n01"], cells)
        n_deltas, per_delta = 30, 40
        for _ in range(n_deltas):
            assert robot.exchange(per_delta).outcome == "ok"
        chunks = math.ceil(n_deltas / (100 // per_delta))  # whole deltas per chunk
        before = {n: c.status(n).sync_answered for n, c in clients.items()}
        t0 = time.monotonic()
        for proxy in proxies:
            proxy.heal()
        wait_same_version([(c, n) for n, c in clients.items()], timeout_s=60)
        window_s = time.monotonic() - t0
        answered = {n: c.status(n).sync_answered - before[n] for n, c in clients.items()}
        rounds = math.ceil(window_s / period_s) + 2  # each node's periodic rounds, at most
        periodic = 3 * 2 * rounds  # three nodes, each asking two peers a round (the fan-out)
        print(f"\npartition repair: {n_deltas} deltas of {per_delta} cells = {chunks} chunks of "
              f"at most 100 cells, sync queries answered {answered} in {window_s:.1f} s "
              f"(periodic asks in that time: at most {periodic})")
        assert answered["n01"] >= chunks, answered  # every chunk comes from n01 once at least
        assert sum(answered.values()) <= 2 * chunks + periodic, (answered, chunks, periodic)
    finally:
        for proxy in proxies:
            proxy.close()
