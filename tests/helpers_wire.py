"""Wire deltas for the tests that speak the exchange themselves: delta ``seq`` of a robot
covers its own block of ``STEPS_PER_DELTA`` steps, so one robot's ranges follow its seqs and
allow any test's few deposits (at most ``STEPS_PER_DELTA`` x deposit_k)."""

from __future__ import annotations

from collections.abc import Iterable

from protocol.messages import WireDelta

STEPS_PER_DELTA = 10_000


def wire_delta(robot_id: str, seq: int, cells: Iterable[int], values: Iterable[float]
               ) -> WireDelta:
    return WireDelta(robot_id=robot_id, seq=seq, first_step=(seq - 1) * STEPS_PER_DELTA + 1,
                     last_step=seq * STEPS_PER_DELTA, cells=list(cells), values=list(values))
