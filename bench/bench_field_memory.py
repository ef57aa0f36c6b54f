"""Memory and start-up of the field processes in a running ``swarm-sim mission`` (a lean
process on the vehicle computer; a benchmark, not a test).

Runs one mission (default: ``swarm-sim mission``'s defaults) with ``NOTIFY_SOCKET`` pointing
at a socket of its own, so that every robot-agent and node-server reports READY=1 to it as it
would to systemd, and samples their /proc while the mission runs. Prints per kind of process:

  - resident memory without Zenoh's shared-memory pools, ``RssAnon + RssFile`` of
    /proc/PID/status, at READY (read the moment READY=1 arrives) and the most through the mission;
  - start to READY: from the process's start (/proc/PID/stat) to its READY=1, and the CPU
    time (user + system) it spent meanwhile, which depends much less on the machine's load;
  - the split of that resident memory into RssAnon (private: heaps, stacks) and RssFile
    (mapped files: libraries, shared between the processes);
  - with ``--pss``: the most summed PSS (/proc/PID/smaps_rollup) of the runner and all its
    processes at one moment, and at that moment its split by kind of process (the runner,
    agents, nodes, any other such as a station) and the share of shared memory (Pss_Shmem:
    Zenoh's pools, counted here though not in the resident memory above);
  - with ``--by-file``: that memory at READY by mapping (each library, the heap, anonymous
    mappings), median over processes, read just after the READY figure (a node may have
    loaded foxglove-sdk for its first map by then: ``_foxglove_py``), and again at each
    process's most through the mission;
  - with ``--mavlink``: the robots drive MAVLink vehicles (``sim.mavlink_vehicle``, one
    process per robot, not counted) through the MAVLink adapter, on the realtime clock, as
    an agent does with a real autopilot (pymavlink and PROJ loaded).

    .venv/bin/python bench/bench_field_memory.py                      # default mission
    .venv/bin/python bench/bench_field_memory.py --pss -- --paper-scale # check `free -g` first
    .venv/bin/python bench/bench_field_memory.py --base 46d4538 --repeat 3
    .venv/bin/python bench/bench_field_memory.py --base 46d4538 --repeat 5 -- --robots 1 --nodes 1
    .venv/bin/python bench/bench_field_memory.py --mavlink --by-file --repeat 3 -- \
        --robots 1 --nodes 1 --no-prefork

With ``--base REV`` the same missions run, alternately, from a temporary ``git worktree`` of
REV (removed afterwards): this machine is shared and noisy, so only a comparison in one run
means anything. Each tree's mission imports pheronet from that tree (PYTHONPATH), run from a
directory without a checkout (``python -m`` puts the working directory first on the
children's sys.path, before PYTHONPATH). With ``--robots 1 --nodes 1`` every start is alone
(the node first, the robot once the node is READY), as on a vehicle or a buoy; in the default
mission the nodes start together, then the robots, on this machine's cores.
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
from typing import Any

from bench_sim import ROOT, base_worktree, remove_worktree
from procfs import cpu_s, smaps_mb, started_s, status_mb

KINDS = ("robot-agent", "node-server")
TARGET_MB = 90.0
"""The field target: RssAnon + RssFile of each process, the most through the mission."""
MAVLINK_ARGS = ("--vehicle", "mavlink", "--clock", "realtime", "--steps", "20")
"""``--mavlink``: what goes before the mission arguments (later ones win)."""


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
    ready_cpu_s: float | None = None
    """CPU time (user + system, all threads) from the start to READY: what the start costs
    whatever else runs on the machine."""
    ready: Rss | None = None
    peak: Rss = Rss(0.0, 0.0)
    """The sample with the most RssAnon + RssFile through the mission."""
    peak_maps: dict[str, float] | None = None
    """RSS by mapping at (about) that sample, kB (``--by-file``)."""


def status_rss(pid: int) -> Rss | None:
    """RssAnon and RssFile of ``pid``; None once it is gone."""
    mb = status_mb(pid)
    return None if mb is None else Rss(mb.get("RssAnon", 0.0), mb.get("RssFile", 0.0))


def pss_mb(pid: int) -> tuple[float, float]:
    """(Pss, Pss_Shmem) of ``pid``, MB; zeros once it is gone."""
    mb = smaps_mb(pid) or {}
    return mb.get("Pss", 0.0), mb.get("Pss_Shmem", 0.0)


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


def listen_ready(sock: socket.socket, procs: dict[int, Proc], lock: threading.Lock,
                 by_file: dict[str, list[dict[str, float]]] | None) -> None:
    """READY=1 from each process (its pid from SCM_CREDENTIALS): time and memory at once (and
    into ``by_file``, if given, its resident memory by mapping, read by a thread of its own).

    Memory is read first and nothing slow is done here: a node records its first map, and so
    imports foxglove-sdk (about 12 MB), within milliseconds of its READY, and processes that
    start together report READY together, so a late reading counts what follows READY."""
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
        rss, cpu = status_rss(pid), cpu_s(pid)
        kind, start = kind_of(pid), started_s(pid)
        if kind is None or start is None or rss is None:
            continue
        with lock:
            p = procs.setdefault(pid, Proc(kind, start))
            p.ready_after_s, p.ready, p.ready_cpu_s = now - start, rss, cpu
        if by_file is not None:
            threading.Thread(target=_record_mappings, args=(pid, kind, by_file, lock),
                             daemon=True).start()


def _record_mappings(pid: int, kind: str, by_file: dict[str, list[dict[str, float]]],
                     lock: threading.Lock) -> None:
    maps = mapped_rss_kb(pid)
    with lock:
        by_file.setdefault(kind, []).append(maps)


@dataclass
class Run:
    """One mission: its processes, and its summed PSS by kind at the peak (with ``--pss``)."""

    procs: list[Proc]
    pss_peak: dict[str, list[tuple[float, float]]]
    wall_s: float
    by_file: dict[str, list[dict[str, float]]]
    """Per kind: for each process, RSS by mapping at READY (``--by-file``)."""


def mapped_rss_kb(pid: int) -> dict[str, float]:
    """Rss of ``pid`` per mapping (a file's base name, or [heap], [stack], [anon]), kB."""
    out: dict[str, float] = {}
    name = "[anon]"
    try:
        lines = Path(f"/proc/{pid}/smaps").read_text().splitlines()
    except OSError:
        return out
    for ln in lines:
        head = ln.split(maxsplit=5)
        if head and "-" in head[0] and not head[0].endswith(":"):  # a mapping's first line
            name = os.path.basename(head[5]).split(".cpython-")[0] if len(head) > 5 else "[anon]"
        elif ln.startswith("Rss:"):
            out[name] = out.get(name, 0.0) + int(ln.split()[1])
    return out


def measure(args: argparse.Namespace, tree: Path | None) -> Run:
    """One ``swarm-sim mission`` with ``args.mission_args``; ``tree``: import pheronet from
    this checkout (PYTHONPATH, run from a directory without one: ``python -m`` puts the working
    directory first on the children's sys.path), else from this interpreter's install."""
    tmp = Path(tempfile.mkdtemp(prefix="pheronet-mem-"))
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    sock.bind(str(tmp / "notify.sock"))
    procs: dict[int, Proc] = {}
    by_file: dict[str, list[dict[str, float]]] = {}
    lock = threading.Lock()
    threading.Thread(target=listen_ready, args=(sock, procs, lock, by_file if args.by_file else None),
                     daemon=True).start()
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp / "notify.sock")}
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    runner = subprocess.Popen(
        [sys.executable, "-m", "sim.mission_cli", "--out", str(tmp / "out"), *args.mission_args],
        env=env, cwd=tmp, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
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
                        if args.by_file and rss.mb > p.peak.mb + PEAK_MAPS_STEP_MB:
                            p.peak_maps = mapped_rss_kb(pid)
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
    if runner.returncode != 0:
        raise SystemExit(f"bench_field_memory: the mission failed ({runner.returncode}): "
                         f"{err.strip()[-400:]}")
    return Run(list(procs.values()), pss_peak, time.monotonic() - t0, by_file)


PEAK_MAPS_STEP_MB = 0.5
"""With ``--by-file``, the mappings are read again whenever the peak grows by this much."""


def summarize(runs: list[Run], pss: bool) -> dict:
    """Medians over every process of every run, per kind; the summed PSS, median over runs."""
    out: dict = {"runs": len(runs), "wall_s_median": statistics.median(r.wall_s for r in runs),
                 "kinds": {}}
    med = statistics.median
    for kind in KINDS:
        ps = [p for r in runs for p in r.procs if p.kind == kind and p.ready is not None]
        if not ps:
            continue
        ready = [p.ready for p in ps if p.ready is not None]
        after = [p.ready_after_s for p in ps if p.ready_after_s is not None]
        cpu = [p.ready_cpu_s for p in ps if p.ready_cpu_s is not None]
        through = [max((p.peak, p.ready or p.peak), key=lambda r: r.mb) for p in ps]
        k: dict[str, Any] = {
            "processes": len(ps),
            "rss_ready_mb_median": med(r.mb for r in ready),
            "rss_ready_mb_min": min(r.mb for r in ready),
            "rss_ready_mb_max": max(r.mb for r in ready),
            "anon_ready_mb_median": med(r.anon_mb for r in ready),
            "file_ready_mb_median": med(r.file_mb for r in ready),
            "rss_mission_mb_median": med(r.mb for r in through),
            "rss_mission_mb_min": min(r.mb for r in through),
            "rss_mission_mb_max": max(r.mb for r in through),
            "anon_mission_mb_median": med(r.anon_mb for r in through),
            "file_mission_mb_median": med(r.file_mb for r in through),
            "ready_s_median": med(after), "ready_s_max": max(after),
            "ready_cpu_s_median": med(cpu), "ready_cpu_s_max": max(cpu),
        }
        out["kinds"][kind] = k
        k["under_target"] = k["rss_mission_mb_max"] < TARGET_MB
        maps = [m for r in runs for m in r.by_file.get(kind, [])]
        if maps:
            k["ready_mb_by_mapping_median"] = _by_mapping(maps)
        peak_maps = [p.peak_maps for p in ps if p.peak_maps]
        if peak_maps:
            k["peak_mb_by_mapping_median"] = _by_mapping(peak_maps)
    if pss:
        peaks = [r.pss_peak for r in runs]
        out["pss_peak_mb"] = med(_total(p) for p in peaks)
        top = max(peaks, key=_total)
        out["pss_peak_by_kind"] = {
            who: {"processes": len(v), "pss_mb": sum(p for p, _ in v),
                  "pss_shmem_mb": sum(s for _, s in v), "pss_mb_median": med(p for p, _ in v),
                  "pss_mb_max": max(p for p, _ in v)}
            for who, v in sorted(top.items())}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pss", action="store_true", help="also the summed PSS of the whole mission")
    ap.add_argument("--base", metavar="REV",
                    help="also measure this commit (a temporary git worktree), alternately")
    ap.add_argument("--repeat", type=int, default=1, help="missions per tree")
    ap.add_argument("--by-file", action="store_true",
                    help="also the resident memory at READY by mapping (library, heap, anon)")
    ap.add_argument("--mavlink", action="store_true",
                    help="robots drive MAVLink vehicle simulators through the MAVLink adapter")
    ap.add_argument("--interval-s", type=float, default=0.25)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("mission_args", nargs="*", help="after --: arguments of swarm-sim mission")
    args = ap.parse_args(argv)
    if args.mavlink:
        args.mission_args = [*MAVLINK_ARGS, *args.mission_args]
    base_path = base_worktree(args.base) if args.base else None
    trees: dict[str, Path] = {"head": ROOT, **({"base": base_path} if base_path else {})}
    runs: dict[str, list[Run]] = {name: [] for name in trees}
    load = [os.getloadavg()[0]]
    try:
        for rep in range(args.repeat):
            for name in (list(trees) if rep % 2 == 0 else list(trees)[::-1]):
                runs[name].append(measure(args, trees[name]))
                load.append(os.getloadavg()[0])
    finally:
        if base_path is not None:
            remove_worktree(base_path)
    out: dict = {"mission_args": args.mission_args, "base": args.base,
                 "load_1min": [min(load), max(load)],
                 "trees": {name: summarize(rs, args.pss) for name, rs in runs.items()}}
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print_table(out)
    return 0


def print_table(out: dict) -> None:
    lo, hi = out["load_1min"]
    print(f"swarm-sim mission {' '.join(out['mission_args'])}: load average {lo:.1f}-{hi:.1f}")
    print("RssAnon+RssFile, MB (median over processes, min-max; anon + file of the median); "
          "start to READY, s, and the CPU time it took (median / max)")
    for name, t in out["trees"].items():
        rev = "this tree" if name == "head" else out["base"]
        print(f" {rev}: {t['runs']} mission(s), {t['wall_s_median']:.1f} s each (median)")
        for kind, k in t["kinds"].items():
            print(f"  {kind:12} x{k['processes']:<3} at READY {k['rss_ready_mb_median']:6.1f} "
                  f"({k['rss_ready_mb_min']:.1f}-{k['rss_ready_mb_max']:.1f}; "
                  f"{k['anon_ready_mb_median']:.1f} + {k['file_ready_mb_median']:.1f})   "
                  f"through the mission {k['rss_mission_mb_median']:6.1f} "
                  f"({k['rss_mission_mb_min']:.1f}-{k['rss_mission_mb_max']:.1f}; "
                  f"{k['anon_mission_mb_median']:.1f} + {k['file_mission_mb_median']:.1f})   "
                  f"READY after {k['ready_s_median']:.2f} / {k['ready_s_max']:.2f} "
                  f"(CPU {k['ready_cpu_s_median']:.2f} / {k['ready_cpu_s_max']:.2f})   "
                  f"< {TARGET_MB:.0f} MB: {'yes' if k['under_target'] else 'NO'}")
            for key, when in (("ready_mb_by_mapping_median", "at READY"),
                              ("peak_mb_by_mapping_median", "at the most")):
                if key in k:
                    top = list(k[key].items())[:14]
                    print(f"    {when} by mapping, MB (median): "
                          + ", ".join(f"{n} {mb:.1f}" for n, mb in top))
        if "pss_peak_mb" in t:
            print(f"  summed PSS of the mission, peak: {t['pss_peak_mb'] / 1024:.2f} GB (median);"
                  " at the highest, MB (sum, of it shared memory; median / max per process):")
            for who, k in t["pss_peak_by_kind"].items():
                print(f"    {who:12} x{k['processes']:<3} {k['pss_mb']:7.0f} "
                      f"({k['pss_shmem_mb']:.0f})   {k['pss_mb_median']:6.1f} / "
                      f"{k['pss_mb_max']:6.1f}")


def _by_mapping(maps: list[dict[str, float]]) -> dict[str, float]:
    """Median MB per mapping over processes, largest first."""
    names = {n for m in maps for n in m}
    return dict(sorted(((n, statistics.median(m.get(n, 0.0) for m in maps) / 1024)
                        for n in names), key=lambda kv: -kv[1]))


def _total(moment: dict[str, list[tuple[float, float]]]) -> float:
    return sum(p for v in moment.values() for p, _ in v)


if __name__ == "__main__":
    sys.exit(main())
