"""``python -m sim.mavlink_vehicle``: the command line, parsed once into a
:class:`VehicleConfig`, and the process around one :class:`Simulator`.

Usage::

    python -m sim.mavlink_vehicle --listen udpin:127.0.0.1:0 --profile usv --speedup 10

``--listen`` takes ``udpin:`` (answers whoever speaks), ``tcpin:`` (waits for its client before
the simulation starts and serves one client at a time, like SITL's ports: a second client
connects and hears nothing) or ``udpout:`` (sends to a listening GCS). On ``tcpin:`` port P it
also serves SITL's further ports P+2 and P+3 (5762 and 5763 beside 5760), each a MAVLink
channel of its own, which open once P has its client (``--no-serial-ports``: P alone). Port 0
picks a free port (with P+2 and P+3 free). Once listening it prints ``READY <connection>`` on
stdout, with the real first port.

A control channel on stdin injects faults (``sim.mavlink_vehicle.control``).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections import Counter
from collections.abc import Callable
from typing import Any

import sim.mavlink_vehicle
from adapters.mavlink_link import LinkError
from adapters.mavlink_session import PROFILES
from adapters.range_sensor import KnownTarget
from sim.mavlink_vehicle.config import VehicleConfig
from sim.mavlink_vehicle.simulator import Simulator


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    # an option not given is left out, so that VehicleConfig's defaults are the only ones
    p = argparse.ArgumentParser(prog="python -m sim.mavlink_vehicle",
                                description=sim.mavlink_vehicle.__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                argument_default=argparse.SUPPRESS)
    p.add_argument("--listen", required=True,
                   help="udpin:HOST:PORT, tcpin:HOST:PORT or udpout:HOST:PORT")
    p.add_argument("--no-serial-ports", dest="serial_ports", action="store_false",
                   help="with tcpin on port P, do not serve SITL's further ports P+2 and P+3")
    p.add_argument("--profile", choices=sorted(PROFILES))
    p.add_argument("--system-id", type=int, help="MAV_SYSID at first boot")
    p.add_argument("--component-id", type=int)
    p.add_argument("--lat", type=float, help="start latitude (deg)")
    p.add_argument("--lon", type=float, help="start longitude (deg)")
    p.add_argument("--speed-m-s", type=float, help="cruise speed (CRUISE_SPEED)")
    p.add_argument("--vertical-speed-m-s", type=float)
    p.add_argument("--response-s", type=float,
                   help="time constant of the speed response (simulated s): overshoot")
    p.add_argument("--max-water-speed-m-s", type=float,
                   help="the hull's top speed through the water (default twice the cruise speed)")
    p.add_argument("--wind", metavar="E,N", help="wind drift, m/s")
    p.add_argument("--current", metavar="E,N", help="current drift, m/s")
    p.add_argument("--speedup", type=float,
                   help="simulated seconds per wall second (SITL --speedup)")
    p.add_argument("--mode", help="mode after boot (default MANUAL, like INITIAL_MODE)")
    p.add_argument("--armed", action="store_true", help="armed after boot")
    p.add_argument("--boot-s", type=float,
                   help="INITIALISING for this long (simulated s)")
    p.add_argument("--heartbeat-hz", type=float, help="ArduPilot sends 1 Hz")
    p.add_argument("--ekf-delay-s", type=float,
                   help="EKF converging for this long after boot (simulated s; SITL ~40)")
    p.add_argument("--h-acc-m", type=float, help="GPS_RAW_INT h_acc")
    p.add_argument("--gps-max-depth-m", type=float,
                   help="ArduSub: the GPS receiver has a fix only this close to the surface")
    p.add_argument("--dead-reckoning-s", type=float,
                   help="the EKF keeps its position this long without GPS (simulated s; a DVL: inf)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="a parameter's value at boot, like a SITL defaults file")
    p.add_argument("--mission-request", choices=["request", "request_int"],
                   help="how to ask for fence items (ArduPilot: MISSION_REQUEST)")
    p.add_argument("--mission-retry-s", type=float)
    p.add_argument("--max-fence-items", type=int)
    p.add_argument("--deny", action="append", metavar="MAV_CMD")
    p.add_argument("--prearm-failure", metavar="TEXT", help="refuse to arm, saying PreArm: TEXT")
    p.add_argument("--drop-out", action="append", metavar="TYPE[:N]")
    p.add_argument("--drop-in", action="append", metavar="TYPE[:N]")
    p.add_argument("--loss", type=float, help="drop this fraction of packets")
    p.add_argument("--fence-nack", metavar="MAV_MISSION_RESULT")
    p.add_argument("--at", action="append", metavar="T:COMMAND",
                   help="run a control command T wall seconds after the start")
    p.add_argument("--no-control", dest="control", action="store_false",
                   help="ignore stdin")
    p.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help="payload process: publish detections via this Zenoh router")
    p.add_argument("--mission", help="payload: the mission name (key expression)")
    p.add_argument("--robot-id", help="payload: the robot this vehicle carries")
    p.add_argument("--mission-origin", metavar="X,Y",
                   help="payload: the start point in mission-local metres (default 0,0)")
    p.add_argument("--target", action="append", metavar="ID:X:Y",
                   help="payload: a static target, mission-local metres")
    p.add_argument("--sensor-range-m", type=float)
    p.add_argument("--trn-hz", type=float,
                   help="TRN estimator: publish the true position on keys.robot_trn this often")
    p.add_argument("--trn-accuracy-m", type=float, help="TRN: the accuracy claimed")
    p.add_argument("--trn-noise-m", type=float, help="TRN: one-sigma error added")
    p.add_argument("--seed", type=int)
    p.add_argument("--log-level", default="INFO")
    return p.parse_args(argv)


def vehicle_config(args: argparse.Namespace) -> VehicleConfig:
    """The config of the parsed command line, the options written as text parsed (here only);
    an option not given keeps VehicleConfig's default. ValueError for a malformed one."""
    parsers: dict[str, Callable[[Any], Any]] = {
        "wind": _pair, "current": _pair,
        "mission_origin": lambda text: _pair(text) if text else (0.0, 0.0),
        "param": _params, "drop_out": _counts, "drop_in": _counts, "at": _schedule,
        "target": lambda specs: tuple(map(_target, specs)), "deny": tuple, "zenoh_connect": tuple}
    options = vars(args).copy()
    del options["log_level"]  # the process's, not the vehicle's
    return VehicleConfig(**{name: parsers.get(name, lambda value: value)(value)
                            for name, value in options.items()})


