"""Give the C heap's free pages back to the operating system.

XLA's compiler and the first run of a program leave hundreds of MB of freed memory inside
glibc's heap, which the process keeps (its resident size) though nothing uses it. Training
drivers call `release_free_memory` after compiling and before the train state exists, so the
compiler's memory and the state's never add up. Only glibc has `malloc_trim`; elsewhere this does
nothing and says so by returning False.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from functools import lru_cache


@lru_cache(maxsize=1)
def _malloc_trim():
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):  # not glibc (musl, macOS)
        return None


def release_free_memory() -> bool:
    """Return free heap pages to the OS (glibc's malloc_trim(0)); True where it could."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
