"""Dynamic re-visit time t_back, the swarm evolution scheme of Section 5.2 (eq. 31-33)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from pheromone._jit import kernel

STALE_SHARE = 0.35
"""p* of :func:`stale_t_back`: weighs the free cells a robot's map shows that others may have
covered against the way to a node (tuned on seed 1, one value for every swarm size)."""

RENDEZVOUS = 5
""":func:`stale_t_back`'s robots leave for a node at mission steps that are multiples of this
many Delta_t (tuned on seed 1 with p*: 1, 2, 3 and 5 tried)."""


@dataclass(frozen=True)
class TBackParams:
    """Initial values of the scheme (docs/SPEC.md: t_back(0) = 50, Delta_t = 50, k(0) = 1,
    p_back(0) = 0); t_back never goes below Delta_t (the paper is silent on a floor).
    ``stale_share``: p* of the ``stale`` scheme (:func:`stale_t_back`)."""

    t_back0: float = 50.0
    delta_t: float = 50.0
    stale_share: float = STALE_SHARE


@kernel
def p_back_from_counts(overlap, own):
    """Eq. 31: ``1 - |c_overlap| / |c_r|`` from the two cell counts (1 if c_r is empty)."""
    if own == 0:
        return 1.0
    return 1.0 - overlap / own


def p_back(own_cells: np.ndarray, others_cells: np.ndarray) -> float:
    """Eq. 31-32 from cell lists: the share of the cells robot r visited since its last sync
    that no other robot's upload covered meanwhile (repeated cells count once)."""
    own = np.unique(own_cells)
    overlap = int(np.isin(own, others_cells).sum())
    return float(p_back_from_counts(overlap, own.size))


@kernel
def evolve_one(t_back, k, p_prev, p_now, delta_t):
    """Eq. 33 for one robot: ``k`` flips sign when ``p_back`` drops, then
    ``t_back = max(Delta_t, t_back + k * Delta_t)``. Returns ``(t_back, k)``."""
    if p_now < p_prev:
        k = -k
    return max(delta_t, t_back + k * delta_t), k


def evolve(t_back, k, p_prev, p_now, delta_t: float):
    """:func:`evolve_one` over arrays of robots. Returns ``(t_back, k)`` arrays."""
    pairs = [evolve_one(float(a), float(b), float(c), float(d), float(delta_t))
             for a, b, c, d in zip(np.atleast_1d(t_back), np.atleast_1d(k),
                                   np.atleast_1d(p_prev), np.atleast_1d(p_now), strict=True)]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


AdaptiveKind = Literal["dynamic", "swarm", "stale"]
"""Adaptive t_back kinds: the paper's per-robot scheme, the swarm's, and the search time until
the robot's map is stale (:func:`stale_t_back`)."""

ADAPTIVE: tuple[str, ...] = get_args(AdaptiveKind)


@kernel
def evolve_swarm(hist_t_back, hist_gain, hist_len, window, t_back, k, gain_prev, gain_now,
                 delta_t):
    """Swarm-level t_back (the paper's future work, Section 7: "utilizing the historical
    performance of other robots"): eq. 33 moved onto the swarm's history.

    Each report adds ``(t_back used, gain)`` to the history the nodes keep, ``gain`` being the
    cells the robot's upload made new to the network per step it covers (one deposit a step
    since its last sync: :func:`swarm_gain`). The robot then starts from the t_back with the
    best gain among the last ``window`` reports of the whole swarm (its own included) and
    steps by ``k * Delta_t``, ``k`` flipping sign when its own gain dropped (eq. 33 with the
    gain for p_back); floor ``Delta_t``. Returns ``(t_back, k)``. The field calls it on the
    window its node returned (:func:`swarm_window`, ``pheromone.fsm.swarm_reported``)."""
    best_t, best_g = t_back, -1.0
    for x in range(max(0, hist_len - window), hist_len):
        if hist_gain[x] > best_g:
            best_t, best_g = hist_t_back[x], hist_gain[x]
    if gain_now < gain_prev:
        k = -k
    return max(delta_t, best_t + k * delta_t), k


@kernel
def swarm_gain(new_cells, steps):
    """The gain of one report for :func:`evolve_swarm`: the cells its upload made new to the
    network map per step of the cycle it covers. A robot enters one cell a step, so an honest
    upload makes at most ``steps`` cells new: the count is capped there (the field's node
    measures the gain of what it applies, and a hostile upload of tiny deposits spread over
    many cells claims no more than an honest robot that found only new cells); 0 for no
    steps."""
    if steps <= 0:
        return 0.0
    return min(new_cells, steps) / steps


def swarm_window(t_backs, gains) -> tuple[np.ndarray, np.ndarray]:
    """A window of the swarm's history as a node returns it (oldest first, the robot's own
    report last) as the arrays :func:`evolve_swarm` reads; raises ``ValueError`` unless there
    is one gain per t_back (docs/SPEC.md, "The exchange")."""
    ts = np.asarray(t_backs, dtype=np.float64)
    gs = np.asarray(gains, dtype=np.float64)
    if ts.shape != gs.shape or ts.ndim != 1:
        raise ValueError(f"window of {ts.shape} t_backs and {gs.shape} gains: one of each "
                         f"per report")
    return ts, gs


@kernel
def stale_t_back(covered, covered_prev, steps, cells, share, delta_t, t_used, now):
    """The ``stale`` t_back, set at a report at mission step ``now`` after a search of
    ``t_used`` steps: search while the steps lost to a map going stale cost less than the way
    to a node and back (weighed by ``share``, p*), then leave for a node at the first mission
    step that is a multiple of ``RENDEZVOUS * Delta_t``.

    At a report the robot's map is the network's: ``covered`` of the AOI's ``cells`` hold
    pheromone, so ``F = cells - covered`` are free; ``covered_prev`` did at its previous sync,
    ``steps`` ago, so the swarm covers ``R = (covered - covered_prev) / steps`` new cells a
    step (its own included; a cycle with none counts one). After ``s`` steps of search about
    ``R s / F`` of the free cells of its map are no longer free, so a search wastes about
    ``R s^2 / (2 F)`` steps on stale cells against the way to the node and back, about
    ``steps - t_used`` (the last cycle's trip): the two balance at
    ``s = sqrt(2 p* trip F / R)`` (floor Delta_t), long while the map is empty or the swarm
    small, short as the swarm closes in. Departures on a common lattice of mission steps
    keep the swarm's syncs together (every map then holds the others' latest searches,
    where free-running cycles drift apart). Returns the search steps from the next one."""
    if steps <= 0:
        return delta_t
    rate = max(covered - covered_prev, 1) / steps
    trip = max(steps - t_used, 1.0)
    search = max(delta_t, np.sqrt(2.0 * share * trip * (cells - covered) / rate))
    lattice = RENDEZVOUS * delta_t
    return np.ceil((now + 1 + search) / lattice) * lattice - now - 1
