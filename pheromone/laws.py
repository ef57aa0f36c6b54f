"""Behaviour laws: pick the next cell among the 3x3 neighbourhood ``C_D`` (eq. 21-22, 34-35).

A law is a kernel ``choose(p_local, p_global, u) -> k``: ``p_local`` is ``P_local`` of
eq. 36 flattened row-major to 9 values, ``p_global`` the 9 values of ``P_global``
(Algorithm 3; ignored by laws that do not need it) or of another far view
(:mod:`pheromone.views`), ``u`` one uniform variate in [0, 1) for the random choice, passed
in so the law stays pure. ``k`` indexes the chosen cell, offset ``(k // 3 - 1, k % 3 - 1)``;
4 is the centre.

A new law is one kernel plus a line in :func:`choose` and an entry in :data:`LAWS`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pheromone._jit import kernel_no_alloc
from pheromone.grid import CENTRE


@kernel_no_alloc
def pick_uniform(candidates, u):
    """The index of a True entry of ``candidates`` (9 bools) chosen uniformly by ``u``;
    the centre if there is none."""
    count = 0
    for k in range(9):
        if candidates[k]:
            count += 1
    if count == 0:
        return CENTRE
    kth = min(int(u * count), count - 1)
    for k in range(9):
        if candidates[k]:
            if kth == 0:
                return k
            kth -= 1
    return CENTRE


@kernel_no_alloc
def pick_equal(values, target, u):
    """:func:`pick_uniform` over the entries of ``values`` (9) equal to ``target``, without
    building the mask (a decision allocates nothing)."""
    count = 0
    for k in range(9):
        if values[k] == target:
            count += 1
    if count == 0:
        return CENTRE
    kth = min(int(u * count), count - 1)
    for k in range(9):
        if values[k] == target:
            if kth == 0:
                return k
            kth -= 1
    return CENTRE


@kernel_no_alloc
def least_of(values):
    """The least of 9 values."""
    least = values[0]
    for k in range(1, 9):
        if values[k] < least:
            least = values[k]
    return least


@kernel_no_alloc
def pick_least_finite(values, u):
    """A random one of the least of ``values`` (9); the centre if every one is +inf."""
    least = least_of(values)
    if not np.isfinite(least):
        return CENTRE
    return pick_equal(values, least, u)


@kernel_no_alloc
def f_local(p_local, p_global, u):
    """Eq. 23-24: the neighbour (centre included) with the least pheromone; ties at random."""
    return pick_equal(p_local, least_of(p_local), u)


@kernel_no_alloc
def f_global(p_local, p_global, u):
    """Algorithm 4: a random neighbour with no pheromone if there is one (steps 4-10), else a
    random direction of least mean pheromone in ``P_global`` (steps 12-18); the centre if
    every direction is +inf."""
    for k in range(9):
        if p_local[k] == 0.0:
            return pick_equal(p_local, 0.0, u)
    return pick_least_finite(p_global, u)


@kernel_no_alloc
def f_random(p_local, p_global, u):
    """The random baseline: uniform among the finite neighbours, never staying put."""
    count = 0
    for k in range(9):
        if k != CENTRE and np.isfinite(p_local[k]):
            count += 1
    if count == 0:
        return CENTRE
    kth = min(int(u * count), count - 1)
    for k in range(9):
        if k != CENTRE and np.isfinite(p_local[k]):
            if kth == 0:
                return k
            kth -= 1
    return CENTRE


@kernel_no_alloc
def f_local_matlab(p_local, p_global, u):
    """Eq. 23-24 as a Matlab implementation most likely ran it (reading ``matlab``): a random
    neighbour with no pheromone if there is one (as Algorithm 4), else the *first* least cell
    in Matlab's column-major order of the 3x3 block, ``min()``'s index, with no random
    tie-break among visited cells."""
    for k in range(9):
        if p_local[k] == 0.0:
            return pick_equal(p_local, 0.0, u)
    best, least = CENTRE, np.inf
    for col in range(3):  # Matlab's P_local(:): the row offset varies fastest
        for row in range(3):
            k = row * 3 + col
            if p_local[k] < least:
                best, least = k, p_local[k]
    return best


@kernel_no_alloc
def f_steer(p_local, p_global, u):
    """The neighbour with the least score in ``p_global`` (``pheromone.views.steer_view``,
    ``sector_view``), ties at random; the centre if every score is +inf."""
    return pick_least_finite(p_global, u)


LOCAL, GLOBAL, RANDOM, LOCAL_MATLAB, GLOBAL_FINITE, FRONTIER, STEER, SECTOR = range(8)
"""Law codes. ``LOCAL_MATLAB`` is f_local under the ``matlab`` reading; ``GLOBAL_FINITE`` and
``FRONTIER`` decide as f_global (Algorithm 4) on another far view (:mod:`pheromone.views`);
``STEER`` and ``SECTOR`` take the least of their far views (:func:`f_steer`)."""


@kernel_no_alloc
def choose(law, p_local, p_global, u):
    """Dispatch on the law's code (compiled kernels cannot take a function table)."""
    if law == LOCAL:
        return f_local(p_local, p_global, u)
    if law in (GLOBAL, GLOBAL_FINITE, FRONTIER):
        return f_global(p_local, p_global, u)
    if law == LOCAL_MATLAB:
        return f_local_matlab(p_local, p_global, u)
    if law in (STEER, SECTOR):
        return f_steer(p_local, p_global, u)
    return f_random(p_local, p_global, u)


