"""Compile the core's scalar kernels with numba when it is there, so that the batch simulator
and the robot agent run the very same functions; set PHERONET_NO_JIT=1 to run them as plain
Python (for debugging; slow in the simulator)."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable)

if os.environ.get("PHERONET_NO_JIT") == "1":

    def kernel(fn: F) -> F:
        return fn

else:
    from numba import njit

    def kernel(fn: F) -> F:
        """Compile ``fn`` lazily (on first call) and cache the machine code on disk."""
        return njit(cache=True, nogil=True)(fn)  # type: ignore[return-value]
