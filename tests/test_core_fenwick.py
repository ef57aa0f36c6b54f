"""The Fenwick walks Algorithm 3 is answered with (pheromone.fenwick), against cumulative sums
and the one-prefix-at-a-time queries, as plain Python (how the field processes run them)."""

from __future__ import annotations

import numpy as np
import pytest

from pheromone.fenwick import Fenwick2D, fen_band, fen_band_pair, fen_build, fen_prefix, fen_quad


def _prefix(dense: np.ndarray, i: int, j: int) -> int:
    return int(dense[: i + 1, : j + 1].sum()) if i >= 0 and j >= 0 else 0


@pytest.mark.parametrize(("m", "n"), [(1, 1), (1, 9), (8, 8), (16, 5), (12, 17)])
def test_four_prefix_sums_in_one_walk_equal_the_cumulative_sums(m, n):
    dense = np.random.default_rng(m * 100 + n).integers(0, 9, (m, n))
    fen = Fenwick2D(1, m, n, np.int64)
    fen.reset(0, dense)
    for i in range(m):
        for j in range(n):
            quad = tuple(int(x) for x in fen_quad(fen.tree[0], i, j))
            assert quad == (_prefix(dense, i, j), _prefix(dense, i, j - 1),
                            _prefix(dense, i - 1, j), _prefix(dense, i - 1, j - 1))
            assert quad[0] == fen_prefix(fen.tree[0], i, j)
        assert tuple(fen_band_pair(fen.rows[0], i)) == (fen_band(fen.rows[0], i),
                                                         fen_band(fen.rows[0], i - 1))
        assert fen_band(fen.rows[0], i) == int(dense[: i + 1].sum())


@pytest.mark.parametrize("dtype", [np.int32, np.float64])
def test_vectorised_reset_equals_the_kernel_build(dtype):
    m, n = 37, 23
    dense = (np.random.default_rng(5).random((m, n)) * 7).round().astype(dtype)
    fen = Fenwick2D(2, m, n, dtype)
    fen.reset(1, dense)
    tree, rows, cols = (np.zeros((m + 1, n + 1), dtype), np.zeros(m + 1, dtype),
                        np.zeros(n + 1, dtype))
    fen_build(tree, rows, cols, dense)
    np.testing.assert_array_equal(fen.tree[1], tree)
    np.testing.assert_array_equal(fen.rows[1], rows)
    np.testing.assert_array_equal(fen.cols[1], cols)
    assert fen.total[1] == dense.sum() and not fen.tree[0].any()


@pytest.mark.parametrize("dtype", [np.float64, np.int32])
def test_one_cell_adds_build_the_trees_the_batched_add_and_a_rebuild_do(dtype):
    rng = np.random.default_rng(7)
    one, batched = Fenwick2D(2, 9, 13, dtype), Fenwick2D(2, 9, 13, dtype)
    dense = np.zeros((9, 13), dtype=dtype)
    for _ in range(200):
        i, j = int(rng.integers(9)), int(rng.integers(13))
        v = dtype(rng.integers(1, 4))
        one.add(1, np.int64(i), j, v)  # scalars, numpy's or Python's
        batched.add(np.array([1]), np.array([i]), np.array([j]), v)
        dense[i, j] += v
    rebuilt = Fenwick2D(2, 9, 13, dtype)
    rebuilt.reset(1, dense)
    for fen in (batched, rebuilt):
        for part in ("tree", "rows", "cols", "total"):
            assert np.array_equal(getattr(one, part), getattr(fen, part)), part
