"""Handing a closed session's memory back to the operating system (both of the lab's processes)."""

from __future__ import annotations

import ctypes
import gc


def _malloc_trim():
    try:
        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc
        return None


_TRIM = _malloc_trim()


def release_freed_memory() -> None:
    """Collect a closed session's cycles and hand freed heap back to the OS.

    Measured (soak, 8 tabs churning for 10 min): without this, resident memory grew ~1.2 MB per
    closed session — not a leak (the sessions are gone) but glibc keeping the freed MuJoCo and
    record buffers in its per-thread arenas; with it, ~0.04 MB.
    """
    gc.unfreeze()  # what the lab froze (its pages) is looked at again: a closed page's cycles go
    gc.collect()
    gc.freeze()
    if _TRIM is not None:
        _TRIM(0)
