"""A fleet file (mission id, robots, nodes with their endpoints) and the credentials generated
from it: a fleet CA, a certificate and key per process (common name = its id) or passwords,
one Zenoh base config per process, and the fleet's access-control list.

Example fleet file::

    mission = "bay"
    robots = ["r1", "r2"]
    runners = ["runner"]              # optional: the mission runner (stepped clock, watches all)
    operators = ["shore"]             # optional: the shore station (telemetry, status; read-only)
    node_interfaces = ["eth1"]        # optional: node powers only on links arriving there
    [[nodes]]
    id = "n1"
    listen = ["tls/10.42.0.11:7447"]
    [[nodes]]
    id = "n2"
    listen = ["tls/10.42.0.12:7447"]
    connect = ["tls/10.42.0.11:7447"]   # cable or radio link to n1

The certificates come from the ``openssl`` command (the ``cryptography`` package is not a
dependency). Output layout, each ``<id>/`` directory being what goes to that machine's
``/etc/pheronet/``::

    DIR/fleet.json                 what was generated from what (makes ``init`` idempotent)
    DIR/acl.json5                  the access-control list (embedded in every node config)
    DIR/ca/ca.pem, ca/ca.key       the fleet CA; keep ca.key offline, it is never deployed
    DIR/<id>/zenoh-<id>.json5      base Zenoh config of the process (a secret: 0600)
    DIR/<id>/<id>.pem, <id>.key    its certificate and key (mtls; nodes in both modes)
    DIR/<id>/zenoh-<id>.users      node routers in password mode: the user dictionary (the
                                   clients' logins and those of the nodes linking to it)

In password mode a node's ``tcp/`` endpoints of the fleet file are where clients log in: the
generated settings serve them as TLS with the node's certificate (``tls/...#enable_mtls=false``)
and the clients connect with ``tls/``, verifying it against the fleet CA.
    DIR/<id>/settings-<id>.toml    the lines to put in the process's settings file
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from protocol.config import ConfigError, describe_validation_error, load_document
from runtime.security import (
    AuthMode,
    Kind,
    common_name,
    dumps_json5,
    endpoint_address,
    fleet_acl,
    merge,
    robot_connector,
    robot_listener,
    tls_client_fragment,
    tls_fragment,
    usrpwd_fragment,
)

Identifier = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
FORMAT = 1
RENEW_BEFORE_S = 30 * 86400
"""A reused certificate that expires sooner than this is reissued."""


class FleetError(ConfigError):
    """A fleet file or credentials directory that cannot be used; one line, naming the file."""


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FleetNode(_Frozen):
    """A node server: the endpoints its router listens on and the other nodes it links to."""

    id: Identifier
    listen: list[str] = Field(min_length=1)
    connect: list[str] = []
    hosts: list[str] = []
    """Extra DNS names or addresses others reach this node by (put in its certificate)."""

    def cert_names(self) -> list[str]:
        """Names the node's certificate carries: its listen addresses (not 0.0.0.0) and ``hosts``."""
        names: list[str] = []
        for e in self.listen:
            a = endpoint_address(e)
            if a and a[1] not in ("0.0.0.0", "::", "") and a[1] not in names:
                names.append(a[1])
        return names + [h for h in self.hosts if h not in names]


