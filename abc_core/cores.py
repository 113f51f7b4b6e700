"""Torch threads from the cores a process owns: its share of those the machine's other work leaves free.

Oversubscribed threads spin against each other. On a 2-core machine, two processes of 2 threads each trained
20-25x slower than with 1 thread each; beside a job that kept both cores busy, one DAgger rollout worker given
both finished a rollout every 145 s, two workers of one thread each one every 8 s. So a process counts what else
is running before it picks."""

from __future__ import annotations

import os
import time


def _cpu_times() -> tuple[int, int]:
    """(busy, total) jiffies of all cores since boot, from /proc/stat."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:9]]  # user nice system idle iowait irq softirq steal
    return sum(fields) - fields[3] - fields[4], sum(fields)


def busy_cores(window_s: float = 0.2) -> float:
    """How many cores the machine kept busy over the next `window_s` seconds (0 where /proc/stat is not there)."""
    try:
        busy0, total0 = _cpu_times()
        time.sleep(window_s)
        busy1, total1 = _cpu_times()
    except OSError:
        return 0.0
    return (os.cpu_count() or 1) * (busy1 - busy0) / max(1, total1 - total0)


def free_cores() -> int:
    """The cores this process may run on (its affinity) that the machine's other work leaves free; at least 1."""
    owned = len(os.sched_getaffinity(0))
    return max(1, min(owned, (os.cpu_count() or owned) - round(busy_cores())))


def thread_share(processes: int = 1) -> int:
    """Torch threads for each of `processes` about to start here: their share of the free cores, at least 1."""
    return max(1, free_cores() // max(1, processes))
