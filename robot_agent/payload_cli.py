"""``robot-payload``: the vehicle's payload process (a program of its own beside
``robot-agent``, configured by the agent's settings file). What it bridges, and how, is
:mod:`adapters.payload_bridge`; this is its command line and its life."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from adapters import payload_bridge
from adapters.base import AdapterError
from adapters.payload_bridge import (
    REHEARSAL_POLL_S,
    DetectionPublisher,
    Inputs,
    Rehearsal,
    check_rehearsal,
    parse_endpoint,
)
from protocol.config import ConfigError, load_document, load_mission
from protocol.keys import robot_detections
from robot_agent.config import AgentConfig

log = logging.getLogger(__name__)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="robot-payload", description=payload_bridge.__doc__.split("\n\n")[0],
                                epilog="See docs/MAVLINK.md, 'The payload program'.")
    p.add_argument("--config", type=Path,
                   help="the agent's settings (TOML): robot_id, mission_file, connect, zenoh_config")
    p.add_argument("--robot-id")
    p.add_argument("--mission-file", type=Path)
    p.add_argument("--connect", action="append", help="a node's router endpoint (repeatable)")
    p.add_argument("--input", action="append", default=[], metavar="SOURCE",
                   help="'-' (stdin), udp:HOST:PORT or tcp:HOST:PORT (listen); repeatable")
    p.add_argument("--rehearse", metavar="MAVLINK_CONNECTION",
                   help="detect the mission's [[targets]] along the vehicle's track, read on this "
                        "MAVLink connection (e.g. udpin:0.0.0.0:14551, tcp:127.0.0.1:5762)")
    p.add_argument("--sensor-range-m", type=float, default=10.0)
    p.add_argument("--target-system", type=int, default=1, help="the vehicle's MAV_SYSID")
    p.add_argument("-v", "--verbose", action="store_true")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    from runtime.settings import load_settings, session_closed_quietly, zenoh_config
    from runtime.systemd import notify_ready, notify_stopping, setup_logging, stop_on_signals

    args = parse_args(argv)
    setup_logging(logging.INFO if args.verbose else logging.WARNING)
    stop = stop_on_signals()
    inputs: Inputs | None = None
    rehearsal: Rehearsal | None = None
    try:
        if not args.input and not args.rehearse:
            raise ConfigError("nothing to bridge: give --input and/or --rehearse")
        if not (args.sensor_range_m >= 0):
            raise ConfigError(f"--sensor-range-m {args.sensor_range_m}: want metres >= 0")
        config = load_settings(AgentConfig, args.config, {
            "robot_id": args.robot_id, "mission_file": args.mission_file,
            "connect": args.connect})
        mission = load_mission(load_document(config.mission_file))
        for spec in args.input:
            if spec != "-":
                parse_endpoint(spec)
        if args.rehearse:
            check_rehearsal(mission)
        conf = zenoh_config("client", [], config.connect, config.zenoh_config)
        key = robot_detections(mission.mission, config.robot_id)
        with session_closed_quietly(conf, f"robot {config.robot_id} payload",
                                    links=len(config.connect)) as session:
            publisher = DetectionPublisher(session, key)
            try:
                inputs = Inputs(args.input, publisher.publish)
                if args.rehearse:
                    rehearsal = Rehearsal(args.rehearse, mission, args.sensor_range_m,
                                          target_system=args.target_system,
                                          publish=publisher.publish)
                sources = [*inputs.bound] + ([f"rehearsal on {args.rehearse}"] if rehearsal
                                             else [])
                print(f"READY {' '.join(s.replace(' ', '-') for s in sources)}", flush=True)
                notify_ready(f"payload of robot {config.robot_id}: {', '.join(sources)} -> {key}")
                while not stop.is_set():
                    inputs.poll(REHEARSAL_POLL_S)
                    if rehearsal is not None:
                        rehearsal.poll()
                    publisher.repeat_due()
                    if rehearsal is None and not inputs.endless and not inputs.stdin_open:
                        break  # stdin ended and nothing else can come
                notify_stopping(f"payload of robot {config.robot_id} stopping")
            finally:
                if rehearsal is not None:
                    rehearsal.close()
                if inputs is not None:
                    inputs.close()
                publisher.close()
    except (ConfigError, AdapterError, ValueError) as exc:
        print(f"robot-payload: {exc}", file=sys.stderr)
        return 2
    log.info("published %d detections", publisher.published)
    return 0


if __name__ == "__main__":
    sys.exit(main())
