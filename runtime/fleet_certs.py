"""The fleet's keys and certificates: its CA, a certificate of that CA per process, and
whether one already issued can be reused. They come from the ``openssl`` command (the
``cryptography`` package is not a dependency)."""

from __future__ import annotations

import ipaddress
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

from runtime.fleet import FleetError

RENEW_BEFORE_S = 30 * 86400
"""A reused certificate that expires sooner than this is reissued."""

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


def write_file(path: Path, data: bytes | str, mode: int) -> None:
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
    write_file(key_path, new_key(), 0o600)
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "req.cnf"
        conf.write_text(_REQ_CONF + "[ext]\nbasicConstraints = critical, CA:TRUE, pathlen:0\n"
                        "keyUsage = critical, keyCertSign, cRLSign\nsubjectKeyIdentifier = hash\n")
        pem = _openssl("req", "-x509", "-new", "-config", str(conf), "-extensions", "ext",
                       "-key", str(key_path), "-sha256", "-days", str(days),
                       "-set_serial", str(secrets.randbits(120)),
                       "-subj", f"/O=pheronet/OU={mission}/CN=pheronet {mission} fleet CA")
    write_file(cert_path, pem, 0o644)


def issue(ca_key: Path, ca_cert: Path, key_path: Path, cert_path: Path, *, mission: str, ident: str,
          names: Sequence[str], server: bool, days: int, cn: str | None = None) -> None:
    """A certificate of the fleet CA for ``ident`` (common name ``cn``, default the id), with
    ``ident`` and ``names`` as subject alternative names; ``server`` certificates (node
    routers) also serve TLS."""
    if not key_path.exists():
        write_file(key_path, new_key(), 0o600)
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
    write_file(cert_path, pem, 0o644)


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
