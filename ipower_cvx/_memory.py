"""How much memory the machine has available, for the guards that refuse or stream a job
before it is killed for lack of it."""

from __future__ import annotations

import math
import os

from .errors import ParameterError


#: an environment variable that caps the memory ipower_cvx counts on (bytes, or with a
#: K, M, G suffix): for a machine shared with other jobs, and for tests of a small machine
LIMIT_VARIABLE = "IPOWER_CVX_MEMORY"


def available_bytes() -> int:
    """Memory available to new allocations: MemAvailable from /proc/meminfo (Linux), else the
    free physical pages; at most ``$IPOWER_CVX_MEMORY`` when that is set."""
    limit = os.environ.get(LIMIT_VARIABLE)
    if limit:
        units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
        scale = units.get(limit[-1].upper(), 1)
        try:
            number = float(limit[:-1] if scale > 1 else limit) * scale
        except ValueError:
            number = float("nan")
        if not (math.isfinite(number) and number > 0):
            raise ParameterError(f"{LIMIT_VARIABLE}={limit!r}: must be a positive, finite number "
                                 "of bytes, optionally with a K, M or G suffix")
        return min(int(number), _system_available())
    return _system_available()


def _system_available() -> int:
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 1 << 62  # unknown: never refuse
