"""The node's durable store: every applied delta, target sighting and swarm t_back report, in
SQLite.

WAL journal with ``synchronous=FULL``: a commit returns only once the delta is on disk, so
what the node acknowledged survives SIGKILL and power loss (``synchronous=NORMAL`` with
``sync=False``: SIGKILL only, for a simulated mission on one machine). The primary key
``(robot_id, seq)`` is the delta's identity; ``INSERT OR IGNORE`` makes applying it again a
no-op whatever node or robot resends it (docs/SPEC.md, "The exchange"). Each delta keeps the
digest of its content (:func:`delta_digest`: cells, values and the steps it covers): one
identity, one content; a different content offered for a held identity is a conflict, kept in
``conflicts`` for the operator.

The swarm's t_back history (``reports``) keeps each report once, by the identity of the delta
it came with, in the order this node applied them (``n``): the order the window a robot gets
is cut from, the same after a restart.

The schema is versioned (``meta.schema``). A store of schema 2 is migrated at open (it gains
the empty ``reports`` table: it was written before any report existed); one of another
version is refused with a sentence saying so: a mission's store is written by one
node-server version (its state directory is per mission, as the fingerprint check already
requires).
"""

from __future__ import annotations

import hashlib
import sqlite3
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pheromone.maps import Delta
from protocol.messages import Sighting, SwarmReport

