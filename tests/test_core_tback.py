"""Dynamic re-visit time t_back, eq. 31-33 (pheromone.tback)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pheromone.tback import (
    RENDEZVOUS,
    TBackParams,
    evolve,
    evolve_swarm,
    p_back,
    stale_t_back,
    swarm_gain,
    swarm_window,
)

PROPERTY = settings(max_examples=150, deadline=None, derandomize=True)

DELTA_T = 50.0


def run(p_backs, t_back0=50.0, delta_t=DELTA_T):
    """Eq. 33 from t_back(0), k(0) = 1, p_back(0) = 0 over a sequence of p_back(i)."""
    t, k, prev = np.array([t_back0]), np.array([1]), np.array([0.0])
    ts, ks = [], []
    for p in p_backs:
        now = np.array([p])
        t, k = evolve(t, k, prev, now, delta_t)
        prev = now
        ts.append(float(t[0]))
        ks.append(int(k[0]))
    return ts, ks


def test_defaults_follow_design():
    params = TBackParams()
    assert (params.t_back0, params.delta_t) == (50.0, 50.0)


@pytest.mark.parametrize(
    ("p_backs", "t_backs", "ks"),
    [
        # p rises (k = 1), rises, drops (k flips to -1), drops again (flips back to +1), rises.
        ([0.5, 0.6, 0.4, 0.3, 0.35], [100, 150, 100, 150, 200], [1, 1, -1, 1, 1]),
        # Equal p_back keeps k: p_back(1) = 0 = p_back(0) keeps k(0) = 1.
        ([0.0, 0.0, 0.0], [100, 150, 200], [1, 1, 1]),
        # The floor: 100 -> 50 (k = -1) -> max(50, 0) = 50 (k stays -1) -> 50 ...
        ([0.5, 0.4, 0.4, 0.4], [100, 50, 50, 50], [1, -1, -1, -1]),
        # ... and a later drop turns k to +1 again and t_back climbs off the floor.
        ([0.5, 0.4, 0.4, 0.3, 0.3], [100, 50, 50, 100, 150], [1, -1, -1, 1, 1]),
        # Alternating: a drop flips k, a rise keeps it, so k sticks at -1 on the floor until
        # the next drop: 100, max(50, 50), max(50, 0), then k = +1: 100, 150.
        ([0.9, 0.2, 0.8, 0.1, 0.1], [100, 50, 50, 100, 150], [1, -1, -1, 1, 1]),
    ],
)
def test_hand_computed_sequences(p_backs, t_backs, ks):
    got_t, got_k = run(p_backs)
    assert got_k == ks
    assert got_t == t_backs


def test_other_initial_values():
    assert run([0.5, 0.4], t_back0=30.0, delta_t=10.0) == ([40.0, 30.0], [1, -1])
    assert run([0.5, 0.4, 0.3], t_back0=10.0, delta_t=10.0) == ([20.0, 10.0, 20.0], [1, -1, 1])


def test_evolve_is_batched_per_robot():
    t = np.array([50.0, 100.0, 50.0, 200.0])
    k = np.array([1, 1, -1, -1])
    prev = np.array([0.2, 0.5, 0.5, 0.5])
    now = np.array([0.3, 0.4, 0.5, 0.6])
    t2, k2 = evolve(t, k, prev, now, 50.0)
    np.testing.assert_array_equal(k2, [1, -1, -1, -1])
    np.testing.assert_array_equal(t2, [100.0, 50.0, 50.0, 150.0])
    np.testing.assert_array_equal(t, [50.0, 100.0, 50.0, 200.0])  # inputs untouched


@PROPERTY
@given(
    st.lists(st.floats(0, 1), max_size=40),
    st.sampled_from([1.0, 10.0, 50.0]),
    st.integers(1, 5),
)
def test_t_back_stays_on_the_lattice_above_the_floor(p_backs, delta_t, start):
    ts, ks = run(p_backs, t_back0=start * delta_t, delta_t=delta_t)
    prev_t, prev_k, prev_p = start * delta_t, 1, 0.0
    for p, t, k in zip(p_backs, ts, ks, strict=True):
        assert k == (prev_k if p >= prev_p else -prev_k)
        assert t >= delta_t
        assert t == max(delta_t, prev_t + k * delta_t)
        assert t / delta_t == int(t / delta_t)
        prev_t, prev_k, prev_p = t, k, p


# --- p_back, eq. 31-32 -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("own", "others", "expected"),
    [
        ([1, 2, 3, 4], [3, 4, 5], 0.5),
        ([1, 1, 1, 2], [1], 0.5),  # own repeats counted once: 1 - 1/2, not 1 - 3/4
        ([1, 2], [2, 2, 2, 9], 0.5),  # repeats among the others do not matter
        ([1, 2, 3], [], 1.0),
        ([1, 2, 3], [4, 5], 1.0),
        ([1, 2, 3], [3, 2, 1, 0], 0.0),
        ([7, 7, 7], [7], 0.0),
        ([], [1, 2], 1.0),  # visited nothing: documented as 1
    ],
)
def test_p_back_by_hand(own, others, expected):
    assert p_back(np.array(own, np.int64), np.array(others, np.int64)) == pytest.approx(expected)


@PROPERTY
@given(st.lists(st.integers(0, 30), max_size=40), st.lists(st.integers(0, 30), max_size=40))
def test_p_back_is_the_share_of_own_cells_nobody_else_covered(own, others):
    p = p_back(np.array(own, np.int64), np.array(others, np.int64))
    assert 0.0 <= p <= 1.0
    if own:
        mine = set(own)
        assert p == pytest.approx(1 - len(mine & set(others)) / len(mine))


def test_swarm_gain_counts_new_cells_per_step_capped_at_one_a_step():
    assert swarm_gain(3, 4) == 0.75
    assert swarm_gain(9, 4) == 1.0  # more new cells than steps: no robot enters two a step
    assert swarm_gain(0, 0) == 0.0


def test_the_field_window_gives_the_batch_history_result():
    """``evolve_swarm`` on the last ``window`` reports as the node cuts them
    (``swarm_window``) is the batch kernel's on the whole history."""
    rng = np.random.default_rng(3)
    hist_t = rng.choice([50.0, 100.0, 150.0, 200.0], 12)
    hist_g = rng.random(12)
    for n in range(1, 13):
        for window in (1, 3, 5):
            cut = slice(max(0, n - window), n)
            ts, gs = swarm_window(list(hist_t[cut]), list(hist_g[cut]))
            got = evolve_swarm(ts, gs, ts.size, ts.size, 100.0, -1.0, 0.4, hist_g[n - 1], 50.0)
            assert got == evolve_swarm(hist_t, hist_g, n, window, 100.0, -1.0, 0.4,
                                       hist_g[n - 1], 50.0)
    with pytest.raises(ValueError, match="one of each per report"):
        swarm_window([50.0], [0.1, 0.2])