class FleetFile(_Frozen):
    """Who is in a deployed fleet; ``swarm-fleet init`` turns it into credentials and an ACL."""

    mission: Identifier
    robots: list[Identifier] = Field(min_length=1)
    nodes: list[FleetNode] = Field(min_length=1)
    runners: list[Identifier] = []
    """Clients that watch the whole mission and put the stepped clock (the mission runner)."""
    operators: list[Identifier] = []
    """Read-only clients (the shore station): robot and node telemetry, liveliness, node status;
    they may not query an exchange or put anything."""
    node_interfaces: list[Annotated[str, Field(pattern=r"^[A-Za-z0-9_.:-]{1,15}$")]] = []
    """Network interfaces the links between nodes arrive on (the buoys' cable, e.g. ``eth1``);
    when given, a node's certificate gives node powers only there (the ACL's subject
    interfaces). Empty: on any interface."""
    cert_days: int = Field(default=825, ge=1, le=3650)
    ca_days: int = Field(default=3650, ge=1, le=36500)

    @model_validator(mode="after")
    def _consistent(self) -> FleetFile:
        seen: set[str] = set()
        for ident in [*self.robots, *(n.id for n in self.nodes), *self.runners, *self.operators]:
            if ident in seen:
                raise ValueError(f"id {ident!r} appears twice: robot, node, runner and operator "
                                 f"ids must all differ (each is a certificate common name)")
            seen.add(ident)
        for n in self.nodes:
            for e in [*n.listen, *n.connect]:
                a = endpoint_address(e)
                if a is None or a[0] not in ("tls", "tcp"):
                    raise ValueError(f"node {n.id}: endpoint {e!r} is not tls/<host>:<port> "
                                     f"or tcp/<host>:<port>")
            if not n.cert_names():
                raise ValueError(f"node {n.id} listens on no specific address: list the "
                                 f"names or addresses others reach it by in hosts")
        for n in self.nodes:
            for e in n.connect:
                proto, host, port = endpoint_address(e)  # type: ignore[misc]
                if not any(m.id != n.id and host in m.cert_names() and any(
                        (a := endpoint_address(x)) and a[0] == proto and a[2] == port for x in m.listen)
                        for m in self.nodes):
                    raise ValueError(f"node {n.id} connects to {e}, where no other node of the "
                                     f"fleet listens (add the host to that node's hosts)")
        return self

    def members(self) -> list[tuple[Kind, str]]:
        return ([("robot", r) for r in self.robots] + [("node", n.id) for n in self.nodes]
                + [("runner", u) for u in self.runners] + [("operator", o) for o in self.operators])

    def acl(self, auth: AuthMode, generations: dict[str, int] | None = None) -> dict[str, Any]:
        """The fleet's access-control list (``runtime.security.fleet_acl``); ``generations``:
        how often each id was rotated (``swarm-fleet rotate``)."""
        return fleet_acl(self.mission, self.robots, [n.id for n in self.nodes], self.operators,
                         auth, runners=self.runners, generations=generations,
                         node_interfaces=self.node_interfaces)

    def linked_from(self, node_id: str) -> list[str]:
        """The nodes that connect to node ``node_id`` (and so log in at its router)."""
        me = next(n for n in self.nodes if n.id == node_id)
        ports = {(a[0], a[2]) for e in me.listen if (a := endpoint_address(e))}
        out = []
        for m in self.nodes:
            for e in m.connect:
                a = endpoint_address(e)
                if m.id != node_id and a and a[1] in me.cert_names() and (a[0], a[2]) in ports:
                    out.append(m.id)
                    break
        return out

    def check_auth(self, auth: AuthMode) -> None:
        """Endpoints must fit the mode: all tls/ for mtls; for password, the nodes' tcp/
        endpoints are where robots log in (served as TLS with the node's certificate, see
        runtime.security.robot_listener) and nodes link over tls/ (mutual TLS)."""
        for n in self.nodes:
            protos = {endpoint_address(e)[0] for e in n.listen}  # type: ignore[index]
            if auth == "mtls" and protos != {"tls"}:
                raise FleetError(f"node {n.id} listens on {', '.join(n.listen)}: --auth mtls needs "
                                 f"tls/ endpoints only (a tcp/ listener would take anyone)")
            if auth == "password" and "tcp" not in protos:
                raise FleetError(f"node {n.id} listens on {', '.join(n.listen)}: --auth password "
                                 f"needs a tcp/ endpoint for the robots' logins (served as TLS "
                                 f"with the node's certificate)")
            for e in n.connect:
                if not e.startswith("tls/"):
                    raise FleetError(f"node {n.id} connects to {e}: links between nodes use "
                                     f"mutual TLS in both modes, give a tls/ endpoint")


