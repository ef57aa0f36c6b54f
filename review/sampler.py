"""A series over mission time in bounded memory: a mission that runs for days would otherwise
hold one sample per step; this one keeps at most ``max_samples``, evenly spaced, by doubling
the interval whenever they fill up."""

from __future__ import annotations

from typing import Generic, Protocol, TypeVar


class Stepped(Protocol):
    """A sample: whatever it holds, it is taken at a mission step, which is all thinning needs."""

    @property
    def step(self) -> int: ...


S = TypeVar("S", bound=Stepped)


class Sampler(Generic[S]):
    """Samples at multiples of ``interval_steps`` mission steps; when ``max_samples`` are held,
    the interval doubles and every other sample goes, so a long mission keeps a bounded series."""

    def __init__(self, interval_steps: int, max_samples: int) -> None:
        self.interval_steps = interval_steps
        self.max_samples = max_samples
        self.samples: list[S] = []
        self.next_step = 0

    def due(self, prev_step: int, new_step: int) -> int | None:
        """The step to sample at when the clock moves from ``prev_step`` to ``new_step``: the
        last multiple of the interval before ``new_step``, if due; nothing happened between
        ``prev_step`` and it, so the state as of ``prev_step`` is the state there."""
        at = (new_step - 1) // self.interval_steps * self.interval_steps
        return at if at >= prev_step and at >= self.next_step else None

    def add(self, sample: S) -> None:
        self.samples.append(sample)
        if len(self.samples) >= self.max_samples:
            self.interval_steps *= 2
            kept = [s for s in self.samples if s.step % self.interval_steps == 0]
            self.samples = kept or self.samples[:1]
        self.next_step = (sample.step // self.interval_steps + 1) * self.interval_steps
