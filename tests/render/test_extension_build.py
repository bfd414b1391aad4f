"""The C++ rasterizer's build folder is keyed by everything that goes into the build, and the build and
load hold that folder's lock, so two checkouts or environments never rebuild each other's library or load
one half-built. Nothing is compiled here: cpp_extension.load is replaced by a recorder."""

from __future__ import annotations

import fcntl
import os
import threading
import time
import types

import pytest

from mgpp.render import cpu_backend


def test_the_build_folder_changes_with_every_build_input(tmp_path, monkeypatch):
    from torch.utils import cpp_extension

    base = cpu_backend.extension_name()
    assert cpu_backend.extension_name() == base  # a pure function of the inputs
    source = tmp_path / "rasterize_cpu.cpp"
    source.write_bytes(cpu_backend.SOURCE.read_bytes())
    monkeypatch.setattr(cpu_backend, "SOURCE", source)
    assert cpu_backend.extension_name() == base  # the content counts, not where the checkout is
    changes = {
        "source": lambda: source.write_bytes(source.read_bytes() + b"\n// edited\n"),
        "flags": lambda: monkeypatch.setattr(cpu_backend, "CFLAGS", [*cpu_backend.CFLAGS, "-DMGPP_X"]),
        "include paths": lambda: monkeypatch.setattr(
            cpp_extension, "include_paths", lambda *a, **k: ["/another/env/torch/include"]
        ),
        "torch version": lambda: monkeypatch.setattr(cpu_backend.torch, "__version__", "0.0.1"),
        "python": lambda: monkeypatch.setattr(
            cpu_backend,
            "sysconfig",
            types.SimpleNamespace(get_paths=lambda: {"include": "/other/python3.99"}),
        ),
        "compiler": lambda: monkeypatch.setattr(cpu_backend, "_compiler", lambda: "g++-99 (GCC) 99.1"),
    }
    seen = {base}
    for what, change in changes.items():
        change()
        name = cpu_backend.extension_name()
        assert name not in seen, f"a change of {what} kept the build folder"
        seen.add(name)


def test_build_and_load_hold_the_folder_lock_and_compile_a_copy_of_the_source(tmp_path, monkeypatch):
    monkeypatch.setenv("MGPP_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(cpu_backend, "_module", None)
    monkeypatch.setattr(cpu_backend, "_error", None)
    calls, release = [], threading.Event()
    built = types.ModuleType("fake_rasterizer")

    def fake_load(name, sources, build_directory, **kwargs):
        fd = os.open(os.path.join(build_directory, cpu_backend.BUILD_LOCK), os.O_RDWR)
        try:
            with pytest.raises(BlockingIOError):  # another process would have to wait: the lock is held
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
        calls.append((name, sources, build_directory))
        release.wait(10)
        return built

    from torch.utils import cpp_extension

    monkeypatch.setattr(cpp_extension, "load", fake_load)
    out = cpu_backend.build_dir()
    thread = threading.Thread(target=cpu_backend.load)
    thread.start()
    while not calls:
        time.sleep(0.01)
    name, sources, build_directory = calls[0]
    assert build_directory == str(out) and name == out.name
    copy = out / cpu_backend.SOURCE.name  # one command line for every checkout with this source
    assert sources == [str(copy)] and copy.read_bytes() == cpu_backend.SOURCE.read_bytes()
    with pytest.raises(BlockingIOError):  # while building (or loading), the folder is held
        fd = os.open(out / cpu_backend.BUILD_LOCK, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
    release.set()
    thread.join(timeout=10)
    assert cpu_backend.load() is built and len(calls) == 1
    fd = os.open(out / cpu_backend.BUILD_LOCK, os.O_RDWR)  # and free again once loaded
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.close(fd)
