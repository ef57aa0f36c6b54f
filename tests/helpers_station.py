"""A Foxglove WebSocket client (the client side of subprotocol ``foxglove.sdk.v1``) and a
``swarm-station`` process for the station tests."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from helpers_procs import dies_with_us

from station.probe import SUBPROTOCOL, FoxgloveClient, Received

__all__ = ["SUBPROTOCOL", "FoxgloveClient", "Received", "StationProcess", "connect_station",
           "schema_of"]


@dataclass
class StationProcess:
    """``python -m station`` on a free port; waits for its ``serving ws://...`` line. Its
    standard error is read as it comes (a pipe nobody reads fills at 64 kB and then blocks
    the station's next log line), and kept for :meth:`stderr`."""

    mission_file: Path
    connect: list[str]
    record: Path
    extra: list[str] = field(default_factory=list)
    url: str = ""
    lines: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        argv = [sys.executable, "-m", "station", "--mission-file", str(self.mission_file),
                "--port", "0", "--record", str(self.record), *self.extra]
        for ep in self.connect:
            argv += ["--connect", ep]
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, start_new_session=True, preexec_fn=dies_with_us())
        self._err: list[str] = []
        self._err_reader = threading.Thread(target=self._read_stderr, daemon=True)
        self._err_reader.start()
        try:
            assert self.proc.stdout is not None
            line = self.proc.stdout.readline()  # the readiness line (or EOF if it failed)
            if "serving ws://" not in line:
                raise AssertionError(f"station did not start: {line!r} {self.stderr()}")
            self.url = line.split("serving ")[1].split()[0]
        except BaseException:
            self.stop()
            raise

    def _read_stderr(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self._err.append(line)

    def stderr(self) -> str:
        """What the station wrote on its standard error (all of it once it has exited)."""
        if self.proc.poll() is not None:
            self._err_reader.join(5.0)
        return "".join(self._err)

    def stop(self, timeout_s: float = 15.0) -> int:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout_s)
        self._err_reader.join(5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if self.proc.stderr is not None and not self._err_reader.is_alive():
            self.proc.stderr.close()  # else its reader still has it (a grandchild holds it)
        return self.proc.returncode


def connect_station(url: str, fleet, timeout_s: float = 60.0) -> FoxgloveClient:
    """A client of the station a mission runner started (its port opens once it has
    imported); fails at once if one of the fleet's processes died."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return FoxgloveClient(url)
        except OSError:
            fleet.procs.check_running()
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)  # polling the port: the readiness signal itself


def schema_of(channel: dict[str, Any]) -> dict:
    assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema", channel
    return json.loads(channel["schema"])
