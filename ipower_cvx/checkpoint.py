"""Resuming a long fit: the outer loop's state, written after every iteration.

Over a billion logged rows an outer iteration takes minutes, and the paper ran 50 and more.
With ``checkpoint=FILE`` (``fit --checkpoint FILE``) the loop writes, after each iteration,
everything it carries from one iteration to the next: the history's rows, every iterate's
parameters (the selection may return any of them), the anchor, each iterate's held-out
estimates, and why the loop stopped when it did. The file is written to a temporary name and
renamed, so Ctrl-C or SIGTERM at any moment leaves the last complete iteration.

A fit started with an existing checkpoint resumes from it when both are of the same fit:

* the same **settings**, all but ``iterations`` (and what cannot change the result: the
  checkpoint itself, a callback, the threads). The checkpoint holds them in plain JSON, so a
  refusal names the first that differs;
* the same **data**, fingerprinted by iteration 0's row: the start's estimates on every training
  row and, with a held-out part, on every held-out row (sums of weighted rewards, of their
  squares, of the weights), with the log's size and columns. The resumed fit computes that row
  anyway (its first pass) and refuses to go on unless it agrees to 1e-12, relative: a change
  of data moves these sums far more (a changed row moves them by its weighted reward over N),
  while the order of a sum's terms moves them by 1e-16.

Each inner step depends on its anchor alone, so a resumed fit takes the steps the straight fit
takes, and ends at the same parameters (tested to 1e-10). A checkpoint further on than
``iterations`` is refused; one whose fit had stopped (converged, ESS floor) returns as it was.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, fields, is_dataclass
from typing import Any

import numpy as np

from ._atomic import atomic_path
from .errors import ParameterError
from .estimates import Estimate
from .history import HistoryRow

#: what the checkpoint file says it is
FORMAT, VERSION = "ipower_cvx.checkpoint", 1
#: settings that do not change the fit's result, left out of the comparison
IGNORED = frozenset({"iterations", "checkpoint", "callback", "n_threads"})
#: iteration 0's estimates must agree to this, relative (see the module's docstring)
FINGERPRINT_RTOL = 1e-12
#: the history fields that are measurements of the run, not of the data
_RUN_FIELDS = frozenset({"solve_seconds", "passes"})
#: the history fields of the fit's settings, not saved: a resumed fit's rows take its own
_OF_THE_FIT = frozenset({"groups", "shown", "panels"})


def plain(value: Any) -> Any:
    """A setting as plain JSON: a policy its file's form, a sequence a list, a dataclass
    (a budget, a QTable) its repr, another object (an objective) its class and fields."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple, np.ndarray)):
        return [plain(v) for v in value]
    if callable(getattr(value, "to_dict", None)):
        return value.to_dict()
    if is_dataclass(value) or not hasattr(value, "__dict__"):
        return repr(value)
    return {"class": type(value).__qualname__,
            **{k: plain(v) for k, v in sorted(vars(value).items())}}


def settings_of(args: Any) -> dict[str, Any]:
    """The settings a checkpoint is of (see :data:`IGNORED`)."""
    return {f.name: plain(getattr(args, f.name)) for f in fields(args) if f.name not in IGNORED}


@dataclass
class Resumed:
    """What a checkpoint gives back to the loop."""

    rows: list[HistoryRow]
    path: list[np.ndarray]
    anchor: np.ndarray
    held_out: dict[tuple[int, str], Estimate]
    stopped: str | None  # why the loop had stopped, None when it had not


