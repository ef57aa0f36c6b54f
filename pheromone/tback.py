"""Dynamic re-visit time t_back, the swarm evolution scheme of Section 5.2 (eq. 31-33)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pheromone._jit import kernel


@dataclass(frozen=True)
class TBackParams:
    """Initial values of the scheme (DESIGN.md: t_back(0) = 50, Delta_t = 50, k(0) = 1,
    p_back(0) = 0); t_back never goes below Delta_t (the paper is silent on a floor)."""

    t_back0: float = 50.0
    delta_t: float = 50.0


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
