"""The robot's side of the exchange: its deltas until a node acknowledges them, and the
version of its map (docs/SPEC.md, "The exchange").

Deposits since the last exchange are sealed into a delta with the next sequence number when
an exchange starts; every unacknowledged delta goes with every exchange, so a refused, failed
or timed-out exchange loses nothing and the next visit, at any node, sends it again. The next
sequence number, the unacknowledged deltas and the deposits not yet sealed are kept in
the state directory, so a restarted agent neither loses them nor reuses a number: ``ledger.json``
(written atomically at every seal and acknowledgement) and, for the deposits since it was
written, ``ledger.journal``, one line per deposit synced to disk before :meth:`Ledger.deposited`
returns. Rewriting ``ledger.json`` at every deposit cost about 0.5 ms of CPU and 6 ms of wall
a step (two opens, a write, an fsync, a rename); a line written in place into the journal's
preallocated zeros and ``fdatasync`` about 0.07 ms and 1 ms (no metadata to commit).

A journal line is ``STEP CELL CRC``, the CRC-32 of ``STEP CELL`` in hex: a reader takes the
lines that carry the steps after the last one ``ledger.json`` holds, in order, and stops at
the first that does not (a torn write, zeros, a line from before ``ledger.json`` was written).

Each delta names the robot's steps it covers (``first_step..last_step``), by which a node
bounds it (``deposit_k`` per step, eq. 19-20). The ledger counts the steps itself, one per
deposit (a robot deposits once per step, and step 0, the start, has none): :attr:`last_step`
is the robot's step, which a restarted agent carries on from, so that its records' steps
keep growing across restarts and a range never claims a step twice.
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path

import numpy as np

from pheromone.maps import Delta
from protocol.messages import Download, ExchangeReply, WireDelta
from protocol.versions import Version

JOURNAL_CHUNK = 64 * 1024
"""The journal grows by this many zero bytes at a time (synced once), so that a deposit's line
overwrites allocated zeros and its ``fdatasync`` has no file size to commit."""


def journal_path(path: Path) -> Path:
    """The deposits since ``path`` (``ledger.json``) was written: ``ledger.journal``."""
    return path.with_suffix(".journal")


def _journal_line(step: int, cell: int) -> bytes:
    body = b"%d %d" % (step, cell)
    return body + b" %08x\n" % zlib.crc32(body)


def _journal_cells(raw: bytes, first_step: int) -> list[int]:
    """The cells of the consecutive journal lines from step ``first_step`` on."""
    cells: list[int] = []
    for line in raw.split(b"\n")[:-1]:  # the last piece has no newline: never whole
        body, _, crc = line.rpartition(b" ")
        parts = body.split(b" ")
        try:
            ok = len(parts) == 2 and int(crc, 16) == zlib.crc32(body)
            step, cell = int(parts[0]), int(parts[1])
        except ValueError:
            break
        if not ok or step != first_step + len(cells):
            if ok and step < first_step and not cells:
                continue  # written before ledger.json was (a crash between the two)
            break
        cells.append(cell)
    return cells


class Ledger:
    def __init__(self, robot_id: str, path: Path | None, deposit_k: float = 1.0, *,
                 sync: bool = True) -> None:
        """The ledger of ``path`` (None: in memory); ``deposit_k`` reads a ledger written by an
        earlier version, whose deltas name no steps (one step per deposit). ``sync``: each
        write is synced to disk before it returns (a power loss keeps it); without, it is
        written to the kernel only (the process's death keeps it, a power loss may not)."""
        self.robot_id = robot_id
        self.path = path
        self.sync = sync
        self.next_seq = 1
        self.next_step = 1
        """The step the next sealed delta begins with."""
        self.pending: dict[int, WireDelta] = {}
        self.unsealed: list[int] = []
        self.have = Version()
        """The deltas the robot's map holds (its own since the restart, and downloaded ones)."""
        if path is not None and path.exists():
            doc = json.loads(path.read_text())
            self.next_seq = int(doc["next_seq"])
            for d in doc["pending"]:
                if "first_step" not in d:  # a ledger of an earlier version: one step a deposit
                    steps = max(1, round(sum(d["values"]) / deposit_k))
                    d = {**d, "first_step": self.next_step, "last_step": self.next_step + steps - 1}
                wire = WireDelta.model_validate(d)
                self.pending[wire.seq] = wire
                self.next_step = max(self.next_step, wire.last_step + 1)
            self.next_step = max(self.next_step, int(doc.get("next_step", 1)))
            self.unsealed = [int(c) for c in doc.get("unsealed", [])]
        if path is not None and journal_path(path).exists():
            self.unsealed += _journal_cells(journal_path(path).read_bytes(), self.last_step + 1)
        self._journal: int | None = None  # the journal's descriptor, once written
        self._journal_at = 0  # where its next line goes
        self._journal_size = 0

    @property
    def last_step(self) -> int:
        """The robot's latest step: that of its latest deposit, 0 before the first."""
        return self.next_step - 1 + len(self.unsealed)

    def deposited(self, flat_cell: int) -> None:
        """One step's deposit, kept on disk before this returns (synced, with ``sync``)."""
        self.unsealed.append(int(flat_cell))
        if self.path is None:
            return
        if self._journal is None:
            self.save()  # ledger.json with what was loaded, and an empty journal
            return
        line = _journal_line(self.last_step, int(flat_cell))
        end = self._journal_at + len(line)
        if end > self._journal_size:
            grow = max(JOURNAL_CHUNK, end - self._journal_size)
            os.pwrite(self._journal, bytes(grow), self._journal_size)
            self._journal_size += grow
            if self.sync:
                os.fsync(self._journal)
        os.pwrite(self._journal, line, self._journal_at)
        if self.sync:
            os.fdatasync(self._journal)
        self._journal_at = end

    def seal(self, k: float) -> None:
        """Turn the deposits since the last seal into the next delta."""
        if self.unsealed:
            seq, first = self.next_seq, self.next_step
            last = first + len(self.unsealed) - 1  # one deposit per step
            self.pending[seq] = WireDelta.of(self.robot_id, seq,
                                             Delta.from_cells(np.asarray(self.unsealed), k),
                                             first, last)
            self.have.add(self.robot_id, seq)
            self.next_seq, self.next_step = seq + 1, last + 1
            self.unsealed = []
            self.save()

    def outgoing(self) -> list[WireDelta]:
        return [d for _, d in sorted(self.pending.items())]

    def settle(self, reply: ExchangeReply, initial: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Drop the acknowledged deltas and take the download. Returns ``(cells, values,
        full)``: what to add to the map, or the whole new map; and records the new version.
        A full map holds none of the pending deltas, which are added back to it."""
        for seq in reply.acked:
            self.pending.pop(seq, None)
        self.save()
        dl: Download | None = reply.download
        empty = np.zeros(0, dtype=np.int64)
        if dl is None:
            return empty, np.zeros(0), None
        if dl.mode == "full":
            full = initial.copy()
            full.ravel()[np.asarray(dl.cells, dtype=np.int64)] += np.asarray(dl.values)
            for d in self.pending.values():
                d.to_delta().add_to(full)
            own = list(self.have.seqs_of(self.robot_id))
            self.have = Version.from_wire(reply.version)
            for s in own:
                self.have.add(self.robot_id, s)
            return empty, None, full
        cells: list[int] = []
        values: list[float] = []
        for wire in dl.deltas:
            if not self.have.has(wire.robot_id, wire.seq):
                self.have.add(wire.robot_id, wire.seq)
                cells.extend(wire.cells)
                values.extend(wire.values)
        return np.asarray(cells, dtype=np.int64), np.asarray(values, dtype=np.float64), None

    def save(self) -> None:
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        doc = {"next_seq": self.next_seq, "next_step": self.next_step,
               "pending": [d.model_dump() for d in self.outgoing()], "unsealed": self.unsealed}
        tmp.write_text(json.dumps(doc))
        if self.sync:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self._reset_journal()

    def _reset_journal(self) -> None:
        """Zero the journal's lines (ledger.json holds them now); open it the first time."""
        assert self.path is not None
        if self._journal is None:
            self._journal = os.open(journal_path(self.path), os.O_RDWR | os.O_CREAT, 0o644)
            self._journal_size = os.fstat(self._journal).st_size
            self._journal_at = self._journal_size  # zero all of what an earlier run left
        if self._journal_at:
            os.pwrite(self._journal, bytes(self._journal_at), 0)
            self._journal_at = 0

    def close(self) -> None:
        """Close the journal (the ledger stays readable from disk)."""
        if self._journal is not None:
            os.close(self._journal)
            self._journal = None