VIEW_NONE, VIEW_MEANS, VIEW_MEANS_FINITE, VIEW_FRONTIER, VIEW_STEER, VIEW_SECTOR = range(6)
"""What a law reads beyond ``P_local`` as its 9 far values (``p_global``,
:mod:`pheromone.views`): nothing; Algorithm 3 as printed (+inf border cells count as zeros);
Algorithm 3 over the AOI's cells only (``global_means_finite``); the frontier distances of
``frontier_view``; ``steer_view`` and ``sector_view``, read at every search step."""


@dataclass(frozen=True)
class Law:
    """A behaviour law and what it needs: its far view (``P_global`` or another), node
    visits or not."""

    name: str
    code: int
    view: int
    visits_nodes: bool
    summary: str = ""

    @property
    def needs_global(self) -> bool:
        """True if the law reads a far view (and so keeps its map's Fenwick trees)."""
        return self.view != VIEW_NONE

    def choose(self, p_local: np.ndarray, p_global: np.ndarray | None, u):
        """Decisions from ``P_local`` / ``P_global`` and uniforms ``u``: one robot (3x3 or 9
        values and a float, returns an int) or a batch (``(B, 3, 3)`` and ``(B,)``, returns
        ``(B,)`` indices)."""
        loc = np.asarray(p_local, dtype=np.float64).reshape(-1, 9)
        glob = (np.full_like(loc, np.inf) if p_global is None
                else np.asarray(p_global, dtype=np.float64).reshape(-1, 9))
        uu = np.atleast_1d(np.asarray(u, dtype=np.float64))
        out = np.array([choose(self.code, loc[r].copy(), glob[r].copy(), float(uu[r]))
                        for r in range(loc.shape[0])], dtype=np.int64)
        return int(out[0]) if np.ndim(u) == 0 else out

    def read_as(self, matlab_ties: bool, finite_corners: bool) -> Law:
        """This law under a reading's switches (:mod:`pheromone.readings`): f_local with
        Matlab's tie-break, f_global with Algorithm 3 over the AOI's cells only."""
        if self.code == LOCAL and matlab_ties:
            return Law(self.name, LOCAL_MATLAB, self.view, self.visits_nodes, self.summary)
        if self.code == GLOBAL and finite_corners:
            return Law(self.name, GLOBAL_FINITE, VIEW_MEANS_FINITE, self.visits_nodes,
                       self.summary)
        return self


LAWS: dict[str, Law] = {
    "local": Law("local", LOCAL, VIEW_NONE, True, "eq. 23-24, the least of the 3x3 block"),
    "global": Law("global", GLOBAL, VIEW_MEANS, True, "Algorithms 3-4 as printed"),
    "random": Law("random", RANDOM, VIEW_NONE, False, "uniform among the free neighbours"),
    "global-finite": Law("global-finite", GLOBAL_FINITE, VIEW_MEANS_FINITE, True,
                         "Algorithm 4 on Algorithm 3's means over AOI cells only: no corner "
                         "artefact"),
    "frontier": Law("frontier", FRONTIER, VIEW_FRONTIER, True,
                    "Algorithm 4 toward the nearest cells without pheromone (Chebyshev "
                    "rings), else as global-finite"),
    "steer": Law("steer", STEER, VIEW_STEER, True,
                 "frontier whose free cells are chosen so that the search ends near a node"),
    "sector": Law("sector", SECTOR, VIEW_SECTOR, True,
                  "frontier toward the robot's own sector of the AOI first (sectors of "
                  "equal cell counts by bearing from the start, one per robot of the fleet)"),
}
"""Every law by name, built once."""
