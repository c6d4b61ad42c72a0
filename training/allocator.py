"""Keep freed memory in the process's heap during training (glibc only).

glibc hands every freed block above its mmap threshold (at most 32 MB by default) straight back
to the OS, and the next allocation of that size page-faults it in again, zeroed. The VAE update
allocates and frees activations of T^2 x B x 64 floats every step (39 MB for Treasure
Mountain), so on one core it spent about 40% of its time in page faults. Raising the thresholds
keeps those blocks for reuse: the update runs 1.7x faster, at the cost of the process holding on
to its peak memory, which a training run reaches every iteration anyway.
"""
from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameters, <malloc.h>


def keep_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Serve blocks up to ``threshold_bytes`` from the heap and never trim it; False where not glibc."""
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):  # musl, macOS, Windows: no mallopt, nothing to do
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, threshold_bytes)) and bool(mallopt(_M_TRIM_THRESHOLD, threshold_bytes))
