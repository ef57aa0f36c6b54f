"""Deposit (eq. 19-20), the trace matrix, and Algorithm 2 with delta semantics.

Algorithm 2 as printed, ``P_net' = P_net + P_r .* M_trace``, re-adds in every visited cell
everything the robot had downloaded. The text says the robot uploads "the change of the
pheromone map caused by its behaviour", so a robot uploads the *delta* since its last sync
and the network adds it. Deltas add, so nodes that apply the same set of deltas hold the
same map in any order; an identity ``(robot id, sequence number)`` makes applying one twice
a no-op (docs/SPEC.md, "The exchange").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pheromone.errors import InvalidDelta


def deposit(pheromone: np.ndarray, trace: np.ndarray, cell: tuple[int, int], k: float = 1.0) -> None:
    """Eq. 19-20 in place: add ``k`` at the robot's cell and mark it in ``M_trace``."""
    pheromone[cell] += k
    trace[cell] = True


@dataclass(frozen=True, eq=False)
class Delta:
    """A sparse change of the pheromone map: ``values`` added at flat ``cells`` (unique, sorted)."""

    cells: np.ndarray
    values: np.ndarray

    @staticmethod
    def empty() -> Delta:
        return Delta(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float64))

    @staticmethod
    def from_cells(cells: np.ndarray, weight: float = 1.0) -> Delta:
        """The delta of deposits at ``cells`` (repeats add up), each of ``weight``."""
        unique, counts = np.unique(np.asarray(cells, dtype=np.int64), return_counts=True)
        return Delta(unique, counts * float(weight))

    def __len__(self) -> int:
        return int(self.cells.size)

    def total(self) -> float:
        return float(self.values.sum())

    def validate(self, map_size: int, accessible: np.ndarray | None = None) -> None:
        """Raise :class:`InvalidDelta` unless this delta may be merged into a map of ``map_size``."""
        c, v = self.cells, self.values
        if not np.issubdtype(c.dtype, np.integer):
            raise InvalidDelta(f"cells must be integer indices, got {c.dtype}")
        if c.ndim != 1 or v.ndim != 1 or c.shape != v.shape:
            raise InvalidDelta(f"cells and values must be 1-D of one length, got {c.shape} and {v.shape}")
        if c.size and (c.min() < 0 or c.max() >= map_size):
            raise InvalidDelta(f"cell index out of range 0..{map_size - 1}")
        if c.size > 1 and np.any(np.diff(c) <= 0):
            raise InvalidDelta("cells must be unique and sorted")
        if not np.all(np.isfinite(v)):
            raise InvalidDelta("values must be finite (no NaN or inf)")
        if np.any(v < 0):
            raise InvalidDelta("values must not be negative: pheromone is only ever deposited")
        if accessible is not None and c.size and not accessible.ravel()[c].all():
            raise InvalidDelta("delta touches a cell outside the area of interest")

    def add_to(self, pheromone: np.ndarray) -> None:
        """``P += delta`` in place (cells are unique, so plain fancy indexing is exact)."""
        pheromone.ravel()[self.cells] += self.values

    @staticmethod
    def sum(deltas: list[Delta]) -> Delta:
        """One delta equal to applying all of ``deltas``."""
        if not deltas:
            return Delta.empty()
        cells = np.concatenate([d.cells for d in deltas])
        values = np.concatenate([d.values for d in deltas])
        unique, inverse = np.unique(cells, return_inverse=True)
        return Delta(unique, np.bincount(inverse, weights=values, minlength=unique.size))


def delta_since_sync(pheromone: np.ndarray, base: np.ndarray) -> Delta:
    """``P_r - base``: what the robot added since its last sync (the finite cells only)."""
    finite = np.isfinite(base).ravel()
    diff = np.zeros(base.size)
    diff[finite] = pheromone.ravel()[finite] - base.ravel()[finite]
    cells = np.flatnonzero(diff)
    return Delta(cells.astype(np.int64), diff[cells])


def merge(net: np.ndarray, robot: np.ndarray, base: np.ndarray) -> tuple[np.ndarray, Delta]:
    """Algorithm 2 with delta semantics: returns ``P_net' = P_net + (P_r - base)`` and the delta.

    After the exchange the robot sets ``P_r' = base' = P_net'`` and clears ``M_trace``.
    """
    delta = delta_since_sync(robot, base)
    merged = net.copy()
    delta.add_to(merged)
    return merged, delta


class NetworkMap:
    """The node network's logical map: the sum of every applied delta, each identity once."""

    def __init__(self, initial: np.ndarray) -> None:
        self.pheromone = initial.astype(np.float64, copy=True)
        self._accessible = np.isfinite(initial)
        self._applied: set[tuple[str, int]] = set()

    @property
    def version(self) -> int:
        """How many distinct deltas have been applied."""
        return len(self._applied)

    def has(self, robot_id: str, seq: int) -> bool:
        return (robot_id, seq) in self._applied

    def apply(self, robot_id: str, seq: int, delta: Delta) -> bool:
        """Add ``delta`` unless identity ``(robot_id, seq)`` was applied already; True if added.

        Invalid deltas raise :class:`InvalidDelta` and change nothing.
        """
        if (robot_id, seq) in self._applied:
            return False
        delta.validate(self.pheromone.size, self._accessible)
        delta.add_to(self.pheromone)
        self._applied.add((robot_id, seq))
        return True
