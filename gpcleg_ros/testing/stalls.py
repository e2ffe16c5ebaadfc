"""Lost-sample masks of real-time runs, for testing what the package does with them.

A plant on the wall clock of this machine (a VM that stalls for 5 - 150 ms several times a
second: bench/RESULTS.md) does not publish the states of the periods a stall swallows. The
mask feeds ``core.excitation.run_excitation(..., lost=...)``; pure numpy, no ROS.
"""

from __future__ import annotations

import numpy as np


def stall_mask(n: int, period_s: float, seed: int,
               long_stalls_s: tuple[tuple[float, float], ...] = ()) -> np.ndarray:
    """(n,) bool, True for a lost sample: a stall every 0.1 - 0.6 s (uniform) losing 10 - 40 ms
    (uniform, in whole periods of ``period_s``), and the stalls ``long_stalls_s`` given as
    (start s, duration s). The first sample is never lost."""
    rng = np.random.default_rng(seed)
    per = max(1, round(0.01 / period_s))  # the draws are in 10 ms units
    lost = np.zeros(n, dtype=bool)
    k = 0
    while k < n:
        k += int(rng.integers(10, 60)) * per
        lost[k:k + int(rng.integers(1, 5)) * per] = True
    for start, length in long_stalls_s:
        a = round(start / period_s)
        lost[a:a + round(length / period_s)] = True
    lost[0] = False
    return lost
