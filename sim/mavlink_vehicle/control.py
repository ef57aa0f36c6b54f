"""The control channel: what a test does to the vehicle that no GCS could (the faults) and
what an operator does at the vehicle (a mode switch, arming, a parameter from another GCS).

One command per line on stdin, answered with ``OK <command>`` or ``ERR <command>: <why>`` on
stdout; ``--at T:COMMAND`` runs one T wall seconds after the start.

    mode NAME            switch mode as an operator would (HOLD, GUIDED, MANUAL, ...)
    arm | disarm         as the operator's switch would
    heartbeat off|on     stop or resume HEARTBEAT only
    link off|on          drop everything, both ways (a radio outage)
    ekf lost|ok          lose or regain the EKF's absolute position
    garbage [N]          send N random bytes (default 64) and one frame with a bad CRC
    deny CMD | allow CMD answer COMMAND_LONG CMD (MAV_CMD_... name) with MAV_RESULT_DENIED
    drop-out TYPE [N]    drop the next N outgoing TYPE messages (default 1)
    drop-in TYPE [N]     ignore the next N incoming TYPE messages (default 1)
    fence-nack RESULT    answer fence uploads with MISSION_ACK RESULT (MAV_MISSION_...); "off"
    reboot [quiet]       reboot the autopilot; quiet: SYSTEM_TIME and GLOBAL_POSITION_INT stay
                         off until a GCS requests them (MAVn_* rates that leave them out)
    param NAME VALUE     set a parameter as from another GCS
    sensor NAME ok|bad   a sensor's health in SYS_STATUS (MAV_SYS_STATUS_SENSOR_..., e.g. GPS)
    drift E N            set the wind drift to (E, N) m/s
    trn off|on           stop or resume the TRN estimator's estimates
    quit                 exit
"""

from __future__ import annotations

import logging

from adapters.mavlink_session import enum_value
from sim.mavlink_vehicle.telemetry import Telemetry

log = logging.getLogger(__package__)


class Control(Telemetry):
    """The control commands; a malformed one is answered ``ERR`` and changes nothing."""

    def control(self, line: str) -> bool:
        """Run one control command; False to quit. Answers on stdout."""
        words = line.split()
        if not words:
            return True
        verb, rest = words[0], words[1:]
        try:
            if verb == "quit":
                return False
            self._control(verb, rest)
        except (ValueError, IndexError, KeyError) as exc:
            print(f"ERR {line}: {exc}", flush=True)
        else:
            print(f"OK {line}", flush=True)
        return True

    def _control(self, verb: str, rest: list[str]) -> None:
        on = rest[0] in ("on", "ok") if rest else True
        if verb == "mode":
            self.change_mode(self.profile.mode_number(rest[0]), "operator")  # no checks
        elif verb in ("arm", "disarm"):
            self.armed = verb == "arm"
        elif verb == "heartbeat":
            self.heartbeat_on = on
        elif verb == "link":
            self.link_on = on
        elif verb == "ekf":
            self.ekf_lost = not on
        elif verb == "garbage":
            self.garbage(int(rest[0]) if rest else 64)
        elif verb == "sensor":  # sensor NAME ok|bad: its health in SYS_STATUS
            bit = enum_value("MAV_SYS_STATUS_SENSOR", rest[0].upper())
            self.unhealthy = self.unhealthy & ~bit if rest[1] == "ok" else self.unhealthy | bit
        elif verb in ("deny", "allow"):
            (self.denied.add if verb == "deny" else self.denied.discard)(self._command_id(rest[0]))
        elif verb in ("drop-out", "drop-in"):
            counter = self.drop_out if verb == "drop-out" else self.drop_in
            counter[rest[0]] += int(rest[1]) if len(rest) > 1 else 1
        elif verb == "fence-nack":
            off = rest[0] == "off"
            self.fence_nack = None if off else enum_value("MAV_MISSION_RESULT", rest[0])
        elif verb == "reboot":
            if rest not in ([], ["quiet"]):
                raise ValueError(f"reboot takes 'quiet' or nothing, not {' '.join(rest)!r}")
            for _ in range(2):
                # The new boot starts its sequence at 0: after a last packet of 255 that reads
                # as the old count going on, after 0 as a duplicate (the 2-in-256 case the
                # adapter cannot tell by the sequence, documented there). A heartbeat or two
                # first, so that a commanded reboot always shows as one (tests rely on it).
                if all(c.seq not in (0, 1) for c in self.channels if c.link.connected):
                    break
                self.send(self.heartbeat())
            self.boot(quiet=bool(rest))
        elif verb == "param":
            if rest[0] not in self.params:
                raise KeyError(f"no parameter {rest[0]!r}")
            self.set_param(rest[0], float(rest[1]))
        elif verb == "drift":
            self.wind = (float(rest[0]), float(rest[1]))
        elif verb == "trn":
            if self.payload is None or self.payload.trn is None:
                raise ValueError("no TRN estimator: start with --zenoh-connect and --trn-hz")
            self.payload.trn.on = on
        else:
            raise ValueError(f"unknown command {verb!r}")

    @staticmethod
    def _command_id(name: str) -> int:
        return enum_value("MAV_CMD", name.upper())

    def garbage(self, nbytes: int) -> None:
        noise = bytes(self.rng.choice(range(0, 0xFD)) for _ in range(nbytes))  # no frame starts
        frame = bytearray(self.heartbeat().pack(self.mav))
        frame[-1] ^= 0xFF  # a MAVLink frame with a bad checksum
        log.info("fault: sending %d bytes of garbage", len(noise) + len(frame))
        if self.link_on:
            self.link.send(noise + bytes(frame))
