"""What the field processes (robot agent, node server) keep out of memory (a lean process on the
vehicle computer). Called first thing by both packages, before any library
is imported, so that it holds however the process starts (``python -m``, the console
scripts, the systemd units)."""

from __future__ import annotations

import sys

OPENSSL_HASHES = "_hashlib"
"""CPython's OpenSSL binding for hashlib and hmac. Nothing in a field process needs OpenSSL:
Zenoh's TLS is its own (rustls, inside the wheel), and the only hash the processes compute is
SHA-256 (node_server.store's digests), for which hashlib falls back to CPython's built-in
implementation, the same digests. pydantic imports ``secrets`` (hence hmac, hence this) at
import; keeping it out keeps libcrypto unmapped: 3.4 MB resident per process (measured,
bench/bench_field_memory.py --by-file)."""


def keep_openssl_out() -> None:
    """Make ``import _hashlib`` fail (a None in sys.modules, importlib's documented way), so
    that hashlib and hmac use CPython's built-in hashes; a no-op where it is already loaded."""
    sys.modules.setdefault(OPENSSL_HASHES, None)  # type: ignore[arg-type]
