"""``node-server``: one communication node's process (a thin shell; see server.py)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from pathlib import Path

import zenoh

from node_server.config import NodeConfig
from node_server.refusals import watch_refusals
from node_server.server import NodeServer
from node_server.state import NodeState
from node_server.store import Store, StoreError, mission_fingerprint
from protocol.config import ConfigError, load_document, load_mission
from protocol.records import MissionRecord, topic
from runtime.recording import Recorder
from runtime.settings import announced_lease_s, load_settings, session_closed_quietly, zenoh_config
from runtime.stall import StallWatch
from runtime.systemd import setup_logging, stop_on_signals

log = logging.getLogger("node_server")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="node-server", description=__doc__)
    p.add_argument("--config", type=Path, help="node settings, TOML")
    p.add_argument("--node-id")
    p.add_argument("--mission-file", type=Path)
    p.add_argument("--fleet", help="comma-separated robot ids")
    p.add_argument("--listen", action="append", help="router endpoint (repeatable)")
    p.add_argument("--connect", action="append", help="another node's router (repeatable)")
    p.add_argument("--state-dir", type=Path)
    p.add_argument("--record", type=Path)
    p.add_argument("--anti-entropy-s", type=float)
    p.add_argument("-v", "--verbose", action="store_true")
    return p.parse_args(argv)


STALL_SHARE = 1.0
"""A stall longer than this share of the node's lease has expired its links at every peer
(each expires it a lease after the last message it heard): then the node reopens its
session. Shorter stalls may expire some too (measured: a 1.4 s freeze under a 2 s lease);
they are not taken for one, because a reopen is not free: closing a session with a link
that died with a reply unsent waits Zenoh's 10 s close timeout, and under a netns mission
(1 s lease, the runner on Unix sockets) the reopened node was not reached again."""


def serve(config: NodeConfig, state: NodeState, conf: zenoh.Config, recorder: Recorder,
          stop: threading.Event) -> None:
    """Serve on a router session until ``stop``; reopen the session, with the same state, after
    the process did not run for its lease (``runtime.stall``: Zenoh 1.10.2's routers do
    not reliably learn again a router that resumes after its links expired)."""
    # Every robot of the fleet and every peer may vanish from this router at once.
    links = len(config.fleet) + len(config.connect)
    telemetry = None
    lease_s = announced_lease_s(conf)
    with StallWatch(STALL_SHARE * lease_s) as stall:
        while not stop.is_set():
            with session_closed_quietly(conf, f"node {config.node_id}", links=links) as session:
                server = NodeServer(config, state, session, recorder, telemetry=telemetry)
                server.run(stop, stall)
                telemetry = server.telemetry
            if stall.stalled.is_set() and not stop.is_set():
                log.warning("node %s did not run for %.1f s, longer than %g x its lease of "
                            "%g s: its session is reopened so that its peers learn it again",
                            config.node_id, stall.take(), STALL_SHARE, lease_s)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging(logging.INFO if args.verbose else logging.WARNING)  # journal levels under systemd
    stop = stop_on_signals()
    try:
        config = load_settings(NodeConfig, args.config, {
            "node_id": args.node_id, "mission_file": args.mission_file,
            "fleet": args.fleet.split(",") if args.fleet else None, "listen": args.listen,
            "connect": args.connect, "state_dir": args.state_dir, "record": args.record,
            "anti_entropy_s": args.anti_entropy_s,
        })
        doc = load_document(config.mission_file)
        mission = load_mission(doc)
        store = Store(config.state_dir, mission_fingerprint(json.dumps(doc, sort_keys=True)))
        state = NodeState(mission, config.node_id, config.fleet, store, mission.limits)
        conf = zenoh_config("router", config.listen, config.connect, config.zenoh_config)
    except (ConfigError, StoreError, ValueError) as exc:
        print(f"node-server: {exc}", file=sys.stderr)
        return 2
    watch_refusals(config.node_id, conf)  # before the session opens: Zenoh's log of refusals
    recorder = config.open_recorder(mission.mission)
    try:
        recorder.record(topic("node", config.node_id, "mission"), MissionRecord(
            process="node", process_id=config.node_id, mission=mission.mission,
            mission_config=doc, started_unix_s=time.time()))
        serve(config, state, conf, recorder, stop)
    except ConfigError as exc:
        print(f"node-server: {exc}", file=sys.stderr)
        return 1
    finally:
        recorder.close()
        store.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
