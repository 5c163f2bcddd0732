"""The cores this process may use, and what uses them: the BLAS pools a fit's linear algebra
runs in (sized to the cores, divided among jobs side by side), and independent work on a large
log (numpy and pyarrow release the GIL in their loops, so the columns of a log are converted
and checked by threads at once)."""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

#: below this many rows the work stays in the calling thread: starting threads would cost more
MIN_ROWS = 1 << 16


#: the variables that size the BLAS and OpenMP pools of a process that has not started yet
POOL_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def cores() -> int:
    """The cores this process may use: those its affinity allows, no more than its cgroup's
    CPU quota (a container's --cpus) rounded up."""
    try:
        allowed = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        allowed = os.cpu_count() or 1
    quota = _cgroup_quota()
    return max(1, min(allowed, math.ceil(quota))) if quota else allowed


def _cgroup_quota(root: Path = Path("/sys/fs/cgroup")) -> float | None:
    """The CPU quota of this process's cgroup, in cores (cgroup v2's cpu.max, or v1's cfs
    quota over its period); None without one."""
    v1 = root / "cpu"
    for read in (lambda: (root / "cpu.max").read_text().split(),
                 lambda: [(v1 / "cpu.cfs_quota_us").read_text().strip(),
                          (v1 / "cpu.cfs_period_us").read_text().strip()]):
        try:
            quota, period = read()
        except (OSError, ValueError):
            continue
        if quota in ("max", "-1"):
            return None
        try:
            return int(quota) / int(period)
        except (ValueError, ZeroDivisionError):
            return None
    return None


def share(jobs: int, threads: int | None = None) -> int:
    """The BLAS threads each of ``jobs`` processes side by side gets: the cores (or
    ``threads`` in all) divided among them, at least one each, so that together they never
    ask for more than there are."""
    return max(1, (threads or cores()) // max(1, jobs))


#: a fit whose passes read fewer rows x parameters than this runs its BLAS on one thread: the
#: products are too small for a second one to gain (measured on 2 cores, 2026-12-17, T = 5
#: fits: the Open Bandit sample 0.63 s on one, 0.69 s on two; K = 80, d = 23, 10^5 rows 99 s
#: and 105 s; logistic at 10^6 rows 3.6 s and 3.7 s), and beside other work two pools spin
#: against each other (the Open Bandit sample with one core busy: 0.63 s on one, 2.4 s on two)
SMALL_PASSES = 1 << 28


def fit_threads(rows: int, params: int) -> int | None:
    """The default BLAS pool of a fit over ``rows`` x ``params``: one thread for small passes
    (:data:`SMALL_PASSES`), else None (:func:`blas_threads`' default, the cores)."""
    return 1 if rows * params < SMALL_PASSES else None


_pools: tuple[int, Any] | None = None


def _blas_pools() -> Any:
    """threadpoolctl's controller of the loaded BLAS libraries, scanned again only once a
    module has been imported since the last scan (a BLAS library arrives with the extension
    module that links it). A scan of the loaded libraries took 3-5 ms: three a fit, 5% of a
    T = 5 fit on 10^6 logistic rows with rare rewards."""
    global _pools
    if _pools is None or _pools[0] != len(sys.modules):
        from threadpoolctl import ThreadpoolController

        _pools = (len(sys.modules), ThreadpoolController().select(user_api="blas"))
    return _pools[1]


@contextmanager
def blas_threads(threads: int | None = None) -> Iterator[int]:
    """The BLAS pools (OpenBLAS, MKL, BLIS) limited to ``threads`` inside the block
    (threadpoolctl); by default to the cores this process may use, and never above the largest
    pool's size (a job's share, once set): a pool larger than the cores spins against itself
    and whatever else runs. Yields the limit."""
    pools = _blas_pools()
    if threads is None:
        sizes = [pool.num_threads for pool in pools.lib_controllers]
        threads = min(cores(), max(sizes, default=cores()))
    with pools.limit(limits=threads):
        yield threads


#: the shortest interval the load is measured over
MEASURED_SECONDS = 0.25


class Adaptive:
    """The fit's BLAS pool (threadpoolctl), resized at each outer iteration to the cores that
    other processes left free since the last one: the machine's busy time (/proc/stat) less
    this process's own (os.times), over the wall time. Two pools on two cores spin against each
    other (OpenBLAS waits busily), so a core that other work keeps busy is given up until it is
    free again. Where /proc/stat cannot be read, the pool stays at the cores."""

    def __init__(self, most: int):
        self.most = most
        self._last = self._sample()
        self.threads = most

    @staticmethod
    def _sample() -> tuple[float, float, float] | None:
        """(wall seconds, the machine's busy CPU seconds, this process's CPU seconds)."""
        try:
            fields = [float(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        except (OSError, ValueError):
            return None
        ticks = os.sysconf("SC_CLK_TCK")
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)  # idle and iowait
        own = os.times()
        return time.monotonic(), (sum(fields[:8]) - idle) / ticks, own.user + own.system

    def adjust(self, _row: Any = None) -> None:
        """Size the pool to the cores that other work left free since the last call."""
        now = self._sample()
        if now is None or self._last is None or now[0] - self._last[0] < MEASURED_SECONDS:
            return  # too short to tell (the counters tick every 10 ms): measured later
        wall = now[0] - self._last[0]
        others = ((now[1] - self._last[1]) - (now[2] - self._last[2])) / wall
        self._last = now
        # a core is taken back only once others leave it clearly free (under 0.3 busy)
        threads = max(1, min(self.most, math.floor(self.most - max(others, 0.0) + 0.3)))
        if threads != self.threads:
            _blas_pools().limit(limits=threads)
            self.threads = threads


def pool_environment(threads: int) -> dict[str, str]:
    """The environment that sizes a new process's pools at ``threads`` (for Dask's worker
    processes, which start before any of our code runs in them)."""
    return {name: str(threads) for name in POOL_VARIABLES}


class Tasks:
    """Calls run side by side on the cores when ``rows`` makes it worth it, else at once in
    the calling thread. The queue is first in, first out: by the time a call starts, every
    call submitted before it has started, so a call may wait on an earlier one's result
    (never on a later one's). A failure is raised by ``result()``, so reading the results
    in a fixed order reports the first failure in that order."""

    def __init__(self, rows: int):
        parallel = rows >= MIN_ROWS and cores() > 1
        self._pool = ThreadPoolExecutor(cores()) if parallel else None

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        if self._pool is not None:
            return self._pool.submit(fn, *args)
        done: Future[T] = Future()
        try:
            done.set_result(fn(*args))
        except BaseException as exc:  # raised again by result(), as from a thread
            done.set_exception(exc)
        return done

    def __enter__(self) -> Tasks:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
