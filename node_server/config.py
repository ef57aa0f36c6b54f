"""Node-server settings: a TOML file (``node-server --config node.toml``) with flag overrides.

Example::

    node_id = "n1"
    mission_file = "mission.toml"
    fleet = ["r1", "r2"]          # robots of this mission; any other id is refused
    listen = ["tcp/127.0.0.1:7447"]
    connect = ["tcp/127.0.0.1:7448"]   # other node servers' routers
    state_dir = "state/n1"

What the node enforces (the proximity gate's fix age, message sizes, deposit plausibility,
queues) is the mission's, ``[limits]`` in the mission file (protocol/limits.py), so every
node of a mission enforces the same bounds.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from protocol.config import Identifier
from runtime.settings import ProcessSettings


class NodeConfig(ProcessSettings):
    node_id: Identifier
    fleet: list[Identifier] = Field(min_length=1)
    """Robot ids of the mission; exchanges from any other id are refused as unknown."""
    listen: list[str] = ["tcp/127.0.0.1:7447"]
    """Endpoints of the embedded Zenoh router (give explicit addresses: the default binds all)."""
    connect: list[str] = []
    """Routers of other node servers to link to (cable and radio links between buoys)."""
    anti_entropy_s: float = Field(default=1.0, gt=0)
    """How often to ask other nodes for the deltas this one lacks (an anti-entropy round)."""
    anti_entropy_fanout: int = Field(default=2, ge=1)
    """How many peers each round asks, in turn (``node_server.replication``): every peer is
    asked within ceil(peers / fanout) rounds. Pushes already carry each delta to every peer,
    so a round only repairs: 2 keeps a second path when one peer is down and lets 16 nodes
    ask 32 times a second instead of 240; at or above the peers, all of them every round."""
    map_record_s: float = Field(default=5.0, gt=0)
    """Record the network map (foxglove.Grid) at most this often, and at close."""

    def identity(self) -> tuple[Literal["robot", "node"], str]:
        return "node", self.node_id
