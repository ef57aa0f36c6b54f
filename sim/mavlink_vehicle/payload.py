"""The vehicle's payload process, so that a mission driving MAVLink vehicles finds targets as
one driving simulated vehicles does.

With ``--zenoh-connect``, ``--mission``, ``--robot-id`` and ``--target ID:X:Y`` (mission-local
metres) it publishes every target that comes within ``--sensor-range-m`` of the vehicle's
track on ``keys.robot_detections`` (``protocol.messages.PayloadDetection``), as a real
sensor's payload process would. With ``--trn-hz`` it also runs a TRN estimator
(:class:`TrnEstimator`): its true position (plus ``--trn-noise-m`` of seeded
noise, claiming ``--trn-accuracy-m``) on ``keys.robot_trn`` at that rate (wall time);
``trn off`` stops it.
"""

from __future__ import annotations

import json
import random
import time

from adapters.range_sensor import RangeSensor
from sim.mavlink_vehicle.config import VehicleConfig


class TrnEstimator:
    """The vehicle's TRN process: its true position (plus seeded noise) on ``keys.robot_trn``
    every ``1 / --trn-hz`` wall seconds, as an estimator on the companion computer would."""

    def __init__(self, config: VehicleConfig, session, key: str,
                 origin: tuple[float, float]) -> None:
        self.period_s = 1.0 / config.trn_hz
        self.accuracy_m, self.noise_m = config.trn_accuracy_m, config.trn_noise_m
        self.origin = origin
        self.rng = random.Random(config.seed + 1)
        self.on = True
        self.next_s = 0.0
        self.key = key
        self.session = session

    def tick(self, x_m: float, y_m: float, depth_m: float) -> None:
        now = time.monotonic()
        if not self.on or now < self.next_s:
            return
        self.next_s = now + self.period_s
        ox, oy = self.origin
        estimate = {"x_m": x_m + ox + self.rng.gauss(0, self.noise_m),
                    "y_m": y_m + oy + self.rng.gauss(0, self.noise_m), "depth_m": depth_m,
                    "accuracy_m": self.accuracy_m, "time_unix_s": time.time()}
        self.session.put(self.key, json.dumps(estimate))


class Payload:
    """The vehicle's target sensor and its payload process: publishes each target that comes
    within ``--sensor-range-m`` of the track on ``keys.robot_detections``, once (and repeats
    it, as ``robot-payload`` does)."""

    def __init__(self, config: VehicleConfig) -> None:
        import zenoh  # only a vehicle with a payload needs Zenoh

        from adapters.payload_bridge import DetectionPublisher
        from protocol.keys import robot_detections, robot_trn
        from runtime.settings import zenoh_config

        mission, robot_id = config.mission, config.robot_id
        if not (mission and robot_id):
            raise ValueError("--zenoh-connect needs --mission and --robot-id")
        # the targets are in mission-local metres; the track is relative to the start point
        self.origin = config.mission_origin
        self.sensor = RangeSensor(config.target, config.sensor_range_m)
        self.session = zenoh.open(zenoh_config("client", [], list(config.zenoh_connect), None))
        self.publisher = DetectionPublisher(self.session, robot_detections(mission, robot_id))
        self.trn = (TrnEstimator(config, self.session, robot_trn(mission, robot_id), self.origin)
                    if config.trn_hz > 0 else None)
        self.sense(0.0, 0.0, 0.0, 0.0)

    def sense(self, x0: float, y0: float, x1: float, y1: float) -> None:
        from protocol.messages import PayloadDetection

        ox, oy = self.origin
        for t in self.sensor.sense(x0 + ox, y0 + oy, x1 + ox, y1 + oy):
            self.publisher.publish(PayloadDetection(target_id=t.target_id, x_m=t.x_m, y_m=t.y_m,
                                                    time_unix_s=time.time()))
        self.publisher.repeat_due()  # best effort: the agent may not listen yet

    def close(self) -> None:
        self.publisher.close()
        self.session.close()
