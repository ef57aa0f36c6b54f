"""Sweeps on a real Dask cluster: a `dask scheduler` and two `dask worker` processes on
127.0.0.1 give exactly the numbers of one local core; a worker SIGKILLed mid-sweep loses no
world; an unreachable scheduler is one line and exit 2."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers_procs import dies_with_us

from sim.cli import main
from sim.sweep import ResultLog

SMALL = ["--robots", "3,6", "--t-backs", "20,inf", "--reps", "3", "--width", "30", "--height", "30",
         "--nodes", "4", "--steps", "300", "--no-progress", "--json"]
LONGER = ["--robots", "3,6", "--t-backs", "20,60,inf", "--reps", "4", "--width", "40", "--height", "40",
          "--nodes", "4", "--steps", "1000", "--no-progress", "--json"]
DASK = [sys.executable, "-m", "dask"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)


def _wait_for(predicate, what: str, timeout_s: float = 60.0, procs: tuple = ()) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        for p in procs:
            assert p.poll() is None, f"{p.args} exited while waiting for {what}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


class Cluster:
    """A `dask scheduler` and `dask worker` processes, each in its own session."""

    def __init__(self, tmp: Path, workers: int) -> None:
        self.tmp = tmp
        self.file = tmp / "scheduler.json"
        self.procs: list[subprocess.Popen] = []
        self.workers: list[subprocess.Popen] = []
        self.scheduler = self._start([*DASK, "scheduler", "--host", "127.0.0.1", "--port", "0",
                                      "--no-dashboard", "--scheduler-file", str(self.file)], "scheduler")
        _wait_for(self._address_written, "the scheduler's address file", procs=(self.scheduler,))
        self.address = json.loads(self.file.read_text())["address"]
        for i in range(workers):
            self.workers.append(self._start(
                [*DASK, "worker", "--scheduler-file", str(self.file), "--host", "127.0.0.1",
                 "--nthreads", "1", "--no-nanny", "--no-dashboard", "--name", f"w{i}"], f"worker{i}"))
        from distributed import Client

        with Client(self.address, timeout="30s") as client:
            client.wait_for_workers(workers, timeout=90)

    def _start(self, argv: list[str], name: str) -> subprocess.Popen:
        log = (self.tmp / f"{name}.log").open("w")
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True, preexec_fn=dies_with_us())
        self.procs.append(proc)
        return proc

    def _address_written(self) -> bool:
        try:
            return bool(json.loads(self.file.read_text()).get("address"))
        except (OSError, ValueError):
            return False

    def close(self) -> None:
        for p in reversed(self.procs):
            _kill(p)


@pytest.fixture
def cluster(tmp_path) -> Iterator[Cluster]:
    c = None
    try:
        c = Cluster(tmp_path, workers=2)
        yield c
    finally:
        if c is not None:
            c.close()


def _files(out: Path) -> tuple[str, str]:
    return (out / "runs.csv").read_text(), (out / "runs.json").read_text()


@pytest.fixture(scope="module")
def one_core(tmp_path_factory) -> tuple[str, str]:
    """The SMALL sweep on one local core: what every engine must reproduce byte for byte."""
    one = tmp_path_factory.mktemp("one")
    assert main(["sweep", *SMALL, "--workers", "1", "--out", str(one)]) == 0
    return _files(one)


def test_cluster_sweep_equals_one_core(one_core, cluster, tmp_path, capsys):
    dask_out = tmp_path / "dask"
    capsys.readouterr()
    assert main(["sweep", *SMALL, "--cluster", cluster.address, "--out", str(dask_out)]) == 0
    doc = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert doc["meta"]["engine"] == f"dask {cluster.address}"
    assert _files(dask_out) == one_core


def test_local_cluster_equals_one_core(one_core, tmp_path, capsys):
    local = tmp_path / "local"
    capsys.readouterr()
    assert main(["sweep", *SMALL, "--cluster", "local", "--workers", "2", "--out", str(local)]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["meta"]["engine"] == "dask local"
    assert _files(local) == one_core


def test_worker_killed_mid_sweep_loses_nothing(cluster, tmp_path, capsys):
    """A worker dies while it runs a world: the scheduler has it run again by the other."""
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main(["sweep", *LONGER, "--workers", "1", "--out", str(whole)]) == 0
    sweep = subprocess.Popen([sys.executable, "-m", "sim.cli", "sweep", *LONGER, "--cluster", cluster.address,
                              "--out", str(cut)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              start_new_session=True, preexec_fn=dies_with_us())
    try:
        log = cut / ResultLog.NAME
        _wait_for(lambda: log.exists() and log.read_bytes().count(b"\n") >= 5, "5 worlds done",
                  procs=(sweep,))
        from distributed import Client

        with Client(cluster.address, timeout="30s") as client:
            addr = next(a for a, w in client.scheduler_info()["workers"].items() if w["name"] == "w0")
            # Kill it while it runs a world, so that world has to be run again elsewhere.
            _wait_for(lambda: bool(client.processing(workers=[addr]).get(addr)), "w0 running a world",
                      procs=(sweep,))
            victim = cluster.workers[0]
            os.killpg(victim.pid, signal.SIGKILL)
        victim.wait(timeout=30)
        done_at_kill = log.read_bytes().count(b"\n")
        out, err = sweep.communicate(timeout=240)
    finally:
        _kill(sweep)
    assert sweep.returncode == 0, err.decode()
    runs = json.loads(out)["meta"]["runs"]
    assert done_at_kill < runs, "the sweep was over before the worker died"
    assert log.read_bytes().count(b"\n") == runs
    assert _files(cut) == _files(whole)


def test_unreachable_scheduler_is_one_line_exit_2(tmp_path):
    address = f"tcp://127.0.0.1:{_free_port()}"
    out = tmp_path / "out"
    out.mkdir()
    (out / "runs.jsonl").write_text("kept\n")
    proc = subprocess.run([sys.executable, "-m", "sim.cli", "sweep", "--cluster", address,
                           "--connect-timeout", "1", "--out", str(out)], capture_output=True, text=True,
                           timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and address in lines[0] and "Traceback" not in proc.stderr, proc.stderr
    assert (out / "runs.jsonl").read_text() == "kept\n"  # nothing touched


def test_bad_cluster_address_is_one_line_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sim.cli", "sweep", "--cluster", "somewhere", "--out",
                           str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "cluster='somewhere'" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
