"""The typed errors of ipower_cvx.

Every error a user can cause or meet derives from :class:`IPowerError`, so a caller (the CLI
among them) can catch the whole family in one place and print one readable line.
"""

from __future__ import annotations


class IPowerError(Exception):
    """Base class of every error raised on purpose by ipower_cvx."""


class LogReadError(IPowerError, OSError):
    """A log file is missing, unreadable, or not Parquet."""


class StoreError(LogReadError):
    """A store failed, not the data: access denied, unreachable, no answer in time, or lost
    mid-read (the command exits 1, as for a failing cluster)."""


class LogValidationError(IPowerError, ValueError):
    """Logged data break a rule of the schema.

    Attributes
    ----------
    column : str
        The column (or argument) at fault.
    rule : str
        The rule that was broken, in words.
    n_bad : int
        How many rows break it (0 when the rule is about the table as a whole).
    first_row : int or None
        The first offending row, counted from 0 in the order of the input.
    """

    def __init__(self, column: str, rule: str, n_bad: int = 0, first_row: int | None = None):
        self.column, self.rule, self.n_bad, self.first_row = column, rule, n_bad, first_row
        where = ""
        if n_bad:
            where = (f": {n_bad} row{' breaks' if n_bad == 1 else 's break'} it, the first is "
                     f"row {first_row}")
        super().__init__(f"column '{column}': {rule}{where}")

    def __reduce__(self):  # picklable across processes (Dask, process pools)
        return type(self), (self.column, self.rule, self.n_bad, self.first_row)


class ParameterError(IPowerError, ValueError):
    """An argument breaks its rule (its name, value and the rule are in the message), or two
    arguments conflict."""


class MissingExtraError(IPowerError, ImportError):
    """An optional part needs an extra that is not installed (the message names it)."""


def install_hint(extra: str, packages: str) -> str:
    """How to install an optional extra: its packages by name, or the extra from a checkout
    (the package is installed from its repository, not from a registry)."""
    return f"pip install {packages} (from a checkout of ipower_cvx: pip install '.[{extra}]')"


class OutputError(IPowerError, OSError):
    """An output cannot be written: its folder is missing, it is not a regular file (a device,
    a FIFO), or the write failed (no space left, a file-size limit, a closed pipe)."""


class PolicyFileError(IPowerError, ValueError):
    """A saved policy is malformed, of an unknown family, or does not fit the data."""


class NotFittedError(IPowerError, AttributeError):
    """A learned attribute was read before ``fit`` was called."""


class SolverError(IPowerError, RuntimeError):
    """The inner convex program could not be solved to a verified optimum.

    Attributes
    ----------
    status : str
        The last status CVXPY reported (``infeasible``, ``unbounded``, ``optimal_inaccurate``,
        ``solver_error``, ...).
    advice : str
        What to change so that the next attempt can succeed.
    """

    def __init__(self, message: str, status: str, advice: str):
        self.message, self.status, self.advice = message, status, advice
        super().__init__(f"{message} (last status: {status}). {advice}")

    def __reduce__(self):  # picklable across processes (Dask, process pools)
        return type(self), (self.message, self.status, self.advice)


class ClusterError(IPowerError, RuntimeError):
    """The Dask cluster cannot run the passes: its scheduler cannot be reached or was lost, or
    no worker joined it in time."""


class BudgetError(IPowerError, ValueError):
    """No policy near the data meets the budget: the constrained inner program is infeasible.

    Attributes
    ----------
    budget : float
    cost_low, cost_high : float
        The range of per-rollout costs in the data.
    """

    def __init__(self, message: str, budget: float, cost_low: float, cost_high: float):
        self.message, self.budget, self.cost_low, self.cost_high = message, budget, cost_low, cost_high
        super().__init__(message)

    def __reduce__(self):
        return type(self), (self.message, self.budget, self.cost_low, self.cost_high)


class MemoryLimitError(IPowerError, MemoryError):
    """A job would need more memory than the machine has available.

    Attributes
    ----------
    what : str
        What needs the memory, in words (a log read into memory, a model of p parameters).
    needed, available : int
        Bytes: the estimate, and what the operating system reports as available.
    advice : str
        What to change.
    """

    def __init__(self, what: str, needed: int, available: int, advice: str):
        self.what, self.needed, self.available, self.advice = what, needed, available, advice
        super().__init__(f"{what} needs about {gib(needed)} of memory, {gib(available)} "
                         f"available: {advice}")

    def __reduce__(self):
        return type(self), (self.what, self.needed, self.available, self.advice)


def gib(n: int) -> str:
    for unit, size in (("GiB", 2**30), ("MiB", 2**20)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n / 2**10:.0f} KiB"


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (pyarrow's and Dask's run over several)."""
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]
