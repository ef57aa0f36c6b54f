"""A field install (``pip install 'pheronet[field]'``) carries what the field processes need.

The check: a real simulated mission (node servers, robot agents driving MAVLink vehicle
simulators, over Zenoh on 127.0.0.1, recording MCAP) in which every ``node_server`` and
``robot_agent`` process starts with an import hook (a ``sitecustomize`` on PYTHONPATH) that
refuses, and logs, any module of a distribution outside the ``field`` extra's dependency
closure as this install's metadata declares it, and the project's own packages a field
process has no use for. A module such a process imports that is not refused is one a
field-only virtualenv has, so the mission's processes would run there alike; and it runs in
seconds where building that virtualenv takes a minute and the network (docs/DEPLOY.md has
its size and time). The control: the same hook on the mission runner, a research tool, stops
it at its first such import.
"""

from __future__ import annotations

import importlib.metadata as metadata
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
FIELD_MAINS = "node_server,robot_agent"
NOT_FIELD_PACKAGES = {"sim", "review", "station", "bench", "tests"}
"""The project's own packages that a field process must not need (pheronet[field] installs
them, but a field process that imported one would be carrying research or shore code)."""

HOOK = textwrap.dedent("""
    import atexit, os, sys
    _argv = sys.orig_argv
    _main = _argv[_argv.index("-m") + 1] if "-m" in _argv[:-1] else None
    if _main in os.environ["PHERONET_HOOK_MAINS"].split(","):
        _blocked = set(os.environ["PHERONET_HOOK_BLOCKED"].split(","))
        _log = os.environ["PHERONET_HOOK_LOG"]

        def _write(line):
            with open(_log, "a") as f:
                f.write(line + "\\n")

        class _FieldInstall:
            def find_spec(self, name, path=None, target=None):
                if name.partition(".")[0] in _blocked:
                    _write(f"refused {_main} {os.getpid()} {name}")
                    raise ModuleNotFoundError(f"{name} is not in pheronet[field]", name=name)
                return None

        def _loaded_at_exit():
            for name in sorted(m for m in sys.modules if m.partition(".")[0] in _blocked):
                _write(f"loaded {_main} {os.getpid()} {name}")
            _write(f"exit {_main} {os.getpid()}")

        for _name in [m for m in sys.modules if m.partition(".")[0] in _blocked]:
            _write(f"loaded {_main} {os.getpid()} {_name}")
        sys.meta_path.insert(0, _FieldInstall())
        atexit.register(_loaded_at_exit)
        _write(f"start {_main} {os.getpid()}")
""")


VENV_ITSELF = {"pip", "setuptools", "wheel"}
"""What ``python3 -m venv`` puts in every virtualenv (setuptools' ``.pth`` loads its
``_distutils_hack`` into every process)."""


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def field_closure() -> set[str]:
    """The distributions ``pheronet[field]`` installs, as the installed metadata declares
    them (base and field requirements, and theirs, with their extras), by normalised name."""
    seen: set[str] = set()
    done: set[tuple[str, frozenset[str]]] = set()
    todo: list[tuple[str, frozenset[str]]] = [("pheronet", frozenset({"field"}))]
    while todo:
        dist, extras = todo.pop()
        key = _norm(dist)
        if (key, extras) in done:
            continue
        done.add((key, extras))
        seen.add(key)
        for line in metadata.requires(dist) or []:
            req = Requirement(line)
            envs = [{"extra": e} for e in extras] or [{"extra": ""}]
            if req.marker is not None and not any(req.marker.evaluate(env) for env in envs):
                continue
            if _norm(req.name) != key or req.extras - extras:
                todo.append((req.name, frozenset(req.extras)))
    return seen | VENV_ITSELF


