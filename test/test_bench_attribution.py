"""The realtime bench's attribution of missed steps to machine stalls (bench/bench_realtime.py):
interval arithmetic and the lookback rule against hand-made cases."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.fixture(scope="module")
def rt():
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location("bench_realtime", BENCH / "bench_realtime.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.path.remove(str(BENCH))


def test_merge_and_intersect(rt) -> None:
    assert rt.merge([[3.0, 4.0], [0.0, 1.0], [0.5, 2.0], [2.0, 2.5]]) == [[0.0, 2.5], [3.0, 4.0]]
    assert rt.intersect([[0.0, 2.0], [3.0, 4.0]], [[1.0, 3.5]]) == [[1.0, 2.0], [3.0, 3.5]]
    assert rt.intersect([[0.0, 1.0]], [[1.0, 2.0]]) == []          # touching is not overlap
    assert rt.length([[0.0, 2.5], [3.0, 4.0]]) == pytest.approx(3.5)


def test_a_miss_is_the_machines_when_a_stall_overlaps_it_or_the_periods_before(rt) -> None:
    stalls = [[1.000, 1.040], [2.000, 2.0005]]
    misses = np.array([
        [1.010, 1.011, 1],    # inside the first stall
        [1.0402, 1.0405, 0],  # right after it (catch-up): within the 1 ms lookback
        [1.0500, 1.0510, 0],  # 10 ms later: the graph's own
        [1.9995, 2.0002, 0],  # overlaps the short stall
        [2.0020, 2.0030, 0],  # 1.5 ms after it: beyond the lookback
    ])
    assert rt.attribute_misses(misses, stalls, 0.0) == 2
    assert rt.attribute_misses(misses, stalls, 0.001) == 3
    assert rt.attribute_misses(misses, [], 0.001) == 0
    assert rt.attribute_misses(np.zeros((0, 3)), stalls, 0.001) == 0


def test_phase_lock_tells_periodic_from_random_stalls(rt) -> None:
    periodic = [[k * 0.1 + 0.081, k * 0.1 + 0.09] for k in range(30)]
    n, share = rt.phase_lock(periodic)
    assert n == 30 and share == 1.0
    rng = np.random.default_rng(0)
    starts = np.sort(rng.uniform(0.0, 100.0, 400))
    n, share = rt.phase_lock([[s, s + 0.006] for s in starts])
    assert n == 400 and share < 0.2          # 10 % expected for random phases
    assert rt.phase_lock([[0.0, 0.001]]) == (0, 0.0)   # none over 5 ms


def test_attribution_reads_the_files_of_a_run(rt, tmp_path) -> None:
    """attribution(): the first n rows of the plant's miss log against the union of every
    CPU's probe stalls, with a lookback of RECOVERY_PERIODS periods."""
    import json
    tag = rt.run_tag("composed", 1000.0, 80)
    (tmp_path / f"probe_{tag}.cpu0.json").write_text(json.dumps({"stalls": [[1.0, 1.04]]}))
    (tmp_path / f"probe_{tag}.cpu1.json").write_text(json.dumps({"stalls": [[1.03, 1.05]]}))
    rows = [(1.049, 1.0495, 0), (1.0525, 1.0530, 0), (1.0540, 1.0545, 0), (1.2, 1.201, 0)]
    (tmp_path / f"misses_{tag}.csv").write_text(
        "# leg_plant miss log\nfrom_s,to_s,kind\n"
        + "".join(f"{a:.9f},{b:.9f},{k}\n" for a, b, k in rows))
    # 1.049: inside cpu1's stall; 1.0525: 2.5 ms after it (within 3 periods of 1 ms);
    # 1.054: 4 ms after; 1.2: long after. Only the first 3 rows are the run's.
    assert rt.RECOVERY_PERIODS == 3
    assert rt.attribution(tmp_path, tag, 3, 1000.0) == (3, 2)
    assert rt.attribution(tmp_path, tag, 4, 100.0) == (4, 3)   # 30 ms lookback at 100 Hz
