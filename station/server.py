"""The station's I/O shell: Zenoh in, Foxglove WebSocket and MCAP out.

Zenoh callbacks (liveliness, telemetry) only queue the input (bounded: when the station falls
behind, inputs are dropped and counted, the mission never waits); a poller thread asks the
nodes for their status every ``poll_s`` and for the network map when its version changed (at
most every ``map_period_s``); one thread owns the :class:`~station.model.Picture` and records
what it returns. The recorder has two sinks of the same records, each behind its own bounded
queue and writer thread (``runtime.recording``): the station's MCAP file and
:class:`FoxgloveSink`, which logs them on foxglove-sdk channels; the SDK's WebSocket server
keeps a bounded backlog per client and drops the oldest messages of one that does not read,
so a slow or vanished client stalls neither the station nor the mission.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import foxglove
import numpy as np
import zenoh
from pydantic import BaseModel

from protocol import keys
from protocol.config import MissionConfig
from protocol.messages import StatusReply, StatusRequest, WireError, decode, encode
from protocol.records import NodeTelemetry, RobotTelemetry
from runtime.recording import Entry, Recorder, json_schema, schema_name
from station.model import Picture, robot_channels

log = logging.getLogger("station")

TICK_S = 0.5
"""How often health, the scene and the status table are refreshed."""
INPUT_QUEUE = 10_000


class FoxgloveSink:
    """A recorder sink that logs every record on a foxglove-sdk channel of its topic (JSON
    with the record's JSON Schema, as in the MCAP files), for the SDK's WebSocket server."""

    name = "foxglove"
    tick_s: float | None = None

    def __init__(self, context: foxglove.Context,
                 advertise: Sequence[tuple[str, type[BaseModel]]] = ()) -> None:
        self._context = context
        self._channels: dict[str, foxglove.Channel] = {}
        self._lock = threading.Lock()  # the writer thread and advertise() both open channels
        for topic, kind in advertise:
            self._channel(topic, kind)

    def write(self, entry: Entry) -> None:
        self._channel(entry.topic, entry.kind).log(entry.data, log_time=entry.log_time_ns)

    def advertise(self, channels: Sequence[tuple[str, type[BaseModel]]]) -> None:
        """Advertise these topics now, before their first record (any thread)."""
        for topic, kind in channels:
            self._channel(topic, kind)

    def _channel(self, topic: str, kind: type[BaseModel]) -> foxglove.Channel:
        with self._lock:
            channel = self._channels.get(topic)
            if channel is None:
                schema = foxglove.Schema(name=schema_name(kind), encoding="jsonschema",
                                         data=json.dumps(json_schema(kind)).encode())
                channel = self._channels[topic] = foxglove.Channel(
                    topic, schema=schema, message_encoding="json", context=self._context)
            return channel

    def tick(self) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None:
        with self._lock:
            channels = list(self._channels.values())
        for channel in channels:
            channel.close()


class Station:
    """Watches mission ``mission`` over ``session``; records what it shows to ``recorder``.
    Building one declares and starts nothing: the owner (``station.__main__``) calls
    :meth:`declare` and runs :meth:`run_picture` and :meth:`run_poll` as its stages."""

    def __init__(self, mission: MissionConfig, session: zenoh.Session, recorder: Recorder, *,
                 poll_s: float = 1.0, map_period_s: float = 3.0, query_timeout_s: float = 1.0,
                 picture: Picture | None = None,
                 advertise: Callable[[Sequence[tuple[str, type[BaseModel]]]], None] | None = None
                 ) -> None:
        self.mission = mission
        self._advertise = advertise
        """Opens a client's topics ahead of their first message (``FoxgloveSink.advertise``)."""
        self.session = session
        self.recorder = recorder
        self.picture = picture or Picture(mission)
        self.poll_s = poll_s
        self.map_period_s = map_period_s
        self.query_timeout_s = query_timeout_s
        self._inputs: queue.Queue[tuple[str, Any]] = queue.Queue(INPUT_QUEUE)
        # Robots' telemetry: one subscriber per robot, declared when its token first appears.
        # The fleet ACL forwards a subscription to a robot only on the robot's own keys, so a
        # wildcard over all robots would never reach one (as the runner's step subscribers).
        self._robot_subs: dict[str, Any] = {}
        self.dropped_inputs = 0

    # -- Zenoh callbacks: queue only -------------------------------------------------------

    def _put(self, kind: str, item: Any) -> None:
        try:
            self._inputs.put_nowait((kind, item))
        except queue.Full:
            self.dropped_inputs += 1

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        for kind in ("node", "robot"):
            if f"/{kind}/" in key and key.endswith("/alive"):
                self._put(f"{kind}_alive", (keys.id_in(key, kind), alive))

    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        self._put("robot_telemetry" if "/robot/" in key else "node_telemetry",
                  sample.payload.to_bytes())

    # -- running ---------------------------------------------------------------------------

    def declare(self) -> list[Any]:
        """Subscribe to the mission's liveliness tokens and the nodes' telemetry; the owner
        undeclares what this returns (and :meth:`undeclare_robots`) on the way out."""
        m = self.mission.mission
        return [
            self.session.liveliness().declare_subscriber(f"{keys.ROOT}/{m}/**", self._on_token,
                                                         history=True),
            self.session.declare_subscriber(keys.node_telemetry(m, keys.ANY), self._on_telemetry),
        ]

    def undeclare_robots(self) -> None:
        for sub in self._robot_subs.values():
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()

    def run_picture(self, stop: threading.Event) -> None:
        """The stage that owns the picture: take the inputs, refresh every ``TICK_S``."""
        next_tick = time.monotonic()
        while not stop.is_set():
            left = next_tick - time.monotonic()
            if left <= 0:
                self._show(self.picture.tick(time.time()))
                next_tick = time.monotonic() + TICK_S
                continue
            try:
                kind, item = self._inputs.get(timeout=left)
            except queue.Empty:
                continue
            try:
                self._show(self._take(kind, item))
            except Exception:  # one bad input must not end the watch
                log.exception("station: failed to take a %s", kind)

    def _take(self, kind: str, item: Any) -> list:
        now = time.time()
        p = self.picture
        if kind == "node_alive":
            return p.node_alive(item[0], item[1], now)
        if kind == "robot_alive":
            robot_id, alive = item
            if alive and robot_id not in self._robot_subs:
                if self._advertise is not None:
                    self._advertise(robot_channels(self.mission, robot_id))
                self._robot_subs[robot_id] = self.session.declare_subscriber(
                    keys.robot_telemetry(self.mission.mission, robot_id), self._on_telemetry)
            return p.robot_alive(robot_id, alive, now)
        if kind == "robot_telemetry":
            return p.robot_telemetry(RobotTelemetry.model_validate_json(item), now)
        if kind == "node_telemetry":
            return p.node_telemetry(NodeTelemetry.model_validate_json(item), now)
        if kind == "status":
            return p.node_status(item, now)
        if kind == "map":
            node_id, version, values = item
            return p.node_map(node_id, version, values, now)
        raise ValueError(f"unknown input {kind!r}")

    def _show(self, out: list) -> None:
        for topic, message in out:
            self.recorder.record(topic, message)

    # -- the status poller -----------------------------------------------------------------

    def run_poll(self, stop: threading.Event) -> None:
        """The stage that asks the nodes for their status (and the map when it changed)."""
        m = self.mission.mission
        last_map = float("-inf")
        shown_version = -1
        while not stop.wait(self.poll_s):
            try:
                replies = self._query(keys.status(m, keys.ANY), StatusRequest(mission=m))
                for reply in replies:
                    self._put("status", reply)
                best = max(replies, key=lambda r: r.map_version, default=None)
                if (best is not None and best.map_version > shown_version
                        and time.monotonic() - last_map >= self.map_period_s):
                    last_map = time.monotonic()
                    got = self._query(keys.status(m, best.node_id),
                                      StatusRequest(mission=m, include_map=True))
                    if got and got[0].map is not None:
                        shown_version = got[0].map_version
                        self._put("map", (got[0].node_id, got[0].map_version,
                                          self._values(got[0])))
            except zenoh.ZError as exc:  # no router reachable now: keep polling
                log.debug("status poll failed: %s", exc)

    def _query(self, key: str, request: StatusRequest) -> list[StatusReply]:
        replies = []
        for reply in self.session.get(key, payload=encode(request),
                                      timeout=self.query_timeout_s):
            if reply.ok is None:
                continue
            try:
                replies.append(decode(reply.ok.payload.to_bytes(), StatusReply))
            except WireError as exc:
                log.warning("unreadable status reply on %s: %s", reply.ok.key_expr, exc)
        return replies

    def _values(self, reply: StatusReply) -> np.ndarray:
        values = self.mission.grid.initial_map()
        assert reply.map is not None
        flat = values.reshape(-1)
        flat[np.asarray(reply.map.cells, dtype=np.int64)] = np.asarray(reply.map.values)
        return values