# --- stale t_back ------------------------------------------------------------------------------


def test_stale_t_back_by_hand():
    # R = 1000 / 100 = 10 cells a step, trip 100 - 50 = 50 steps, F = 39,000 free cells:
    # search sqrt(2 * 0.35 * 50 * 39000 / 10) = 369.5 steps from step 101, so the robot leaves
    # at step 500 (the next multiple of 5 * 50): 399 steps of search.
    assert stale_t_back(1000, 0, 100, 40000, 0.35, 50.0, 50.0, 100) == 399.0
    # A full map: the floor Delta_t, then the next departure on the lattice (step 250).
    assert stale_t_back(40000, 39000, 100, 40000, 0.35, 50.0, 50.0, 100) == 149.0
    # No new cell in the cycle counts as one; no steps at all gives Delta_t.
    assert stale_t_back(500, 500, 10, 1000, 0.35, 10.0, 5.0, 9) == pytest.approx(
        np.ceil((10 + np.sqrt(2 * 0.35 * 5 * 500 / 0.1)) / 50) * 50 - 10)
    assert stale_t_back(0, 0, 0, 1000, 0.35, 50.0, 50.0, 0) == 50.0
    assert RENDEZVOUS == 5 and TBackParams().stale_share == 0.35


@PROPERTY
@given(st.integers(0, 40000), st.integers(0, 40000), st.integers(1, 2000), st.integers(1, 2000),
       st.integers(0, 20000), st.sampled_from([0.05, 0.35, 1.0]), st.sampled_from([10.0, 50.0]))
def test_stale_t_back_leaves_on_the_lattice_after_the_search_it_needs(covered, prev, steps,
                                                                     t_used, now, share,
                                                                     delta_t):
    covered, prev = max(covered, prev), min(covered, prev)
    t = stale_t_back(covered, prev, steps, 40000, share, delta_t, float(t_used), now)
    lattice = RENDEZVOUS * delta_t
    assert (now + 1 + t) % lattice == 0  # the departure step: the swarm meets
    rate = max(covered - prev, 1) / steps
    search = max(delta_t, np.sqrt(2 * share * max(steps - t_used, 1) * (40000 - covered) / rate))
    assert search <= t < search + lattice
    # more free cells never shorten the search, a faster swarm never lengthens it
    assert stale_t_back(max(prev, covered - 100), prev, steps, 40000, share, delta_t,
                        float(t_used), now) >= t
    assert stale_t_back(covered, max(0, prev - 100), steps, 40000, share, delta_t,
                        float(t_used), now) <= t
