"""Who the node refused, on which key: said at warning (rate-limited) and counted by identity
in the node's status and telemetry, so that an operator sees an intruder or a misconfigured
robot.

Zenoh's router drops what its access-control list denies without a word to either side; its
ACL logs each decision at trace level (target :data:`ACL_TARGET`) and its TLS listener each
refused handshake at warning, on Zenoh's own log, which Zenoh writes to the process's stdout.
:func:`watch_refusals` turns that log on for those targets only and reads it through a pipe put
in place of stdout (:class:`ZenohLogTap`; every other line goes on to the real stdout). The
node's own checks report here too (an exchange whose request names another robot than the
key it came on, which the ACL admits only that robot's login to query).

Decision lines of Zenoh 1.10, as read (``<zid>`` the session's id)::

    <zid> on Interface(lo)+CertCommonName(r1)+Transport(Tls)+<zid> is unauthorized to Query (ingress) on <key>
    ACL (ingress): caching permissions for `<key>` ...      then one such line per message kind
    Using cached result: <zid> is unauthorized to Declare Subscriber (ingress) on <key>

A declaration (subscriber, queryable, liveliness token) is decided once per key and cached: the
lines computed for the cache list every message kind, and only the "cached result" line says
what was asked. Only ingress denials count: what an identity tried to send. Routers (nodes, the
mission runner's relay) propagate declarations that are not theirs as part of routing, so their
denied declarations are routine and not counted; their denied puts and queries are.
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import json
import logging
import os
import re
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from protocol import keys
from runtime.security import IdentityMismatch, exchange_requester

log = logging.getLogger(__name__)

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
"""Its decisions are at trace level; a session in no policy is said at info, once."""
TLS_TARGET = "zenoh_link_tls::unicast"
WARN_EVERY_S = 60.0
"""At most one warning per identity, message kind and key in this time; the count of those not
said is in the next one (and every refusal is in the counts)."""
TLS_REFUSED = "tls-handshake"
"""The identity a refused TLS handshake is counted under: it has none (no certificate, one of
another CA, an expired one)."""
MARKERS = (b"unauthorized", b"caching permissions", b"Using cached result", b"did not match",
           TLS_TARGET.encode())
"""What the lines :class:`AclLogReader` reads hold (the allowed decisions are skipped: a cached
result names its session by the zid of the cache's lines, which hold "unauthorized" when
any of its kinds is denied, and a denial of a session is all that is counted)."""
ROUTED = frozenset({"declare_subscriber", "declare_queryable", "liveliness_token",
                    "declare_liveliness_subscriber"})
"""Declarations a router propagates for others (not counted for routers: see the module)."""


class RefusalLog:
    """Counts refusals by identity and warns about each (identity, message, key) at most once
    per ``warn_every_s``. Thread-safe: Zenoh's log is read on its own thread."""

    def __init__(self, node_id: str, warn_every_s: float = WARN_EVERY_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.node_id = node_id
        self.warn_every_s = warn_every_s
        self._clock = clock
        self._lock = threading.Lock()
        self._counts: collections.Counter[str] = collections.Counter()
        self._last_warned: dict[tuple[str, str, str], float] = {}
        self._unsaid: collections.Counter[tuple[str, str, str]] = collections.Counter()

    def refused(self, who: str, what: str, key: str, why: str = "") -> None:
        """``who`` (an ACL subject id such as ``robot-r1``, or what its credentials say) was
        refused ``what`` (a message kind) on ``key``."""
        k = (who, what, key)
        now = self._clock()
        with self._lock:
            self._counts[who] += 1
            last = self._last_warned.get(k)
            if last is not None and now - last < self.warn_every_s:
                self._unsaid[k] += 1
                return
            self._last_warned[k] = now
            unsaid = self._unsaid.pop(k, 0)
        more = f" ({unsaid} more since the last warning)" if unsaid else ""
        log.warning("node %s refused %s: %s on %s%s%s", self.node_id, who, what, key or "-",
                    f": {why}" if why else "", more)

    def counts(self) -> dict[str, int]:
        """Refusals so far by identity."""
        with self._lock:
            return dict(self._counts)


# ---------------------------------------------------------------- Zenoh's log, parsed

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DECISION = re.compile(r"(?P<cached>Using cached result: )?(?P<zid>[0-9a-f]+)(?: on (?P<subject>\S+))? "
                       r"is (?P<verdict>un)?authorized to (?P<action>[A-Za-z/ ]+?) "
                       r"\((?P<flow>ingress|egress)\) on (?P<key>\S+)")
_NO_SUBJECT = re.compile(r"(?P<zid>[0-9a-f]+) did not match any configured ACL subject")
_CACHING = re.compile(r"ACL \((?:ingress|egress)\): caching permissions for `(?P<key>[^`]+)`")
_THREAD = re.compile(r"ThreadId\((\d+)\)")
_ATTR = re.compile(r"(Interface|CertCommonName|Username)\(([^)]*)\)")
_TLS = re.compile(re.escape(TLS_TARGET) + r": (?P<why>.*?)(?:\. Hint: .*)?$")


@dataclass(frozen=True)
class Credentials:
    """What a Zenoh session authenticated with, as the ACL log names it."""

    interface: str | None = None
    cert_common_name: str | None = None
    username: str | None = None

    @classmethod
    def parse(cls, subject: str) -> Credentials:
        attrs = dict(_ATTR.findall(subject))
        return cls(attrs.get("Interface"), attrs.get("CertCommonName"), attrs.get("Username"))

    def describe(self) -> str:
        parts = [f"certificate {self.cert_common_name}" if self.cert_common_name else "",
                 f"login {self.username}" if self.username else ""]
        return " and ".join(p for p in parts if p) or "no credentials"


def subject_name(acl: dict[str, Any], cred: Credentials) -> str:
    """The id of the ACL subject ``cred`` matches (``robot-r1``), or, matching none (a node's
    login, a rotated-out certificate), what its credentials are."""
    for s in acl.get("subjects", []):
        tests = [(s.get("cert_common_names"), cred.cert_common_name),
                 (s.get("usernames"), cred.username), (s.get("interfaces"), cred.interface)]
        if all(allowed is None or have in allowed for allowed, have in tests) and (
                s.get("cert_common_names") or s.get("usernames")):
            return str(s["id"])
    return f"{cred.describe()} (in no ACL policy)"


class AclLogReader:
    """Turns Zenoh's ACL and TLS log lines into :meth:`RefusalLog.refused` calls.

    A key's cache is computed on one thread, from its "caching permissions" line to its
    "cached result" line, with nothing else between on that thread: the decision lines of
    that thread and key in between are the cache's, not messages."""

    RESOLVE_AFTER_S = 0.5
    """A session in no policy is named once its link is up (the line comes in its handshake)."""

    def __init__(self, refusals: RefusalLog, acl: dict[str, Any]) -> None:
        self.refusals = refusals
        self.acl = acl
        self.links: Callable[[], list[zenoh.Link]] | None = None
        """The node session's links (``name_links`` sets it), to name such a session."""
        self._names: dict[str, str] = {}
        """zid -> subject id, learnt from the lines that name the subject."""
        self._caching: dict[str, str] = {}
        """thread -> the key whose permissions it is caching."""

    def line(self, text: str) -> None:
        text = _ANSI.sub("", text).rstrip()
        if TLS_TARGET in text:
            m = _TLS.search(text)
            if m and " WARN " in text:
                self.refusals.refused(TLS_REFUSED, "session", "", m["why"])
            return
        if (n := _NO_SUBJECT.search(text)) is not None:
            # Zenoh denies all its messages without a line each: one refusal per session
            self._names[n["zid"]] = f"session {n['zid']} (in no ACL policy)"
            timer = threading.Timer(self.RESOLVE_AFTER_S, self._no_policy, args=(n["zid"],))
            timer.daemon = True
            timer.start()
            return
        t = _THREAD.search(text)
        thread = t[1] if t else ""
        if (c := _CACHING.search(text)) is not None:
            self._caching[thread] = c["key"]
            return
        m = _DECISION.search(text)
        if m is None:
            return
        zid, key = m["zid"], m["key"]
        if m["subject"]:
            self._names[zid] = subject_name(self.acl, Credentials.parse(m["subject"]))
        caching = self._caching.pop(thread, None)
        if not m["cached"] and caching == key:
            self._caching[thread] = key
            return  # computed for the cache: not what was asked
        if not m["verdict"] or m["flow"] != "ingress":
            return
        what = re.sub(r"\W+", "_", m["action"].strip().lower())
        who = self._names.get(zid, f"session {zid}")
        if what in ROUTED and who.startswith(("node-", "runner-")):
            return
        self.refusals.refused(who, what, key)


    def _no_policy(self, zid: str) -> None:
        """Name the session by its certificate if its link says (a password login it does
        not: then by its Zenoh id) and count it once."""
        with contextlib.suppress(zenoh.ZError, AttributeError):
            for link in (self.links() if self.links else []):
                if str(link.zid) == zid and link.auth_identifier:
                    self._names[zid] = f"certificate {link.auth_identifier} (in no ACL policy)"
        self.refusals.refused(self._names[zid], "session", "",
                              "its credentials are valid but the ACL grants them nothing")


# ---------------------------------------------------------------- the process's stdout

class ZenohLogTap:
    """Zenoh's log (written to fd 1) read through a pipe: the lines holding one of ``markers``
    go to ``on_line``, and every line on to the real stdout if ``passes`` says so.

    Zenoh's ACL logs every decision, allowed ones too (two lines a query). Waking a Python
    thread for each cost a node several times its CPU and its latency (bench/
    bench_refusal_log.py), so the tap reads at most every :data:`READ_EVERY_S` into a large
    pipe, and looks at a line only if it holds a marker (a test in C)."""

    READ_EVERY_S = 0.05
    PIPE_BYTES = 1 << 20
    """A full pipe would block Zenoh's threads: 1 MiB holds about 4,000 lines, 80,000 a second."""

    def __init__(self, on_line: Callable[[str], None], markers: tuple[bytes, ...],
                 passes: Callable[[bytes], bool]) -> None:
        self.on_line = on_line
        self.markers = markers
        self.passes = passes
        self._stdout = -1
        self._thread: threading.Thread | None = None
        self._failed = False

    def start(self) -> None:
        with contextlib.suppress(AttributeError, ValueError):
            sys.stdout.flush()
        self._stdout = os.dup(1)
        r, w = os.pipe()
        with contextlib.suppress(OSError, AttributeError):
            fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, self.PIPE_BYTES)
        os.dup2(w, 1)
        os.close(w)
        self._thread = threading.Thread(target=self._run, args=(r,), daemon=True,
                                        name="zenoh-log")
        self._thread.start()

    def _run(self, fd: int) -> None:
        # Never stop reading: Zenoh's threads would block on a full pipe.
        rest = b""
        while chunk := os.read(fd, self.PIPE_BYTES):
            *lines, rest = (rest + chunk).split(b"\n")
            for raw in lines:
                try:
                    if any(m in raw for m in self.markers):
                        self.on_line(raw.decode(errors="replace"))
                    if self.passes(raw):
                        os.write(self._stdout, raw + b"\n")
                except Exception:  # a bug here must not stop the reading
                    if not self._failed:
                        self._failed = True
                        log.exception("reading Zenoh's log failed on %r", raw[:200])
            time.sleep(self.READ_EVERY_S)


