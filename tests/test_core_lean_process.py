"""The field processes run the core uncompiled (a lean process): the robot agent
and the node server never import numba (nor what only some missions need), and a whole
simulated mission runs under the kernel's memory-deny-write-execute, which is what systemd's
``MemoryDenyWriteExecute=yes`` enforces. That the plain functions take the compiled kernel's
decisions cell for cell is tests/test_agent_fsm.py."""

from __future__ import annotations

import errno
import hmac
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from helpers_procs import dies_with_us

ROOT = Path(__file__).resolve().parents[1]
PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1  # linux/prctl.h, Linux 6.3+

# Runs the rest of argv as ``python -m MODULE ARGS`` with MDWE on; every child inherits it.
MDWE_LAUNCHER = textwrap.dedent(f"""
    import ctypes, runpy, sys
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl({PR_SET_MDWE}, {PR_MDWE_REFUSE_EXEC_GAIN}, 0, 0, 0) != 0:
        sys.exit("prctl(PR_SET_MDWE) failed: errno %d" % ctypes.get_errno())
    sys.argv = sys.argv[1:]
    runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
""")


def _mdwe_supported() -> bool:
    """Whether this kernel has PR_SET_MDWE (checked in a child: the flag cannot be undone)."""
    probe = ("import ctypes, sys; libc = ctypes.CDLL(None, use_errno=True); "
             f"sys.exit(0 if libc.prctl({PR_SET_MDWE}, {PR_MDWE_REFUSE_EXEC_GAIN}, 0, 0, 0) == 0 "
             "else ctypes.get_errno())")
    rc = subprocess.run([sys.executable, "-c", probe], timeout=30).returncode
    assert rc in (0, errno.EINVAL), f"prctl(PR_SET_MDWE) failed with errno {rc}"
    return rc == 0


