"""Threads that fit the machine (ipower_cvx._threads): the cores from the affinity and the
cgroup's quota, the BLAS pool a fit runs in (observed from inside the fit), and the share of
each of several jobs or Dask workers."""

from __future__ import annotations

import os

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from ipower_cvx import IPower, LoggedData, ParameterError
from ipower_cvx._threads import _cgroup_quota, blas_threads, cores, fit_threads, share
from ipower_cvx.simulators.bandit import BanditSimulator


def _blas() -> list[int]:
    return [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]


def test_the_cgroup_quota_is_read_in_cores(tmp_path):
    (tmp_path / "cpu.max").write_text("150000 100000\n")
    assert _cgroup_quota(tmp_path) == 1.5
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert _cgroup_quota(tmp_path) is None
    (tmp_path / "cpu.max").unlink()
    (tmp_path / "cpu").mkdir()
    (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text("50000\n")
    (tmp_path / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert _cgroup_quota(tmp_path) == 0.5
    (tmp_path / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    assert _cgroup_quota(tmp_path) is None
    assert 1 <= cores() <= len(os.sched_getaffinity(0))


def test_jobs_share_the_cores_and_never_ask_for_more():
    for threads in (1, 2, 8):
        for jobs in (1, 2, 3, 16):
            assert share(jobs, threads) >= 1
            assert share(jobs, threads) * jobs <= max(threads, jobs)


@pytest.mark.skipif(not _blas(), reason="numpy's BLAS is not one threadpoolctl controls")
def test_the_fit_runs_in_the_pool_it_is_given():
    sim = BanditSimulator("softmax", 3, 4, 100, seed=0)
    data = LoggedData.from_frame(sim.sample(500, 1))
    for threads, expected in ((1, 1), (2, min(cores(), 2, max(_blas()))),
                              (None, 1)):  # (500 rows x 16 parameters: small passes)
        seen = []
        IPower(policy="softmax", iterations=2, n_threads=threads,
               callback=lambda row: seen.append(_blas())).fit(data)
        # every pool within the limit, the largest at it (a library built single-threaded
        # stays at 1)
        assert seen and all(max(sizes) == expected for sizes in seen)
    # past SMALL_PASSES rows x parameters, by default the cores
    assert fit_threads(1 << 14, 1 << 14) is None and fit_threads(500, 16) == 1
    with threadpool_limits(limits=1, user_api="blas"):  # a job's share is never raised
        seen = []
        IPower(policy="softmax", iterations=1, callback=lambda row: seen.append(_blas())).fit(data)
        assert seen and all(max(sizes) == 1 for sizes in seen)
    with blas_threads(1):
        assert set(_blas()) == {1}
    with pytest.raises(ParameterError, match="n_threads = 0"):
        IPower(policy="softmax", n_threads=0).fit(data)


def test_the_pools_are_scanned_again_once_a_module_is_imported(monkeypatch):
    """The scan of the loaded BLAS libraries is kept until a module is imported (one may
    link a new library): against threadpoolctl's own scan, inside and after a limit."""
    import sys
    import types

    from ipower_cvx import _threads

    before = _blas()
    pools = _threads._blas_pools()
    assert _threads._blas_pools() is pools
    assert sorted(p.num_threads for p in pools.lib_controllers) == sorted(before)
    monkeypatch.setitem(sys.modules, "ipower_cvx_test_new_module", types.ModuleType("new"))
    assert _threads._blas_pools() is not pools
    with blas_threads(1):
        assert set(_blas()) <= {1}
    assert _blas() == before


def test_a_local_clusters_workers_share_the_cores(tmp_path):
    pytest.importorskip("distributed")
    from ipower_cvx.datapass import open_source

    sim = BanditSimulator("softmax", 3, 4, 100, seed=0)
    sim.sample(400, 1).to_parquet(tmp_path / "logs.parquet", index=False)
    source = open_source(tmp_path / "logs.parquet", scheduler="local", workers=2)
    try:
        found = source.client.run(lambda: os.environ.get("OPENBLAS_NUM_THREADS"))
        assert sorted(found.values()) == [str(share(2))] * 2
    finally:
        source.close()
    assert np.isfinite(share(2))


def test_auto_gives_up_the_cores_other_work_keeps_busy_and_takes_them_back(monkeypatch):
    """The rule on given load samples (wall, machine busy, own CPU seconds): others' cores are
    the machine's busy time less this process's own, over the wall time."""
    from ipower_cvx import _threads
    from ipower_cvx._threads import Adaptive

    samples = iter([(0.0, 0.0, 0.0),
                    (1.0, 2.0, 1.0),    # others kept 1 core busy: 3 cores -> 2
                    (1.1, 2.1, 1.05),   # 0.1 s: too short to tell, nothing changes
                    (2.0, 5.0, 1.2),    # since t = 1: others 2.8 cores busy -> 1 (never 0)
                    (3.0, 5.3, 1.4),    # others 0.1: every core back
                    (4.0, 6.6, 2.0)])   # others 0.7: floor(3 - 0.7 + 0.3) = 2
    monkeypatch.setattr(Adaptive, "_sample", staticmethod(lambda: next(samples)))
    adaptive = Adaptive(3)
    limits, applied = [], []
    monkeypatch.setattr(_threads, "_blas_pools", lambda: type(
        "Pools", (), {"limit": lambda self, limits: applied.append(limits)})())
    for _ in range(5):
        adaptive.adjust()
        limits.append(adaptive.threads)
    assert limits == [2, 2, 1, 3, 2]
    assert applied == [2, 1, 3, 2]  # the pools are resized at each change, and only then


@pytest.mark.skipif(cores() < 2 or not _blas() or not os.path.exists("/proc/stat"),
                    reason="needs two cores, a BLAS threadpoolctl controls and /proc/stat")
def test_auto_shrinks_the_pool_beside_a_busy_loop_and_a_count_is_kept():
    """A busy loop beside the fit: with 'auto' the pool drops below the cores at some row
    once the load is measured; a count given is kept whatever the load (not timed: the sizes
    the fit ran with, observed from inside it)."""
    import subprocess
    import sys
    import time

    sim = BanditSimulator("softmax", 6, 10, 400, seed=0)
    data = LoggedData.from_frame(sim.sample(20_000, 1))
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    seen: list[int] = []
    fixed: list[int] = []
    try:
        time.sleep(0.3)  # the loop is running before the fit starts
        IPower(policy="softmax", iterations=6, n_threads="auto",
               callback=lambda row: seen.append(max(_blas()))).fit(data)
        IPower(policy="softmax", iterations=2, n_threads=cores(),
               callback=lambda row: fixed.append(max(_blas()))).fit(data)
    finally:
        busy.kill()
        busy.wait()
    assert len(seen) == 7 and min(seen[1:]) <= cores() - 1, seen
    assert set(fixed) == {cores()}