SCHEMA_VERSION = "3"
"""1: no step ranges (and, before that, no digests); 2: each delta's ``first_step`` and
``last_step``, covered by its digest; 3: the swarm t_back reports (``reports``)."""
MIGRATES_FROM = "2"
"""The one earlier schema opened and migrated (it only lacks ``reports``)."""
SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS deltas (
    robot_id TEXT NOT NULL, seq INTEGER NOT NULL,
    first_step INTEGER NOT NULL, last_step INTEGER NOT NULL,
    cells BLOB NOT NULL, vals BLOB NOT NULL,
    via_node TEXT NOT NULL, applied_unix_s REAL NOT NULL, digest BLOB NOT NULL,
    PRIMARY KEY (robot_id, seq)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS conflicts (
    robot_id TEXT NOT NULL, seq INTEGER NOT NULL, held BLOB NOT NULL, offered BLOB NOT NULL,
    via TEXT NOT NULL, unix_s REAL NOT NULL);
CREATE TABLE IF NOT EXISTS sightings (
    robot_id TEXT NOT NULL, target_id TEXT NOT NULL,
    x_m REAL NOT NULL, y_m REAL NOT NULL, step INTEGER NOT NULL,
    PRIMARY KEY (robot_id, target_id)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS reports (
    n INTEGER PRIMARY KEY, robot_id TEXT NOT NULL, seq INTEGER NOT NULL,
    t_back REAL NOT NULL, gain REAL NOT NULL, UNIQUE (robot_id, seq));
"""


class StoreError(RuntimeError):
    """The store cannot be opened or belongs to another mission."""


@dataclass(frozen=True)
class StoredDelta:
    robot_id: str
    seq: int
    first_step: int
    last_step: int
    delta: Delta
    digest: bytes = b""

    def __post_init__(self) -> None:
        if not self.digest:
            object.__setattr__(self, "digest", delta_digest(self.delta, self.first_step,
                                                            self.last_step))

    @property
    def steps(self) -> tuple[int, int]:
        return self.first_step, self.last_step


def delta_digest(delta: Delta, first_step: int, last_step: int) -> bytes:
    """The content of a delta in 16 bytes: SHA-256 of its step range (two int64 LE), cells
    (int64 LE) and values (f64 LE), the same on every node whatever path the delta took."""
    h = hashlib.sha256(np.asarray([first_step, last_step], dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(delta.cells, dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(delta.values, dtype="<f8").tobytes())
    return h.digest()[:16]


def mission_fingerprint(mission_json: str) -> str:
    return hashlib.sha256(mission_json.encode()).hexdigest()[:16]


class Store:
    """``deltas.sqlite`` in the node's state directory."""

    def __init__(self, state_dir: Path, fingerprint: str, *, sync: bool = True) -> None:
        state_dir.mkdir(parents=True, exist_ok=True)
        self.path = state_dir / "deltas.sqlite"
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(f"PRAGMA synchronous={'FULL' if sync else 'NORMAL'}")
            self._db.executescript(SCHEMA)
            row = self._db.execute("SELECT value FROM meta WHERE key='mission'").fetchone()
            version = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
            if row is None:
                self._db.execute("INSERT INTO meta VALUES ('mission', ?), ('schema', ?)",
                                 (fingerprint, SCHEMA_VERSION))
            elif version is not None and version[0] == MIGRATES_FROM and row[0] == fingerprint:
                # SCHEMA above created the empty reports table: schema 3 from here on
                self._db.execute("UPDATE meta SET value = ? WHERE key = 'schema'",
                                 (SCHEMA_VERSION,))
                version = (SCHEMA_VERSION,)
        except sqlite3.Error as exc:
            raise StoreError(f"{self.path}: cannot open the store: {exc}") from None
        if row is not None and (version is None or version[0] != SCHEMA_VERSION):
            raise StoreError(
                f"{self.path}: a store of schema {version[0] if version else 1}, written by "
                f"another node-server version (this one writes schema {SCHEMA_VERSION}: deltas "
                f"with their step ranges, and migrates schema {MIGRATES_FROM}); give a fresh "
                f"state directory"
            )
        if row is not None and row[0] != fingerprint:
            raise StoreError(
                f"{self.path}: holds another mission (fingerprint {row[0]}, this one "
                f"{fingerprint}); give a fresh state directory"
            )

    def add(self, deltas: list[StoredDelta], sightings: list[Sighting], via_node: str,
            reports: Sequence[SwarmReport] = ()) -> list[bool]:
        """Make ``deltas``, ``sightings`` and swarm ``reports`` durable in one transaction;
        per delta, True where it is new (False: that identity was stored already). A report
        is kept once per identity, appended to the history's order."""
        now = time.time()
        new: list[bool] = []
        cur = self._db.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            for d in deltas:
                cur.execute(
                    "INSERT OR IGNORE INTO deltas VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (d.robot_id, d.seq, d.first_step, d.last_step,
                     d.delta.cells.astype("<i4").tobytes(),
                     d.delta.values.astype("<f8").tobytes(), via_node, now, d.digest),
                )
                new.append(cur.rowcount == 1)
            for s in sightings:
                cur.execute(
                    "INSERT OR IGNORE INTO sightings VALUES (?, ?, ?, ?, ?)",
                    (s.robot_id, s.target_id, s.x_m, s.y_m, s.step),
                )
            for r in reports:
                cur.execute("INSERT OR IGNORE INTO reports (robot_id, seq, t_back, gain) "
                            "VALUES (?, ?, ?, ?)", (r.robot_id, r.seq, r.t_back, r.gain))
            cur.execute("COMMIT")
        except BaseException:
            if self._db.in_transaction:  # SQLite may have rolled back itself (a full disk)
                cur.execute("ROLLBACK")
            raise
        return new

    def add_conflict(self, robot_id: str, seq: int, held: bytes, offered: bytes, via: str) -> None:
        """Keep a conflict (one identity, two contents) for the operator; durable at once."""
        self._db.execute("INSERT INTO conflicts VALUES (?, ?, ?, ?, ?, ?)",
                         (robot_id, seq, held, offered, via, time.time()))

    def conflicts(self) -> list[tuple[str, int, str]]:
        """``(robot_id, seq, via)`` of every conflict recorded."""
        return [(r, s, v) for r, s, v in
                self._db.execute("SELECT robot_id, seq, via FROM conflicts ORDER BY unix_s")]

    def deltas(self) -> Iterator[StoredDelta]:
        for robot_id, seq, first, last, cells, vals, digest in self._db.execute(
            "SELECT robot_id, seq, first_step, last_step, cells, vals, digest FROM deltas"
        ):
            cells_a = np.frombuffer(cells, "<i4").astype(np.int64)
            yield StoredDelta(robot_id, seq, first, last,
                              Delta(cells_a, np.frombuffer(vals, "<f8").copy()), digest)

    def sightings(self) -> list[Sighting]:
        return [
            Sighting(robot_id=r, target_id=t, x_m=x, y_m=y, step=s)
            for r, t, x, y, s in self._db.execute("SELECT * FROM sightings")
        ]

    def reports(self) -> list[SwarmReport]:
        """The swarm's t_back history, in the order this node applied it."""
        return [SwarmReport(robot_id=r, seq=s, t_back=t, gain=g) for r, s, t, g in
                self._db.execute("SELECT robot_id, seq, t_back, gain FROM reports ORDER BY n")]

    def close(self) -> None:
        self._db.close()
