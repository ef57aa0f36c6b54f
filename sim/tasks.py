"""The worlds of a sweep as tasks: a setting, a repetition and the world's seed (derived from
the sweep's seed, the setting and the repetition), the function that runs one (module level,
for process pools and Dask workers), and a world's rough cost, to start the slowest first.
Used by the local sweep (``sim.sweep``) and the cluster (``sim.cluster``)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from sim.batch import RunResult, Setting, World, run_one, world_seed


@dataclass(frozen=True)
class Task:
    """One world: a setting, a repetition and the world's seed."""

    setting: Setting
    rep: int
    seed: int

    @property
    def id(self) -> tuple[str, int]:
        return self.setting.key(), self.rep


def plan(settings: Iterable[Setting], reps: int, seed: int) -> list[Task]:
    """Every setting ``reps`` times, in (setting, rep) order."""
    return [Task(s, r, world_seed(seed, s.key(), r)) for s in settings for r in range(reps)]


def run_task(task: Task, world: World | None = None) -> RunResult:
    """Run one world (module level, so that process pools and Dask workers can call it)."""
    return run_one(task.setting, world or task.setting.world(), task.rep, task.seed)


def cost(setting: Setting) -> float:
    """Rough relative cost of a world, to start the slowest first: linear in robot-steps (no
    robot keeps a map of its own in the kernel), an f_global step about twice another's
    (the paper sweep's worlds at 200 x 200: 50 robots take five times 10 robots' time, and
    f_global twice f_local's)."""
    per_step = 2.0 if setting.law == "global" else 1.0
    return setting.robots * setting.steps * per_step