_PROCESS: RefusalLog | None = None
_READER: AclLogReader | None = None


def log_filter(user: str | None) -> str:
    """Zenoh's log filter (``RUST_LOG`` syntax): the user's, or nothing, plus the ACL's
    decisions and the TLS listener's warnings."""
    return ",".join([user or "off", f"{ACL_TARGET}=trace", f"{TLS_TARGET}=warn"])


def watch_refusals(node_id: str, conf: zenoh.Config) -> RefusalLog:
    """The process's refusal log (one per process: Zenoh's log is), reading Zenoh's log when
    ``conf`` enables access control. Call before the node's session opens."""
    global _PROCESS, _READER
    if _PROCESS is not None:
        return _PROCESS
    _PROCESS = RefusalLog(node_id)
    try:
        acl = json.loads(conf.get_json("access_control"))
    except (zenoh.ZError, ValueError):
        acl = {}
    if not acl.get("enabled"):
        return _PROCESS
    user = os.environ.get("RUST_LOG")
    reader = _READER = AclLogReader(_PROCESS, acl)
    acl_target = ACL_TARGET.encode()

    def asked_by_user(raw: bytes) -> bool:
        # the ACL's trace lines are this tap's; the rest were asked for by RUST_LOG
        return bool(user) and acl_target not in raw

    ZenohLogTap(reader.line, MARKERS, asked_by_user).start()
    os.environ["RUST_LOG"] = log_filter(user)
    zenoh.try_init_log_from_env()
    return _PROCESS


def name_links(session: zenoh.Session) -> None:
    """Name the sessions Zenoh's log refuses by the links of ``session``, the node's (after it
    opened or reopened it); nothing where :func:`watch_refusals` reads no log."""
    if _READER is not None:
        _READER.links = session.info.links


def refused_by_node(refusals: RefusalLog, kind: str, key: str, reason: str) -> None:
    """An identity refusal of the node's own checks (``Code.IDENTITY``): an exchange whose
    request names another robot than its key, counted under the robot the ACL admits on that
    key; a replica that claims another node's deltas, under the node of its key."""
    with contextlib.suppress(IdentityMismatch, ValueError, IndexError):
        who = (f"robot-{exchange_requester(key)}" if kind == "exchange"
               else f"node-{keys.id_in(key, 'node')}")
        refusals.refused(who, kind, key, reason)