def load_fleet(path: Path) -> FleetFile:
    """Read and validate a fleet file (TOML or JSON); :class:`FleetError` in one line."""
    try:
        doc = load_document(path)
        return FleetFile.model_validate(doc)
    except ValidationError as exc:
        err = exc.errors()[0]
        if not err["loc"]:  # a check across fields: its message names them
            raise FleetError(f"{path}: {err['msg'].removeprefix('Value error, ')}") from None
        raise FleetError(f"{path}: {describe_validation_error(exc)}") from None
    except FleetError:
        raise
    except ConfigError as exc:
        raise FleetError(str(exc)) from None


# ---------------------------------------------------------------- openssl

_OPENSSL_ENV = {**os.environ, "SSL_CERT_FILE": os.devnull, "SSL_CERT_DIR": os.devnull}
"""Keep the system's trusted CAs out: only the fleet CA counts (and loading them is slow)."""


def _openssl(*args: str, stdin: bytes | None = None) -> bytes:
    exe = shutil.which("openssl")
    if exe is None:
        raise FleetError("the openssl command is not on PATH: install it (Debian: apt install "
                         "openssl) to generate the fleet's certificates")
    try:
        done = subprocess.run([exe, *args], input=stdin, capture_output=True, timeout=60, check=False,
                              env=_OPENSSL_ENV)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise FleetError(f"openssl {args[0]} could not run: {exc}") from None
    if done.returncode != 0:
        last = (done.stderr.decode(errors="replace").strip().splitlines() or ["no message"])[-1]
        raise FleetError(f"openssl {args[0]} failed (exit {done.returncode}): {last}")
    return done.stdout


def _write(path: Path, data: bytes | str, mode: int) -> None:
    """Write atomically with ``mode`` from the start (a key is never world-readable)."""
    raw = data.encode() if isinstance(data, str) else data
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.write(fd, raw)
        os.fchmod(fd, mode)
    finally:
        os.close(fd)
    os.replace(tmp, path)


_REQ_CONF = "[req]\ndistinguished_name = dn\nprompt = no\n[dn]\nCN = unused\n"


def new_key() -> bytes:
    """An EC P-256 private key, PKCS#8 PEM."""
    return _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256")


def make_ca(key_path: Path, cert_path: Path, mission: str, days: int) -> None:
    _write(key_path, new_key(), 0o600)
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "req.cnf"
        conf.write_text(_REQ_CONF + "[ext]\nbasicConstraints = critical, CA:TRUE, pathlen:0\n"
                        "keyUsage = critical, keyCertSign, cRLSign\nsubjectKeyIdentifier = hash\n")
        pem = _openssl("req", "-x509", "-new", "-config", str(conf), "-extensions", "ext",
                       "-key", str(key_path), "-sha256", "-days", str(days),
                       "-set_serial", str(secrets.randbits(120)),
                       "-subj", f"/O=pheronet/OU={mission}/CN=pheronet {mission} fleet CA")
    _write(cert_path, pem, 0o644)


