"""The parts of the analysis of recordings that keep fixed memory: the latency sketch and the step sampler."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest

from review.quantiles import QuantileSketch
from review.sampler import Sampler


class Point(NamedTuple):
    step: int


@pytest.mark.parametrize("n", [1, 2, 18, 1000])
def test_sketch_quantiles_are_numpys_within_the_relative_error(n: int) -> None:
    values = np.random.default_rng(n).lognormal(-4, 1, n)
    sketch = QuantileSketch(rel_error=0.005)
    for v in values:
        sketch.add(float(v))
    for q in (0.0, 0.5, 0.9, 0.99, 1.0):
        got = sketch.quantile(q)
        assert got == pytest.approx(float(np.percentile(values, 100 * q)), rel=0.0101), q
    halves = QuantileSketch(), QuantileSketch()
    for k, v in enumerate(values):
        halves[k % 2].add(float(v))
    halves[0].merge(halves[1])
    assert halves[0].quantile(0.5) == sketch.quantile(0.5) and halves[0].count == n
    assert QuantileSketch().quantile(0.5) is None


def test_sampler_stays_bounded_over_a_long_mission() -> None:
    """A week at one step per 10 s is 60,480 steps: the series keeps at most max_samples,
    evenly spaced on steps, the first at step 0."""
    sampler: Sampler[Point] = Sampler(interval_steps=1, max_samples=100)
    taken = 0
    for step in range(60_481):
        at = sampler.due(step, step + 1)
        if at is not None:
            sampler.add(Point(at))
            taken += 1
    steps = [s.step for s in sampler.samples]
    assert len(steps) < 100 and steps[0] == 0
    assert len(set(np.diff(steps))) == 1 and steps[-1] > 60_480 - 2 * (steps[1] - steps[0])
    # half the samples go at each doubling: O(max_samples * log2(steps / max_samples)) taken
    assert taken <= 100 + 50 * int(np.ceil(np.log2(60_481 / 100)))


def test_sampler_samples_a_jump_once_at_the_last_boundary() -> None:
    sampler: Sampler[Point] = Sampler(interval_steps=4, max_samples=100)
    assert sampler.due(0, 1) == 0
    sampler.add(Point(0))
    assert sampler.due(1, 3) is None  # no multiple of 4 in [1, 3)
    assert sampler.due(3, 10) == 8  # nothing happened in (3, 8]: the state at 3 is the one at 8
    sampler.add(Point(8))
    assert sampler.due(10, 12) is None and sampler.due(10, 13) == 12
