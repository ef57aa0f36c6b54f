"""The topology of a netns mission (sim/netns.py): its namespaces' names, the addresses in
them and the ``ip -batch`` lines that build it, and which nodes a robot at a position has a
link to. Pure: nothing here touches the system."""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.mission_procs import MissionError

RELAY_ADDRESS = "198.18.0.254"


@dataclass(frozen=True)
class Topology:
    """Names and addresses of one netns mission."""

    prefix: str
    node_ids: tuple[str, ...]
    robot_ids: tuple[str, ...]
    relay: bool = False
    """A namespace ``<prefix>rn`` on the backbone (``RELAY_ADDRESS``) for the runner's relay
    router (a secured mission: see :class:`sim.netns_fleet.NetnsFleet`)."""

    def __post_init__(self) -> None:
        if len(self.node_ids) > 250 or len(self.robot_ids) > 240:
            raise MissionError("--network netns: at most 250 nodes and 240 robots")

    @property
    def backbone_ns(self) -> str:
        return f"{self.prefix}bb"

    @property
    def relay_ns(self) -> str:
        return f"{self.prefix}rn"

    def ns(self, ident: str) -> str:
        return f"{self.prefix}{ident}"

    def node_k(self, node_id: str) -> int:
        return self.node_ids.index(node_id) + 1

    def backbone_address(self, node_id: str) -> str:
        return f"198.18.0.{self.node_k(node_id)}"

    def access_point(self, node_id: str) -> str:
        return f"198.19.{self.node_k(node_id)}.1"

    def robot_address(self, robot_id: str, node_id: str) -> str:
        return f"198.19.{self.node_k(node_id)}.{10 + self.robot_ids.index(robot_id) + 1}"

    def port(self, node_id: str) -> str:
        """Node ``node_id``'s port on the backbone bridge; also the robot end of its link
        to that node's access point."""
        return f"n{self.node_k(node_id)}"

    def robot_port(self, robot_id: str) -> str:
        """Robot ``robot_id``'s port on a node's access-point bridge."""
        return f"r{self.robot_ids.index(robot_id) + 1}"

    def setup(self) -> dict[str | None, list[str]]:
        """The ``ip -batch`` lines of the whole topology, by namespace (None: the root
        namespace, which only creates the namespaces and the veths placed into them)."""
        bb = self.backbone_ns
        root = [f"netns add {self.ns(i)}" for i in (*self.node_ids, *self.robot_ids)]
        root.insert(0, f"netns add {bb}")
        per: dict[str | None, list[str]] = {None: root}
        per[bb] = ["link set dev lo up", "link add name bb type bridge", "link set dev bb up"]
        for n in self.node_ids:
            root.append(f"link add name bb netns {self.ns(n)} type veth peer name "
                        f"{self.port(n)} netns {bb}")
            per[bb] += [f"link set dev {self.port(n)} master bb", f"link set dev {self.port(n)} up"]
            per[self.ns(n)] = [
                "link set dev lo up", f"addr add {self.backbone_address(n)}/24 dev bb",
                "link set dev bb up", "link add name ap type bridge",
                f"addr add {self.access_point(n)}/24 dev ap", "link set dev ap up"]
        if self.relay:
            root.insert(1, f"netns add {self.relay_ns}")
            root.append(f"link add name bb netns {self.relay_ns} type veth peer name rn "
                        f"netns {bb}")
            per[bb] += ["link set dev rn master bb", "link set dev rn up"]
            per[self.relay_ns] = ["link set dev lo up", f"addr add {RELAY_ADDRESS}/24 dev bb",
                                  "link set dev bb up"]
        for r in self.robot_ids:
            per[self.ns(r)] = ["link set dev lo up"]
            for n in self.node_ids:
                root.append(f"link add name {self.port(n)} netns {self.ns(r)} type veth peer "
                            f"name {self.robot_port(r)} netns {self.ns(n)}")
                per[self.ns(n)] += [f"link set dev {self.robot_port(r)} master ap",
                                    f"link set dev {self.robot_port(r)} up"]
                per[self.ns(r)].append(
                    f"addr add {self.robot_address(r, n)}/24 dev {self.port(n)}")
        return per


def in_range(x_m: float, y_m: float, nodes: dict[str, tuple[float, float]], range_m: float
             ) -> set[str]:
    """The nodes within ``range_m`` of (x_m, y_m): those a robot there has a link to."""
    return {n for n, (nx, ny) in nodes.items() if math.hypot(x_m - nx, y_m - ny) <= range_m}

