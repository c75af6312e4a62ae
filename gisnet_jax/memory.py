"""Freed memory stays in the process, so that each train step does not fault its buffers in anew.

glibc's malloc hands large blocks back to the system when they are freed (unmapping them, or
trimming the heap's top), and XLA:CPU allocates a step's temporary buffers afresh on every
execution. Every step then faulted tens of megabytes back in page by page: the default
gisnet train step (batch 128, 12 neighbours) took about 11,900 page faults, and 124 ms on this
2-core machine against 80 ms with them kept (2026-12-22, docs/history.md). The peak memory
does not change; what was freed is reused instead of returned.

`keep_freed_memory()` sets glibc's thresholds once (the run scripts call it through
`gisnet_jax.cli.run_cli`, the training loop at its start); GISNET_KEEP_FREED_MEMORY=0 turns it
off. Elsewhere than glibc (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import functools
import os
import sys

__all__ = ["keep_freed_memory"]

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_SETTINGS = ((_M_MMAP_THRESHOLD, 32 << 20),  # glibc's largest: blocks up to 32 MiB come from the heap
             (_M_TRIM_THRESHOLD, 2 ** 31 - 1),  # never trim the heap's free top
             (_M_TOP_PAD, 64 << 20))  # and grow it in steps of 64 MiB


@functools.lru_cache(maxsize=None)
def keep_freed_memory() -> bool:
    """Whether glibc's malloc now keeps freed memory for reuse (False where it is not glibc,
    or GISNET_KEEP_FREED_MEMORY=0)."""
    if os.environ.get("GISNET_KEEP_FREED_MEMORY", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # no mallopt: not glibc
        return False
    return all(mallopt(param, value) == 1 for param, value in _SETTINGS)
