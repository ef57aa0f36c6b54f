"""The compiled world's numba cache (sim.kernel._cache_dir): numba's own cache directory
setting, in a directory named by every core kernel's source, so that an edit of a kernel
outside sim/kernel.py (numba checks only that file) is compiled afresh."""

from __future__ import annotations

import inspect
from pathlib import Path

import pytest

pytest.importorskip("numba")

from numba.core import config  # noqa: E402

from pheromone.fenwick import fen_add  # noqa: E402
from sim import kernel  # noqa: E402


def test_the_cache_directory_is_numbas_setting_named_by_the_sources():
    assert str(kernel._cache_dir()) == config.CACHE_DIR
    assert Path(config.CACHE_DIR).name == f"numba-{kernel._sources_stamp()}"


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
