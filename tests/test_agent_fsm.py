"""The agent's FSM (robot_agent.fsm.Brain) and the batch simulator's kernel run one FSM
(pheromone.fsm): a swarm of Brains sharing a network map through reports visits exactly the
cells of the simulator's world with the same seed, for every law and kind of t_back; no
Brain reports before the step its lower bound (``Brain.steps_to_report``) named."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers_water import island_world

from pheromone.laws import LAWS
from pheromone.maps import Delta, NetworkMap
from pheromone.tback import ADAPTIVE, TBackParams, swarm_gain
from protocol.config import ConfigError, load_mission
from protocol.messages import SwarmWindow
from protocol.records import MissionRecord, topic
from robot_agent.agent import Agent
from robot_agent.config import AgentConfig
from robot_agent.fsm import REPORT, SEARCH, VISIT, Brain
from sim.batch import Setting, World, run_one
from sim.mission_summary import robot_records


def field_swarm(setting: Setting, seed: int, report_fail_p: float = 0.0,
                world: World | None = None):
    """Brains stepped in robot order from one generator (the simulator draws one variate per
    robot per step in that order), exchanging with one node network as the agent and node
    server do: upload the deposits since the last acknowledged report, download what others
    uploaded since (cells and values), ``others`` = where those arrived. An exchange fails
    when the report step's variate is below ``report_fail_p``, as in the simulator."""
    world = world or setting.world()
    grid = world.grid
    rng = np.random.default_rng(seed)
    params = TBackParams(setting.t_back0, setting.delta_t, setting.stale_share)
    brains = [Brain(grid, world.node_cells, setting.law, setting.t_back, params, 1.0, rng,
                    reading=setting.reading, roster=(r, setting.robots),
                    sector_centre=world.start) for r in range(setting.robots)]
    net = NetworkMap(grid.initial_map())
    bases = [grid.initial_map() for _ in brains]
    seq = [0] * len(brains)
    cells = [world.start] * len(brains)
    visits = np.zeros(grid.shape)
    failed = 0
    history: list[tuple[float, float]] = []
    states: set[str] = set()
    due = [0.0] * len(brains)  # each robot's earliest next report, by its lower bound
    for step in range(setting.steps):
        for r, brain in enumerate(brains):
            due[r] = max(due[r], step + brain.steps_to_report(cells[r]) - 1)
            plan = brain.plan(cells[r])
            states.add(plan.state)
            if plan.state == REPORT:
                assert step >= due[r], f"robot {r} reports at step {step}, bound {due[r]}"
                due[r] = 0.0
                if plan.u < report_fail_p:
                    brain.report_failed()
                    failed += 1
                else:
                    finite = np.isfinite(bases[r]).ravel()
                    diff = np.zeros(finite.size)
                    diff[finite] = net.pheromone.ravel()[finite] - bases[r].ravel()[finite]
                    others = np.flatnonzero(diff > 0)
                    # Swarm t_back as a node measures it (node_server.state), every node
                    # holding every earlier report: the batch simulator's history
                    own = np.unique(np.array(brain.trace, dtype=np.int64))
                    new = int(np.count_nonzero(net.pheromone.ravel()[own] == 0))
                    history.append((brain.t_back, swarm_gain(new, len(brain.trace))))
                    window = history[-len(brains):]
                    swarm = SwarmWindow(gain=history[-1][1], t_backs=[t for t, _ in window],
                                        gains=[g for _, g in window])
                    seq[r] += 1
                    assert net.apply(f"r{r}", seq[r], Delta.from_cells(np.array(brain.trace)))
                    brain.downloaded(others, diff[others], None)
                    update = brain.reported(others, swarm)
                    assert (update is None) == (setting.t_back not in ADAPTIVE)
                    bases[r] = net.pheromone.copy()
                    np.testing.assert_array_equal(brain.map, net.pheromone)
            cells[r] = plan.cell
            visits[divmod(brain.deposit(cells[r]), grid.shape[1])] += 1
    return visits, brains, net.pheromone, failed, states


LAW_CASES = [(law, tb) for law in LAWS for tb in (12.0, *ADAPTIVE, math.inf)
             if LAWS[law].visits_nodes or tb == math.inf]


