"""``swarm-sim mission --network netns``: links as at sea, a robot reachable only near a node.

Every node server and robot agent runs in its own Linux network namespace, with addresses
in 198.18.0.0/15 (reserved for network testing, RFC 2544):

- backbone: the nodes' cable or radio between buoys, one bridge ``bb`` in the namespace
  ``<prefix>bb``; node k's port ``n<k>`` on it, its address 198.18.0.k/24. A partition is a
  bridge port taken down.
- access points: node k's bridge ``ap`` (198.19.k.1/24) in its namespace; robot r has one
  veth to each node's access point (robot end ``n<k>``, 198.19.k.(10 + r)/24), up only while
  its vehicle is within the mission's ``link_range_m`` of node k. The robot end is taken
  down (admin), which removes its route: a connect into a dead link fails at once.
- the runner's own plumbing, outside the simulated radio: Unix sockets (no network
  namespace) to every node router (status, convergence) and its control router for the
  robots (the stepped clock, step reports, positions). Secured (``--secure``), the nodes
  listen only as in the field (TLS on their two addresses, the fleet ACL) and the runner
  reaches them through a relay router of its own in a namespace ``<prefix>rn`` on the
  backbone bridge (198.18.0.254), which logs in with the runner's fleet identity.
- ``--vehicle mavlink``: each robot's vehicle simulator runs in the robot's namespace, whose
  loopback stands for the cable between the robot's computer and its autopilot; its payload
  reaches the nodes over the robot's links, as the agent does.

At paper scale (50 robots x 16 nodes) that is 16 + 800 veth pairs, created with one
``ip -batch`` for the root namespace and one per namespace (67 ``ip`` runs); the links then
change by netlink messages on a socket held open in each robot's namespace (no process per
change).

Nothing outlives the mission: namespaces are named ``pheronet-<runner pid>-...``; the runner
deletes them at its end, a reaper process deletes them when the runner's pipe closes (the
runner killed, even by SIGKILL), and each start sweeps those of runners no longer alive.

The parts: the topology's names, addresses and ``ip`` commands (sim/netns_topology.py), the
links driven by netlink from the vehicles' fixes (sim/netns_links.py) and the fleet that
runs in the namespaces (sim/netns_fleet.py); this module holds the namespaces themselves and
the two helper processes (``python -m sim.netns relay`` and ``reap``).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

from runtime.settings import open_session, zenoh_config
from sim.mission_procs import MissionError

PREFIX = "pheronet-"
NETNS_DIR = Path("/run/netns")


def available() -> str | None:
    """None if this process can create network namespaces; else why not."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is missing"
    name = f"{PREFIX}{os.getpid()}-probe"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot create a network namespace: {r.stderr.strip() or r.returncode}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


def ip_batch(lines: list[str], netns: str | None = None) -> None:
    """Run ``ip`` commands in one process (in namespace ``netns``); raise on a failure."""
    if not lines:
        return
    argv = ["ip", *(["-n", netns] if netns else []), "-batch", "-"]
    r = subprocess.run(argv, input="\n".join(lines) + "\n", capture_output=True, text=True)
    if r.returncode != 0:
        raise MissionError(f"ip {'-n ' + netns if netns else ''} -batch failed: "
                           f"{r.stderr.strip()[:300]}")


def namespaces(prefix: str = PREFIX) -> list[str]:
    """Names of the network namespaces starting with ``prefix``."""
    try:
        return sorted(p.name for p in NETNS_DIR.iterdir() if p.name.startswith(prefix))
    except OSError:
        return []


def remove(prefix: str, grace_s: float = 10.0) -> None:
    """Stop what still runs in the namespaces named ``prefix*`` (SIGTERM, then SIGKILL after
    ``grace_s``) and delete them; their veths and bridges go with them."""
    names = namespaces(prefix)
    deadline = time.monotonic() + grace_s
    for sig in (15, 9):
        pids = _pids_in(names)
        for pid in pids:
            with contextlib.suppress(OSError):
                os.kill(pid, sig)
        while pids and time.monotonic() < deadline:
            time.sleep(0.1)  # polling for the processes to exit after the signal
            pids = _pids_in(names)
        if not pids:
            break
        deadline = time.monotonic() + 2.0
    for n in names:
        subprocess.run(["ip", "netns", "del", n], capture_output=True)


def _pids_in(names: list[str]) -> list[int]:
    pids: list[int] = []
    for n in names:
        r = subprocess.run(["ip", "netns", "pids", n], capture_output=True, text=True)
        pids += [int(p) for p in r.stdout.split()]
    return pids


def sweep_stale() -> list[str]:
    """Delete the namespaces of mission runners that are no longer alive (a runner killed
    while its reaper was killed too); returns their prefixes."""
    stale = set()
    for n in namespaces():
        m = re.match(rf"{PREFIX}(\d+)-", n)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            stale.add(f"{PREFIX}{m.group(1)}-")
    for prefix in sorted(stale):
        remove(prefix, grace_s=2.0)
    return sorted(stale)


def _relay(config_file: str, listen: str, nodes: list[str]) -> int:
    """The runner's relay router: listen on ``listen`` (the runner's Unix socket), link to
    every node's router at ``nodes``, until SIGTERM."""
    import signal

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    conf = zenoh_config("router", [listen], nodes, Path(config_file))
    with open_session(conf, "the mission runner's relay", links=len(nodes)):
        stop.wait()
    return 0


def _reap(prefix: str, sock_dir: str) -> int:
    """The reaper: block until the runner's end of the pipe closes (its normal end, or its
    death), then remove what is left of its namespaces."""
    if not prefix.startswith(PREFIX):
        print(f"sim.netns reap: {prefix!r} is not a pheronet prefix", file=sys.stderr)
        return 2
    while sys.stdin.buffer.read(4096):
        pass
    remove(prefix)
    shutil.rmtree(sock_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 5 and sys.argv[1] == "relay":
        sys.exit(_relay(sys.argv[2], sys.argv[3], sys.argv[4:]))
    if len(sys.argv) == 4 and sys.argv[1] == "reap":
        import signal
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(s, signal.SIG_IGN)  # it must outlive the runner's stop
        sys.exit(_reap(sys.argv[2], sys.argv[3]))
    print("usage: python -m sim.netns reap PREFIX SOCK_DIR | relay CONFIG LISTEN NODE...",
          file=sys.stderr)
    sys.exit(2)
