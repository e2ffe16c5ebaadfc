"""Fill numpy's cache of small data blocks at start-up, so a node's memory stays flat.

numpy keeps the data block of a freed small array for reuse instead of freeing it: up to
``NCACHE_DATA`` = 7 blocks for every size below ``NBUCKETS_DATA`` = 1024 bytes
(numpy/_core/src/multiarray/alloc.c, numpy 1.x and 2.x; ``npy_alloc_cache`` /
``npy_free_cache``). A block of a size not seen before is malloc'd, and when it is freed it
stays in the cache. The cache is bounded (7 x (1 + ... + 1023) bytes, about 3.6 MiB), but it
fills only as new sizes appear.

A controller meets new sizes for minutes: its reference windows, resampled tables and
catch-up stretches change length with the timing of the states and references. Measured with
heaptrack on a 1 kHz gpc_controller (issue 14): the numpy blocks still allocated grew by
+521 KiB between minute 2 and minute 6, 690 blocks of 750 bytes on average, from ufunc
results and ``np.empty`` that had long been freed by the program. Python's own heap
(tracemalloc) stayed flat. That was the controllers' 80-90 KiB/min of RSS growth.

``fill()`` allocates and frees 7 blocks of every cached size once per process (3.6 MiB,
about 10 ms), so the cache is full before the first step, and later small arrays reuse those
blocks. What remains is glibc's own churn (bench/bench_memory.py measures the result).
"""

from __future__ import annotations

import numpy as np

#: numpy/_core/src/multiarray/alloc.c: NBUCKETS_DATA, NCACHE_DATA.
DATA_BUCKETS = 1024
DATA_ENTRIES = 7

_filled = False


def fill() -> bool:
    """Fill the cache once per process; True if this call filled it."""
    global _filled
    if _filled:
        return False
    # All blocks of one size are alive at once: freeing them then puts all 7 in its bucket.
    for size in range(1, DATA_BUCKETS):
        blocks = [np.empty(size, np.uint8) for _ in range(DATA_ENTRIES)]
        del blocks
    _filled = True
    return True
