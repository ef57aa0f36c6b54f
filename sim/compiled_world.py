"""The batch simulator's world compiled ahead of time, one extension module per variant of its
arguments; numba's JIT where no module can be built.

Why: a command that runs a few small worlds spent more time starting numba than running them.
Importing numba takes about 0.17 s, and setting up its CPU target on the first call of a cached
function another 0.23 s, for a tiny world whose 40,000 robot-steps take 0.03 s
(docs/PERFORMANCE.md, "Batch simulator start"). numba's ahead-of-time compiler (``numba.pycc``)
builds an extension module from the very same source, and that module needs only numpy to load
and to run.

A *variant* is the types of one world's arguments, as numba types them (:func:`variant`).
``sim.batch.kernel_args`` makes a few of them (deposit counts, or the printed reading's floats).
A variant's module is built the first time a world of it runs. That takes about as long as
numba's JIT takes for it, some 20 s of CPU. The module goes into the cache directory, which
``sim.kernel._cache_dir`` names by the sources. Processes started at once wait on a file lock
and build it once.

Where no module can be built, the world runs under numba's JIT and says why once in the log.
That happens without a C compiler and Python's headers, or with a numba that has no ``pycc``
(pending deprecation since numba 0.57). The module holds the GIL while a world runs, where the
JIT released it. Every pool of worlds here runs single-threaded processes (docs/CLUSTER.md).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import importlib.machinery
import importlib.metadata
import importlib.util
import logging
import os
import tempfile
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

log = logging.getLogger(__name__)

EXTENSION_SUFFIX = importlib.machinery.EXTENSION_SUFFIXES[0]
"""This interpreter's suffix for extension modules (``.cpython-311-x86_64-linux-gnu.so``)."""


def _scalar_type(value: object) -> str | None:
    """How numba types a scalar argument: a numpy scalar by its dtype, a Python bool, int or
    float as bool, int64 or float64, a numpy Generator as itself; None for anything else."""
    if isinstance(value, np.generic):
        return value.dtype.str
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int"
    if isinstance(value, float):
        return "float"
    if isinstance(value, np.random.Generator):
        return "Generator"
    return None


def variant(args: NamedTuple) -> str | None:
    """A name for the numba types of ``args``, or None where a field is of a kind this does not
    know (its world runs under the JIT). An array's type is its dtype, dimensions, layout and
    whether it is writable. The versions of numba and numpy count too: the module was built by
    one and against the other."""
    parts = [type(args).__qualname__, _NUMBA_VERSION, np.__version__]
    for name, value in zip(args._fields, args, strict=True):
        if isinstance(value, np.ndarray):
            flags = value.flags
            layout = "C" if flags.c_contiguous else "F" if flags.f_contiguous else "A"
            kind: str | None = f"{value.dtype.str}{value.ndim}{layout}{'w' * flags.writeable}"
        else:
            kind = _scalar_type(value)
        if kind is None:
            return None
        parts.append(f"{name}:{kind}")
    return hashlib.sha256(";".join(parts).encode()).hexdigest()[:16]


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "none"


_NUMBA_VERSION = _version("numba")


def _load(path: Path) -> Callable:
    """The ``run`` function of the extension module at ``path``."""
    name = path.name.removesuffix(EXTENSION_SUFFIX)
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.run


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` (created if need be) until the block ends."""
    with open(path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def build(fn: Callable, args: NamedTuple, path: Path) -> None:
    """Compile ``fn`` for the types of ``args`` into the extension module ``path`` (built
    aside, then moved into place, so that a reader never finds half a file)."""
    with warnings.catch_warnings():
        # numba.pycc is pending deprecation with no replacement yet; the JIT is the fallback.
        warnings.simplefilter("ignore")
        from numba.pycc import CC
    from numba import typeof

    from pheromone._jit import compile_kernels

    compile_kernels()
    name = path.name.removesuffix(EXTENSION_SUFFIX)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".build-") as tmp:
        cc = CC(name)
        cc.output_dir = tmp
        cc.verbose = False
        cc.export("run", (typeof(args),))(fn)
        cc.compile()
        os.replace(Path(tmp) / path.name, path)


class CompiledWorld:
    """``fn`` (one argument, a ``NamedTuple``) run from the extension module of its argument's
    variant, built on first use in ``directory()``; under numba's JIT where that fails."""

    def __init__(self, fn: Callable, directory: Callable[[], Path],
                 jit: Callable[[], Callable]) -> None:
        self._fn = fn
        self._directory = directory
        self._jit_factory = jit
        self._jit: Callable | None = None
        self._runs: dict[str, Callable] = {}

    def __call__(self, args: Any) -> Any:
        key = variant(args)
        if key is None:
            return self.jitted()(args)
        run = self._runs.get(key)
        if run is None:
            run = self._runs[key] = self._module(args, key)
        return run(args)

    def module_path(self, args: NamedTuple) -> Path | None:
        """Where the module of ``args``' variant is (or would be) kept; None: no variant."""
        key = variant(args)
        return None if key is None else self._path(key)

    def _path(self, key: str) -> Path:
        return self._directory() / f"world_{key}{EXTENSION_SUFFIX}"

    def jitted(self) -> Callable:
        """``fn`` under numba's JIT (its own cache in the same directory)."""
        if self._jit is None:
            self._jit = self._jit_factory()
        return self._jit

    def _module(self, args: NamedTuple, key: str) -> Callable:
        path = self._path(key)
        try:
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                with _locked(path.with_suffix(".lock")):
                    if not path.exists():  # another process may have built it meanwhile
                        log.info("compiling the world's variant %s into %s (once)", key, path)
                        build(self._fn, args, path)
            return _load(path)
        except Exception as exc:  # noqa: BLE001 - the JIT runs the same source
            log.warning("the compiled world %s could not be built or loaded (%s: %s); it runs "
                        "under numba's JIT (remove the file, if any, to build it again)",
                        path, type(exc).__name__, exc)
            return self.jitted()
