"""The fence's upload and download over MAVLink's mission protocol, as ArduPilot runs it: the
vehicle asks for each item and re-asks while the GCS is silent, so an adapter's upload must
survive a lossy link and a re-asked item."""

from __future__ import annotations

import logging
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.mavlink_vehicle.state import Channel, Upload, VehicleState

log = logging.getLogger(__package__)

FENCE = mavlink.MAV_MISSION_TYPE_FENCE
_FENCE_COMMANDS = {mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                   mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
                   mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT,
                   mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                   mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION}
GLOBAL_FRAMES = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT,
                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
_UPLOAD_TIMEOUT_S = 8.0


class MissionProtocol(VehicleState):
    """The fence mission's handlers; other mission types are refused."""

    def mission_ack(self, peer: tuple[int, int], result: int,
                    channel: Channel | None = None) -> None:
        self.send(self.mav.mission_ack_encode(*peer, result, FENCE), channel)

    def on_mission_count(self, msg) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != FENCE:
            self.mission_ack(peer, mavlink.MAV_MISSION_UNSUPPORTED)
        elif self.fence_nack is not None:
            self.mission_ack(peer, self.fence_nack)
        elif msg.count > self.config.max_fence_items:
            self.text(mavlink.MAV_SEVERITY_WARNING,
                      f"Only {self.config.max_fence_items} items are supported")
            self.mission_ack(peer, mavlink.MAV_MISSION_NO_SPACE)
        elif msg.count == 0:
            self.fence = []
            self.mission_ack(peer, mavlink.MAV_MISSION_ACCEPTED)
        else:
            self.upload = Upload(msg.count, peer, self.replying, last_item=time.monotonic())
            self.request_next()

    def request_next(self) -> None:
        up = self.upload
        assert up is not None
        up.last_request = time.monotonic()
        seq = len(up.items)
        if self.config.mission_request == "request_int":
            self.send(self.mav.mission_request_int_encode(*up.peer, seq, FENCE), up.channel)
        else:
            self.send(self.mav.mission_request_encode(*up.peer, seq, FENCE), up.channel)

    def on_mission_item_int(self, msg) -> None:
        up = self.upload
        if up is None or msg.mission_type != FENCE:
            return
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.seq != len(up.items):
            self.mission_ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        if msg.frame not in GLOBAL_FRAMES or msg.command not in _FENCE_COMMANDS:
            bad_frame = msg.frame not in GLOBAL_FRAMES
            self.mission_ack(peer, mavlink.MAV_MISSION_UNSUPPORTED_FRAME if bad_frame
                             else mavlink.MAV_MISSION_UNSUPPORTED)
            self.upload = None
            return
        up.items.append(msg)
        up.last_item = time.monotonic()
        if len(up.items) < up.count:
            self.request_next()
            return
        self.fence, self.upload = up.items, None
        log.info("fence of %d items stored", len(self.fence))
        self.mission_ack(peer, mavlink.MAV_MISSION_ACCEPTED)

    def on_mission_request_list(self, msg) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != FENCE or self.upload is not None:
            self.mission_ack(peer, mavlink.MAV_MISSION_DENIED)
        else:
            self.send(self.mav.mission_count_encode(*peer, len(self.fence), FENCE))

    def on_mission_request_int(self, msg) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != FENCE or self.upload is not None:
            self.mission_ack(peer, mavlink.MAV_MISSION_DENIED)
        elif msg.seq >= len(self.fence):
            self.mission_ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
        else:
            item = self.fence[msg.seq]
            self.send(self.mav.mission_item_int_encode(
                *peer, msg.seq, mavlink.MAV_FRAME_GLOBAL, item.command, 0, 0, item.param1, 0, 0, 0,
                item.x, item.y, 0, FENCE))

    def on_mission_clear_all(self, msg) -> None:
        if msg.mission_type == FENCE:
            self.fence = []
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        self.mission_ack(peer, mavlink.MAV_MISSION_ACCEPTED)

    def service_upload(self) -> None:
        up, now = self.upload, time.monotonic()
        if up is None:
            return
        if now - up.last_item > _UPLOAD_TIMEOUT_S:
            self.upload = None
            self.text(mavlink.MAV_SEVERITY_WARNING, "Fence upload timeout")
            self.mission_ack(up.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED, up.channel)
        elif now - up.last_request > self.config.mission_retry_s:
            self.request_next()
