"""Sweeps on a Dask distributed cluster (``swarm-sim sweep --cluster``).

Each world is one Dask task calling :func:`sim.tasks.run_task`; its seed travels with it, so a
world gives the same result on any worker. Dask reruns the tasks of a worker that dies (up to
``distributed.scheduler.allowed-failures`` times per task), so a lost worker loses no world.
Workers need this package importable (the same install as the client).
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING

from protocol.config import ConfigError
from sim.batch import RunResult, World
from sim.tasks import Task, cost, run_task

if TYPE_CHECKING:
    from distributed import Client


#: How long to wait for a scheduler to answer before giving up (seconds).
CONNECT_TIMEOUT_S = 10.0

_ADDRESS = re.compile(r"^(tcp|tls)://[^\s:/]+:\d{1,5}$")


class ClusterError(ConfigError):
    """No usable Dask cluster at the address given."""


@contextmanager
def dask_client(address: str, workers: int | None = None,
                timeout_s: float = CONNECT_TIMEOUT_S) -> Iterator[Client]:
    """A client of the scheduler at ``address`` (``tcp://HOST:PORT``), or of a LocalCluster
    of ``workers`` single-threaded processes (default: every core) for ``"local"``."""
    from distributed import Client, LocalCluster

    if address == "local":
        n = workers or os.cpu_count() or 1
        # ':0': any free port (None still binds the scheduler's HTTP server to 8787, warning if taken)
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                          silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
            yield client
        return
    if not _ADDRESS.match(address):
        raise ClusterError(f"cluster={address!r}: expected tcp://HOST:PORT or local")
    try:
        client = Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"cluster={address}: no Dask scheduler answered within "
                           f"{timeout_s:g} s ({type(exc).__name__})") from None
    try:
        yield client
    finally:
        client.close()


def run_on_cluster(client: Client, tasks: Sequence[Task], world: World | None = None) -> Iterator[RunResult]:
    """Submit every task (the costliest first) and yield results as they complete."""
    from distributed import as_completed


    if not tasks:
        return
    shared = client.scatter(world, broadcast=True) if world is not None else None
    futures = [client.submit(run_task, t, shared, priority=int(cost(t.setting)), pure=False,
                             key=f"world-{t.seed:x}-{i}")
               for i, t in enumerate(tasks)]
    try:
        for fut in as_completed(futures):
            res = fut.result()
            fut.release()
            yield res
    finally:
        client.cancel(futures)
