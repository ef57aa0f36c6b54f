"""``robot-agent``: one vehicle's process (a thin shell; the process is put together in
process.py, the FSM is in agent.py and fsm.py).

Every error that stops it (settings, mission, the vehicle refusing to start, a start position
off the grid) is one line on stderr and exit status 2, no traceback: under systemd the unit's
``RestartPreventExitStatus=2`` keeps a configuration error from looping through restarts. A
stage of the process that dies ends it with status 70 (``runtime.lifecycle.EXIT_STAGE_DIED``),
which the unit restarts.

At the default level the journal shows the start's milestones (the vehicle found, its
parameters, waiting for the EKF, the fence verified, control taken or what the agent waits
for), holds, alerts and warnings; ``-v`` adds the per-message detail (debug).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from adapters.base import AdapterError
from pheromone.errors import PheromoneError
from protocol.config import ConfigError, load_document, load_mission
from robot_agent.agent import AgentError
from robot_agent.config import AgentConfig
from robot_agent.process import RobotAgentProcess
from runtime.lean import keep_tls_out
from runtime.settings import add_durable_writes_flag, load_settings
from runtime.systemd import setup_logging, stop_on_signals


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="robot-agent", description=__doc__)
    p.add_argument("--config", type=Path, help="agent settings, TOML")
    p.add_argument("--robot-id")
    p.add_argument("--mission-file", type=Path)
    p.add_argument("--connect", action="append", help="a node's router endpoint (repeatable)")
    p.add_argument("--state-dir", type=Path)
    p.add_argument("--record", type=Path)
    p.add_argument("--seed", type=int)
    p.add_argument("--clock", choices=["realtime", "stepped"])
    p.add_argument("--max-steps", type=int)
    p.add_argument("--max-fix-age-s", type=float)
    add_durable_writes_flag(p)
    p.add_argument("-v", "--verbose", action="store_true", help="debug detail in the log")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    keep_tls_out()
    args = parse_args(argv)
    setup_logging(logging.DEBUG if args.verbose else logging.INFO)  # journal levels under systemd
    stop = stop_on_signals()
    try:
        config = load_settings(AgentConfig, args.config, {
            "robot_id": args.robot_id, "mission_file": args.mission_file, "connect": args.connect,
            "state_dir": args.state_dir, "record": args.record, "seed": args.seed,
            "clock": args.clock, "max_steps": args.max_steps, "max_fix_age_s": args.max_fix_age_s,
            "durable_writes": args.durable_writes,
        })
        doc = load_document(config.mission_file)
        mission = load_mission(doc)
        mission.roster_place(config.robot_id)  # not in the roster 'sector' needs: stop now
        if config.adapter == "sim" and config.sim is None:
            raise ConfigError("sim: the sim adapter needs a [sim] table (start_x_m, start_y_m)")
        if config.adapter == "sim" and config.sim is not None:
            try:
                mission.start_cell("sim.start", config.sim.start_x_m, config.sim.start_y_m)
            except PheromoneError as exc:
                raise ConfigError(str(exc)) from None
        if config.adapter == "mavlink" and (config.mavlink is None or config.clock != "realtime"):
            raise ConfigError("mavlink: adapter 'mavlink' needs a [mavlink] table and the "
                              "realtime clock")
    except ConfigError as exc:
        print(f"robot-agent: {exc}", file=sys.stderr)
        return 2
    try:
        return RobotAgentProcess(config, mission, doc, stop).run()
    except (ConfigError, AgentError, AdapterError, PheromoneError) as exc:
        print(f"robot-agent: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