def test_agent_and_node_import_neither_numba_nor_what_their_mission_may_not_need():
    code = ("import sys, robot_agent.__main__, node_server.__main__; "
            "print(sorted({m.split('.')[0] for m in sys.modules if sys.modules[m] is not None}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    loaded = set(json.loads(out.replace("'", '"')))
    assert {"robot_agent", "node_server", "numpy", "zenoh", "hashlib"} <= loaded  # the probe saw them
    # numba + LLVM (~65 MB), PROJ (only with a geographic origin), pymavlink (only for the
    # MAVLink adapter), foxglove-sdk and protobuf (~12 MB, only for a foxglove.* record),
    # CPython's OpenSSL binding (libcrypto, 3.4 MB: runtime.lean), subprocess (ctypes.util's
    # find_library ran ldconfig at the node's start).
    assert not loaded & {"numba", "llvmlite", "pyproj", "pymavlink", "foxglove", "google",
                         "_hashlib", "subprocess"}


@pytest.mark.parametrize("package", ["robot_agent", "node_server"])
def test_a_field_process_maps_no_openssl_and_hashes_as_with_it(package):
    """Without OpenSSL hashlib and hmac fall back to CPython's own SHA-256: the same digests
    (FIPS 180-2's test vector; the node's delta digest as OpenSSL computes it here). PROJ, which
    a georeferenced mission loads and which imports ``urllib.request`` and so ``ssl``, brings
    no OpenSSL in either."""
    from node_server.store import delta_digest
    from pheromone.maps import Delta

    code = textwrap.dedent(f"""
        import {package}.__main__  # first, as when the process starts
        from runtime.lean import keep_tls_out
        keep_tls_out()  # what its main() does first
        import hashlib, hmac, json, sys
        import numpy as np
        from node_server.store import delta_digest
        from pheromone.maps import Delta
        from protocol.geo import LocalFrame
        LocalFrame(41.93, 123.65)  # PROJ, as in a georeferenced mission
        assert "pyproj" in sys.modules and "urllib.request" in sys.modules  # what the probe saw
        maps = [ln.split()[-1] for ln in open("/proc/self/maps")
                if "libcrypto" in ln or "libssl" in ln]
        delta = Delta.from_cells(np.array([3, 7, 7]), 1.0)
        print(json.dumps({{"maps": maps, "abc": hashlib.sha256(b"abc").hexdigest(),
                           "hmac": hmac.new(b"k", b"m", "sha256").hexdigest(),
                           "delta": delta_digest(delta, 10, 12).hex()}}))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True, cwd=ROOT).stdout
    probe = json.loads(out)
    assert probe["maps"] == []
    assert probe["abc"] == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    assert probe["hmac"] == hmac.new(b"k", b"m", "sha256").hexdigest()  # this process: OpenSSL
    assert probe["delta"] == delta_digest(Delta.from_cells(np.array([3, 7, 7]), 1.0), 10, 12).hex()
    assert "_hashlib" in sys.modules and sys.modules["_hashlib"] is not None  # the control


def test_a_mission_runs_under_memory_deny_write_execute(tmp_path):
    if not _mdwe_supported():
        pytest.skip("this kernel has no PR_SET_MDWE (Linux 6.3+)")
    # The control: under MDWE numba cannot even start, so the mission below ran uncompiled.
    control = subprocess.run([sys.executable, "-c", MDWE_LAUNCHER, "numba"],
                             capture_output=True, text=True, timeout=60)
    assert control.returncode != 0 and "executable memory" in control.stderr
    proc = subprocess.Popen(
        [sys.executable, "-c", MDWE_LAUNCHER, "sim.mission_cli", "--robots", "2", "--nodes", "1",
         "--steps", "80", "--law", "global", "--t-back", "dynamic", "--width-cells", "20",
         "--height-cells", "20", "--out", str(tmp_path), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True, preexec_fn=dies_with_us())
    try:
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.send_signal(2)  # the runner stops its nodes and robots on SIGINT
            proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads(out)
    assert summary["exchanges_ok"] >= 1 and summary["coverage"] > 0


@pytest.mark.parametrize("unit", ["robot-agent@.service", "node-server@.service"])
def test_both_units_deny_writable_executable_memory(unit):
    lines = (ROOT / "deploy" / "systemd" / unit).read_text().splitlines()
    service = lines[lines.index("[Service]"):]
    assert "MemoryDenyWriteExecute=yes" in service
    assert not [ln for ln in lines if "NUMBA" in ln]  # no compile cache any more


# A router and a client from runtime.settings.zenoh_config in one process; a 100 kB put (over
# Zenoh's 3 kB shared-memory threshold) from the client to the router's subscriber; then the
# Zenoh pools mapped into the process. CONTROL re-enables shared memory on top.
SHM_PROBE = textwrap.dedent("""
    import json, sys, threading, zenoh
    from runtime.settings import zenoh_config
    from sim.mission_procs import endpoint, free_port
    ep, got = endpoint(free_port()), threading.Event()
    def conf(mode, listen, connect):
        c = zenoh_config(mode, listen, connect)
        if sys.argv[1] == "control":
            c.insert_json5("transport/shared_memory/enabled", "true")
        return c
    with zenoh.open(conf("router", [ep], [])) as router, \\
            zenoh.open(conf("client", [], [ep])) as client:
        sub = router.declare_subscriber("t/big", lambda s: got.set())
        for _ in range(100):
            client.put("t/big", b"x" * 100_000)
            if got.wait(0.1):
                break
        pools = {ln.split()[-1] for ln in open("/proc/self/maps") if "/dev/shm/" in ln}
    print(json.dumps({"delivered": got.is_set(), "pools": sorted(pools)}))
""")


@pytest.mark.parametrize("which", ["ours", "control"])
def test_field_sessions_map_no_zenoh_shared_memory(which):
    """Every process's pool (16 MiB), the peers' pools it maps and a watchdog channel per
    pool cost about 40 MB per process on one machine, for nothing in the field."""
    out = subprocess.run([sys.executable, "-c", SHM_PROBE, which], capture_output=True,
                         text=True, timeout=60, check=True, cwd=ROOT).stdout
    probe = json.loads(out)
    assert probe["delivered"]
    if which == "ours":
        assert probe["pools"] == []
    else:  # the probe sees pools when shared memory is on
        assert probe["pools"] and all(p.endswith(".zenoh") for p in probe["pools"])


def test_a_field_process_records_foxglove_messages_without_the_sdk(tmp_path):
    """A robot's fixes in a georeferenced mission are recorded with foxglove.LocationFix
    beside them; the schema is derived by a child process, so neither foxglove-sdk nor
    protobuf (about 12 MB resident) is mapped by the recording process."""
    code = textwrap.dedent(f"""
        import json, sys
        from helpers_review import one_of_each
        from protocol.records import topic
        from runtime.recording import Recorder
        with Recorder({str(tmp_path / "r1.mcap")!r}) as rec:
            for kind, msg in one_of_each():
                rec.record(topic("robot", "r1", kind), msg)
        print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True, cwd=ROOT / "tests").stdout
    loaded = set(json.loads(out))
    assert "runtime" in loaded and not loaded & {"foxglove", "google"}
    from mcap.reader import make_reader

    with open(tmp_path / "r1.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert schemas["foxglove.LocationFix"]["title"] == "foxglove.LocationFix"
    assert schemas["foxglove.Grid"]["properties"]["cell_size"]["title"] == "foxglove.Vector2"


def test_importing_the_field_packages_leaves_ssl_to_the_importer():
    """Only a field process's main() takes ``ssl`` away: a process that imports the packages
    (a test, the mission runner) and then Dask or the station's WebSocket keeps it; and the
    packages import nothing that would load it before main() can."""
    code = ("import sys, robot_agent.__main__, node_server.__main__; "
            "assert 'ssl' not in sys.modules and 'pyproj' not in sys.modules, 'loaded early'; "
            "import ssl; print(ssl.OPENSSL_VERSION)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert out.returncode == 0 and "OpenSSL" in out.stdout, out.stderr