def modules_outside(closure: set[str]) -> set[str]:
    """Top-level modules installed here that only distributions outside ``closure`` provide,
    and the project's packages a field process has no use for."""
    outside = {module for module, dists in metadata.packages_distributions().items()
               if not {_norm(d) for d in dists} & closure and module not in sys.stdlib_module_names}
    return outside | NOT_FIELD_PACKAGES


def hooked_env(tmp_path: Path, mains: str) -> tuple[dict[str, str], Path]:
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(HOOK)
    log = tmp_path / "imports.log"
    log.touch()
    blocked = modules_outside(field_closure())
    path = os.pathsep.join(filter(None, [str(hook), os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "PYTHONPATH": path,
           "PHERONET_HOOK_MAINS": mains, "PHERONET_HOOK_BLOCKED": ",".join(sorted(blocked)),
           "PHERONET_HOOK_LOG": str(log)}
    return env, log


def test_the_field_closure_holds_the_field_stack_and_not_the_research_one():
    closure = field_closure()
    assert {"eclipse-zenoh", "pymavlink", "mcap", "numpy", "shapely", "pydantic", "pyproj",
            "foxglove-sdk", "protobuf", "lz4", "zstandard"} <= closure
    outside = modules_outside(closure)
    assert {"numba", "llvmlite", "dask", "distributed", "matplotlib", "tqdm", "websockets",
            "pytest", "hypothesis", "sim", "review", "station"} <= outside
    assert not {"zenoh", "pymavlink", "numpy", "shapely", "pydantic", "mcap", "pyproj",
                "foxglove", "google", "robot_agent", "node_server", "adapters", "protocol",
                "runtime", "pheromone"} & outside


def test_a_mavlink_mission_runs_with_the_field_install_alone(tmp_path):
    env, log = hooked_env(tmp_path, FIELD_MAINS)
    proc = subprocess.run(
        [sys.executable, "-m", "sim.mission_cli", "--robots", "2", "--nodes", "1", "--steps", "12",
         "--width-cells", "8", "--height-cells", "8", "--t-back", "4", "--targets", "5",
         "--sensor-range-m", "60", "--clock", "realtime", "--vehicle", "mavlink",
         "--no-prefork",  # each process exec'd under the hook, as systemd starts it
         "--out", str(tmp_path / "runs"), "--json"],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    assert summary["exchanges_ok"] >= 2 and summary["errors"] == 0 and summary["targets_found"]
    lines = log.read_text().splitlines()
    assert not [ln for ln in lines if ln.startswith(("refused", "loaded"))], lines
    started = [ln.split()[1] for ln in lines if ln.startswith("start")]
    exited = [ln.split()[1] for ln in lines if ln.startswith("exit")]
    # every field process ran under the hook, from start to a clean exit
    assert sorted(started) == sorted(exited) == ["node_server"] + ["robot_agent"] * 2
    assert list((tmp_path / "runs").glob("**/*robot-r*.mcap"))


def test_the_hook_stops_a_process_that_needs_the_research_stack(tmp_path):
    """The control: the mission runner (``[sim]``) imports tqdm, so under the hook it fails."""
    env, log = hooked_env(tmp_path, "sim.mission_cli")
    proc = subprocess.run([sys.executable, "-m", "sim.mission_cli", "--help"], capture_output=True,
                          text=True, env=env, cwd=ROOT, timeout=60)
    assert proc.returncode != 0 and "is not in pheronet[field]" in proc.stderr
    assert [ln for ln in log.read_text().splitlines() if ln.startswith("refused sim.mission_cli")]


def test_swarm_fleet_runs_with_the_field_install_alone(tmp_path):
    env, log = hooked_env(tmp_path, "runtime.fleet_cli")
    proc = subprocess.run([sys.executable, "-m", "runtime.fleet_cli", "init",
                           str(ROOT / "deploy" / "examples" / "fleet.toml"), "--out",
                           str(tmp_path / "creds")], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = log.read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == ["start", "exit"], lines
    assert list((tmp_path / "creds").glob("*/zenoh-*.json5"))
