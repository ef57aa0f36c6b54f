"""Exceptions of the pheromone core: one root, each carrying the field and value at fault."""

from __future__ import annotations


class PheromoneError(ValueError):
    """Root of every error the core raises."""


class InvalidGrid(PheromoneError):
    """The area of interest, cell size or a position cannot make a valid grid (Algorithm 1)."""

    def __init__(self, field: str, value: object, reason: str) -> None:
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"{field}={value!r}: {reason}")


class InvalidDelta(PheromoneError):
    """A pheromone delta that must not be merged (wrong shape, non-finite or negative values)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)
