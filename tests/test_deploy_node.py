"""The real ``node-server`` process in secured mode: its settings select the base config that
``swarm-fleet init`` generated (one setting plus TLS endpoints), it serves through mutual TLS
and the ACL, refuses a client without a certificate, and stops cleanly on SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from helpers_procs import dies_with_us

from protocol.messages import StatusReply, StatusRequest, decode, encode
from runtime.fleet import FleetFile, FleetNode
from runtime.fleet_init import init_fleet
from runtime.security import LoginRefused, Permissions, checked_get, open_session_or_explain
from runtime.settings import zenoh_config

ROOT = Path(__file__).resolve().parents[1]
M = "tnode"
B = f"pheronet/{M}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def secured_node(tmp_path):
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    creds = tmp_path / "creds"
    init_fleet(FleetFile(mission=M, robots=["r1", "r2"], nodes=[FleetNode(id="n1", listen=[endpoint])],
                         runners=["runner"]), creds, auth="mtls")
    (tmp_path / "mission.toml").write_text(
        f'mission = "{M}"\naoi = [[0, 0], [100, 0], [100, 100], [0, 100]]\ncell_m = 10\n'
        'nodes = [{ id = "n1", x_m = 50, y_m = 50 }]\n')
    (tmp_path / "node-n1.toml").write_text(
        'node_id = "n1"\nmission_file = "mission.toml"\nfleet = ["r1", "r2"]\n'
        f"listen = {json.dumps([endpoint])}\nconnect = []\n"
        f'zenoh_config = "{creds / "n1" / "zenoh-n1.json5"}"\nstate_dir = "state"\n')
    log = open(tmp_path / "node.log", "wb")  # noqa: SIM115 - closed in finally
    proc = subprocess.Popen([sys.executable, "-m", "node_server", "--config", str(tmp_path / "node-n1.toml"),
                             "-v"], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            start_new_session=True, preexec_fn=dies_with_us())
    try:
        yield endpoint, creds, proc, tmp_path / "node.log"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()


def test_node_server_serves_a_secured_fleet(secured_node):
    endpoint, creds, proc, log = secured_node
    # The operator waits for the node's router (its client retries until it answers) and for
    # its liveliness token: the node serves.
    runner = open_session_or_explain(zenoh_config("client", [], [endpoint],
                                                  creds / "runner" / "zenoh-runner.json5"),
                                     "the mission runner", connect_timeout_s=60)
    alive = threading.Event()
    try:
        sub = runner.liveliness().declare_subscriber(
            f"{B}/node/n1/alive", lambda s: alive.set(), history=True)
        assert alive.wait(60), f"node n1 never declared itself alive: {log.read_text()[-500:]}"
        sub.undeclare()
        r1 = open_session_or_explain(zenoh_config("client", [], [endpoint], creds / "r1" / "zenoh-r1.json5"),
                                     "robot r1", connect_timeout_s=10)
        try:
            replies = checked_get(r1, f"{B}/node/n1/status", who="robot r1", timeout_s=10,
                                  payload=encode(StatusRequest(mission=M)),
                                  permissions=Permissions.of("robot", M, "r1"))
            status = decode(replies[0].ok.payload.to_bytes(), StatusReply)
            assert status.outcome == "ok" and status.node_id == "n1" and status.mission == M
        finally:
            r1.close()
        with pytest.raises(LoginRefused, match="refused the Zenoh session"):
            open_session_or_explain(zenoh_config("client", [], [endpoint]), "a stranger",
                                    connect_timeout_s=1)
    finally:
        runner.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0, log.read_text()[-500:]
