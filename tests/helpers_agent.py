"""A robot agent built in the test's own process around a real Link, with one sealed delta
of three deposits (cells (3, 3) once and (3, 4) twice: a map total of 3 once applied)."""

from __future__ import annotations

import threading
from pathlib import Path

from adapters.sim import SimVehicle
from protocol.config import MissionConfig
from robot_agent.agent import Agent
from robot_agent.config import AgentConfig
from robot_agent.link import Link, RealTimeClock
from runtime.recording import Recorder


def agent_with_one_delta(config: AgentConfig, mission: MissionConfig, link: Link,
                         recorder: Recorder, x_m: float, y_m: float) -> Agent:
    """An agent on a still sim vehicle at (``x_m``, ``y_m``) whose ledger holds delta 1."""
    vehicle = SimVehicle(start_x_m=x_m, start_y_m=y_m, speed_m_s=1.0, clock=lambda: 0.0)
    agent = Agent(config, mission, vehicle, link, RealTimeClock(link, 0.01, threading.Event()),
                  recorder)
    for cell in [(3, 3), (3, 4), (3, 4)]:
        agent.deposit(cell)
    agent.ledger.seal(1.0)
    return agent


def sim_agent_toml(path: Path, fleet, robot_id: str, x_m: float, y_m: float, state_dir: Path,
                   time_scale: float = 50.0) -> Path:
    """An agent settings file for a sim vehicle at (``x_m``, ``y_m``) on ``fleet``'s nodes."""
    path.write_text(f'robot_id = "{robot_id}"\nmission_file = "{fleet.mission_file}"\n'
                    f'connect = {fleet.endpoints!r}\nstate_dir = "{state_dir}"\n'
                    f'[sim]\nstart_x_m = {x_m}\nstart_y_m = {y_m}\ntime_scale = {time_scale}\n'
                    .replace("'", '"'))
    return path
