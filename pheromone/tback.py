"""Dynamic re-visit time t_back, the swarm evolution scheme of Section 5.2 (eq. 31-33)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TBackParams:
    """Initial values of the scheme (DESIGN.md: t_back(0) = 50, Delta_t = 50, k(0) = 1,
    p_back(0) = 0), and the floor t_back never goes below (Delta_t; the paper is silent)."""

    t_back0: float = 50.0
    delta_t: float = 50.0


def p_back(own_cells: np.ndarray, others_cells: np.ndarray) -> float:
    """Eq. 31-32: the share of the cells robot r visited since its last sync that no other
    robot's upload covered meanwhile, ``1 - |c_r & c_others| / |c_r|`` (1 if it visited none)."""
    own = np.unique(own_cells)
    if own.size == 0:
        return 1.0
    overlap = np.isin(own, others_cells, assume_unique=False).sum()
    return 1.0 - float(overlap) / float(own.size)


def evolve(
    t_back: np.ndarray, k: np.ndarray, p_prev: np.ndarray, p_now: np.ndarray, delta_t: float
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 33 for a batch of robots: ``k`` flips sign when ``p_back`` drops, then
    ``t_back = max(Delta_t, t_back + k Delta_t)``. Returns ``(t_back, k)``."""
    k_new = np.where(p_now >= p_prev, k, -k)
    return np.maximum(delta_t, t_back + k_new * delta_t), k_new
