"""The core's scalar kernels: plain Python everywhere, compiled by numba only in the batch
simulator.

The field processes (robot agent, node server) make one decision per waypoint, so they run
the kernels as the plain functions they are and never import numba: that keeps them small
(numba and LLVM are about 65 MB resident) and lets systemd deny them writable-executable
memory (``MemoryDenyWriteExecute=yes``). The batch simulator calls :func:`compile_kernels`
before it compiles its world: every kernel registered here (and every one registered later)
becomes callable from numba's compiled code, where it is compiled from the very same source.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable)

_KERNELS: list[Callable] = []
_NO_ALLOC: set[Callable] = set()
_compiling = False


def kernel(fn: F) -> F:
    """Register ``fn`` as a core kernel and return it unchanged (plain Python)."""
    _KERNELS.append(fn)
    if _compiling:
        _make_jitable(fn)
    return fn


def kernel_no_alloc(fn: F) -> F:
    """:func:`kernel` for a kernel that creates no array (nor calls one that does): numba
    compiles it without reference counting, so a call with arrays costs no atomic counts.
    Every call of a counted kernel with arrays costs four to six (``lock``-prefixed
    increments and decrements): perf put them at a third of an f_local step in the batch
    simulator, most of them in the law's decision. An allocation in such a kernel fails to
    compile."""
    _NO_ALLOC.add(fn)
    return kernel(fn)


def kernels() -> tuple[Callable, ...]:
    """Every kernel registered so far, in registration order."""
    return tuple(_KERNELS)


def compile_kernels() -> None:
    """Make every core kernel, present and future, compilable inside numba's compiled code
    (``numba.extending.register_jitable``: plain calls stay plain). Imports numba: call it
    only from the batch simulator. Idempotent."""
    global _compiling
    if _compiling:
        return
    _compiling = True
    for fn in _KERNELS:
        _make_jitable(fn)


def _make_jitable(fn: Callable) -> None:
    from numba.extending import register_jitable

    if fn in _NO_ALLOC:
        register_jitable(_nrt=False)(fn)
    else:
        register_jitable(fn)
