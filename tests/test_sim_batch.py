"""The batch simulator against a direct reference of docs/SPEC.md's normative semantics,
its determinism, and the paper's orderings at a reduced size."""

from __future__ import annotations

import json
import math
import threading

import numpy as np
import pytest
from helpers_laws import (
    frontier_bruteforce,
    global_bruteforce,
    neighbourhood,
    sector_bruteforce,
    steer_bruteforce,
)
from helpers_water import (
    ISLAND_BETWEEN,
    island_world,
    node_fields,
    reference_nearest,
    reference_step,
    reference_way,
)

from pheromone.laws import LAWS, VIEW_FRONTIER, VIEW_MEANS_FINITE, VIEW_SECTOR, VIEW_STEER
from pheromone.maps import Delta, NetworkMap, delta_since_sync
from pheromone.readings import READINGS, reading
from pheromone.tback import RENDEZVOUS, evolve_one, p_back
from pheromone.views import FRONTIER_RADIUS, sector_table
from protocol.config import load_mission
from sim import batch
from sim.batch import Setting, World, kernel_args, run_one, simulate, world_seed
from sim.sweep import paper_settings, run_sweep


def reference_run(setting: Setting, world: World, seed: int, report_fail_p: float = 0.0):
    """The semantics written out plainly: dense float maps, base copies, NetworkMap deltas,
    Algorithm 3 by brute force; and each reading's switches (pheromone.readings) as the
    sentence of the paper it reads. Slow, and independent of the kernel's bookkeeping."""
    rng = np.random.default_rng(seed)
    rd = reading(setting.reading)
    law = LAWS[setting.law].read_as(rd.matlab_ties, rd.finite_corners)
    grid = world.grid
    net = NetworkMap(grid.initial_map())
    n_r = setting.robots
    maps = [grid.initial_map() for _ in range(n_r)]
    bases = [grid.initial_map() for _ in range(n_r)]
    traces: list[list[tuple[int, int]]] = [[] for _ in range(n_r)]
    pos = [world.start] * n_r
    state = ["search"] * n_r
    count = [0] * n_r
    dynamic = setting.t_back == "dynamic"
    swarm = setting.t_back == "swarm"  # the swarm-level scheme, pheromone.tback.evolve_swarm
    stale = setting.t_back == "stale"  # the search until the map is stale
    t_back = [setting.t_back0 if dynamic or swarm or stale else float(setting.t_back)] * n_r
    covered_at_sync = [0] * n_r
    history: list[tuple[float, float]] = []  # (t_back used, gain) of every report, as nodes keep
    if not law.visits_nodes:
        t_back = [math.inf] * n_r
    k_dir, p_prev, reports = [1.0] * n_r, [0.0] * n_r, [0] * n_r
    target = [0] * n_r
    seq = [0] * n_r
    visits = np.zeros(grid.shape, dtype=np.int64)
    nodes = [(int(c[0]), int(c[1])) for c in world.node_cells]
    fields = node_fields(grid.accessible, nodes)  # paths by water: one field per node
    sectors = sector_table(grid.accessible, world.start, n_r)  # robot r owns sector r
    for step in range(setting.steps):
        for r in range(n_r):
            u = rng.random()
            i, j = pos[r]
            if state[r] == "search":  # the node nearest by water
                near = reference_nearest(grid.accessible, nodes, fields, i, j)
                way = reference_way(grid.accessible, nodes, fields, i, j, near) if rd.cycle else 0
                if count[r] + way >= t_back[r]:  # Table 1 (1); "cycle": search + way back
                    state[r], target[r] = "visit", near
            if state[r] == "visit" and (i, j) == nodes[target[r]]:
                state[r] = "report"
            if state[r] == "search":
                p_local = neighbourhood(maps[r], i, j)
                if not law.visits_nodes:  # f_random keeps no map
                    p_local = np.where(np.isinf(p_local), np.inf, 0.0)
                p_global = None
                if law.needs_global:
                    if law.view == VIEW_FRONTIER:
                        p_global = frontier_bruteforce(maps[r], i, j, FRONTIER_RADIUS)
                    elif law.view == VIEW_STEER:
                        p_global = steer_bruteforce(maps[r], i, j, t_back[r] - count[r] - 1,
                                                    world.node_cells, FRONTIER_RADIUS)
                    elif law.view == VIEW_SECTOR:
                        p_global = sector_bruteforce(maps[r], i, j, sectors, r, FRONTIER_RADIUS)
                    if p_global is None:
                        p_global = global_bruteforce(
                            maps[r], i, j, finite_only=law.view in (
                                VIEW_MEANS_FINITE, VIEW_FRONTIER, VIEW_STEER, VIEW_SECTOR))
                k = law.choose(p_local, p_global, u)
                pos[r] = (i + k // 3 - 1, j + k % 3 - 1)
                count[r] += 1
            elif state[r] == "visit":
                pos[r] = reference_step(grid.accessible, nodes, fields, i, j, target[r])
            elif u < report_fail_p:  # the exchange failed: search again, keep the trace
                state[r], count[r] = "search", 0
            else:
                finite = np.isfinite(bases[r])
                others = np.flatnonzero(finite & (net.pheromone > bases[r]))
                own = np.array([a * grid.shape[1] + b for a, b in traces[r]], dtype=np.int64)
                if dynamic:
                    p_now = p_back(own, others)
                    t_back[r], k_dir[r] = evolve_one(t_back[r], k_dir[r], p_prev[r], p_now,
                                                     setting.delta_t)
                    p_prev[r] = p_now
                if swarm:  # new cells for the network per step (deposit) since the last sync;
                    # best of the swarm's
                    new = np.count_nonzero(net.pheromone.ravel()[np.unique(own)] == 0)
                    gain = new / len(own)
                    history.append((t_back[r], gain))
                    recent = history[-n_r:]
                    best = recent[int(np.argmax([g for _, g in recent]))][0]
                    if gain < p_prev[r]:
                        k_dir[r] = -k_dir[r]
                    t_back[r] = max(setting.delta_t, best + k_dir[r] * setting.delta_t)
                    p_prev[r] = gain
                seq[r] += 1
                if rd.printed:  # Algorithm 2 step 1 as printed: P_net + P_r .* M_trace
                    trace = np.unique(own)
                    upload = Delta(trace, maps[r].ravel()[trace])
                else:
                    upload = delta_since_sync(maps[r], bases[r])
                assert net.apply(f"r{r}", seq[r], upload)
                if stale:  # sqrt(2 p* trip F / R) steps of search, leaving on the lattice
                    covered = int(np.count_nonzero(np.isfinite(net.pheromone)
                                                   & (net.pheromone > 0)))
                    rate = max(covered - covered_at_sync[r], 1) / len(own)
                    trip = max(len(own) - t_back[r], 1)
                    search = max(setting.delta_t, math.sqrt(
                        2 * setting.stale_share * trip * (grid.interior_cells - covered) / rate))
                    lattice = RENDEZVOUS * setting.delta_t
                    t_back[r] = math.ceil((step + 1 + search) / lattice) * lattice - step - 1
                    covered_at_sync[r] = covered
                maps[r] = net.pheromone.copy()
                bases[r] = net.pheromone.copy()
                traces[r] = []
                state[r], count[r] = "search", 0
                reports[r] += 1
            # Deposit (eq. 19-20): the cell entered, or ("deposit=left") the cell left.
            cell = (i, j) if rd.deposit_left else pos[r]
            maps[r][cell] += 1.0
            traces[r].append(cell)
            visits[cell] += 1
    return visits, reports, t_back, net.pheromone


def assert_matches_reference(setting: Setting, world, seed: int, fail_p: float):
    """The compiled kernel's world equals the plain reference's, cell for cell."""
    ref_visits, ref_reports, ref_t_back, ref_net = reference_run(setting, world, seed, fail_p)
    res = run_one(setting, world, 0, seed, keep_maps=True, report_fail_p=fail_p)
    np.testing.assert_array_equal(res.visits, ref_visits)
    assert res.reports == sum(ref_reports)
    assert res.t_back_final_mean == pytest.approx(float(np.mean(ref_t_back)))
    finite = np.isfinite(ref_net)
    assert res.network is not None
    np.testing.assert_array_equal(res.network[finite], ref_net[finite])
    return res


@pytest.mark.parametrize("law", ["local", "global", "random"])
@pytest.mark.parametrize("t_back", [15, "dynamic", "swarm", "stale", math.inf])
def test_kernel_matches_reference_semantics(law, t_back):
    setting = Setting(law=law, robots=4, t_back=t_back, width=12, height=10, nodes=4, steps=160,
                      t_back0=10, delta_t=10)
    world = setting.world()
    seed = world_seed(7, setting.key(), 0)
    res = assert_matches_reference(setting, world, seed, 0.0)
    if law != "random" and t_back != math.inf:
        assert res.reports > 0


@pytest.mark.parametrize("name", sorted(READINGS))
@pytest.mark.parametrize(("law", "t_back"), [
    ("local", 15), ("global", "dynamic"), ("global-finite", 15), ("frontier", "dynamic"),
    ("frontier", math.inf), ("frontier", "swarm"), ("frontier", "stale"), ("steer", 15),
    ("steer", "dynamic"), ("steer", math.inf), ("sector", 15), ("sector", "dynamic"),
    ("sector", "swarm"), ("sector", "stale"), ("sector", math.inf), ("random", math.inf),
])
def test_kernel_matches_reference_semantics_under_every_reading_and_law(name, law, t_back):
    setting = Setting(law=law, robots=4, t_back=t_back, width=12, height=10, nodes=4, steps=120,
                      t_back0=10, delta_t=10, reading=name)
    world = setting.world()
    seed = world_seed(7, setting.key(), 0)
    fail_p = 0.3 if name == "normative" else 0.0
    assert_matches_reference(setting, world, seed, fail_p)


@pytest.mark.parametrize("name", ["normative", "t_back-cycle"])
@pytest.mark.parametrize("law", ["local", "global", "frontier", "sector"])
@pytest.mark.parametrize("t_back", [15, "dynamic", "swarm", "stale"])
def test_kernel_matches_reference_semantics_around_an_island(name, law, t_back):
    setting = Setting(law=law, robots=4, t_back=t_back, width=16, height=12, nodes=1, steps=160,
                      t_back0=10, delta_t=10, reading=name)
    world = island_world()
    assert not world.water.open_water
    seed = world_seed(7, setting.key(), 0)
    res = assert_matches_reference(setting, world, seed, 0.3 if name == "normative" else 0.0)
    assert res.reports > 0
    assert res.visits is not None and not res.visits[~world.grid.accessible].any()


@pytest.mark.parametrize("t_back", [50, 100, 250, "dynamic", "swarm", "stale"])
def test_robots_with_an_island_between_them_and_the_only_node_report_at_every_t_back(t_back):
    """A 1 km square, an island between the start (west) and the only node (east); 5 robots,
    2000 steps. Heading straight for the node, they stopped at the island's shore: no report
    at t_back 50, 100, dynamic, swarm or stale (coverage 0.03-0.06)."""
    mission = load_mission(ISLAND_BETWEEN)
    world = World(grid=mission.grid, node_cells=mission.node_cells,
                  start=mission.start_cell("start", 150.0, 500.0))
    setting = Setting(law="global", robots=5, t_back=t_back, width=100, height=100, nodes=1,
                      steps=2000)
    [res] = simulate(setting, reps=1, seed=2019, world=world, keep_maps=True)
    assert res.reports >= 5
    assert res.visits is not None and not res.visits[~world.grid.accessible].any()
    args = kernel_args(setting, world, 1)
    assert (args.open_water, args.dist, args.label) == world.water.kernel_args()  # built once


@pytest.mark.parametrize(("law", "t_back", "fail_p"), [
    ("global", 15, 0.0), ("global", "dynamic", 0.3), ("global", "swarm", 0.0),
    ("global", "stale", 0.3),
    ("global-finite", "dynamic", 0.0), ("frontier", 15, 0.3), ("steer", 15, 0.3),
    ("sector", 15, 0.3),
])
def test_far_view_by_scan_matches_reference_semantics(monkeypatch, law, t_back, fail_p):
    monkeypatch.setattr(batch, "FAR_SCAN_TREE_CELLS", 0)  # every world scans
    setting = Setting(law=law, robots=4, t_back=t_back, width=12, height=10, nodes=4, steps=160,
                      t_back0=10, delta_t=10)
    world = setting.world()
    seed = world_seed(7, setting.key(), 0)
    assert kernel_args(setting, world, seed).far_scan
    assert_matches_reference(setting, world, seed, fail_p)


@pytest.mark.parametrize("law", ["global", "global-finite"])
def test_far_view_by_scan_gives_the_results_of_the_trees(monkeypatch, law):
    """A world bigger than the reference can run (16 robots, 60 x 50 cells, failed
    exchanges) gives the same results, maps included, whether a far view reads trees that
    follow the running robot's map or scans."""
    setting = Setting(law=law, robots=16, t_back="dynamic", width=60, height=50, nodes=4,
                      steps=500, t_back0=20, delta_t=20)
    world = setting.world()
    seed = world_seed(3, setting.key(), 0)
    assert not kernel_args(setting, world, seed).far_scan
    trees = run_one(setting, world, 0, seed, keep_maps=True, report_fail_p=0.2)
    monkeypatch.setattr(batch, "FAR_SCAN_TREE_CELLS", 0)
    assert kernel_args(setting, world, seed).far_scan
    scan = run_one(setting, world, 0, seed, keep_maps=True, report_fail_p=0.2)
    assert scan.row() == trees.row()
    np.testing.assert_array_equal(scan.visits, trees.visits)
    np.testing.assert_array_equal(scan.network, trees.network)
    assert trees.reports > 16


@pytest.mark.parametrize("name", ["printed-algorithm2", "deposit-left", "t_back-cycle"])
@pytest.mark.parametrize(("law", "t_back"), [
    ("local", 15), ("global", 15), ("global", "dynamic"), ("global-finite", "stale"),
    ("frontier", "swarm"), ("steer", 15), ("sector", "dynamic"),
])
def test_robots_whose_reports_failed_match_reference_semantics(name, law, t_back):
    """A robot whose report failed keeps its map of its last sync and its trace, while the
    network map moves on: the kernel turns the network map back into that map over the
    robot's run (sim.kernel._as_seen_by), under every reading and kind of far view."""
    setting = Setting(law=law, robots=4, t_back=t_back, width=12, height=10, nodes=4, steps=160,
                      t_back0=10, delta_t=10, reading=name)
    world = setting.world()
    seed = world_seed(7, setting.key(), 0)
    res = assert_matches_reference(setting, world, seed, 0.4)
    assert res.reports > 0


@pytest.mark.parametrize(("width", "height"), [(1, 1), (12, 10), (7, 31), (200, 200)])
def test_a_settings_world_knows_its_interior_as_the_grid_counts_it(width, height):
    world = Setting(law="local", robots=1, t_back=10, width=width, height=height,
                    nodes=1).world()
    assert world.interior_cells == world.grid.interior_cells == width * height


def test_a_reading_changes_the_key_only_when_it_is_not_normative():
    plain = Setting(law="local", robots=3, t_back=50)
    assert plain.key() == "local|3|50|200x200|K=16|T=2000|50|50"
    assert Setting(law="local", robots=3, t_back=50, reading="matlab").key() == (
        plain.key() + "|reading=matlab")
    with pytest.raises(ValueError, match="reading='nope'"):
        Setting(law="local", robots=3, t_back=50, reading="nope")


def test_same_seed_same_result_and_seeds_differ():
    s = Setting(law="global", robots=6, t_back="dynamic", width=40, height=40, nodes=4, steps=300)
    a = [r.row() for r in simulate(s, reps=3, seed=11)]
    b = [r.row() for r in simulate(s, reps=3, seed=11)]
    c = [r.row() for r in simulate(s, reps=3, seed=12)]
    assert a == b
    assert [r["coverage"] for r in a] != [r["coverage"] for r in c]
    assert len({r["seed"] for r in a}) == 3


def _rows(results) -> str:
    return json.dumps([r.row() for r in results])  # NaN-aware comparison


def test_results_do_not_depend_on_workers_or_neighbours():
    settings = paper_settings(robots=[3, 5], t_backs=[20, math.inf], width=30, height=30,
                              nodes=4, steps=200)
    got: list = []
    calls: dict[int, list] = {1: [], 2: []}  # (results in hand, in the main thread?) a call

    def meanwhile(workers: int) -> None:
        calls[workers].append((len(got), threading.current_thread() is threading.main_thread()))

    one = run_sweep(settings, reps=2, seed=5, workers=1, on_result=got.append,
                    meanwhile=lambda: meanwhile(1))
    got.clear()
    two = run_sweep(settings, reps=2, seed=5, workers=2, on_result=got.append,
                    meanwhile=lambda: meanwhile(2))
    assert _rows(one) == _rows(two)
    # once each: after the last world on one core, in a thread of its own with workers
    assert calls[1] == [(len(one), True)]
    assert [main for _, main in calls[2]] == [False]
    alone = simulate(settings[3], reps=2, seed=5)
    assert _rows([r for r in one if r.setting == settings[3]]) == _rows(alone)


# The paper's orderings (Section 6.1), at a size that runs in about a second: 60 x 60 cells,
# 4 nodes, 600 steps, 8 repetitions, fixed seeds. A claim holds if the gap exceeds three
# standard errors of the difference.
def _coverage(law, robots: int, t_back) -> np.ndarray:
    s = Setting(law=law, robots=robots, t_back=t_back, width=60, height=60, nodes=4, steps=600,
                t_back0=20, delta_t=20)
    return np.array([r.coverage for r in simulate(s, reps=8, seed=3)])


def _clearly_greater(a: np.ndarray, b: np.ndarray) -> bool:
    se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
    return a.mean() - b.mean() > 3 * se


@pytest.fixture(scope="module")
def small_study() -> dict:
    cov: dict[tuple, np.ndarray] = {("random", 10, None): _coverage("random", 10, math.inf)}
    for law in ("local", "global"):
        for tb in (10, 40, 160, math.inf, "dynamic"):
            cov[(law, 10, tb)] = _coverage(law, 10, tb)
        cov[(law, 20, 160)] = _coverage(law, 20, 160)
    return cov


@pytest.mark.parametrize("law", ["local", "global"])
def test_pheromone_laws_beat_random(small_study, law):
    assert _clearly_greater(small_study[(law, 10, 160)], small_study[("random", 10, None)])


def test_global_beats_local_at_moderate_t_back(small_study):
    assert _clearly_greater(small_study[("global", 10, 40)], small_study[("local", 10, 40)])


@pytest.mark.parametrize("law", ["local", "global"])
def test_coverage_first_rises_then_falls_with_t_back(small_study, law):
    assert _clearly_greater(small_study[(law, 10, 160)], small_study[(law, 10, 10)])
    assert _clearly_greater(small_study[(law, 10, 160)], small_study[(law, 10, math.inf)])


@pytest.mark.parametrize("law", ["local", "global"])
def test_more_robots_cover_more(small_study, law):
    assert _clearly_greater(small_study[(law, 20, 160)], small_study[(law, 10, 160)])


@pytest.mark.parametrize("law", ["local", "global"])
def test_dynamic_t_back_avoids_the_bad_extremes(small_study, law):
    dyn = small_study[(law, 10, "dynamic")]
    fixed = [small_study[(law, 10, tb)].mean() for tb in (10, 40, 160, math.inf)]
    assert _clearly_greater(dyn, small_study[(law, 10, 10)])
    assert dyn.mean() >= np.median(fixed)


# Results of commit 596c3f7 (before the kernel's speed-ups and incremental metrics), seed 2019,
# two reps each: the same seed must keep giving the same numbers. Counts are exact; the MSE
# may differ from the old per-cell float sum in its last bits (it is now computed from exact
# integer sums), hence rel=1e-12.
PINNED = [
    (dict(law="local", robots=5, t_back=40, width=60, height=50, nodes=4, steps=600),
     [(0.6773333333333333, 1.8106666666666666, 1.8873505038046163, 385.20466666666664, 34, 55, 40.0),
      (0.6713333333333333, 1.8793333333333333, 2.017959244290276, 378.9916666666667, 36, 55, 40.0)]),
    (dict(law="global", robots=5, t_back=40, width=60, height=50, nodes=4, steps=600),
     [(0.6326666666666667, 2.3073333333333332, 2.4027354637478777, 410.5473333333333, 41, 55, 40.0),
      (0.6453333333333333, 2.16, 2.220405809382577, 400.875, 36, 56, 40.0)]),
    (dict(law="global", robots=6, t_back="dynamic", width=60, height=50, nodes=4, steps=600,
          t_back0=20, delta_t=20),
     [(0.74, 1.9004629629629632, 2.079713490576357, 363.415, 36, 66, 56.666666666666664),
      (0.7806666666666666, 1.5217592592592597, 1.5146109107937409, 368.7513333333333, 38, 58,
       56.666666666666664)]),
    (dict(law="local", robots=6, t_back="dynamic", width=60, height=50, nodes=9, steps=600,
          t_back0=20, delta_t=20),
     [(0.7726666666666666, 1.0662037037037038, 1.2032810494348958, 348.19733333333335, 24, 66,
       66.66666666666667),
      (0.7273333333333334, 1.5208333333333333, 1.6653236782208154, 359.854, 32, 85,
       63.333333333333336)]),
    (dict(law="random", robots=5, t_back=math.inf, width=60, height=50, nodes=4, steps=600),
     [(0.36, 3.632, math.nan, 466.9526666666667, 17, 0, math.inf),
      (0.3263333333333333, 3.698, math.nan, 477.85366666666664, 14, 0, math.inf)]),
    (dict(law="global", robots=10, t_back=250, width=200, height=200, nodes=16, steps=2000),
     [(0.42145, 1.9046, 2.1047694050563512, 1554.164775, 25, 70, 250.0),
      (0.40365, 2.3274, 2.5190117083807086, 1578.701325, 40, 70, 250.0)]),
    (dict(law="local", robots=3, t_back=math.inf, width=40, height=40, nodes=4, steps=400),
     [(0.48375, 1.613333333333333, math.nan, 289.455, 4, 0, math.inf),
      (0.600625, 0.8933333333333331, math.nan, 272.0025, 3, 0, math.inf)]),
]


@pytest.mark.parametrize(("fields", "expected"), PINNED, ids=[str(i) for i in range(len(PINNED))])
def test_same_seed_gives_the_numbers_of_596c3f7(fields, expected):
    got = [(r.coverage, r.mse, r.mse_network, r.idle_mean, r.visits_max, r.reports,
            r.t_back_final_mean) for r in simulate(Setting(**fields), reps=2, seed=2019)]
    for g, e in zip(got, expected, strict=True):
        assert g[0] == e[0]
        assert g[1] == pytest.approx(e[1], rel=1e-12)
        assert g[2] == pytest.approx(e[2], rel=1e-12, nan_ok=True)
        assert g[3] == pytest.approx(e[3], rel=1e-12)
        assert g[4:] == e[4:]


def test_a_fleet_s_sector_table_is_built_once_per_world_and_fleet_size():
    """Every world of every t_back of a (grid, robots) pair shares one table: no world pays
    the sort of the AOI's cells."""
    a = Setting(law="sector", robots=7, t_back=50, width=30, height=20, nodes=4)
    b = Setting(law="sector", robots=7, t_back="dynamic", width=30, height=20, nodes=4)
    table = kernel_args(a, a.world(), 1).sector
    assert kernel_args(b, b.world(), 2).sector is table is batch.world_sectors(a.world(), 7)
    assert not table.flags.writeable
    np.testing.assert_array_equal(table, sector_table(a.world().grid.accessible,
                                                      a.world().start, 7))
    assert set(np.unique(table[a.world().grid.accessible])) == set(range(7))
    other = Setting(law="global", robots=7, t_back=50, width=30, height=20, nodes=4)
    assert kernel_args(other, other.world(), 1).sector.shape == (1, 1)  # no table without sector


@pytest.mark.parametrize("fields", [
    dict(law="global", robots=4, t_back=30, width=12, height=9, nodes=4, steps=300),
    dict(law="sector", robots=5, t_back=40, width=15, height=10, nodes=4, steps=250),
    dict(law="random", robots=3, t_back=math.inf, width=20, height=20, nodes=4, steps=60),
], ids=["global", "sector", "random-uncovered"])
def test_the_idleness_over_the_mission_is_the_mean_of_every_step_s_idleness(fields):
    """The kernel's closed form (one sum a step) against the idleness recomputed at every
    step from the cells each robot entered (the visit log): a cell never visited is idle
    since time 0, the start cell too until a robot enters it again."""
    setting = Setting(**fields)
    world = setting.world()
    seed = world_seed(7, setting.key(), 0)
    log = np.zeros(setting.steps * setting.robots, dtype=np.int32)
    from sim.kernel import run_world

    run_world(kernel_args(setting, world, seed, visit_log=log))
    acc = np.flatnonzero(world.grid.accessible.ravel())
    last = np.zeros(world.grid.accessible.size, dtype=np.int64)
    total = 0.0
    for step in range(1, setting.steps + 1):
        last[log[(step - 1) * setting.robots:step * setting.robots]] = step
        total += float((step - last[acc]).mean())
    got = run_one(setting, world, 0, seed)
    assert got.idle_mission == pytest.approx(total / setting.steps, rel=1e-12)
    assert fields["law"] != "random" or got.coverage < 1.0  # the never-visited case is in it
