"""Every Zenoh key expression of pheronet, in one place; agents, nodes and the runner import it.

All keys live under ``pheronet/<mission>/``. Queryables reply on their own concrete key
(docs/SPEC.md, "Transport"): a reply on a wildcard would be consolidated away.

========================================  ===========  =====================================
key                                       kind         who
========================================  ===========  =====================================
``node/<node>/exchange/<robot>``          queryable    node server (on ``exchange/*``); a robot
                                                       queries its own key only: the fleet ACL
                                                       binds the key to the robot's login and
                                                       the node checks the request's robot id
``node/<node>/status``                    queryable    node server; status for anyone
``node/<node>/sync``                      queryable    node server; anti-entropy from peers
``node/<node>/replica``                   put (DROP)   node server; deltas it applied first
                                                       (anti-entropy repairs what is lost)
``node/<node>/alive``                     liveliness   node server, once it serves
``robot/<robot>/alive``                   liveliness   robot agent, once it runs
``clock``                                 put (BLOCK)  mission runner; stepped clock ticks
``robot/<robot>/step``                    put (BLOCK)  robot agent; the tick it finished
``robot/<robot>/trn``                     put          TRN estimator; the robot's position
``robot/<robot>/position``                put (BLOCK)  robot agent in a simulated mission with
                                                       real links (``--network netns``): each
                                                       trusted fix, for the runner driving them
``robot/<robot>/detections``              put          payload process; target detections
``robot/<robot>/telemetry``               put (DROP)   robot agent; live fix, state, alerts
``node/<node>/telemetry``                 put (DROP)   node server; live health
========================================  ===========  =====================================
"""

from __future__ import annotations

ROOT = "pheronet"


def _base(mission: str) -> str:
    return f"{ROOT}/{mission}"


def exchange(mission: str, node: str, robot: str) -> str:
    """Robot ``robot``'s exchanges with node ``node``; the robot id is the last chunk."""
    return f"{_base(mission)}/node/{node}/exchange/{robot}"


def status(mission: str, node: str) -> str:
    return f"{_base(mission)}/node/{node}/status"


def sync(mission: str, node: str) -> str:
    return f"{_base(mission)}/node/{node}/sync"


def replica(mission: str, node: str) -> str:
    return f"{_base(mission)}/node/{node}/replica"


def node_alive(mission: str, node: str) -> str:
    return f"{_base(mission)}/node/{node}/alive"


def robot_alive(mission: str, robot: str) -> str:
    return f"{_base(mission)}/robot/{robot}/alive"


def clock(mission: str) -> str:
    return f"{_base(mission)}/clock"


def robot_step(mission: str, robot: str) -> str:
    return f"{_base(mission)}/robot/{robot}/step"


def robot_position(mission: str, robot: str) -> str:
    """A simulated robot's trusted fixes, for the mission runner that drives its links."""
    return f"{_base(mission)}/robot/{robot}/position"


def robot_trn(mission: str, robot: str) -> str:
    """Terrain-referenced position estimates for one robot (``adapters.trn``)."""
    return f"{_base(mission)}/robot/{robot}/trn"


def robot_detections(mission: str, robot: str) -> str:
    """Target detections from a payload process on the vehicle (real sensors, MAVLink sims)."""
    return f"{_base(mission)}/robot/{robot}/detections"


def robot_telemetry(mission: str, robot: str) -> str:
    """Live, best-effort robot telemetry for the shore station (congestion control DROP)."""
    return f"{_base(mission)}/robot/{robot}/telemetry"


def node_telemetry(mission: str, node: str) -> str:
    """Live, best-effort node health for the shore station (congestion control DROP)."""
    return f"{_base(mission)}/node/{node}/telemetry"


def robot_all(mission: str, robot: str) -> str:
    """Every key of one robot (``robot/<robot>/**``): what its login may publish."""
    return f"{_base(mission)}/robot/{robot}/**"


def node_all(mission: str, node: str) -> str:
    """Every key of one node (``node/<node>/**``): what only that node serves or publishes."""
    return f"{_base(mission)}/node/{node}/**"


def mission_all(mission: str) -> str:
    """Every key of the mission."""
    return f"{_base(mission)}/**"


ANY = "*"
"""Pass as ``node`` or ``robot`` to any function above for the wildcard over all of them."""


def id_in(key: str, kind: str) -> str:
    """The ``<node>`` or ``<robot>`` chunk of a concrete key: ``id_in(k, "node")``."""
    chunks = str(key).split("/")
    return chunks[chunks.index(kind) + 1]