@pytest.mark.parametrize(("law", "t_back"), LAW_CASES)
@pytest.mark.parametrize("report_fail_p", [0.0, 0.4])
def test_a_swarm_of_brains_visits_exactly_the_cells_of_the_batch_simulator(law, t_back,
                                                                           report_fail_p):
    setting = Setting(law=law, robots=5, t_back=t_back, width=16, height=14, nodes=4, steps=150,
                      t_back0=8, delta_t=8)
    expected = run_one(setting, setting.world(), 0, seed=99, keep_maps=True,
                       report_fail_p=report_fail_p)
    visits, brains, network, failed, states = field_swarm(setting, 99, report_fail_p)
    np.testing.assert_array_equal(visits, expected.visits)
    assert sum(b.reports for b in brains) == expected.reports
    assert np.mean([b.t_back for b in brains]) == pytest.approx(expected.t_back_final_mean)
    finite = np.isfinite(network)
    np.testing.assert_array_equal(network[finite], expected.network[finite])
    if t_back != math.inf:  # the world is small enough that robots do report (and fail)
        assert expected.reports > 0 and states == {SEARCH, VISIT, REPORT}
        assert (failed > 0) == (report_fail_p > 0)


@pytest.mark.parametrize(("law", "t_back"), [("global", 12.0), ("local", "dynamic"),
                                             ("sector", "stale"), ("steer", 12.0)])
@pytest.mark.parametrize("reading", ["normative", "t_back-cycle"])
def test_brains_around_an_island_visit_exactly_the_cells_of_the_batch_simulator(law, t_back,
                                                                                reading):
    """No node's normative way from the start is water: the Brain's VISIT follows the
    kernel's path by water, cell for cell, and never steps onto land."""
    world = island_world()
    setting = Setting(law=law, robots=4, t_back=t_back, width=16, height=12, nodes=1,
                      steps=150, t_back0=8, delta_t=8, reading=reading)
    expected = run_one(setting, world, 0, seed=99, keep_maps=True, report_fail_p=0.3)
    visits, brains, _, _, states = field_swarm(setting, 99, 0.3, world)
    np.testing.assert_array_equal(visits, expected.visits)
    assert sum(b.reports for b in brains) == expected.reports > 0
    assert not visits[~world.grid.accessible].any() and VISIT in states


def test_a_failed_report_keeps_the_trace_and_searches_again():
    setting = Setting(law="local", robots=1, t_back=3.0, width=12, height=12, nodes=1, steps=1)
    world = setting.world()
    brain = Brain(world.grid, world.node_cells, "local", 3.0, TBackParams(), 1.0,
                  np.random.default_rng(0))
    cell = world.start
    plans = []
    while not plans or plans[-1].state != REPORT:
        plans.append(brain.plan(cell))
        cell = plans[-1].cell
        brain.deposit(cell)
    trace = list(brain.trace)
    brain.report_failed()
    assert (brain.state, brain.count, brain.reports, brain.trace) == (SEARCH, 0, 0, trace)
    assert brain.plan(cell).state == SEARCH
    brain.reported(np.zeros(0, dtype=np.int64))
    assert (brain.reports, brain.trace) == (1, [])


def test_the_field_refuses_algorithm2_as_printed():
    world = Setting(law="local", robots=1, t_back=3.0, width=12, height=12, nodes=1).world()
    with pytest.raises(ValueError, match="printed runs in the batch simulator only"):
        Brain(world.grid, world.node_cells, "local", 3.0, TBackParams(), 1.0,
              np.random.default_rng(0), reading="printed-algorithm2")


MISSION = {"aoi": [[0, 0], [60, 0], [60, 60], [0, 60]], "cell_m": 5.0,
           "nodes": [{"id": "n1", "x_m": 30, "y_m": 30}]}


def test_the_mission_config_carries_the_roster_that_sector_divides_the_aoi_by(tmp_path):
    roster = ["r01", "r02", "r03"]
    mission = load_mission({**MISSION, "law": "sector", "robots": roster,
                            "sector_centre_m": [32.5, 32.5]})
    assert mission.roster_place("r03") == (2, 3) and mission.sector_centre_cell == (7, 7)
    assert load_mission({**MISSION, "law": "sector", "robots": roster}).sector_centre_cell \
        in {(6, 6), (6, 7), (7, 6), (7, 7)}  # the AOI's centre, whichever cell is nearest
    config = AgentConfig(robot_id="r02", mission_file=tmp_path / "mission.json",
                         connect=["tcp/127.0.0.1:7447"], state_dir=tmp_path / "r02")
    agent = Agent(config, mission, None, None, None, None)  # type: ignore[arg-type]
    assert agent.brain.sector == 1
    for bad, why in (({"robots": []}, "needs the fleet's roster"),
                     ({"robots": ["r01", "r01"]}, "must be unique"),
                     ({"robots": ["r 1"]}, "robots.0"),
                     ({"sector_centre_m": [100.0, 5.0]}, "sector_centre_m.*outside")):
        with pytest.raises(ConfigError, match=why):
            load_mission({**MISSION, "law": "sector", "robots": roster, **bad})
    with pytest.raises(ConfigError, match="'r09' is not in the roster"):
        mission.roster_place("r09")
    assert load_mission(MISSION).roster_place("r09") == (0, 1)  # other laws need no roster


