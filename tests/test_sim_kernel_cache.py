"""The compiled world (sim.compiled_world, sim.kernel): one extension module per variant of
the world's arguments, built once into a directory named by every core kernel's source, equal
to the plain source, loaded without numba; numba's JIT (its cache in the same directory) where
no module can be built."""

from __future__ import annotations

import inspect
import logging
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba")

from numba.core import config  # noqa: E402

from pheromone.fenwick import fen_add  # noqa: E402
from sim import compiled_world, kernel  # noqa: E402
from sim.batch import Setting, kernel_args, rectangle_world  # noqa: E402
from sim.compiled_world import CompiledWorld, variant  # noqa: E402

TINY = rectangle_world(10, 10, 4)


def tiny_args(reading: str = "normative", law: str = "global", seed: int = 3):
    setting = Setting(law=law, robots=3, steps=60, t_back="dynamic", width=10, height=10,
                      nodes=4, reading=reading)
    return kernel_args(setting, TINY, seed)


def test_the_jit_caches_in_the_directory_named_by_the_sources():
    kernel.run_world.jitted()
    assert str(kernel._cache_dir()) == config.CACHE_DIR
    assert Path(config.CACHE_DIR).name == f"numba-{kernel._sources_stamp()}"
    assert kernel.run_world.module_path(tiny_args()).parent == kernel._cache_dir()


def test_an_edit_of_a_core_kernels_module_names_another_directory(monkeypatch):
    before = kernel._cache_dir()
    edited = Path(inspect.getfile(fen_add))
    read = Path.read_bytes
    monkeypatch.setattr(Path, "read_bytes",
                        lambda self: read(self) + (b"\n# edited\n" if self == edited else b""))
    assert kernel._cache_dir() != before


def test_numba_cache_dir_is_the_root(monkeypatch, tmp_path):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    assert kernel._cache_dir().parent == tmp_path


@pytest.mark.parametrize("reading", ["normative", "printed-algorithm2"])
@pytest.mark.parametrize("law", ["local", "global", "sector"])
def test_the_compiled_world_equals_its_plain_source(reading, law):
    compiled = kernel.run_world(tiny_args(reading, law))
    plain = kernel._run_world(tiny_args(reading, law))
    assert len(compiled) == len(plain) == 5
    for a, b in zip(compiled, plain, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_variant_is_the_types_not_the_values():
    assert variant(tiny_args(seed=1)) == variant(tiny_args(seed=2))
    assert variant(tiny_args("printed-algorithm2")) != variant(tiny_args())  # float maps
    args = tiny_args()
    assert variant(args._replace(visits=args.visits[::2])) != variant(args)  # not contiguous
    assert variant(args._replace(n_robots=np.int32(3))) != variant(args)
    assert variant(args._replace(rng=None)) is None  # a kind it does not know: the JIT


def test_a_tiny_world_runs_without_importing_numba():
    kernel.run_world(tiny_args("normative", "local"))  # its module is built (once) if need be
    code = ("import sys; from sim.batch import simulate, Setting;"
            "simulate(Setting(law='local', robots=3, steps=60, t_back='dynamic', width=10,"
            " height=10, nodes=4), reps=1);"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'numba', 'llvmlite'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=Path(kernel.__file__).parent.parent)
    assert out.stdout.strip() == "[]"


def test_where_no_module_can_be_built_the_world_runs_under_the_jit(monkeypatch, tmp_path,
                                                                  caplog):
    def no_compiler(fn, args, path):
        raise FileNotFoundError("gcc")

    monkeypatch.setattr(compiled_world, "build", no_compiler)
    jitted = []
    world = CompiledWorld(kernel._run_world, lambda: tmp_path,
                          lambda: jitted.append(1) or kernel._run_world)
    with caplog.at_level(logging.WARNING, logger="sim.compiled_world"):
        first = world(tiny_args())
        world(tiny_args())
    assert jitted == [1]  # made once, then kept
    assert "could not be built or loaded (FileNotFoundError: gcc)" in caplog.text
    assert str(tmp_path) in caplog.text
    np.testing.assert_array_equal(first[2], kernel._run_world(tiny_args())[2])
    assert not list(tmp_path.glob("*.so"))


def test_builders_started_at_once_build_a_variant_once(monkeypatch, tmp_path):
    built: list[Path] = []
    started = threading.Barrier(2)

    def slow_build(fn, args, path):
        built.append(path)
        time.sleep(0.2)  # long enough for the other to find no module, were it not locked
        path.write_bytes(b"module")

    monkeypatch.setattr(compiled_world, "build", slow_build)
    monkeypatch.setattr(compiled_world, "_load", lambda path: kernel._run_world)
    results = []

    def run():
        world = CompiledWorld(kernel._run_world, lambda: tmp_path, lambda: pytest.fail("JIT"))
        started.wait()
        results.append(world(tiny_args())[2])

    threads = [threading.Thread(target=run) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(built) == 1 and len(results) == 2
    np.testing.assert_array_equal(results[0], results[1])


def test_a_module_that_does_not_load_leaves_the_world_to_the_jit(tmp_path, caplog):
    world = CompiledWorld(kernel._run_world, lambda: tmp_path, lambda: kernel._run_world)
    path = world.module_path(tiny_args())
    assert path is not None
    path.write_bytes(b"not a module")  # a disk that filled up, a copy cut short
    with caplog.at_level(logging.WARNING, logger="sim.compiled_world"):
        out = world(tiny_args())
    assert f"the compiled world {path} could not be built or loaded (ImportError" in caplog.text
    np.testing.assert_array_equal(out[2], kernel._run_world(tiny_args())[2])
