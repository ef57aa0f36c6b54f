"""Every bound a node server enforces, declared once with the reason for its value.

The wire models (:mod:`protocol.messages`) take the absolute ceilings below (``MAX_SEQ``,
``MAX_CELL``...): no integer on the wire is unbounded, so nothing downstream (numpy, SQLite,
a JSON reader in another language) can overflow. :class:`Limits` holds the bounds a
deployment may tune in its mission file (``[limits]``); the node's admission step
(``node_server.admission``), its store, its target registry and its ingress all read them
from there, so this module is the one place a reader sees them all::

    [limits]
    max_fix_age_s = 5.0
    max_depth_m = 300.0
    max_step = 20000
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

MAX_SEQ = 2**53 - 1
"""Sequence numbers and steps: the largest integer a JSON number (an IEEE double) holds
exactly, so every reader of the wire sees the same number; also below SQLite's 2^63."""
MAX_CELL = 2**31 - 1
"""Flat cell indices: the store keeps cells as int32 (a 46,000 x 46,000 grid at most); the
admission step further requires a cell below the mission grid's size."""
MAX_LIST = 1_000_000
"""The longest list any wire message may hold at all (cells of one delta, ranges of a
version): a 1,000 x 1,000 grid; the per-message limits below are tighter."""
MAX_CALLER_TIMEOUT_S = 600.0
"""The longest reply timeout a robot may state (``ExchangeHead.timeout_s``): longer than any
exchange timeout in use (3 s by default), and the node drops a query after its own
``ingress_deadline_s`` anyway."""


class Limits(BaseModel):
    """The tunable bounds (mission file ``[limits]``); the defaults fit the paper's missions
    (200 x 200 cells, 50 robots, 16 nodes, 2,000 steps) with a wide margin."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # -- size: checked on the raw bytes, before anything is parsed
    max_message_bytes: int = Field(default=4 * 1024 * 1024, gt=0, le=256 * 1024 * 1024)
    """A full 200 x 200 map is about 0.6 MB and a sync chunk of ``sync_max_cells`` cells about
    2 MB: 4 MiB passes both; bigger is refused ``oversized`` before it is read."""
    max_deltas_per_exchange: int = Field(default=10_000, gt=0, le=MAX_LIST)
    """A robot away from every node for a whole mission sends one delta per exchange it
    attempted; 10,000 is five times the paper's 2,000 steps."""
    max_targets_per_exchange: int = Field(default=100, gt=0, le=MAX_LIST)
    """Detections since the robot's last exchange; the paper's missions have a few targets."""
    max_version_ranges: int = Field(default=100_000, gt=0, le=MAX_LIST)
    """Ranges in a version vector (``have``, a sync request): one per robot plus one per gap."""

    # -- the proximity gate (Section 4.2: a robot exchanges only within reach of a node)
    max_fix_age_s: float = Field(default=10.0, gt=0)
    """A fix older than this does not pass the gate: the robot's reported age plus the time
    the query waited at the node. The one fix-age setting of the node."""
    max_depth_m: float = Field(default=11_000.0, gt=0)
    """Depth beyond this is refused (``gate``); the deepest ocean by default, a mission sets
    its own water depth."""
    fix_clock_slack_s: float = Field(default=5.0, ge=0)
    """A fix may be at most this much older than the newest fix the node already accepted
    from that robot (a replayed old fix is refused ``stale_fix``)."""

    # -- deposits (eq. 19-20): a robot adds deposit_k in one cell per step. Each delta names
    # the steps it covers (first_step..last_step, counted by the robot's ledger): its total,
    # and so any one cell of it, is at most deposit_k per step of that range; one robot's
    # ranges may not overlap, nor go backwards against its sequence numbers.
    max_step: int = Field(default=10_000_000, gt=0, le=MAX_SEQ)
    """The highest step a robot can reach in one mission: a bound on every delta's range
    that needs no clock. 10^7 steps of 1 s are 115 days; the paper's missions take 2,000."""
    step_min_s: float | None = Field(default=None, gt=0)
    """The shortest time one step can take (a cell's width at the fleet's top speed), with
    ``mission_start_unix_s``: a delta's ``last_step`` may then be at most the steps the
    mission's elapsed time allows, plus ``step_slack``. None (the default) turns that check
    off: under ``swarm-sim mission``'s stepped clock steps follow the runner's ticks as fast
    as the processes go, and a realtime simulation runs ``time_scale`` times faster than the
    wall clock, so only a field deployment can state it."""
    mission_start_unix_s: float | None = Field(default=None, gt=0)
    """When the mission started (UNIX time, the node's clock): the origin of ``step_min_s``."""
    step_slack: int = Field(default=100, ge=0, le=MAX_SEQ)
    """Steps a robot may be ahead of what the mission clock allows: vehicles launched before
    the declared start, and the nodes' clocks off by up to a minute against it."""
    deposit_rel_tol: float = Field(default=1e-9, ge=0, lt=0.5)
    """A deposit value must be a whole multiple of ``deposit_k`` within this relative error."""

    # -- targets
    target_margin_m: float = Field(default=50.0, ge=0)
    """Target reports farther than this outside the AOI are refused: an estimate of a target
    near the border may fall a sensor range outside it, not farther."""
    max_sightings_per_robot: int = Field(default=1_000, gt=0)
    """Targets one robot may report over the mission: more is a broken or hostile sensor."""
    target_merge_radius_m: float = Field(default=10.0, ge=0)
    """Reports closer than this are one target in the registry."""

    # -- anti-entropy
    sync_max_cells: int = Field(default=100_000, gt=0, le=MAX_LIST)
    """Cells per sync answer (a chunk); the asking node asks that peer again while ``more``."""

    # -- ingress: what the node holds in memory at once, and for how long
    ingress_queue: int = Field(default=64, gt=0, le=100_000)
    """Queries waiting to be admitted; one more is answered ``busy`` at once."""
    ingress_queued_bytes: int = Field(default=32 * 1024 * 1024, gt=0)
    """Payload bytes waiting at once (with ``max_message_bytes``, node memory is bounded by
    configuration); a query that would pass it is answered ``busy``."""
    ingress_deadline_s: float = Field(default=2.5, gt=0)
    """A query that waited longer is dropped unanswered: its caller has given up (the robot
    agent's ``exchange_timeout_s`` is 3 s by default)."""
    state_queue: int = Field(default=256, gt=0)
    """Admitted work (exchanges, replicas) waiting for the node's state; one exchange per
    robot id is in flight at once, so robots cannot crowd each other out."""


DEFAULT_LIMITS = Limits()