class Checkpoint:
    """The checkpoint file ``path`` of a fit with settings ``args`` on a log of ``n_steps``
    steps with these ``features``."""

    def __init__(self, path: Any, args: Any, n_steps: int, features: tuple[str, ...]):
        self.path = path
        self.settings = settings_of(args)
        self.data = {"n_steps": int(n_steps), "features": list(features)}

    # ------------------------------------------------------------ writing
    def save(self, rows: list[HistoryRow], path: list[np.ndarray], anchor: np.ndarray,
             held_out: dict[tuple[int, str], Estimate], stopped: str | None) -> None:
        """Write the loop's state atomically (a temporary file renamed onto ``path``)."""
        state = {"format": FORMAT, "version": VERSION, "settings": self.settings,
                 "data": self.data, "stopped": stopped,
                 "rows": [_row_dict(row) for row in rows],
                 "held_out": [[t, form, asdict(est)] for (t, form), est in held_out.items()]}
        with atomic_path(self.path) as tmp, open(tmp, "wb") as out:
            np.savez(out, state=np.frombuffer(json.dumps(state).encode(), dtype=np.uint8),
                     path=np.array(path), anchor=np.asarray(anchor))

    # ------------------------------------------------------------ reading
    def resume(self, start: HistoryRow, iterations: int) -> Resumed | None:
        """The state to resume from, None when there is no checkpoint yet; ``start`` is this
        fit's own iteration 0, the data's fingerprint. A checkpoint of another fit is a
        :class:`ParameterError` that names what differs."""
        if not os.path.exists(self.path):
            return None
        try:
            with np.load(self.path, allow_pickle=False) as saved:
                state = json.loads(saved["state"].tobytes().decode())
                path, anchor = saved["path"], saved["anchor"]
        except (OSError, ValueError, KeyError, UnicodeDecodeError) as exc:
            raise ParameterError(f"checkpoint {self.path}: not a checkpoint this fit wrote "
                                 f"({type(exc).__name__}); remove it to start afresh") from None
        if not isinstance(state, dict) or state.get("format") != FORMAT or state.get(
                "version") != VERSION:
            raise ParameterError(f"checkpoint {self.path}: not a version-{VERSION} checkpoint")
        try:
            self._check_same(state, start)
            rows = [_row_from(spec, start) for spec in state["rows"]]
            held = {(int(t), form): Estimate(**est) for t, form, est in state["held_out"]}
            stopped = state["stopped"]
        except (KeyError, TypeError, AttributeError, IndexError) as exc:  # a file edited by hand
            raise ParameterError(f"checkpoint {self.path}: its {type(exc).__name__} ({exc}); "
                                 "remove it to start afresh") from None
        done = rows[-1].iteration
        if done > iterations:
            raise ParameterError(f"checkpoint {self.path} is {done} iterations in, iterations = "
                                 f"{iterations}: ask for at least {done}, or remove it")
        return Resumed(rows, list(path), anchor, held, stopped)

    def _check_same(self, state: dict, start: HistoryRow) -> None:
        theirs = state["settings"]
        for name in sorted(set(theirs) | set(self.settings)):
            if theirs.get(name) != self.settings.get(name):
                raise ParameterError(
                    f"checkpoint {self.path} is of another fit: it was made with {name} = "
                    f"{_short(theirs.get(name))}, this fit has {_short(self.settings.get(name))} "
                    "(only iterations may change); remove it to start afresh")
        for name, ours in self.data.items():
            if state["data"].get(name) != ours:
                raise ParameterError(f"checkpoint {self.path} is of other data: its {name} "
                                     f"{_short(state['data'].get(name))} there, "
                                     f"{_short(ours)} here")
        saved = state["rows"][0]
        for name, value in _row_dict(start).items():
            if name in _RUN_FIELDS or not isinstance(value, float):
                continue
            if not _close(value, saved.get(name)):
                raise ParameterError(
                    f"checkpoint {self.path} is of other data: the starting policy's {name} "
                    f"was {saved.get(name)!r} there, {value!r} on this log")


def _close(ours: float, theirs: Any) -> bool:
    if not isinstance(theirs, (int, float)) or theirs is True or theirs is False:
        return False
    if math.isnan(ours) or math.isnan(theirs):
        return math.isnan(ours) and math.isnan(theirs)
    return abs(ours - theirs) <= FINGERPRINT_RTOL * max(abs(ours), abs(theirs))


def _row_dict(row: HistoryRow) -> dict[str, Any]:
    return {f.name: getattr(row, f.name) for f in fields(row) if f.name not in _OF_THE_FIT}


def _row_from(spec: dict[str, Any], like: HistoryRow) -> HistoryRow:
    """A saved row, with this fit's groups, table columns and panels (settings equal)."""
    return HistoryRow(**spec, groups=like.groups, shown=like.shown, panels=like.panels)


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 80 else text[:77] + "..."
