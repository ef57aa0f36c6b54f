"""The mission runner's view of who is alive (``sim.mission_procs.SwarmClient``), over a real
Zenoh router on 127.0.0.1: a process killed and restarted by its supervisor holds its token
again perhaps before the waiter looks, and ``wait_gone(since=...)`` still sees it went."""

from __future__ import annotations

import time

import pytest
import zenoh

from protocol import keys
from runtime.settings import zenoh_config
from sim.mission_procs import MissionError, SwarmClient, endpoint, free_port

MISSION = "t-swarm-client"


@pytest.fixture
def router():
    ep = endpoint(free_port())
    session = zenoh.open(zenoh_config("router", [ep], []))
    yield ep
    session.close()


def test_a_token_that_went_and_came_back_counts_as_gone_since_before_it_went(router):
    swarm = SwarmClient(MISSION, [router])
    node = zenoh.open(zenoh_config("client", [], [router]))
    try:
        token = node.liveliness().declare_token(keys.node_alive(MISSION, "n01"))
        swarm.wait_alive("node", ["n01"], timeout_s=10)
        before_kill = time.monotonic()
        token.undeclare()  # the old incarnation dies...
        again = node.liveliness().declare_token(keys.node_alive(MISSION, "n01"))  # a new one
        # a later token of the same session comes after both, in order: a barrier
        barrier = node.liveliness().declare_token(keys.node_alive(MISSION, "n09"))
        swarm.wait_alive("node", ["n09"], timeout_s=10)
        assert "n01" in swarm.alive("node")

        swarm.wait_gone("node", ["n01"], timeout_s=10, since=before_kill)  # returns at once
        with pytest.raises(MissionError, match=r"nodes still alive after 0.2 s: \['n01'\]"):
            swarm.wait_gone("node", ["n01"], timeout_s=0.2)  # the token is held now
        with pytest.raises(MissionError, match=r"never went since: \['n01'\]"):
            swarm.wait_gone("node", ["n01"], timeout_s=0.2, since=time.monotonic())
        again.undeclare()
        barrier.undeclare()
    finally:
        node.close()
        swarm.close()


def test_wait_gone_names_only_the_tokens_still_held(router):
    swarm = SwarmClient(MISSION, [router])
    node = zenoh.open(zenoh_config("client", [], [router]))
    try:
        tokens = {n: node.liveliness().declare_token(keys.node_alive(MISSION, n))
                  for n in ("n01", "n02")}
        other = node.liveliness().declare_token(keys.robot_alive(MISSION, "n01"))  # a robot
        swarm.wait_alive("node", ["n01", "n02"], timeout_s=10)
        tokens["n01"].undeclare()
        swarm.wait_gone("node", ["n01"], timeout_s=10)
        with pytest.raises(MissionError, match=r"still alive after 0.2 s: \['n02'\]$"):
            swarm.wait_gone("node", ["n01", "n02"], timeout_s=0.2)
        other.undeclare()
    finally:
        node.close()
        swarm.close()
