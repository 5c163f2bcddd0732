"""Independent work on a large log, side by side on the machine's cores: numpy and pyarrow
release the GIL in their loops, so the columns of a log are converted and checked by threads
at once."""

from __future__ import annotations

import os
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar
from collections.abc import Callable

T = TypeVar("T")

#: below this many rows the work stays in the calling thread: starting threads would cost more
MIN_ROWS = 1 << 16


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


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
