"""Node-server settings: a TOML file (``node-server --config node.toml``) with flag overrides.

Example::

    node_id = "n1"
    mission_file = "mission.toml"
    fleet = ["r1", "r2"]          # robots of this mission; any other id is refused
    listen = ["tcp/127.0.0.1:7447"]
    connect = ["tcp/127.0.0.1:7448"]   # other node servers' routers
    state_dir = "state/n1"
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from protocol.recording import Recorder

Identifier = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]


class NodeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    node_id: Identifier
    mission_file: Path
    fleet: list[Identifier] = Field(min_length=1)
    """Robot ids of the mission; exchanges from any other id are refused as unknown."""
    listen: list[str] = ["tcp/127.0.0.1:7447"]
    """Endpoints of the embedded Zenoh router (give explicit addresses: the default binds all)."""
    connect: list[str] = []
    """Routers of other node servers to link to (cable and radio links between buoys)."""
    zenoh_config: Path | None = None
    """Optional JSON5 Zenoh config (TLS, credentials, ACLs) under the settings above."""
    state_dir: Path = Path("state")
    record: Path | None = None
    """One MCAP file, no rotation (tests, short runs); by default the process records to
    ``record_dir`` instead."""
    record_dir: Path | None = None
    """Directory of this process's MCAP files, one per process named by mission, node id
    and start time, rotated hourly or at 512 MiB (default: ``state_dir``; under systemd the
    unit's LogsDirectory)."""
    anti_entropy_s: float = Field(default=1.0, gt=0)
    """How often to ask the other nodes for the deltas this one lacks."""
    max_fix_age_s: float = Field(default=10.0, gt=0)
    """A robot's fix older than this does not pass the proximity gate."""
    target_merge_radius_m: float = Field(default=10.0, ge=0)
    sync_max_cells: int = Field(default=200_000, gt=0)
    map_record_s: float = Field(default=5.0, gt=0)
    """Record the network map (foxglove.Grid) at most this often, and at close."""

    def open_recorder(self, mission: str) -> Recorder:
        """The process's MCAP recorder (see ``record`` and ``record_dir``)."""
        if self.record is not None:
            return Recorder(self.record)
        return Recorder.for_process(self.record_dir or self.state_dir, mission, "node",
                                    self.node_id)
