"""One simulated vehicle: its concerns together, its state at power-on, and the loop that
serves the link, the control channel and the clock."""

from __future__ import annotations

import dataclasses
import logging
import os
import random
import select
import sys
import time
from collections import Counter

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from adapters.mavlink_link import LinkError, TcpServerLink, open_link, parse_endpoint
from adapters.mavlink_session import PROFILES, enum_value
from protocol.geo import LocalFrame
from sim.mavlink_vehicle.boot import default_params
from sim.mavlink_vehicle.commands import Commands
from sim.mavlink_vehicle.config import VehicleConfig
from sim.mavlink_vehicle.control import Control
from sim.mavlink_vehicle.mission_protocol import MissionProtocol
from sim.mavlink_vehicle.payload import Payload
from sim.mavlink_vehicle.state import Channel

log = logging.getLogger(__package__)

FURTHER_PORTS = (2, 3)
"""SITL's further serial ports (SERIAL1, SERIAL2) beside its first: 5762 and 5763 to 5760."""
_PORT_TRIES = 20


def open_channels(config: VehicleConfig) -> list[Channel]:
    """The vehicle's channels: its ``--listen`` link, and on ``tcpin`` with ``serial_ports``
    SITL's further ports, bound (so taken) but refusing connections until the first has a
    client. On port 0 the first port is picked so that the further ones are free too."""
    endpoint = parse_endpoint(config.listen)
    if endpoint.kind != "tcpin" or not config.serial_ports:
        return [Channel(open_link(endpoint))]
    for _ in range(_PORT_TRIES if endpoint.port == 0 else 1):
        links = [TcpServerLink(endpoint)]
        first = links[0].local_port
        try:
            if first + max(FURTHER_PORTS) > 65535:
                raise LinkError(f"connection {endpoint}: no room for ports {first}+"
                                f"{', +'.join(map(str, FURTHER_PORTS))}")
            for offset in FURTHER_PORTS:
                further = dataclasses.replace(endpoint, port=first + offset)
                links.append(TcpServerLink(further, listening=False))
        except LinkError as exc:
            for link in links:
                link.close()
            if endpoint.port != 0:
                raise LinkError(f"{exc} (a further serial port of SITL's numbering; "
                                "--no-serial-ports serves the first port alone)") from None
            continue
        return [Channel(link) for link in links]
    raise LinkError(f"connection {endpoint}: found no free port P with P+2 and P+3 free "
                    f"in {_PORT_TRIES} tries")


class Simulator(Commands, Control, MissionProtocol):
    """One simulated vehicle: every concern's MAVLink handlers, physics and fault switches
    over one state, which it starts powered on."""

    def __init__(self, config: VehicleConfig) -> None:
        self.config = config
        self.profile = PROFILES[config.profile]
        self.frame = LocalFrame(config.lat, config.lon)
        self.params = default_params(config)
        self.param_names = sorted(self.params)
        self.mav = mavlink.MAVLink(None, srcSystem=config.system_id, srcComponent=config.component_id)
        self.rng = random.Random(config.seed)
        self.channels = open_channels(config)
        self.replying = None
        # the vehicle
        self.x_m = self.y_m = self.depth_m = self.heading_rad = 0.0
        self.vx = self.vy = 0.0
        self.wind = config.wind
        self.current = config.current
        self.mode = self.profile.mode_number("MANUAL")
        self.armed = False
        self.target = None
        self.target_e7 = (0, 0)
        self.reached = False
        self.fence = []
        self.fence_enabled = False
        self.breached = False
        self.breach_count = 0
        self._fence_area = None
        self.gcs_failsafe = False
        self.last_gcs_s = None
        self.upload = None
        self.booting = True
        # faults
        self.heartbeat_on = self.link_on = True
        self.ekf_lost = False
        self.denied = {self._command_id(c) for c in config.deny}
        self.unhealthy = 0
        self.drop_out = Counter(config.drop_out)
        self.drop_in = Counter(config.drop_in)
        self.fence_nack = (enum_value("MAV_MISSION_RESULT", config.fence_nack)
                           if config.fence_nack else None)
        self.schedule = sorted(config.at)
        self.payload = Payload(config) if config.zenoh_connect else None
        # clocks
        self.start = time.monotonic()
        self.boot(first=True)

    # main loop

    def run(self, stopping) -> None:
        stdin = sys.stdin.fileno() if self.config.control else None
        buffer = b""
        started = self.link.endpoint.kind != "tcpin"
        last = time.monotonic()
        while not stopping():
            for channel in self.channels:  # the first waits a little: the loop's pace
                data = channel.link.recv(0.01 if channel is self.channels[0] else 0.0)
                if data:
                    self.receive(channel, data)
            if not started and self.link.connected:
                started = True  # SITL starts once its client is there
                self.start = time.monotonic()
                self.boot(first=True)
                for channel in self.channels[1:]:  # and only then opens its further ports
                    if isinstance(channel.link, TcpServerLink):
                        channel.link.listen()
                log.info("client connected: simulation starts")
            if stdin is not None and select.select([stdin], [], [], 0)[0]:
                chunk = os.read(stdin, 4096)
                if not chunk:
                    stdin = None  # EOF: no more control
                buffer += chunk
                *lines, buffer = buffer.split(b"\n")
                for line in lines:
                    if not self.control(line.decode(errors="replace").strip()):
                        return
            now = time.monotonic()
            if not started:
                last = now
                continue
            while self.schedule and self.schedule[0][0] <= self.wall_s():
                _, cmd = self.schedule.pop(0)
                if not self.control(cmd):
                    return
            self.step(now - last)
            last = now
            self.service_upload()
            self.telemetry()

    def close(self) -> None:
        if self.payload is not None:
            self.payload.close()
        for channel in self.channels:
            channel.link.close()
