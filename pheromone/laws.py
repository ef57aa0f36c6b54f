"""Behaviour laws: pick the next cell among the 3x3 neighbourhood ``C_D`` (eq. 21-22, 34-35).

Every law works on a batch of robots at once (the batch simulator steps hundreds together;
the robot agent passes a batch of one) and takes the randomness it needs as uniform
variates ``u`` in [0, 1), one per robot, so that it stays pure. A law returns, per robot,
the index 0..8 of the chosen cell in ``P_local`` (offset ``(k // 3 - 1, k % 3 - 1)``).

A new law is one function with the signature of :data:`ChooseFn` plus an entry in
:data:`LAWS`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pheromone.grid import CENTRE

#: ``choose(p_local (B,3,3), p_global (B,3,3) or None, u (B,)) -> (B,) indices 0..8``
ChooseFn = Callable[[np.ndarray, np.ndarray | None, np.ndarray], np.ndarray]


def pick_uniform(candidates: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Per row, the index of a True entry of ``candidates (B, 9)`` chosen uniformly by ``u``.

    Rows without a candidate stay in the centre.
    """
    count = candidates.sum(axis=1)
    kth = np.minimum((u * count).astype(np.int64), np.maximum(count - 1, 0))
    chosen = np.argmax(np.cumsum(candidates, axis=1) > kth[:, None], axis=1)
    return np.where(count > 0, chosen, CENTRE)


def f_local(p_local: np.ndarray, p_global: np.ndarray | None, u: np.ndarray) -> np.ndarray:
    """Eq. 23-24: the neighbour (centre included) with the least pheromone; ties at random."""
    flat = p_local.reshape(len(p_local), 9)
    return pick_uniform(flat == flat.min(axis=1, keepdims=True), u)


def f_global(p_local: np.ndarray, p_global: np.ndarray | None, u: np.ndarray) -> np.ndarray:
    """Algorithm 4: a random neighbour with no pheromone if there is one (steps 4-10), else a
    random direction of least mean pheromone in ``P_global`` (steps 12-18)."""
    assert p_global is not None, "f_global needs P_global (Algorithm 3)"
    local = p_local.reshape(len(p_local), 9)
    glob = p_global.reshape(len(p_global), 9)
    zero = local == 0
    has_zero = zero.any(axis=1)
    least = (glob == glob.min(axis=1, keepdims=True)) & np.isfinite(glob)
    return pick_uniform(np.where(has_zero[:, None], zero, least), u)


def f_random(p_local: np.ndarray, p_global: np.ndarray | None, u: np.ndarray) -> np.ndarray:
    """The random baseline: uniform among the finite neighbours, never staying put."""
    finite = np.isfinite(p_local.reshape(len(p_local), 9))
    finite[:, CENTRE] = False
    return pick_uniform(finite, u)


@dataclass(frozen=True)
class Law:
    """A behaviour law and what it needs: ``P_global`` or not, node visits or not."""

    name: str
    choose: ChooseFn
    needs_global: bool
    visits_nodes: bool


LAWS: dict[str, Law] = {
    "local": Law("local", f_local, needs_global=False, visits_nodes=True),
    "global": Law("global", f_global, needs_global=True, visits_nodes=True),
    "random": Law("random", f_random, needs_global=False, visits_nodes=False),
}


def global_from_sums(
    q: np.ndarray, rows: np.ndarray, cols: np.ndarray, total: np.ndarray,
    i: np.ndarray, j: np.ndarray, m: int, n: int, p_local: np.ndarray,
) -> np.ndarray:
    """Algorithm 3 from prefix sums of ``P'`` (+inf replaced by 0, step 1).

    :param q: ``(B, 4)`` quadrant prefix sums Q(i, j), Q(i, j-1), Q(i-1, j), Q(i-1, j-1), where
        Q(a, b) is the sum over rows 0..a and columns 0..b.
    :param rows: ``(B, 2)`` row-band prefix sums R(i), R(i-1).
    :param cols: ``(B, 2)`` column-band prefix sums C(j), C(j-1).
    :param total: ``(B,)`` sum of P'.
    :param i, j: 0-based robot cell; ``m, n`` the map shape (border included).
    :returns: ``P_global = P'_local + P'_global`` (steps 2-4), ``(B, 3, 3)``.

    The regions overlap and include row i / column j, and the divisor is the region's number
    of cells with +inf cells counted as zeros, exactly as printed (1-based ``i x j`` etc.).
    """
    q_ij, q_ijm, q_imj, q_imjm = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r_i, r_im = rows[:, 0], rows[:, 1]
    c_j, c_jm = cols[:, 0], cols[:, 1]
    top, bottom = r_i, total - r_im
    left, right = c_j, total - c_jm
    sums = np.stack(
        [
            q_ij, top, r_i - q_ijm,
            left, np.zeros_like(total), right,
            c_j - q_imj, bottom, total - r_im - c_jm + q_imjm,
        ],
        axis=1,
    ).astype(np.float64)
    a, b = i + 1, j + 1  # the paper's 1-based indices
    up, down, west, east = a, m - a + 1, b, n - b + 1
    counts = np.stack(
        [up * west, up * n, up * east, m * west, np.ones_like(a), m * east,
         down * west, down * n, down * east],
        axis=1,
    ).astype(np.float64)
    means = sums / counts
    means[:, CENTRE] = np.inf
    local_inf = np.where(np.isinf(p_local.reshape(len(p_local), 9)), np.inf, 0.0)
    return (means + local_inf).reshape(-1, 3, 3)


def global_bruteforce(p: np.ndarray, i: int, j: int) -> np.ndarray:
    """Algorithm 3 by direct summation over the map: the reference for tests, O(m n)."""
    m, n = p.shape
    pp = np.where(np.isinf(p), 0.0, p)
    bands = {-1: slice(0, i + 1), 0: slice(0, m), 1: slice(i, m)}
    bands_j = {-1: slice(0, j + 1), 0: slice(0, n), 1: slice(j, n)}
    out = np.empty((3, 3))
    for da in (-1, 0, 1):
        for db in (-1, 0, 1):
            block = pp[bands[da], bands_j[db]]
            out[da + 1, db + 1] = np.inf if da == db == 0 else block.sum() / block.size
    local = neighbourhood(p, i, j)
    return out + np.where(np.isinf(local), np.inf, 0.0)


def neighbourhood(p: np.ndarray, i: int, j: int) -> np.ndarray:
    """``P_local`` of eq. 36, the 3x3 block around (i, j); +inf beyond the map's edge."""
    m, n = p.shape
    out = np.full((3, 3), np.inf)
    for da in (-1, 0, 1):
        for db in (-1, 0, 1):
            a, b = i + da, j + db
            if 0 <= a < m and 0 <= b < n:
                out[da + 1, db + 1] = p[a, b]
    return out


def global_from_fenwick(fen, b: np.ndarray, i: np.ndarray, j: np.ndarray, p_local: np.ndarray):
    """Algorithm 3 for robots ``b`` at cells ``(i, j)`` from their :class:`Fenwick2D` trees,
    in O(log m log n) per robot."""
    q = fen.prefix(b, np.stack([i, i, i - 1, i - 1], 1), np.stack([j, j - 1, j, j - 1], 1))
    rows = fen.row_prefix(b, np.stack([i, i - 1], 1))
    cols = fen.col_prefix(b, np.stack([j, j - 1], 1))
    return global_from_sums(q, rows, cols, fen.total[b], i, j, fen.m, fen.n, p_local)