def test_the_mission_config_carries_the_law_and_reading_the_agent_runs():
    mission = load_mission({**MISSION, "law": "frontier", "reading": "matlab+t_back-cycle"})
    brain = Brain(mission.grid, mission.node_cells, mission.law, mission.t_back,
                  mission.t_back_params, 1.0, np.random.default_rng(0), reading=mission.reading)
    assert brain.law.name == "frontier" and brain.reading.cycle and brain.reading.matlab_ties
    for bad, why in (({"reading": "nope"}, "unknown 'nope'"), ({"law": "best"}, "law"),
                     ({"reading": "printed-algorithm2"}, "batch simulator only")):
        with pytest.raises(ConfigError, match=why):
            load_mission({**MISSION, **bad})


@pytest.mark.parametrize("reading", ["normative", "deposit-left"])
def test_the_agents_deposit_record_names_the_cell_the_pheromone_went_to(tmp_path, reading):
    """Recorded as the agent does (a real MCAP file read back): under ``deposit=left`` the
    pheromone of a step goes to the cell it left (eq. 1-2 read so), and so does the record."""
    mission = load_mission({**MISSION, "reading": reading})
    config = AgentConfig(robot_id="r01", mission_file=tmp_path / "mission.json",
                         connect=["tcp/127.0.0.1:7447"], state_dir=tmp_path / "r01",
                         record=tmp_path / "r01.mcap")  # never opened: no link in this test
    recorder = config.open_recorder(mission.mission)
    recorder.record(topic("robot", "r01", "mission"), MissionRecord(
        process="robot", process_id="r01", mission=mission.mission, mission_config=MISSION,
        started_unix_s=0.0))
    agent = Agent(config, mission, None, None, None, recorder)  # type: ignore[arg-type]
    cell, left, entered = (5, 5), [], []
    for _ in range(3):
        plan = agent.brain.plan(cell)
        left.append(cell)
        cell = plan.cell
        entered.append(cell)
        agent.deposit(cell)
    recorder.close()
    records = [(rec["cell_i"], rec["cell_j"])
               for _k, rec, _t in robot_records(tmp_path / "r01.mcap", {"deposit"})]
    assert records == (left if reading == "deposit-left" else entered)
    assert [divmod(c, agent.brain.n) for c in agent.brain.trace] == records


def test_a_held_sim_vehicle_stays_held_until_handed_back():
    """The adapter protocol's hold: not commandable, not moving, the waypoint kept for the
    operator's hand-back."""
    from adapters.base import Waypoint
    from adapters.sim import SimVehicle
    from protocol.records import HoldKind

    now = [0.0]
    vehicle = SimVehicle(start_x_m=0.0, start_y_m=0.0, speed_m_s=1.0, clock=lambda: now[0])
    vehicle.start()
    vehicle.goto(Waypoint(x_m=10.0, y_m=0.0, depth_m=0.0, accept_radius_m=1.0))
    now[0] = 2.0
    vehicle.hold("off course")
    status = vehicle.status()
    assert not status.commandable and status.hold is HoldKind.SUPERVISION
    vehicle.goto(Waypoint(x_m=0.0, y_m=10.0, depth_m=0.0, accept_radius_m=1.0))
    now[0] = 5.0
    fix = vehicle.position()
    assert (fix.x_m, fix.y_m) == (2.0, 0.0)  # held where it was
    assert not vehicle.status().commandable
    vehicle.hand_back()
    assert vehicle.status().commandable
    now[0] = 7.0
    fix = vehicle.position()
    assert fix.x_m < 2.0 and fix.y_m > 0.0  # on to the waypoint given while held
