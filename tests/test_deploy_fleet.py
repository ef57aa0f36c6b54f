"""``swarm-fleet init``: a valid CA and per-process certificates (checked with openssl), keys
0600, Zenoh base configs that runtime.settings loads, idempotence, and one-line refusals."""

from __future__ import annotations

import contextlib
import io
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from runtime.fleet_cli import main
from runtime.settings import zenoh_config

ROOT = Path(__file__).resolve().parents[1]

FLEET = """
mission = "tfleet"
robots = ["r1", "r2"]
operators = ["ops"]
[[nodes]]
id = "n1"
listen = ["tls/127.0.0.1:17447"]
[[nodes]]
id = "n2"
listen = ["tls/127.0.0.1:17448"]
connect = ["tls/127.0.0.1:17447"]
hosts = ["buoy-n2.local"]
"""


def openssl(*args: str) -> str:
    return subprocess.run(["openssl", *args], capture_output=True, text=True, check=True,
                          env={**os.environ, "SSL_CERT_FILE": os.devnull, "SSL_CERT_DIR": os.devnull}).stdout


def cli(*args: str) -> subprocess.CompletedProcess:
    """``swarm-fleet args`` (runtime.fleet_cli:main) in this process, its output captured."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(args))
    return subprocess.CompletedProcess(args, rc, out.getvalue(), err.getvalue())


def test_the_command_line_itself_prints_one_line_and_exits_2(tmp_path):
    (tmp_path / "fleet.toml").write_text(FLEET + "colour = 'red'\n")
    done = subprocess.run([sys.executable, "-m", "runtime.fleet_cli", "init", str(tmp_path / "fleet.toml"),
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, cwd=ROOT,
                          timeout=120)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr == (f"swarm-fleet: {tmp_path / 'fleet.toml'}: nodes.1.colour='red': "
                           f"Extra inputs are not permitted\n")


def files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    (d / "fleet.toml").write_text(FLEET)
    done = cli("init", str(d / "fleet.toml"), "--out", str(d / "out"))
    assert done.returncode == 0, done.stderr
    return d


def test_init_writes_a_ca_and_a_certificate_per_process(generated):
    out = generated / "out"
    ca = out / "ca" / "ca.pem"
    ca_text = openssl("x509", "-in", str(ca), "-noout", "-text")
    assert "CA:TRUE" in ca_text and "Certificate Sign" in ca_text
    for ident, server in [("r1", False), ("r2", False), ("ops", False), ("n1", True), ("n2", True)]:
        cert = out / ident / f"{ident}.pem"
        assert openssl("verify", "-CAfile", str(ca), str(cert)).strip() == f"{cert}: OK"
        assert openssl("x509", "-in", str(cert), "-noout", "-subject", "-nameopt", "RFC2253"
                       ).startswith(f"subject=CN={ident},OU=tfleet,O=pheronet")
        text = openssl("x509", "-in", str(cert), "-noout", "-text")
        assert "CA:FALSE" in text and "TLS Web Client Authentication" in text
        assert ("TLS Web Server Authentication" in text) == server
        # The key is the certificate's, and only its owner can read it.
        key = out / ident / f"{ident}.key"
        assert openssl("pkey", "-in", str(key), "-pubout") == openssl("x509", "-in", str(cert),
                                                                       "-noout", "-pubkey")
        assert mode(key) == 0o600 and mode(out / ident / f"zenoh-{ident}.json5") == 0o600
        assert mode(out / ident) == 0o700
    n2 = openssl("x509", "-in", str(out / "n2" / "n2.pem"), "-noout", "-ext", "subjectAltName")
    assert "IP Address:127.0.0.1" in n2 and "DNS:buoy-n2.local" in n2
    assert mode(out / "ca" / "ca.key") == 0o600 and mode(out) == 0o700


def test_generated_configs_load_as_the_settings_base_file(generated):
    out = generated / "out"
    for ident, role in [("n1", "router"), ("n2", "router"), ("r1", "client"), ("ops", "client")]:
        conf = zenoh_config(role, [], [], out / ident / f"zenoh-{ident}.json5")
        assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
        assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
        acl = json.loads(conf.get_json("access_control"))
        assert acl["enabled"] is (role == "router")
    node = zenoh_config("router", [], [], out / "n1" / "zenoh-n1.json5")
    acl = json.loads(node.get_json("access_control"))
    assert acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == {"robot-r1", "robot-r2", "node-n1", "node-n2",
                                                  "operator-ops"}
    snippet = (out / "n2" / "settings-n2.toml").read_text()
    assert 'listen = ["tls/127.0.0.1:17448"]' in snippet and "zenoh-n2.json5" in snippet


def test_init_again_changes_nothing_and_adding_a_robot_keeps_the_ca(generated, tmp_path):
    out = tmp_path / "out"
    (tmp_path / "fleet.toml").write_text(FLEET)
    assert cli("init", str(tmp_path / "fleet.toml"), "--out", str(out)).returncode == 0
    before = files(out)
    again = cli("init", str(tmp_path / "fleet.toml"), "--out", str(out))
    assert again.returncode == 0 and "0 created" in again.stdout
    assert files(out) == before
    (tmp_path / "fleet.toml").write_text(FLEET.replace('["r1", "r2"]', '["r1", "r2", "r3"]'))
    grown = cli("init", str(tmp_path / "fleet.toml"), "--out", str(out))
    assert grown.returncode == 0 and "1 created" in grown.stdout, grown.stdout
    after = files(out)
    assert after["ca/ca.pem"] == before["ca/ca.pem"] and after["r1/r1.pem"] == before["r1/r1.pem"]
    assert "r3/r3.pem" in after and b"robot-r3" in after["acl.json5"]
    assert after["n1/zenoh-n1.json5"] != before["n1/zenoh-n1.json5"]  # the ACL in it grew


def test_init_refuses_to_overwrite_without_force(generated, tmp_path):
    out = generated / "out"
    other = tmp_path / "other.toml"
    other.write_text(FLEET.replace('"tfleet"', '"elsewhere"'))
    done = cli("init", str(other), "--out", str(out))
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "mission 'tfleet'" in done.stderr and "--force" in done.stderr
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    done = cli("init", str(generated / "fleet.toml"), "--out", str(foreign))
    assert done.returncode == 2 and "holds no fleet.json" in done.stderr
    forced = tmp_path / "forced"
    assert cli("init", str(generated / "fleet.toml"), "--out", str(forced)).returncode == 0
    ca = (forced / "ca" / "ca.pem").read_bytes()
    assert cli("init", str(other), "--out", str(forced), "--force").returncode == 0
    assert (forced / "ca" / "ca.pem").read_bytes() != ca


@pytest.mark.parametrize("text, expected", [
    (FLEET + "colour = 'red'\n", "colour="),
    (FLEET.replace('["r1", "r2"]', '["r1", "n1"]'), "appears twice"),
    (FLEET.replace('listen = ["tls/127.0.0.1:17448"]', 'listen = ["tcp/127.0.0.1:17448"]'),
     "node n2 listens on tcp/127.0.0.1:17448: --auth mtls needs tls/"),
    (FLEET.replace('connect = ["tls/127.0.0.1:17447"]', 'connect = ["tls/127.0.0.1:9"]'),
     ": node n2 connects to tls/127.0.0.1:9, where no other node of the fleet listens"),
    (FLEET.replace('"r1"', '"r 1"'), "robots.0="),
    (FLEET.replace("mission =", "mission"), "not valid toml"),
    (None, "cannot read"),
])
def test_bad_fleet_files_get_one_line(tmp_path, text, expected):
    path = tmp_path / "fleet.toml"
    if text is not None:
        path.write_text(text)
    done = cli("init", str(path), "--out", str(tmp_path / "out"))
    assert done.returncode == 2
    assert done.stderr.startswith("swarm-fleet: ") and done.stderr.count("\n") == 1, done.stderr
    assert expected in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "out").exists()


def test_missing_openssl_is_one_clear_line(generated, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", str(tmp_path))
    assert main(["init", str(generated / "fleet.toml"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "openssl command is not on PATH" in err


def test_password_mode_writes_users_and_tls_only_between_nodes(tmp_path):
    text = FLEET.replace('listen = ["tls/127.0.0.1:17447"]',
                         'listen = ["tcp/127.0.0.1:17447", "tls/127.0.0.1:17449"]')
    text = text.replace('listen = ["tls/127.0.0.1:17448"]', 'listen = ["tcp/127.0.0.1:17448"]')
    text = text.replace('connect = ["tls/127.0.0.1:17447"]', 'connect = ["tls/127.0.0.1:17449"]')
    (tmp_path / "fleet.toml").write_text(text)
    out = tmp_path / "out"
    done = cli("init", str(tmp_path / "fleet.toml"), "--out", str(out), "--auth", "password",
               "--install-dir", "/etc/pheronet")
    assert done.returncode == 0, done.stderr
    users = (out / "n1" / "zenoh-n1.users").read_text().splitlines()
    assert sorted(u.split(":")[0] for u in users) == ["n2", "ops", "r1", "r2"]  # n2 links to n1
    users2 = (out / "n2" / "zenoh-n2.users").read_text().splitlines()
    assert sorted(u.split(":")[0] for u in users2) == ["ops", "r1", "r2"]
    assert mode(out / "n1" / "zenoh-n1.users") == 0o600
    assert not (out / "r1" / "r1.pem").exists() and (out / "n1" / "n1.pem").exists()
    doc = zenoh_config("client", [], [], out / "r1" / "zenoh-r1.json5")
    assert json.loads(doc.get_json("transport/auth/usrpwd/user")) == "r1"
    assert json.loads(doc.get_json("transport/link/protocols")) == ["tls"]  # password over TLS
    assert json.loads(doc.get_json("transport/link/tls/verify_name_on_connect")) is True
    snippet = (out / "r1" / "settings-r1.toml").read_text()
    assert '"tls/127.0.0.1:17447"' in snippet and "tcp/" not in snippet
    assert "tls/127.0.0.1:17447#enable_mtls=false" in (out / "n1" / "settings-n1.toml").read_text()
    node = json.loads("\n".join(line for line in (out / "n1" / "zenoh-n1.json5").read_text().splitlines()
                                if not line.startswith("//")))
    assert node["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/etc/pheronet/zenoh-n1.users"
    subjects = {s["id"]: s for s in node["access_control"]["subjects"]}
    assert subjects["robot-r1"] == {"id": "robot-r1", "usernames": ["r1"]}
    assert subjects["node-n2"] == {"id": "node-n2", "cert_common_names": ["n2"]}


def test_acl_subcommand_and_the_example_fleet(tmp_path):
    done = cli("acl", str(ROOT / "deploy" / "examples" / "fleet.toml"))
    assert done.returncode == 0, done.stderr
    acl = json.loads(done.stdout)
    assert acl["default_permission"] == "deny" and len(acl["policies"]) == 7
    done = cli("init", str(ROOT / "deploy" / "examples" / "fleet.toml"), "--out", str(tmp_path / "ex"),
               "--install-dir", "/etc/pheronet")
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "ex" / "n3" / "settings-n3.toml").read_text().count("zenoh-n3.json5") == 1


def _router_and_probe(out: Path, port_ep: list[str], node: str, client_ep: str):
    """A router with ``node``'s generated config answering its exchange keys, and a function
    telling whether a client with a given base config gets an exchange answered there."""
    import zenoh  # noqa: PLC0415 - only these tests open sessions

    from runtime.security import LoginRefused, open_session_or_explain  # noqa: PLC0415

    router = open_session_or_explain(zenoh_config("router", port_ep, [], out / node / f"zenoh-{node}.json5"),
                                     f"node {node}")
    router.declare_queryable(f"pheronet/tfleet/node/{node}/exchange/*",
                             lambda q: (q.reply(q.key_expr, b"ok"), q.drop()))

    def answered(base: Path, robot: str = "r1") -> bool:
        try:
            s = open_session_or_explain(zenoh_config("client", [], [client_ep], base), "probe",
                                        connect_timeout_s=2)
        except LoginRefused:
            return False
        try:
            return bool(list(s.get(f"pheronet/tfleet/node/{node}/exchange/{robot}", timeout=2)))
        finally:
            s.close()
    return router, answered, zenoh


@pytest.mark.parametrize("auth", ["mtls", "password"])
def test_rotate_reissues_one_identity_and_every_node_refuses_the_old(tmp_path, auth):
    from sim.mission_procs import free_port  # noqa: PLC0415

    p1, p2, link = free_port(), free_port(), free_port()
    if auth == "mtls":
        n1, n2 = f'["tls/127.0.0.1:{p1}"]', f'["tls/127.0.0.1:{p2}"]'
        connect = f"tls/127.0.0.1:{p1}"
    else:
        n1 = f'["tcp/127.0.0.1:{p1}", "tls/127.0.0.1:{link}"]'
        n2, connect = f'["tcp/127.0.0.1:{p2}"]', f"tls/127.0.0.1:{link}"
    text = (FLEET.replace('listen = ["tls/127.0.0.1:17447"]', f"listen = {n1}")
            .replace('listen = ["tls/127.0.0.1:17448"]', f"listen = {n2}")
            .replace('connect = ["tls/127.0.0.1:17447"]', f'connect = ["{connect}"]'))
    (tmp_path / "fleet.toml").write_text(text)
    out = tmp_path / "out"
    assert cli("init", str(tmp_path / "fleet.toml"), "--out", str(out), "--auth", auth).returncode == 0
    old = tmp_path / "old-r1"
    old.mkdir()
    (old / "zenoh-r1.json5").write_bytes((out / "r1" / "zenoh-r1.json5").read_bytes())
    before = files(out)

    done = cli("rotate", str(tmp_path / "fleet.toml"), "--out", str(out), "r1")
    assert done.returncode == 0, done.stderr
    assert "r1: re-issued" in done.stdout and "zenoh-n1.json5" in done.stdout
    assert "zenoh-n2.json5" in done.stdout
    after = files(out)
    changed = {k for k in after if after[k] != before.get(k)}
    # r1's credential and what every node checks it by (mtls: the ACL in its config;
    # password: its user dictionary) change; no other identity's key, certificate or config.
    node_file = "json5" if auth == "mtls" else "users"
    assert {"r1/zenoh-r1.json5", f"n1/zenoh-n1.{node_file}", f"n2/zenoh-n2.{node_file}"} <= changed
    assert not {k for k in changed if k.startswith(("r2/", "ops/", "ca/ca."))}
    if auth == "mtls":
        assert openssl("x509", "-in", str(out / "r1" / "r1.pem"), "-noout", "-subject", "-nameopt",
                       "RFC2253").startswith("subject=CN=r1.1,")
        assert after["r1/r1.key"] != before["r1/r1.key"]
    else:
        assert after["n1/zenoh-n1.users"] != before["n1/zenoh-n1.users"]
    assert json.loads(after["fleet.json"])["generations"] == {"r1": 1}

    # At both nodes, with their new configs: the new r1 is answered, the old one refused.
    client_ep = {"mtls": "tls/127.0.0.1:{}", "password": "tls/127.0.0.1:{}"}[auth]
    listen = {"n1": [f"tls/127.0.0.1:{p1}"] if auth == "mtls" else
              [f"tls/127.0.0.1:{p1}#enable_mtls=false", f"tls/127.0.0.1:{link}"],
              "n2": [f"tls/127.0.0.1:{p2}"] if auth == "mtls" else
              [f"tls/127.0.0.1:{p2}#enable_mtls=false"]}
    for node, port in (("n1", p1), ("n2", p2)):
        router, answered, _ = _router_and_probe(out, listen[node], node, client_ep.format(port))
        try:
            assert answered(out / "r1" / "zenoh-r1.json5")
            assert not answered(old / "zenoh-r1.json5")
            assert answered(out / "r2" / "zenoh-r2.json5", "r2")  # the others keep working
        finally:
            router.close()
    again = cli("init", str(tmp_path / "fleet.toml"), "--out", str(out), "--auth", auth)
    assert again.returncode == 0 and files(out) == after  # init keeps the rotation


def test_rotate_refuses_what_it_cannot_do_in_one_line(generated, tmp_path):
    done = cli("rotate", str(generated / "fleet.toml"), "--out", str(generated / "out"), "r9")
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "rotate r9: not a member of the fleet file" in done.stderr
    done = cli("rotate", str(generated / "fleet.toml"), "--out", str(tmp_path / "none"), "r1")
    assert done.returncode == 2 and "holds no readable fleet.json" in done.stderr
