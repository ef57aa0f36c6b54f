"""What the field processes (robot agent, node server) keep out of memory (a lean process on the
vehicle computer).

:func:`keep_openssl_out` is called first thing by both packages, before any library is
imported, so that it holds however the process starts (``python -m``, the console scripts,
the systemd units); hashlib falls back, so any other process importing the packages loses
nothing. :func:`keep_tls_out` takes ``ssl`` away altogether, so it is called only by the
processes' ``main()`` (every way of starting them goes through it), never on import: a test
process or the mission runner imports the packages and then needs ``ssl`` (Dask's TCP, the
station's WebSocket)."""

from __future__ import annotations

import sys

OPENSSL_HASHES = "_hashlib"
"""CPython's OpenSSL binding for hashlib and hmac. Nothing in a field process needs OpenSSL:
Zenoh's TLS is its own (rustls, inside the wheel), and the only hash the processes compute is
SHA-256 (node_server.store's digests), for which hashlib falls back to CPython's built-in
implementation, the same digests. pydantic imports ``secrets`` (hence hmac, hence this) at
import; keeping it out keeps libcrypto unmapped: 3.4 MB resident per process (measured,
bench/bench_field_memory.py --by-file)."""
OPENSSL_TLS = "_ssl"
"""CPython's OpenSSL binding for the ``ssl`` module (libssl and libcrypto). pyproj imports
``urllib.request`` at import (for its grid downloader, ``pyproj.sync``, which a field process
never runs), and that imports ``ssl``; without ``_ssl`` it raises ImportError, which
``http.client`` and ``urllib.request`` expect (they carry on without HTTPS). No field process
speaks HTTPS or TLS from Python: Zenoh's TLS is rustls, and PROJ's network access is off and
goes through its own libcurl. Keeping it out: about 4 MB resident in a process with PROJ
(bench/bench_field_memory.py --mavlink --by-file)."""


def keep_openssl_out() -> None:
    """Make ``import _hashlib`` fail (a None in sys.modules, importlib's documented way), so
    that hashlib and hmac use CPython's built-in hashes; a no-op where it is already loaded."""
    sys.modules.setdefault(OPENSSL_HASHES, None)  # type: ignore[arg-type]


def keep_tls_out() -> None:
    """Make ``import _ssl`` fail, so that ``ssl`` is not there (before PROJ is first loaded:
    ``protocol.geo`` imports it when a frame is made); a no-op where it is already loaded."""
    sys.modules.setdefault(OPENSSL_TLS, None)  # type: ignore[arg-type]
