"""A robot's Link and Agent in a process of its own, for a test that runs it inside the
robot's network namespace (``ip netns exec``): one sealed delta, an exchange with each node
named in turn. Once the route check to the first node has passed it prints ``route`` and
waits for a line on stdin (the test freezes that node then, so the query goes out unanswered,
and takes the link down); after each exchange it prints ``outcome NODE OUTCOME SECONDS``.

    python tests/helpers_netns_robot.py '{"mission_file": ..., "connect": [...], ...}'
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from helpers_agent import agent_with_one_delta

from adapters.base import PositionFix
from protocol.config import load_document, load_mission
from protocol.records import MissionRecord, topic
from robot_agent.config import AgentConfig, SimSettings
from robot_agent.link import Link, node_session
from runtime.settings import zenoh_config


def main(args: dict) -> None:
    doc = load_document(Path(args["mission_file"]))
    mission = load_mission(doc)
    where = {n.id: (n.x_m, n.y_m) for n in mission.nodes}
    x, y = where[args["nodes"][0]]
    config = AgentConfig(robot_id="r01", mission_file=Path(args["mission_file"]),
                         connect=args["connect"], state_dir=Path(args["state_dir"]),
                         record=Path(args["record"]), sim=SimSettings(start_x_m=x, start_y_m=y),
                         exchange_timeout_s=args["timeout_s"])
    recorder = config.open_recorder(mission.mission)
    recorder.record(topic("robot", "r01", "mission"), MissionRecord(
        process="robot", process_id="r01", mission=mission.mission, mission_config=doc,
        started_unix_s=time.time()))
    conf = zenoh_config("client", [], config.connect, Path(args["zenoh_config"]))
    with node_session(conf, "robot r01") as session:
        link = Link(session, mission.mission, "r01", route_wait_s=args["route_wait_s"]).open()
        route_to = link.wait_route
        paused: list[str] = []

        def route_then_pause(node_id: str, timeout_s: float) -> bool:
            ok = route_to(node_id, timeout_s)
            if ok and not paused:
                paused.append(node_id)
                print("route", flush=True)
                sys.stdin.readline()
            return ok

        link.wait_route = route_then_pause  # type: ignore[method-assign]
        agent = agent_with_one_delta(config, mission, link, recorder, x, y)
        for node_id in args["nodes"]:
            fix = PositionFix(x_m=where[node_id][0], y_m=where[node_id][1], depth_m=0.0,
                              accuracy_m=0.0, time_s=0.0, source="sim")
            t0 = time.monotonic()
            outcome = agent.exchange(node_id, fix)
            print("outcome", node_id, outcome, f"{time.monotonic() - t0:.3f}", flush=True)
            if node_id == args["nodes"][0]:
                sys.stdin.readline()  # the test has set the links for the next node
        link.close()
    recorder.close()


if __name__ == "__main__":
    main(json.loads(sys.argv[1]))
