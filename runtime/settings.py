"""Process settings shared by the robot agent and the node server: a TOML file validated by
a pydantic model that forbids unknown keys, overridden by command-line flags (file, then
flags, as pydantic-settings orders its sources); and the Zenoh session config they open."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal, TypeVar

import zenoh
from pydantic import BaseModel, Field, ValidationError

from protocol.config import ConfigError, describe_validation_error, load_document
from runtime.lifecycle import StageFaults
from runtime.recording import Recorder
from runtime.security import open_session_or_explain

S = TypeVar("S", bound=BaseModel)
log = logging.getLogger(__name__)


class ProcessSettings(StageFaults):
    """What the settings of every pheronet process hold: its mission, its Zenoh base config,
    its state directory and its recordings."""

    mission_file: Path
    zenoh_config: Path | None = None
    """Optional JSON5 Zenoh config (TLS, credentials, ACLs) under the settings above."""
    state_dir: Path = Path("state")
    record: Path | None = None
    """One MCAP file, no rotation (tests, short runs); by default the process records to
    ``record_dir`` instead."""
    record_dir: Path | None = None
    """Directory of this process's MCAP files, one per process named by mission, process id
    and start time, rotated hourly or at 512 MiB (default: ``state_dir``; under systemd the
    unit's LogsDirectory)."""
    telemetry_period_s: float | None = Field(default=1.0, gt=0)
    """Live telemetry for the shore station (best effort, congestion control DROP): at most
    one message per this many seconds; None: none. An AUV publishes only right after an
    exchange, when it is within reach of a node."""
    durable_writes: bool = True
    """Sync to disk what must outlive a power loss before it counts as kept: the robot's
    ledger (each deposit), the node's store (each commit) and the MCAP files (each flush).
    False keeps it against the process's own death only (written to the kernel, not synced):
    for a simulated mission on one machine, whose vehicles can lose power only with the
    machine that runs them all."""

    def identity(self) -> tuple[Literal["robot", "node"], str]:
        """``("robot", robot_id)`` or ``("node", node_id)``."""
        raise NotImplementedError

    def open_recorder(self, mission: str) -> Recorder:
        """The process's MCAP recorder (see ``record`` and ``record_dir``)."""
        if self.record is not None:
            return Recorder(self.record)
        kind, process_id = self.identity()
        return Recorder.for_process(self.record_dir or self.state_dir, mission, kind, process_id,
                                    fsync=self.durable_writes)


def add_durable_writes_flag(p: argparse.ArgumentParser) -> None:
    """``--no-durable-writes``: ``durable_writes = false`` for this run only. A simulated
    mission passes it on the command line, so that the settings file it writes stays the one a
    vehicle or buoy installs."""
    p.add_argument("--no-durable-writes", dest="durable_writes", action="store_const",
                   const=False, help="write the ledger, store and recordings without syncing "
                   "them to disk (a simulated mission on one machine)")


def load_settings(model: type[S], path: Path | None, overrides: dict[str, Any]) -> S:
    """``model`` from the file at ``path`` (TOML or JSON; optional) with ``overrides`` (flags
    that were given, None values dropped) on top. Relative paths in the file are relative to
    the file. Raises :class:`ConfigError` with one line naming the field."""
    doc: dict[str, Any] = {}
    if path is not None:
        doc = load_document(path)
        for name, info in model.model_fields.items():
            if name in doc and isinstance(doc[name], str) and _is_path(info.annotation):
                p = Path(doc[name]).expanduser()
                doc[name] = str(p if p.is_absolute() else (path.parent / p))
    doc.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        where = f"{path}: " if path is not None else ""
        raise ConfigError(where + describe_validation_error(exc)) from None


def _is_path(annotation: Any) -> bool:
    return annotation is Path or "Path" in str(annotation)


LEASE_MS = 2000
"""The Zenoh lease every process announces (keep-alive 4 per lease): a peer that hears
nothing from it for that long drops the link. A peer expires a link by the lease the *other*
side announced (measured: a client of a frozen router announcing 10 s noticed after 8.7 s,
of one announcing 1 s after 0.87 s), so a node's lease is how soon its robots leave it when
it freezes (SIGSTOP, a hung host) for another node's router: within their 3 s exchange
timeout, which Zenoh's default would outlast."""
ZENOH_DEFAULT_LEASE_MS = 10000
OPEN_TIMEOUT_MS = 1000
"""How long a client's handshake with one router may take (measured: after a frozen first
router's lease, the client reached the second one 10.05 s later with Zenoh's default, 1.1 s
with this)."""


def announced_lease_s(conf: zenoh.Config) -> float:
    """The lease ``conf`` announces (``LEASE_MS``, or the operator's base file's), in s."""
    return float(json.loads(conf.get_json("transport/link/tx/lease"))) / 1000


def zenoh_config(mode: str, listen: list[str], connect: list[str],
                 base_file: Path | None = None) -> zenoh.Config:
    """A Zenoh config with multicast and gossip scouting off and explicit endpoints (docs/SPEC.md,
    "Transport"); ``base_file`` (JSON5: TLS, credentials, ACLs) is loaded first.

    Links retry quickly (every 0.1 s rising to 1 s), so that a restarted node or a healed
    partition reconnects within a second; a client does not exit when its router is away.
    Every link announces ``LEASE_MS`` unless the base file sets a lease of its own.

    Shared memory is off: in the field every process talks to the others across a radio or a
    cable, never through memory, and on one machine (a simulated mission) each process's
    16 MiB pool, the peers' pools it maps and a 2 MiB watchdog channel per peer pool cost about
    40 MB per process (bench/bench_field_memory.py --pss) for messages of a few kB.
    """
    try:
        conf = zenoh.Config.from_file(str(base_file)) if base_file else zenoh.Config()
    except zenoh.ZError as exc:
        raise ConfigError(f"{base_file}: not a valid Zenoh config: {exc}") from None
    if conf.get_json("transport/link/tx/lease") == str(ZENOH_DEFAULT_LEASE_MS):
        conf.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("connect/retry", json.dumps(
        {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
    if mode == "client":
        # A client reopens its routers one at a time, in order: a frozen one (its kernel
        # still accepts) would hold the next for Zenoh's 10 s handshake timeout.
        conf.insert_json5("transport/unicast/open_timeout", str(OPEN_TIMEOUT_MS))
        conf.insert_json5("connect/timeout_ms", "30000")
        conf.insert_json5("connect/exit_on_failure", "false")
    return conf


ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"
"""Zenoh's own runtime settings (RON), read once, when the process's first session opens."""
TCP_LINGER_S = 10
"""SO_LINGER of every Zenoh TCP link (zenoh 1.10, a compile-time constant of the wheel)."""


def link_threads(links: int) -> str:
    """Zenoh's runtime settings with one RX worker thread per link that may die silently at
    once, plus two.

    Why: Zenoh closes a TCP link with SO_LINGER ``TCP_LINGER_S``, and closing one whose peer
    vanished without a FIN (a robot out of radio range, a node cut off) blocks the RX worker
    thread that closes it until the linger ends, the FIN never being acknowledged. Zenoh's
    default is two RX threads: two such closes at once and the whole session stalls for up
    to 10 s, no declarations, no queries, on every link of a node's router (measured:
    docs/MISSIONS.md, "Links that die and nodes that freeze"; eclipse-zenoh/zenoh#1101 and
    #2718). A thread costs about 13 kB resident."""
    return f"(rx: (worker_threads: {max(2, links + 2)}))"


def open_session(conf: zenoh.Config, what: str, *, links: int = 0) -> zenoh.Session:
    """Open a Zenoh session; Zenoh's generic failure becomes a sentence naming the likely
    cause (``runtime.security.open_session_or_explain``).

    ``links``: how many of its links may die silently at once (:func:`link_threads`). Zenoh
    reads its runtime settings once, when the process's first session opens, so that one
    decides; an operator's ``ZENOH_RUNTIME`` wins. The variable is set only while opening,
    so that child processes choose their own."""
    ours = ZENOH_RUNTIME_ENV not in os.environ
    if ours:
        os.environ[ZENOH_RUNTIME_ENV] = link_threads(links)
    try:
        return open_session_or_explain(conf, what)
    finally:
        if ours:
            del os.environ[ZENOH_RUNTIME_ENV]


@contextlib.contextmanager
def session_closed_quietly(conf: zenoh.Config, what: str, *, links: int = 0
                           ) -> Iterator[zenoh.Session]:
    """:func:`open_session`, closed at the end. Closing one with a link down (a robot out of
    range, a reply left unsent in a dead link) times out in zenoh 1.10 (10 s, then an error):
    that is logged, not raised, since what the process must keep is on disk by then."""
    session = open_session(conf, what, links=links)
    try:
        yield session
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:
            log.warning("%s: closing the Zenoh session timed out (a link is down): %s",
                        what, str(exc).split(" at /")[0])
