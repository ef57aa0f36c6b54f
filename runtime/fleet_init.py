"""The credentials generated from a fleet file (``runtime.fleet``): a fleet CA, a certificate
and key per process (common name = its id) or passwords, one Zenoh base config per process,
and the fleet's access-control list. Output layout, each ``<id>/`` directory being what goes
to that machine's ``/etc/pheronet/``::

    DIR/fleet.json                 what was generated from what (makes ``init`` idempotent)
    DIR/acl.json5                  the access-control list (embedded in every node config)
    DIR/ca/ca.pem, ca/ca.key       the fleet CA; keep ca.key offline, it is never deployed
    DIR/<id>/zenoh-<id>.json5      base Zenoh config of the process (a secret: 0600)
    DIR/<id>/<id>.pem, <id>.key    its certificate and key (mtls; nodes in both modes)
    DIR/<id>/zenoh-<id>.users      node routers in password mode: the user dictionary (the
                                   clients' logins and those of the nodes linking to it)
    DIR/<id>/settings-<id>.toml    the lines to put in the process's settings file

In password mode a node's ``tcp/`` endpoints of the fleet file are where clients log in: the
generated settings serve them as TLS with the node's certificate (``tls/...#enable_mtls=false``)
and the clients connect with ``tls/``, verifying it against the fleet CA.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.fleet import FleetError, FleetFile
from runtime.fleet_certs import cert_problem, issue, make_ca, write_file
from runtime.security import (
    AuthMode,
    Kind,
    common_name,
    dumps_json5,
    merge,
    robot_connector,
    robot_listener,
    tls_client_fragment,
    tls_fragment,
    usrpwd_fragment,
)

FORMAT = 1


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
        write_file(secrets_path, json.dumps(passwords, indent=2, sort_keys=True) + "\n", 0o600)

    generations = {i: g for i, g in generations.items() if i in {m for _, m in fleet.members()}}
    acl = fleet.acl(auth, generations)
    write_file(out / "acl.json5", dumps_json5(acl, f"access_control of mission {fleet.mission} "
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
                write_file(d / f"zenoh-{ident}.users",
                           "".join(f"{i}:{passwords[i]}\n" for i in users), 0o600)
        if kind == "node":
            frags.append({"access_control": acl})
        header = (f"Zenoh base config of {kind} {ident}, mission {fleet.mission} ({auth}).\n"
                  f"Generated by swarm-fleet init; a secret: install it 0640 root:pheronet.\n"
                  f"pheronet sets mode, scouting and endpoints on top (runtime/settings.py).")
        write_file(d / f"zenoh-{ident}.json5", dumps_json5(merge(*frags), header), 0o600)
        write_file(d / f"settings-{ident}.toml",
                   settings_snippet(fleet, kind, ident, auth, where), 0o644)

    report.stale = sorted(p.name for p in out.iterdir() if p.is_dir() and p.name != "ca"
                          and p.name not in {i for _, i in fleet.members()})
    manifest = {"format": FORMAT, "mission": fleet.mission, "auth": auth,
                "fleet": fleet.model_dump(mode="json"), "cert_names": cert_names,
                "generations": generations}
    write_file(manifest_path, json.dumps(manifest, indent=2) + "\n", 0o644)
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
