"""``robot-agent``: one vehicle's process (a thin shell; the FSM is in agent.py and fsm.py).

Every error that stops it (settings, mission, the vehicle refusing to start, a start position
off the grid) is one line on stderr and exit status 2, no traceback: under systemd the unit's
``RestartPreventExitStatus=2`` keeps a configuration error from looping through restarts.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

from adapters.base import AdapterError, VehicleAdapter
from adapters.sim import ScaledClock, SimTarget, SimVehicle
from pheromone.errors import PheromoneError
from protocol.config import ConfigError, MissionConfig, load_document, load_mission
from protocol.records import MissionRecord, topic
from robot_agent.agent import Agent, AgentError, Clock
from robot_agent.config import AgentConfig
from robot_agent.link import Link, RealTimeClock, SteppedClock, control_session, node_session
from runtime.settings import load_settings, zenoh_config
from runtime.systemd import notify_stopping, setup_logging, stop_on_signals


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
    p.add_argument("-v", "--verbose", action="store_true")
    return p.parse_args(argv)


def step_s(mission: MissionConfig, speed_m_s: float) -> float:
    """Simulated seconds per stepped tick: time to cross one cell diagonally, with margin."""
    return 1.01 * math.sqrt(2) * mission.cell_m / speed_m_s


def build_adapter(config: AgentConfig, clock: Callable[[], float]) -> VehicleAdapter:
    """The sim adapter (``[sim]``); the MAVLink adapter is built in :func:`main`, on the
    agent's Zenoh session (for a TRN position source) and the real-time clock."""
    s = config.sim
    assert s is not None, "checked at load"
    return SimVehicle(start_x_m=s.start_x_m, start_y_m=s.start_y_m, speed_m_s=s.speed_m_s,
                      clock=clock, noise_m=s.noise_m, seed=config.seed,
                      targets=[SimTarget(target_id=t.id, x_m=t.x_m, y_m=t.y_m) for t in s.targets],
                      sensor_range_m=s.sensor_range_m)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging(logging.INFO if args.verbose else logging.WARNING)  # journal levels under systemd
    stop = stop_on_signals()
    try:
        config = load_settings(AgentConfig, args.config, {
            "robot_id": args.robot_id, "mission_file": args.mission_file, "connect": args.connect,
            "state_dir": args.state_dir, "record": args.record, "seed": args.seed,
            "clock": args.clock, "max_steps": args.max_steps, "max_fix_age_s": args.max_fix_age_s,
        })
        doc = load_document(config.mission_file)
        mission = load_mission(doc)
        mission.roster_place(config.robot_id)  # not in the roster 'sector' needs: stop now
        conf = zenoh_config("client", [], config.connect, config.zenoh_config)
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
    recorder = config.open_recorder(mission.mission)
    try:
        recorder.record(topic("robot", config.robot_id, "mission"), MissionRecord(
            process="robot", process_id=config.robot_id, mission=mission.mission,
            mission_config=doc, started_unix_s=time.time()))
        with node_session(conf, f"robot {config.robot_id}", links=len(config.connect)) as session, \
                control_session(config.sim_control, f"robot {config.robot_id}") as control:
            link = Link(session, mission.mission, config.robot_id, control=control)
            try:
                clock, adapter = build_vehicle(config, mission, link, session, stop)
                agent = Agent(config, mission, adapter, link, clock, recorder)
                try:
                    agent.run(stop)  # starts and always closes the adapter
                finally:
                    notify_stopping(f"robot {config.robot_id} stopping")
                    agent.shutdown()
            finally:
                link.close()
    except (ConfigError, AgentError, AdapterError, PheromoneError) as exc:
        print(f"robot-agent: {exc}", file=sys.stderr)
        return 2
    finally:
        recorder.close()
    return 0


def build_vehicle(config: AgentConfig, mission: MissionConfig, link: Link, session,
                  stop) -> tuple[Clock, VehicleAdapter]:
    """The agent's clock and its vehicle adapter, as the settings say."""
    if config.adapter == "mavlink":
        assert config.mavlink is not None, "checked at load"
        # Only a MAVLink vehicle's agent loads pymavlink (~10 MB resident).
        from adapters.mavlink import MavlinkAdapter

        # One fix-age limit: the agent's decides trust, the adapter's drives its log.
        mav = config.mavlink.model_copy(update={"max_fix_age_s": config.max_fix_age_s})
        return (RealTimeClock(link, config.poll_s, stop),
                MavlinkAdapter(mav, mission, robot_id=config.robot_id, zenoh_session=session))
    assert config.sim is not None, "checked at load"
    if config.clock == "stepped":
        stepped = SteppedClock(link, step_s(mission, config.sim.speed_m_s), stop)
        return stepped, build_adapter(config, stepped.now_s)
    return (RealTimeClock(link, config.poll_s, stop),
            build_adapter(config, ScaledClock(config.sim.time_scale, time.monotonic)))


if __name__ == "__main__":
    sys.exit(main())
