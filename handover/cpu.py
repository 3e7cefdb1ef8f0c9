"""CPU use of processes over an interval, in cores: CPU seconds (user + system) per wall second.

:func:`process_cpu_s` reads ``/proc/<pid>/stat`` (``utime + stime`` in clock ticks, every
thread of the process), :func:`own_cpu_s` this process's (``os.times()``). :func:`sample`
takes both for named processes at one instant; :func:`cpu_cores` turns two samples into
each process's cores (1.0: one core busy for the whole interval) and their ``total``.
Linux only (``/proc``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def process_cpu_s(pid: int) -> float:
    """CPU seconds process ``pid`` has used so far; OSError if it is gone."""
    with open(f"/proc/{pid}/stat", "rb") as f:
        stat = f.read()
    fields = stat[stat.rindex(b")") + 2 :].split()  # after the command name, which may hold spaces
    return (int(fields[11]) + int(fields[12])) * _TICK_S  # fields 14, 15 of proc(5): utime, stime


def own_cpu_s() -> float:
    """CPU seconds this process (all its threads) has used so far."""
    t = os.times()
    return t.user + t.system


@dataclass(frozen=True)
class CpuSample:
    """CPU seconds of named processes (None: gone) at monotonic time ``t_s``."""

    t_s: float
    cpu_s: dict[str, float | None]


def sample(pids: dict[str, int | None]) -> CpuSample:
    """CPU seconds now of each named process; pid None means this process."""
    cpu: dict[str, float | None] = {}
    for name, pid in pids.items():
        try:
            cpu[name] = own_cpu_s() if pid is None else process_cpu_s(pid)
        except OSError:
            cpu[name] = None
    return CpuSample(time.monotonic(), cpu)


def cpu_cores(start: CpuSample, end: CpuSample) -> dict[str, float | None]:
    """Each process's CPU seconds over the wall seconds between the samples (None if it was gone at
    either), rounded to 3 decimals, and ``total``, the sum of the others."""
    wall_s = end.t_s - start.t_s
    cores: dict[str, float | None] = {}
    for name, c0 in start.cpu_s.items():
        c1 = end.cpu_s.get(name)
        cores[name] = None if c0 is None or c1 is None or wall_s <= 0.0 else (c1 - c0) / wall_s
    cores["total"] = sum(v for v in cores.values() if v is not None)
    return {name: None if v is None else round(v, 3) for name, v in cores.items()}
