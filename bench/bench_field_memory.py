"""Memory and start-up of the field processes in a running ``swarm-sim mission`` (issue 10,
"a lean process on the vehicle computer"; a benchmark, not a test).

Runs one mission (default: ``swarm-sim mission``'s defaults) with ``NOTIFY_SOCKET`` pointing
at a socket of its own, so that every robot-agent and node-server reports READY=1 to it as it
would to systemd, and samples their /proc while the mission runs. Prints per kind of process:

  - resident memory without Zenoh's shared-memory pools, ``RssAnon + RssFile`` of
    /proc/PID/status, at READY (read the moment READY=1 arrives) and the most through the mission;
  - start to READY: from the process's start (/proc/PID/stat) to its READY=1;
  - the split of that resident memory into RssAnon (private: heaps, stacks) and RssFile
    (mapped files: libraries, shared between the processes);
  - with ``--pss``: the most summed PSS (/proc/PID/smaps_rollup) of the runner and all its
    processes at one moment, and at that moment its split by kind of process (the runner,
    agents, nodes, any other such as a station) and the share of shared memory (Pss_Shmem:
    Zenoh's pools, counted here though not in the resident memory above).

    .venv/bin/python bench/bench_field_memory.py                      # default mission
    .venv/bin/python bench/bench_field_memory.py --pss -- --paper-scale # check `free -g` first

Against another commit, alternately in one session: ``git worktree add /tmp/base REV``, then run
both from a directory without a checkout (``python -m`` puts the working directory first on
the children's sys.path, before PYTHONPATH)::

    cd /tmp && PYTHONPATH=/tmp/base $VENV/bin/python $TREE/bench/bench_field_memory.py --pss
    cd /tmp && $VENV/bin/python $TREE/bench/bench_field_memory.py --pss
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

KINDS = ("robot-agent", "node-server")
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Rss:
    """Resident memory of one process from /proc/PID/status, MB."""

    anon_mb: float
    file_mb: float

    @property
    def mb(self) -> float:
        """The target metric: RssAnon + RssFile (not RssShmem: Zenoh's shared-memory pools)."""
        return self.anon_mb + self.file_mb


@dataclass
class Proc:
    kind: str
    started_s: float  # CLOCK_BOOTTIME seconds
    ready_after_s: float | None = None
    ready: Rss | None = None
    peak: Rss = Rss(0.0, 0.0)
    """The sample with the most RssAnon + RssFile through the mission."""


def status_rss(pid: int) -> Rss | None:
    """RssAnon and RssFile of ``pid``; None once it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    kb = {k: int(v.split()[0]) for k, v in (ln.split(":", 1) for ln in text.splitlines())
          if k in ("RssAnon", "RssFile")}
    return Rss(kb.get("RssAnon", 0) / 1024, kb.get("RssFile", 0) / 1024)


def pss_mb(pid: int) -> tuple[float, float]:
    """(Pss, Pss_Shmem) of ``pid``, MB; zeros once it is gone."""
    pss = shmem = 0.0
    try:
        for ln in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if ln.startswith("Pss:"):
                pss = int(ln.split()[1]) / 1024
            elif ln.startswith("Pss_Shmem:"):
                shmem = int(ln.split()[1]) / 1024
    except OSError:
        pass
    return pss, shmem


def started_s(pid: int) -> float | None:
    """The process's start, seconds since boot (field 22 of /proc/PID/stat)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19]) / CLK_TCK


def kind_of(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    for a in argv[:3]:  # .../robot-agent, or python -m robot_agent as the mission runs it
        name = os.path.basename(a.decode(errors="replace")).replace("_", "-")
        if name in KINDS:
            return name
    return None


def descendants(root: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return out


def listen_ready(sock: socket.socket, procs: dict[int, Proc], lock: threading.Lock) -> None:
    """READY=1 from each process (its pid from SCM_CREDENTIALS): time and memory at once."""
    while True:
        try:
            data, anc, _, _ = sock.recvmsg(4096, socket.CMSG_SPACE(12))
        except OSError:
            return
        now = time.clock_gettime(time.CLOCK_BOOTTIME)
        if b"READY=1" not in data.split(b"\n"):
            continue
        pid = next((struct.unpack("iII", p[:12])[0] for lv, ty, p in anc
                    if lv == socket.SOL_SOCKET and ty == socket.SCM_CREDENTIALS), -1)
        kind, start, rss = kind_of(pid), started_s(pid), status_rss(pid)
        if kind is None or start is None or rss is None:
            continue
        with lock:
            p = procs.setdefault(pid, Proc(kind, start))
            p.ready_after_s, p.ready = now - start, rss


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pss", action="store_true", help="also the summed PSS of the whole mission")
    ap.add_argument("--interval-s", type=float, default=0.25)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("mission_args", nargs="*", help="after --: arguments of swarm-sim mission")
    args = ap.parse_args(argv)
    exe = shutil.which("swarm-sim", path=os.path.dirname(sys.executable)) or "swarm-sim"
    tmp = Path(tempfile.mkdtemp(prefix="pheronet-mem-"))
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    sock.bind(str(tmp / "notify.sock"))
    procs: dict[int, Proc] = {}
    lock = threading.Lock()
    threading.Thread(target=listen_ready, args=(sock, procs, lock), daemon=True).start()
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp / "notify.sock")}
    runner = subprocess.Popen([exe, "mission", "--out", str(tmp / "out"), *args.mission_args],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              start_new_session=True)
    pss_peak: dict[str, list[tuple[float, float]]] = {}
    """At the moment of the most summed PSS: per kind of process, (Pss, Pss_Shmem) of each."""
    t0 = time.monotonic()
    try:
        while runner.poll() is None:
            pids = descendants(runner.pid)
            if args.pss:
                moment: dict[str, list[tuple[float, float]]] = {}
                for pid in pids:
                    who = "runner" if pid == runner.pid else kind_of(pid) or "other"
                    moment.setdefault(who, []).append(pss_mb(pid))
                if _total(moment) > _total(pss_peak):
                    pss_peak = moment
            for pid in pids:
                kind = kind_of(pid)
                rss = status_rss(pid) if kind else None
                if kind is None or rss is None:
                    continue
                with lock:
                    start = started_s(pid)
                    p = procs.setdefault(pid, Proc(kind, start or 0.0))
                    if rss.mb > p.peak.mb:
                        p.peak = rss
            time.sleep(args.interval_s)
    finally:
        if runner.poll() is None:
            os.killpg(runner.pid, signal.SIGINT)
            try:
                runner.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(runner.pid, signal.SIGKILL)
        sock.close()
    err = runner.stderr.read().decode() if runner.stderr else ""
    shutil.rmtree(tmp, ignore_errors=True)
    wall_s = time.monotonic() - t0
    if runner.returncode != 0:
        print(f"bench_field_memory: the mission failed ({runner.returncode}): {err.strip()[-400:]}",
              file=sys.stderr)
        return 1
    out: dict = {"mission_args": args.mission_args, "wall_s": wall_s, "kinds": {}}
    med = statistics.median
    for kind in KINDS:
        ps = [p for p in procs.values() if p.kind == kind and p.ready is not None]
        if not ps:
            continue
        ready = [p.ready for p in ps if p.ready is not None]
        after = [p.ready_after_s for p in ps if p.ready_after_s is not None]
        through = [max((p.peak, p.ready or p.peak), key=lambda r: r.mb) for p in ps]
        out["kinds"][kind] = {
            "processes": len(ps),
            "rss_ready_mb_median": med(r.mb for r in ready),
            "rss_ready_mb_max": max(r.mb for r in ready),
            "anon_ready_mb_median": med(r.anon_mb for r in ready),
            "file_ready_mb_median": med(r.file_mb for r in ready),
            "rss_mission_mb_median": med(r.mb for r in through),
            "rss_mission_mb_max": max(r.mb for r in through),
            "anon_mission_mb_median": med(r.anon_mb for r in through),
            "file_mission_mb_median": med(r.file_mb for r in through),
            "ready_s_median": med(after), "ready_s_max": max(after),
        }
    if args.pss:
        out["pss_peak_mb"] = _total(pss_peak)
        out["pss_peak_by_kind"] = {
            who: {"processes": len(v), "pss_mb": sum(p for p, _ in v),
                  "pss_shmem_mb": sum(s for _, s in v), "pss_mb_median": med(p for p, _ in v),
                  "pss_mb_max": max(p for p, _ in v)}
            for who, v in sorted(pss_peak.items())}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"swarm-sim mission {' '.join(args.mission_args)}: {wall_s:.1f} s")
    print("RssAnon+RssFile, MB (median / max over processes; anon + file of the median); "
          "start to READY, s (median / max)")
    for kind, k in out["kinds"].items():
        print(f"  {kind:12} x{k['processes']:<3} at READY {k['rss_ready_mb_median']:6.1f} / "
              f"{k['rss_ready_mb_max']:6.1f} ({k['anon_ready_mb_median']:.1f} + "
              f"{k['file_ready_mb_median']:.1f})   through the mission "
              f"{k['rss_mission_mb_median']:6.1f} / {k['rss_mission_mb_max']:6.1f} "
              f"({k['anon_mission_mb_median']:.1f} + {k['file_mission_mb_median']:.1f})   "
              f"READY after {k['ready_s_median']:.2f} / {k['ready_s_max']:.2f}")
    if args.pss:
        print(f"  summed PSS of the mission, peak: {out['pss_peak_mb'] / 1024:.2f} GB; at that "
              f"moment, MB (sum, of it shared memory; median / max per process):")
        for who, k in out["pss_peak_by_kind"].items():
            print(f"    {who:12} x{k['processes']:<3} {k['pss_mb']:7.0f} ({k['pss_shmem_mb']:.0f})"
                  f"   {k['pss_mb_median']:6.1f} / {k['pss_mb_max']:6.1f}")
    return 0


def _total(moment: dict[str, list[tuple[float, float]]]) -> float:
    return sum(p for v in moment.values() for p, _ in v)


if __name__ == "__main__":
    sys.exit(main())