def issue(ca_key: Path, ca_cert: Path, key_path: Path, cert_path: Path, *, mission: str, ident: str,
          names: Sequence[str], server: bool, days: int, cn: str | None = None) -> None:
    """A certificate of the fleet CA for ``ident`` (common name ``cn``, default the id), with
    ``ident`` and ``names`` as subject alternative names; ``server`` certificates (node
    routers) also serve TLS."""
    if not key_path.exists():
        _write(key_path, new_key(), 0o600)
    sans = [f"IP:{n}" if _is_ip(n) else f"DNS:{n}" for n in [ident, *names]]
    usage = "serverAuth, clientAuth" if server else "clientAuth"
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "req.cnf"
        conf.write_text(_REQ_CONF)
        ext = Path(tmp) / "ext.cnf"
        ext.write_text("basicConstraints = critical, CA:FALSE\nkeyUsage = critical, digitalSignature\n"
                       f"extendedKeyUsage = {usage}\nsubjectAltName = {', '.join(sans)}\n"
                       "subjectKeyIdentifier = hash\nauthorityKeyIdentifier = keyid\n")
        csr = _openssl("req", "-new", "-config", str(conf), "-key", str(key_path),
                       "-subj", f"/O=pheronet/OU={mission}/CN={cn or ident}")
        pem = _openssl("x509", "-req", "-CA", str(ca_cert), "-CAkey", str(ca_key), "-sha256",
                       "-days", str(days), "-set_serial", str(secrets.randbits(120)),
                       "-extfile", str(ext), stdin=csr)
    _write(cert_path, pem, 0o644)


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def cert_problem(ca_cert: Path, key_path: Path, cert_path: Path, cn: str) -> str | None:
    """Why an existing certificate cannot be reused (None if it can): missing, another CA,
    another common name than ``cn``, not its key's, expiring within 30 days."""
    if not (key_path.exists() and cert_path.exists()):
        return "missing"
    try:
        _openssl("verify", "-CAfile", str(ca_cert), str(cert_path))
    except FleetError:
        return "not signed by this fleet's CA"
    subject = _openssl("x509", "-in", str(cert_path), "-noout", "-subject", "-nameopt", "RFC2253")
    if f"CN={cn}," not in subject.decode() + ",":
        return "issued for another id or before a rotation"
    pub_cert = _openssl("x509", "-in", str(cert_path), "-noout", "-pubkey")
    pub_key = _openssl("pkey", "-in", str(key_path), "-pubout")
    if pub_cert.strip() != pub_key.strip():
        return "does not match its key"
    try:
        _openssl("x509", "-in", str(cert_path), "-noout", "-checkend", str(RENEW_BEFORE_S))
    except FleetError:
        return "expires within 30 days"
    return None


# ---------------------------------------------------------------- init

@dataclass
class InitReport:
    out: Path
    auth: AuthMode
    created: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    stale: list[str] = field(default_factory=list)
    rotated: str | None = None
    nodes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        parts = [f"{len(self.created)} created", f"{len(self.reused)} reused"]
        if self.stale:
            parts.append(f"no longer in the fleet (the ACL now refuses them): {', '.join(self.stale)}")
        return f"{self.out}: {self.auth} credentials, " + "; ".join(parts)

    def rotation_steps(self) -> str:
        """What to install where after ``rotate``: the old credential works until then."""
        files = ", ".join(f"{self.out}/{n}/zenoh-{n}.json5"
                          + (f" and zenoh-{n}.users" if self.auth == "password" else "")
                          for n in self.nodes)
        return (f"{self.rotated}: re-issued; install {self.out}/{self.rotated}/* on "
                f"{self.rotated}, and on every node (the old credential is refused where the "
                f"new file is installed, accepted where it is not yet): {files}")


