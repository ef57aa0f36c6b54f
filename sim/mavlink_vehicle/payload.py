"""The vehicle's payload process, so that a mission driving MAVLink vehicles finds targets as
one driving simulated vehicles does.

With ``--zenoh-connect``, ``--mission``, ``--robot-id`` and ``--target ID:X:Y`` (mission-local
metres) it publishes every target that comes within ``--sensor-range-m`` of the vehicle's
track on ``keys.robot_detections`` (``protocol.messages.PayloadDetection``), as a real
sensor's payload process would. With ``--trn-hz`` it also runs a TRN estimator
(``sim.mavlink_vehicle.navigation``): its true position (plus ``--trn-noise-m`` of seeded
noise, claiming ``--trn-accuracy-m``) on ``keys.robot_trn`` at that rate (wall time);
``trn off`` stops it.
"""

from __future__ import annotations

import time

from adapters.range_sensor import RangeSensor
from sim.mavlink_vehicle.config import VehicleConfig
from sim.mavlink_vehicle.navigation import TrnEstimator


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
