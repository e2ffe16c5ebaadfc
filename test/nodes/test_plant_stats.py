"""plant_stats.sample_percentiles against numpy's percentile, and common.StagedJob (the
plant's and the controllers' reports in stages, issue 14)."""

from __future__ import annotations

import numpy as np
import pytest

from gpcleg_ros.nodes.common import StagedJob
from gpcleg_ros.nodes.plant_stats import sample_percentiles


@pytest.mark.parametrize("n", [1, 2, 3, 7, 100, 1000])
def test_sample_percentiles_equal_numpys_linear_method(n: int) -> None:
    rng = np.random.default_rng(n)
    ps = (0, 1, 37.5, 50, 99, 99.9, 100)
    for x in (rng.exponential(size=n) * 1e-3, rng.normal(size=n), np.full(n, 0.25),
              np.round(rng.normal(size=n), 1)):          # ties
        assert sample_percentiles(x, ps) == np.percentile(x, ps).tolist()


def test_sample_percentiles_of_nothing_are_zero() -> None:
    assert sample_percentiles(np.array([]), (50, 99)) == [0.0, 0.0]


def test_staged_job_runs_one_stage_per_step() -> None:
    done: list[str] = []

    def stages():
        done.append("a")
        yield
        done.append("b")
        yield
        done.append("c")

    job = StagedJob()
    assert not job.busy
    job.step()                      # idle: nothing
    job.start(stages(), at=7)       # runs the first stage
    assert done == ["a"] and job.busy and job.started_at == 7
    job.step()
    assert done == ["a", "b"] and job.busy
    job.step()
    assert done == ["a", "b", "c"] and not job.busy
    assert job.last_s >= job.max_stage_s > 0.0


def test_staged_job_finish_and_restart_drop_nothing_they_should_not() -> None:
    done: list[int] = []

    def stages(tag: int):
        for i in range(3):
            done.append(tag * 10 + i)
            yield

    job = StagedJob()
    job.start(stages(1))
    job.finish()                    # the rest now
    assert done == [10, 11, 12] and not job.busy
    job.start(stages(2))
    job.start(stages(3))            # an unfinished job is dropped, the new one starts
    job.cancel()
    assert done == [10, 11, 12, 20, 30] and not job.busy
