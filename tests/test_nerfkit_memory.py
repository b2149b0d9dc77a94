"""nerfkit.memory: freed memory kept for reuse, measured by the page faults of the later
allocations of a large buffer that is allocated, written and freed again (glibc's malloc, through
ctypes), in child processes (the setting is for the whole process). What it buys in training is
bench/bench_malloc.py's."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"

PROBE = """
import ctypes, resource
from nerfkit.memory import reuse_freed_memory
set_ = reuse_freed_memory()
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
n = 96 << 20  # above glibc's largest mmap threshold (32 MB)
faults = []
for _ in range(4):  # as a training step's gradient: allocated, written whole, freed
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    p = libc.malloc(n)
    libc.memset(p, 1, n)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    libc.free(p)
print(int(set_), sum(faults[1:]), 3 * n // 4096)
"""


def _probe(setting: str | None) -> tuple[bool, int, int]:
    env = {k: v for k, v in os.environ.items() if k != "NERFKIT_MALLOC"}
    if setting is not None:
        env["NERFKIT_MALLOC"] = setting
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, check=True)
    was_set, faults, pages = (int(v) for v in p.stdout.split())
    return bool(was_set), faults, pages


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc only")
def test_a_freed_buffer_is_reused_without_page_faults():
    was_set, faults, pages = _probe(None)
    assert was_set
    assert faults < 0.05 * pages, (faults, pages)


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc only")
def test_the_system_setting_maps_it_afresh():
    """The twin that shows the probe can fail: glibc as the system sets it maps a 96 MB buffer
    afresh at every allocation, and every page of it faults in again."""
    was_set, faults, pages = _probe("system")
    assert not was_set
    assert faults > 0.8 * pages, (faults, pages)


def test_every_command_sets_it(monkeypatch):
    import nerfkit.memory
    from nerfkit.cli import run_main

    calls = []
    monkeypatch.setattr(nerfkit.memory, "reuse_freed_memory", lambda: calls.append(1) or True)
    assert run_main(lambda argv: 0, []) == 0
    assert calls == [1]