def init_fleet(fleet: FleetFile, out: Path, *, auth: AuthMode = "mtls", force: bool = False,
               install_dir: Path | None = None, rotate: str | None = None) -> InitReport:
    """Write the fleet's CA, per-process credentials and Zenoh base configs, and the ACL.

    Idempotent: a second run with the same fleet reuses the CA, keys, certificates and
    passwords and rewrites identical files; added members get new credentials. Refuses a
    directory holding something else, or another mission or auth mode, unless ``force``
    (which starts over with a new CA). ``install_dir``: where the per-process files will sit on
    the target (default: ``DIR/<id>``), for the one path a config holds (the user dictionary).

    ``rotate``: re-issue that identity (a lifted buoy, a lost laptop): a new key and a
    certificate of the next common name (``runtime.security.common_name``) or a new password,
    and an ACL and user dictionaries that admit only those, in every node's config.
    """
    fleet.check_auth(auth)
    out = out.resolve()
    manifest_path = out / "fleet.json"
    old: dict[str, Any] = {}
    if manifest_path.exists() and not force:
        try:
            old = json.loads(manifest_path.read_text())
        except (OSError, ValueError):
            raise FleetError(f"{manifest_path}: unreadable; use --force to start over") from None
        if old.get("mission") != fleet.mission or old.get("auth") != auth:
            raise FleetError(f"{out} holds {old.get('auth')} credentials of mission "
                             f"{old.get('mission')!r}, not {auth} of {fleet.mission!r}: use "
                             f"another directory, or --force to replace them (with a new CA)")
    elif out.exists() and any(out.iterdir()) and not force:
        raise FleetError(f"{out} is not empty and holds no fleet.json: refusing to write "
                         f"credentials into it (use an empty directory, or --force)")
    generations: dict[str, int] = dict(old.get("generations", {})) if old else {}
    if rotate is not None:
        if rotate not in {i for _, i in fleet.members()}:
            raise FleetError(f"rotate {rotate}: not a member of the fleet file (its ids: "
                             f"{', '.join(i for _, i in fleet.members())})")
        if not old:
            raise FleetError(f"rotate {rotate}: {out} holds no credentials yet: run init first")
        generations[rotate] = generations.get(rotate, 0) + 1
    report = InitReport(out, auth, rotated=rotate, nodes=[n.id for n in fleet.nodes])
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    (out / "ca").mkdir(exist_ok=True)
    os.chmod(out / "ca", 0o700)

    ca_key, ca_cert = out / "ca" / "ca.key", out / "ca" / "ca.pem"
    if force or not (ca_key.exists() and ca_cert.exists()) or not old:
        make_ca(ca_key, ca_cert, fleet.mission, fleet.ca_days)
        report.created.append("ca")
    else:
        report.reused.append("ca")
    ca_pem = ca_cert.read_bytes()

    secrets_path = out / "ca" / "passwords.json"
    passwords: dict[str, str] = {}
    if auth == "password" and secrets_path.exists() and old:
        passwords = json.loads(secrets_path.read_text())
    if rotate is not None:
        passwords.pop(rotate, None)
        (out / rotate / f"{rotate}.key").unlink(missing_ok=True)

    old_names = old.get("cert_names", {}) if old else {}
    cert_names: dict[str, list[str]] = {}
    nodes = {n.id: n for n in fleet.nodes}
    for kind, ident in fleet.members():
        d = out / ident
        d.mkdir(exist_ok=True)
        os.chmod(d, 0o700)
        names = nodes[ident].cert_names() if kind == "node" else []
        cert_names[ident] = names
        if auth == "mtls" or kind == "node":
            key, cert = d / f"{ident}.key", d / f"{ident}.pem"
            cn = common_name(ident, generations.get(ident, 0))
            problem = None if force else cert_problem(ca_cert, key, cert, cn)
            if problem is None and not force and old_names.get(ident) != names:
                problem = "its names changed"
            if force or problem:
                if force and key.exists():
                    key.unlink()
                issue(ca_key, ca_cert, key, cert, mission=fleet.mission, ident=ident, names=names,
                      server=(kind == "node"), days=fleet.cert_days, cn=cn)
                report.created.append(ident)
            else:
                report.reused.append(ident)
        if auth == "password" and kind != "node":
            if ident not in passwords:
                passwords[ident] = secrets.token_urlsafe(24)
                report.created.append(ident)
            else:
                report.reused.append(ident)
    if auth == "password":
        for kind, ident in fleet.members():
            if kind == "node" and ident not in passwords:
                passwords[ident] = secrets.token_urlsafe(24)
        members = {i for _, i in fleet.members()}
        passwords = {k: v for k, v in passwords.items() if k in members}
        _write(secrets_path, json.dumps(passwords, indent=2, sort_keys=True) + "\n", 0o600)

    generations = {i: g for i, g in generations.items() if i in {m for _, m in fleet.members()}}
    acl = fleet.acl(auth, generations)
    _write(out / "acl.json5", dumps_json5(acl, f"access_control of mission {fleet.mission} "
                                          f"({auth}); generated by swarm-fleet init"), 0o644)
    clients = [i for k, i in fleet.members() if k != "node"]

    for kind, ident in fleet.members():
        d = out / ident
        where = d if install_dir is None else install_dir
        frags: list[dict[str, Any]] = []
        if auth == "mtls" or kind == "node":
            frags.append(tls_fragment(ca_pem, (d / f"{ident}.pem").read_bytes(),
                                      (d / f"{ident}.key").read_bytes(), listens=(kind == "node")))
        else:  # a password client verifies the node's certificate
            frags.append(tls_client_fragment(ca_pem))
        if auth == "password":
            dictionary = where / f"zenoh-{ident}.users" if kind == "node" else None
            frags.append(usrpwd_fragment(ident, passwords[ident], dictionary))
            # Who logs in here: every client, and the nodes linking to it (Zenoh makes a
            # router with a dictionary ask every link for a login; a node's login is the
            # subject of no ACL policy: its certificate is what makes it a node).
            if kind == "node":
                users = [*clients, *fleet.linked_from(ident)]
                _write(d / f"zenoh-{ident}.users",
                       "".join(f"{i}:{passwords[i]}\n" for i in users), 0o600)
        if kind == "node":
            frags.append({"access_control": acl})
        header = (f"Zenoh base config of {kind} {ident}, mission {fleet.mission} ({auth}).\n"
                  f"Generated by swarm-fleet init; a secret: install it 0640 root:pheronet.\n"
                  f"pheronet sets mode, scouting and endpoints on top (runtime/settings.py).")
        _write(d / f"zenoh-{ident}.json5", dumps_json5(merge(*frags), header), 0o600)
        _write(d / f"settings-{ident}.toml", settings_snippet(fleet, kind, ident, auth, where), 0o644)

    report.stale = sorted(p.name for p in out.iterdir() if p.is_dir() and p.name != "ca"
                          and p.name not in {i for _, i in fleet.members()})
    manifest = {"format": FORMAT, "mission": fleet.mission, "auth": auth,
                "fleet": fleet.model_dump(mode="json"), "cert_names": cert_names,
                "generations": generations}
    _write(manifest_path, json.dumps(manifest, indent=2) + "\n", 0o644)
    return report


