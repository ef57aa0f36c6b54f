"""``node-server``: one communication node's process (a thin shell; see process.py)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from node_server.config import NodeConfig
from node_server.process import NodeProcess
from node_server.store import Store, StoreError, mission_fingerprint
from protocol.config import ConfigError, load_document, load_mission
from runtime.lean import keep_tls_out
from runtime.settings import add_durable_writes_flag, load_settings, zenoh_config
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
    p.add_argument("--anti-entropy-fanout", type=int)
    add_durable_writes_flag(p)
    p.add_argument("-v", "--verbose", action="store_true")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    keep_tls_out()
    args = parse_args(argv)
    setup_logging(logging.INFO if args.verbose else logging.WARNING)  # journal levels under systemd
    stop = stop_on_signals()
    try:
        config = load_settings(NodeConfig, args.config, {
            "node_id": args.node_id, "mission_file": args.mission_file,
            "fleet": args.fleet.split(",") if args.fleet else None, "listen": args.listen,
            "connect": args.connect, "state_dir": args.state_dir, "record": args.record,
            "anti_entropy_s": args.anti_entropy_s, "anti_entropy_fanout": args.anti_entropy_fanout,
            "durable_writes": args.durable_writes,
        })
        doc = load_document(config.mission_file)
        mission = load_mission(doc)
        mission.node(config.node_id)
        conf = zenoh_config("router", config.listen, config.connect, config.zenoh_config)
    except (ConfigError, ValueError) as exc:
        print(f"node-server: {exc}", file=sys.stderr)
        return 2
    fingerprint = mission_fingerprint(json.dumps(doc, sort_keys=True))
    process = NodeProcess(stop, config, mission, doc,
                          lambda: Store(config.state_dir, fingerprint, sync=config.durable_writes),
                          conf)
    try:
        return process.run()
    except StoreError as exc:
        print(f"node-server: {exc}", file=sys.stderr)
        return 2
    except ConfigError as exc:
        print(f"node-server: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
