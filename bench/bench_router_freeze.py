"""A router frozen past its lease, and how soon the others reach it again (runtime/stall.py).

Nine routers in a ring on loopback, a client on the first; the fifth is frozen (SIGSTOP) for
FREEZE_S at a time, ROUNDS times. After each SIGCONT the client polls the frozen one (a
status query) for up to 30 s, and looks whether its liveliness token is held a second after
it answered. ``--bare``: bare Zenoh routers with pheronet's session config and nothing else
(each declares a token and a status queryable), to show what is Zenoh's; ``--reopen`` makes
them reopen their session after a stall, as the node server does. Without ``--bare``: real
node servers. Prints each round and the count of rounds the frozen router did not come back.

    .venv/bin/python bench/bench_router_freeze.py --rounds 20             # node servers
    .venv/bin/python bench/bench_router_freeze.py --rounds 20 --bare      # Zenoh alone
    .venv/bin/python bench/bench_router_freeze.py --rounds 20 --bare --reopen
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from node_server.process import STALL_SHARE  # noqa: E402
from runtime.settings import announced_lease_s, open_session, zenoh_config  # noqa: E402
from runtime.stall import StallWatch  # noqa: E402
from sim.mission_fleet import Fleet  # noqa: E402
from sim.mission_procs import MissionError, ProcessGroup  # noqa: E402
from sim.mission_scenario import Scenario  # noqa: E402

NODES, FROZEN = 9, "n05"
SCENARIO = Scenario(mission="b-freeze", width_cells=21, height_cells=21, nodes=NODES, robots=1,
                    steps=10)


def bare_router(name: str, listen: str, connect: list[str], reopen: bool) -> None:
    """One bare router (``--role router``): a token and a status queryable, forever."""
    conf = zenoh_config("router", [listen], connect)
    with StallWatch(STALL_SHARE * announced_lease_s(conf)) as stall:  # as a node does
        while True:
            with open_session(conf, name, links=4) as session:
                held = (session.liveliness().declare_token(f"{SCENARIO.mission}/node/{name}"),
                        session.declare_queryable(f"{SCENARIO.mission}/status/{name}",
                                                  lambda q: q.reply(q.key_expr, b"ok")))
                while not (reopen and stall.stalled.is_set()):
                    time.sleep(0.1)
                del held  # dropped: undeclared with the session
            stall.take()


class BareRing:
    """The ring of bare routers, its links as the fleet's (each to the previous one)."""

    def __init__(self, root: Path, reopen: bool) -> None:
        fleet = Fleet(SCENARIO, root / "ports")  # only for its free ports and ring links
        self.procs = ProcessGroup(root / "logs")
        for n in SCENARIO.node_ids:
            listen = f"tcp/127.0.0.1:{fleet.ports[n]}"
            self.procs.spawn(n, [sys.executable, __file__, "--role", "router", n, listen,
                                  *fleet.links(n), *(["--reopen"] if reopen else [])])
        fleet.close()
        self.session = open_session(zenoh_config("client", [], fleet.endpoints[:1]), "bench")

    def answers(self, node_id: str) -> bool:
        return any(r.ok is not None for r in
                   self.session.get(f"{SCENARIO.mission}/status/{node_id}", timeout=1.0))

    def holds(self, node_id: str) -> bool:
        return any(r.ok is not None for r in self.session.liveliness().get(
            f"{SCENARIO.mission}/node/{node_id}", timeout=1.0))

    def close(self) -> None:
        self.session.close()
        self.procs.stop(grace_s=2.0)


class NodeRing:
    """The ring of node servers."""

    def __init__(self, root: Path) -> None:
        self.fleet = Fleet(SCENARIO, root / "fleet")
        self.procs = self.fleet.procs
        for n in SCENARIO.node_ids:
            self.fleet.start_node(n)
        self.swarm = self.fleet.client(self.fleet.endpoints[:1])
        self.swarm.wait_alive("node", SCENARIO.node_ids, 60, self.procs)

    def answers(self, node_id: str) -> bool:
        try:
            self.swarm.status(node_id, timeout_s=1.0)
            return True
        except MissionError:
            return False

    def holds(self, node_id: str) -> bool:
        return node_id in self.swarm.alive("node")

    def close(self) -> None:
        self.fleet.close(grace_s=5.0)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--freeze-s", type=float, default=5.0)
    p.add_argument("--bare", action="store_true", help="bare Zenoh routers, not node servers")
    p.add_argument("--reopen", action="store_true", help="bare routers reopen after a stall")
    p.add_argument("--role", help=argparse.SUPPRESS)
    args, rest = p.parse_known_args()
    if args.role == "router":
        bare_router(rest[0], rest[1], [e for e in rest[2:] if e != "--reopen"], args.reopen)
        return 0
    with tempfile.TemporaryDirectory() as d:
        ring = BareRing(Path(d), args.reopen) if args.bare else NodeRing(Path(d))
        try:
            time.sleep(2.0 if args.bare else 0.0)  # bare routers: no readiness signal to wait on
            lost, back_s = 0, []
            for r in range(args.rounds):
                ring.procs.freeze(FROZEN)
                time.sleep(args.freeze_s)
                ring.procs.signal(FROZEN, signal.SIGCONT)
                t0, answered = time.monotonic(), None
                while answered is None and time.monotonic() - t0 < 30.0:
                    if ring.answers(FROZEN):
                        answered = time.monotonic() - t0
                    else:
                        time.sleep(0.3)
                time.sleep(1.0)
                held = ring.holds(FROZEN)
                if answered is None or not held:
                    lost += 1
                else:
                    back_s.append(answered)
                print(f"round {r}: answered after "
                      f"{'-' if answered is None else f'{answered:.2f} s'}, token held: {held}",
                      flush=True)
                time.sleep(1.0)
        finally:
            ring.close()
    median = f"{statistics.median(back_s):.2f} s" if back_s else "-"
    print(f"{'bare routers' if args.bare else 'node servers'}"
          f"{' reopening' if args.reopen else ''}: {FROZEN} lost after {lost} of {args.rounds} "
          f"freezes of {args.freeze_s:g} s; back after {median} (median) otherwise")
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # run the finally: stop the ring
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
