"""``swarm-station``: the live mission in Foxglove, on the shore laptop.

Joins the mission's Zenoh network as an operator through a node's router (``--connect``, and
``--zenoh-config`` for the operator's credentials from ``swarm-fleet init``), serves what it
sees over the Foxglove WebSocket protocol (foxglove-sdk, ``ws://127.0.0.1:8765`` by default;
open it in Foxglove with "Open connection") and records the same to one MCAP file.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any, NoReturn

import foxglove
import zenoh
from pydantic import Field

from protocol.config import ConfigError, MissionConfig, load_document, load_mission
from protocol.records import MissionRecord, topic
from runtime.lifecycle import Lifecycle, StageFaults
from runtime.recording import Recorder, RecordingError
from runtime.settings import load_settings, open_session, zenoh_config
from runtime.systemd import setup_logging, stop_on_signals
from station.model import fixed_channels
from station.server import FoxgloveSink, Station

PROG = "swarm-station"


class ServeError(RuntimeError):
    """The Foxglove WebSocket server could not start (a port in use ...)."""


class StationSettings(StageFaults):
    """The station's settings (TOML ``--config``, flags on top)."""

    mission_file: Path
    connect: list[str] = Field(min_length=1)
    """Node routers to join through (the first that answers; the others as fallbacks)."""
    zenoh_config: Path | None = None
    """JSON5 Zenoh base config: the operator identity (TLS or password) of ``swarm-fleet``."""
    host: str = "127.0.0.1"
    port: int = Field(default=8765, ge=0, le=65535)
    """Foxglove WebSocket port; 0 picks a free one (printed)."""
    record: Path | None = None
    """The station's MCAP file (default: ``<record_dir>/<mission>_station-<host>_<start>.mcap``)."""
    record_dir: Path = Path(".")
    poll_s: float = Field(default=1.0, gt=0)
    """How often every node is asked for its status (liveliness, map version, targets)."""
    map_period_s: float = Field(default=3.0, gt=0)
    """The network map is fetched at most this often, and only when its version changed."""
    client_backlog: int = Field(default=1024, ge=1)
    """Messages buffered per WebSocket client; a client that does not read loses the oldest."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2: no usage dump
        self.exit(2, f"{PROG}: {message}\n")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = _Parser(prog=PROG, description=__doc__)
    p.add_argument("--config", type=Path, help="station settings, TOML")
    p.add_argument("--mission-file", type=Path)
    p.add_argument("--connect", action="append", help="a node's router endpoint (repeatable)")
    p.add_argument("--zenoh-config", type=Path, help="Zenoh base config (operator identity)")
    p.add_argument("--host")
    p.add_argument("--port", type=int)
    p.add_argument("--record", type=Path, help="the station's MCAP file")
    p.add_argument("--record-dir", type=Path)
    p.add_argument("--poll-s", type=float)
    p.add_argument("--map-period-s", type=float)
    p.add_argument("-v", "--verbose", action="store_true")
    return p.parse_args(argv)


class StationProcess(Lifecycle):
    """The station's composition root: the recorder, the Foxglove server and its sink, the
    Zenoh session and the subscriptions, opened in order and closed in reverse; its stages
    are the picture (:meth:`Station.run_picture`) and the status poll."""

    name = PROG

    def __init__(self, stop: threading.Event, settings: StationSettings, mission: MissionConfig,
                 document: dict[str, Any], conf: zenoh.Config) -> None:
        super().__init__(stop, kill_stage=settings.debug_kill_stage)
        self.settings, self.mission, self.document, self._conf = settings, mission, document, conf
        self.station: Station | None = None

    def on_configure(self) -> None:
        st, parts, started = self.settings, self.parts, time.time()
        # foxglove=False: the picture itself shows what the Map panel needs (station.model)
        recorder = parts.enter_context(
            Recorder(st.record, foxglove=False) if st.record is not None else
            Recorder.for_process(st.record_dir, self.mission.mission, "station", "station",
                                 start_unix_s=started, fsync=False, foxglove=False))
        recorder.record(topic("station", "station", "mission"), MissionRecord(
            process="station", process_id="station", mission=self.mission.mission,
            mission_config=self.document, started_unix_s=started))
        context = foxglove.Context()
        try:
            server = foxglove.start_server(
                name=f"pheronet {self.mission.mission}", host=st.host, port=st.port,
                context=context, message_backlog_size=st.client_backlog)
        except Exception as exc:  # the SDK raises its own error types (port in use ...)
            raise ServeError(f"cannot serve on {st.host}:{st.port}: {exc}") from exc
        parts.callback(server.stop)
        foxglove_sink = FoxgloveSink(context, fixed_channels(self.mission))
        parts.callback(recorder.remove_sink, recorder.add_sink(foxglove_sink))
        session = parts.enter_context(open_session(self._conf, "the station"))
        self.station = Station(self.mission, session, recorder, poll_s=st.poll_s,
                               map_period_s=st.map_period_s, advertise=foxglove_sink.advertise)
        print(f"{PROG}: serving ws://{st.host}:{server.port} (mission {self.mission.mission}),"
              f" recording to {recorder.paths[0]}", flush=True)

    def on_activate(self) -> None:
        station, stop = self.station, self.stop
        assert station is not None
        for declared in station.declare():
            self.parts.callback(_undeclare, declared)
        self.parts.callback(station.undeclare_robots)
        self.stages.start("picture", lambda: station.run_picture(stop))
        self.stages.start("poll", lambda: station.run_poll(stop))


def _undeclare(declared: Any) -> None:
    with contextlib.suppress(zenoh.ZError):
        declared.undeclare()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging(logging.INFO if args.verbose else logging.WARNING)
    stop = stop_on_signals()
    try:
        settings = load_settings(StationSettings, args.config, {
            "mission_file": args.mission_file, "connect": args.connect,
            "zenoh_config": args.zenoh_config, "host": args.host, "port": args.port,
            "record": args.record, "record_dir": args.record_dir, "poll_s": args.poll_s,
            "map_period_s": args.map_period_s,
        })
        doc = load_document(settings.mission_file)
        mission = load_mission(doc)
        conf = zenoh_config("client", [], settings.connect, settings.zenoh_config)
    except ConfigError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    try:
        return StationProcess(stop, settings, mission, doc, conf).run()
    except RecordingError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except (ConfigError, ServeError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
