"""Independent work on a large log, side by side on the machine's cores: numpy and pyarrow
release the GIL in their loops, so the columns of a log (or ranges of its rows) are converted
and checked by threads at once."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence, TypeVar

T = TypeVar("T")

#: below this many rows the work stays in the calling thread: starting threads would cost more
MIN_ROWS = 1 << 16


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def run_all(calls: Sequence[Callable[[], T]], rows: int) -> list[T]:
    """``[call() for call in calls]``, on threads when ``rows`` makes it worth it. A failure
    is raised as the loop would raise it: the first failing call's, in order."""
    if rows < MIN_ROWS or len(calls) < 2 or cores() < 2:
        return [call() for call in calls]
    with ThreadPoolExecutor(min(cores(), len(calls))) as pool:
        futures = [pool.submit(call) for call in calls]
        return [future.result() for future in futures]


def row_ranges(rows: int) -> list[tuple[int, int]]:
    """[start, stop) ranges splitting ``rows`` rows evenly over the cores (one range below
    :data:`MIN_ROWS`)."""
    parts = cores() if rows >= MIN_ROWS else 1
    bounds = [rows * k // parts for k in range(parts + 1)]
    return list(zip(bounds[:-1], bounds[1:]))