def credentials_auth(out: Path) -> AuthMode:
    """The auth mode a credentials directory was generated with (its ``fleet.json``)."""
    try:
        auth = json.loads((out / "fleet.json").read_text()).get("auth")
    except (OSError, ValueError):
        raise FleetError(f"{out}: holds no readable fleet.json: not a directory of swarm-fleet "
                         f"init") from None
    if auth not in ("mtls", "password"):
        raise FleetError(f"{out / 'fleet.json'}: auth {auth!r} is neither mtls nor password")
    return auth  # type: ignore[no-any-return]


def settings_snippet(fleet: FleetFile, kind: Kind, ident: str, auth: AuthMode, where: Path) -> str:
    """The lines of the process's settings TOML that select the secured config."""
    lines = [f"# secured Zenoh of {kind} {ident} (mission {fleet.mission}, {auth}); merge into "
             f"/etc/pheronet/{kind}-{ident}.toml", f'zenoh_config = "{where / f"zenoh-{ident}.json5"}"']
    if kind == "node":
        n = next(n for n in fleet.nodes if n.id == ident)
        listen = n.listen if auth == "mtls" else [
            robot_listener(e) if e.startswith("tcp/") else e for e in n.listen]
        lines.append(f"listen = {json.dumps(listen)}")
        lines.append(f"connect = {json.dumps(n.connect)}")
    else:
        proto = "tls" if auth == "mtls" else "tcp"
        eps = [e if auth == "mtls" else robot_connector(e)
               for n in fleet.nodes for e in n.listen if e.startswith(proto + "/")]
        lines.append(f"connect = {json.dumps(eps)}")
    return "\n".join(lines) + "\n"
