"""How much memory the machine has available, for the guards that refuse or stream a job
before it is killed for lack of it."""

from __future__ import annotations

import os


def available_bytes() -> int:
    """Memory available to new allocations: MemAvailable from /proc/meminfo (Linux), else the
    free physical pages; the tests replace this function to simulate a small machine."""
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
