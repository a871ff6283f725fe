"""What the benchmark scripts share: free loopback ports and a process's CPU time (Linux /proc).

The scripts run as ``python bench/<script>.py``, which puts this folder on ``sys.path``. The
free-port finder is the tests' own (``tests/ports.py``), so a benchmark and a test take their
port blocks the same way; the tests never import ``bench/``.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from ports import free_base

__all__ = ["cpu_s", "free_base", "steal_s"]

_TICK_HZ = os.sysconf("SC_CLK_TCK")


def steal_s(cpus: Iterable[int] | None = None) -> float:
    """Time the hypervisor kept these CPUs (all when None) from running this machine, s
    (``/proc/stat`` steal; 0 on bare metal). A tick can overrun for it whatever the loop does."""
    total = 0
    for line in Path("/proc/stat").read_text().splitlines():
        name, *values = line.split()
        if name.startswith("cpu") and name != "cpu" and (cpus is None or int(name[3:]) in cpus):
            total += int(values[7])
    return total / _TICK_HZ


def cpu_s(pid: int) -> float:
    """utime + stime of a process and of its running child processes (e.g. ``gcs serve``'s
    formation worker), s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    total = (int(fields[11]) + int(fields[12])) / _TICK_HZ
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            children = (task / "children").read_text().split()
        except OSError:
            continue  # the thread ended meanwhile
        for child in children:
            with contextlib.suppress(OSError):  # the child ended meanwhile
                total += cpu_s(int(child))
    return total