def _pair(text: str) -> tuple[float, float]:
    east, _, north = text.partition(",")
    return float(east), float(north or 0.0)


def _params(specs: list[str]) -> dict[str, float]:
    """``NAME=VALUE`` each; the last value of a name counts."""
    return {name: float(value) for name, _, value in (spec.partition("=") for spec in specs)}


def _counts(specs: list[str]) -> dict[str, int]:
    """``TYPE[:N]`` each (N defaults to 1); a type given twice adds up."""
    counts: Counter[str] = Counter()
    for spec in specs:
        name, _, n = spec.partition(":")
        counts[name] += int(n or 1)
    return dict(counts)


def _schedule(specs: list[str]) -> tuple[tuple[float, str], ...]:
    """``T:COMMAND`` each."""
    return tuple((float(t), command) for t, _, command in (spec.partition(":") for spec in specs))


def _target(spec: str) -> KnownTarget:
    target_id, x, y = spec.split(":")
    return KnownTarget(target_id=target_id, x_m=float(x), y_m=float(y))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        sim = Simulator(vehicle_config(args))
    except (LinkError, ValueError) as exc:
        print(f"mavlink_vehicle: {exc}", file=sys.stderr)
        return 2
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    endpoint = sim.link.endpoint
    print(f"READY {endpoint.kind}:{endpoint.host}:{sim.link.local_port}", flush=True)
    try:
        sim.run(lambda: bool(stop))
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
