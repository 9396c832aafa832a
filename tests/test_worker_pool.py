"""The reused worker pool of osil.stacking.dataset.run_jobs: same results, same processes,
and a failed call leaves no busy pool behind."""

from __future__ import annotations

import os

import pytest

from osil.stacking import dataset as DS


def _pid_and_square(job: dict) -> tuple[int, int]:
    if job.get("fail"):
        raise ValueError(f"job {job['x']} asked to fail")
    return os.getpid(), job["x"] ** 2


def test_run_jobs_reuses_its_workers_and_keeps_job_order():
    DS.close_worker_pools()
    jobs = [{"x": x} for x in range(6)]
    first = DS.run_jobs(_pid_and_square, jobs, workers=2, progress=False)
    second = DS.run_jobs(_pid_and_square, jobs, workers=2, progress=False)
    assert [s for _, s in first] == [s for _, s in second] == [x * x for x in range(6)]
    pids1, pids2 = {p for p, _ in first}, {p for p, _ in second}
    assert os.getpid() not in pids1 and pids2 <= set(p.pid for p in DS._POOLS[2]._pool)
    assert pids1 <= set(p.pid for p in DS._POOLS[2]._pool)  # the same processes both times
    DS.close_worker_pools()
    assert not DS._POOLS


def test_a_failing_job_stops_the_pool_and_the_next_call_starts_a_fresh_one():
    DS.close_worker_pools()
    DS.run_jobs(_pid_and_square, [{"x": 1}, {"x": 2}], workers=2, progress=False)
    old = DS._POOLS[2]
    with pytest.raises(ValueError, match="job 3 asked to fail"):
        DS.run_jobs(_pid_and_square, [{"x": 2}, {"x": 3, "fail": True}], workers=2,
                    progress=False)
    assert 2 not in DS._POOLS  # dropped: it could still be running this call's jobs
    out = DS.run_jobs(_pid_and_square, [{"x": 4}, {"x": 5}], workers=2, progress=False)
    assert [s for _, s in out] == [16, 25] and DS._POOLS[2] is not old
    DS.close_worker_pools()
