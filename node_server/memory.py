"""Give the C heap back after a burst: a flood of large queries leaves glibc's malloc (which
Zenoh's Rust runtime and Python's large objects both use) holding freed pages, so without
this the node's RSS stays at its peak after the flood ends (bench/bench_node_flood.py).
A no-op where glibc is not the C library.
"""

from __future__ import annotations

import ctypes


def _libc() -> ctypes.CDLL | None:
    """The C library already in the process (``dlopen(NULL)``), not ``ctypes.util.find_library``:
    on Linux that runs ``ldconfig -p`` in a child process at every node's start, and imports
    subprocess for it."""
    try:
        lib = ctypes.CDLL(None)
    except OSError:
        return None
    return lib if hasattr(lib, "malloc_trim") else None


_LIBC = _libc()


def trim() -> None:
    """Return the free pages of every malloc arena to the OS (``malloc_trim(0)``)."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)
