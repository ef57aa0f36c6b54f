"""Readings: named sets of choices where the paper can be read more than one way.

docs/SPEC.md "Simulation semantics (normative)" fixes one reading, ``normative`` (the default).
Each switch below names the sentence of the paper it reads; a reading is a ``+``-joined list
of named readings, each setting some switches (``matlab+deposit-left``), applied left to
right on top of ``normative``.

- ``local_ties``, eq. 24 "p_{i*,j*} = min{p_{i+a,j+b}}" does not say which of several least
  cells: ``random`` (normative, uniform among them) or ``matlab`` (a 0-cell at random as
  Algorithm 4 steps 1-10 do, else Matlab's ``min()``: the first least cell in column-major
  order of the 3x3 block, (-1,-1), (0,-1), (1,-1), (-1,0), ...).
- ``deposit``, eq. 19 "p_{i,j}(t+1) = p_{i,j}(t) + g(r_pos(t))": the cell occupied at t,
  i.e. the cell the step leaves (``left``), or the cell it enters (``entered``, normative:
  eq. 1-2's map then holds the robot's current cell).
- ``algorithm2``, Algorithm 2 step 1 "P_net' <- P_net + P_r .* M_trace" (``printed``: the
  robot's whole value in each visited cell) vs the text's "uploads the change of the
  pheromone map caused by its behavior" (``deltas``, normative).
- ``corners``, Algorithm 3 step 1 "replace the inf elements in P with 0 ... so that we can
  sum elements up and calculate the average value": the border counts as zeros in each
  region's mean (``zeros``, normative, as printed) or is left out of the count
  (``excluded``), which stops small regions next to a corner looking empty.
- ``t_back``, Section 5.1 "When a robot has monitored the environment and searched for a
  period t_back, it will change to the visit state" (``search``, normative) vs Section 4.2
  "one robot has visited a communication node at T and visits ... again at T + t_back"
  (``cycle``: search time plus the way to the node make t_back).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from pheromone.errors import InvalidGrid

SWITCHES: dict[str, tuple[str, ...]] = {
    "local_ties": ("random", "matlab"),
    "deposit": ("entered", "left"),
    "algorithm2": ("deltas", "printed"),
    "corners": ("zeros", "excluded"),
    "t_back": ("search", "cycle"),
}


@dataclass(frozen=True)
class Reading:
    """One value per switch (the first of each in :data:`SWITCHES` is normative)."""

    local_ties: str = "random"
    deposit: str = "entered"
    algorithm2: str = "deltas"
    corners: str = "zeros"
    t_back: str = "search"

    @property
    def matlab_ties(self) -> bool:
        return self.local_ties == "matlab"

    @property
    def deposit_left(self) -> bool:
        return self.deposit == "left"

    @property
    def printed(self) -> bool:
        return self.algorithm2 == "printed"

    @property
    def finite_corners(self) -> bool:
        return self.corners == "excluded"

    @property
    def cycle(self) -> bool:
        return self.t_back == "cycle"


#: The named readings and the switches each sets.
READINGS: dict[str, dict[str, str]] = {
    "normative": {},
    "matlab": {"local_ties": "matlab"},
    "deposit-left": {"deposit": "left"},
    "printed-algorithm2": {"algorithm2": "printed"},
    "corners-excluded": {"corners": "excluded"},
    "t_back-cycle": {"t_back": "cycle"},
}


def reading(name: str) -> Reading:
    """The reading called ``name``: one of :data:`READINGS`, or several joined by ``+``.
    Raises :class:`InvalidGrid` (a clear one-line error) for an unknown name."""
    if not isinstance(name, str) or not name:
        raise InvalidGrid("reading", name, f"must be one of {sorted(READINGS)} (or a+b)")
    out = Reading()
    for part in name.split("+"):
        if part not in READINGS:
            raise InvalidGrid("reading", name, f"unknown {part!r}: use {', '.join(READINGS)}"
                              " or several joined by '+'")
        out = replace(out, **READINGS[part])
    return out
