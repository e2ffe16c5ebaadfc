"""numpy_cache: after ``fill()``, small arrays of sizes never seen before leave malloc's heap
where it was; without it, every new size keeps its freed blocks (the controllers' growth of
issue 14). Each case runs in a fresh interpreter, measured with glibc's mallinfo2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

PROBE = r"""
import ctypes, json, random, sys
import numpy as np
from gpcleg_ros.nodes import numpy_cache

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost"
                .split()]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
filled = again = False
if sys.argv[1] == "fill":
    filled = numpy_cache.fill()
    again = numpy_cache.fill()
rng = random.Random(14)
# What a controller does: windows of varying length, masks, ufunc temporaries, freed at once.
sizes = rng.sample(range(1, 128), 120)
before = libc.mallinfo2().uordblks
for n in sizes:
    for _ in range(3):
        w = np.empty(n)                     # 8 n bytes
        mask = np.isfinite(w) | (w > 0.0)   # n bytes, and a temporary
        del w, mask
after = libc.mallinfo2().uordblks
print(json.dumps({"filled": filled, "again": again, "growth": after - before}))
"""


def probe(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallinfo2 is glibc's")
def test_filled_cache_keeps_the_heap_flat_and_an_empty_one_grows() -> None:
    empty = probe("none")
    filled = probe("fill")
    assert filled["filled"] is True and filled["again"] is False   # once per process
    # 120 new sizes x (8n + n bytes): the empty cache keeps ~70 KiB of freed blocks.
    assert empty["growth"] > 40_000, empty
    assert filled["growth"] < 4_096, filled
