"""release_free_memory hands freed heap pages back to the OS (where the C library is glibc)."""

import ctypes
import ctypes.util
import platform

import pytest

from bmocap_jax.infra import host_memory


def _resident_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                    reason="malloc_trim is glibc's")
def test_freed_heap_blocks_leave_the_resident_set():
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    blocks = [libc.malloc(4096) for _ in range(40_000)]  # 160 MB of small heap blocks
    for b in blocks:
        ctypes.memset(b, 1, 4096)  # touched: resident
    pin = libc.malloc(4096)  # keeps the heap's top in use, so free() alone cannot shrink it
    before = _resident_mb()
    for b in blocks:
        libc.free(b)
    after_free = _resident_mb()
    assert host_memory.release_free_memory()
    after_release = _resident_mb()
    libc.free(pin)
    assert after_free > before - 40  # free() kept (nearly) all of it
    assert after_release < after_free - 120  # the release gave at least 120 of the 160 MB back
