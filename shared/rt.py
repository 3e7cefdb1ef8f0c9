"""Real-time loop support: scheduling requests that degrade gracefully, gc freezing, an absolute
deadline clock and a preallocated per-tick timing log.

The periodic loops (the plant's 1 ms physics steps, which set the pace of the 3 ms
control periods of paper §4.3; the camera's 60 Hz; the benchmark's bare loop) sleep to
absolute monotonic deadlines ``deadline_k = t0 + k * period`` so they never drift (a
relative ``sleep(period)`` drifts by the work time plus the wake-up cost, measured 8%
on this machine). When
a tick's work overruns the next deadline, the clock skips to the first deadline
still in the future and counts the skipped periods instead of running a burst of
late ticks.

Optional hybrid wait (``spin_us`` > 0): sleep until ``spin_us`` before the deadline,
then spin on the clock. It cuts the median lateness to ~0 but burns ``spin_us`` of
CPU every period; on a 2-core machine that CPU belongs to the other services. See
``bench/bench_zenoh.py --parts loop`` and the README for the measured decision
(default: no spin).
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypedDict

import numpy as np

PERCENTILES = (50.0, 99.0, 99.9)


@dataclass(frozen=True)
class RealtimeReport:
    """What :func:`try_realtime` asked for and what the kernel granted."""

    requested_priority: int | None
    requested_cpu: int | None
    fifo_granted: bool
    priority: int | None
    affinity_granted: bool
    cpus: tuple[int, ...]
    errors: tuple[str, ...] = ()

    def summary(self) -> str:
        sched = f"SCHED_FIFO {self.priority}" if self.fifo_granted else "SCHED_OTHER"
        text = f"{sched}, cpus {list(self.cpus)}"
        return text + (f" (refused: {'; '.join(self.errors)})" if self.errors else "")


def _current_cpus() -> tuple[int, ...]:
    try:
        return tuple(sorted(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return ()


def try_realtime(priority: int | None = 80, cpu: int | None = None) -> RealtimeReport:
    """Ask for SCHED_FIFO at ``priority`` and pinning to ``cpu`` for the calling process; never raises.

    ``None`` skips that request. Refusals (no permission, invalid priority or CPU,
    platform without the call) are reported in ``errors`` and leave the process as it was.
    """
    errors: list[str] = []
    fifo = False
    granted_priority: int | None = None
    if priority is not None:
        try:
            lo = os.sched_get_priority_min(os.SCHED_FIFO)
            hi = os.sched_get_priority_max(os.SCHED_FIFO)
            if not lo <= int(priority) <= hi:
                errors.append(f"SCHED_FIFO priority {priority} outside [{lo}, {hi}]")
            else:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
                fifo = os.sched_getscheduler(0) == os.SCHED_FIFO
                granted_priority = os.sched_getparam(0).sched_priority if fifo else None
        except (AttributeError, OSError, ValueError, TypeError, OverflowError) as exc:
            errors.append(f"SCHED_FIFO {priority}: {type(exc).__name__}: {exc}")
    affinity = False
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {int(cpu)})
            affinity = _current_cpus() == (int(cpu),)
        except (AttributeError, OSError, ValueError, TypeError, OverflowError) as exc:
            errors.append(f"affinity cpu {cpu}: {type(exc).__name__}: {exc}")
    return RealtimeReport(priority, cpu, fifo, granted_priority, affinity, _current_cpus(), tuple(errors))


ZENOH_THREAD_PREFIXES: tuple[str, ...] = ("acc-", "app-", "net-", "rx-", "tx-")
"""The names (``/proc/<tid>/comm``) of Zenoh's runtime threads, where subscriber callbacks run."""


def threads_to_fifo(priority: int, prefixes: tuple[str, ...] | None = None) -> tuple[int, int]:
    """Put every thread of this process (``/proc/self/task``) under SCHED_FIFO ``priority``.

    For a service whose Zenoh threads (where the subscriber callbacks run) were started
    before the main thread asked for SCHED_FIFO: without this they stay SCHED_OTHER and a
    busy core delays every message the loop is waiting for. With ``prefixes``, only the threads whose
    name starts with one (:data:`ZENOH_THREAD_PREFIXES`: a tool's callbacks, not its main thread).
    Returns ``(changed, refused)``; never raises (Linux only: elsewhere ``(0, 0)``).
    """
    changed = refused = 0
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return 0, 0
    for tid in tids:
        if prefixes is not None and not _thread_name(tid).startswith(prefixes):
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(priority)))
            changed += 1
        except (AttributeError, OSError, ValueError, OverflowError):
            refused += 1
    return changed, refused


def _thread_name(tid: int) -> str:
    try:
        with open(f"/proc/self/task/{tid}/comm") as f:
            return f.read().strip()
    except OSError:
        return ""


def enter_realtime(priority: int, log: logging.Logger) -> RealtimeReport:
    """A service's real-time start: SCHED_FIFO ``priority`` for the calling thread and, when
    granted, for the process's Zenoh threads too (:func:`threads_to_fifo`), the shorter GIL
    switch interval (:func:`shorten_gil_switch_interval`); logs what was granted. Never raises."""
    report = try_realtime(priority)
    if report.fifo_granted:
        log.info("Zenoh threads to SCHED_FIFO %d: %d changed, %d refused", priority, *threads_to_fifo(priority))
    shorten_gil_switch_interval()
    log.info("scheduling: %s", report.summary())
    return report


def reset_scheduling(cpus: tuple[int, ...] | None = None) -> None:
    """Back to SCHED_OTHER (and to ``cpus`` if given); errors are ignored like in try_realtime."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if cpus:
        with contextlib.suppress(AttributeError, OSError):
            os.sched_setaffinity(0, set(cpus))


@dataclass(frozen=True)
class GcReport:
    frozen_objects: int
    disabled: bool


def freeze_gc(disable: bool = False) -> GcReport:
    """Collect, then move every live object to the permanent generation (``gc.freeze``).

    After start-up the loop's collections then only scan objects allocated since, which
    keeps young collections short. ``disable=True`` also switches the collector off (only
    for loops that allocate no reference cycles); :func:`unfreeze_gc` undoes both.
    """
    gc.collect()
    gc.freeze()
    if disable:
        gc.disable()
    return GcReport(gc.get_freeze_count(), disable)


def unfreeze_gc() -> None:
    gc.unfreeze()
    gc.enable()


class DeadlineClock:
    """Sleeps to absolute monotonic deadlines ``t0 + k * period`` (no drift), measuring lateness.

    Use: ``clock.start()`` once, then each tick ``lateness_ns = clock.wait()`` followed by the
    work. ``k`` is the index of the deadline just waited for. If the work overran so that
    the next deadline has already passed when ``wait`` is called, the clock skips to the
    first future deadline: ``overruns`` counts such events, ``skipped`` the periods lost.
    ``spin_us`` > 0 selects the hybrid wait (sleep, then spin the last ``spin_us``).
    ``late_ok_s`` > 0: a deadline that passed less than this long ago is still served
    (the tick runs late, at once) instead of skipped; only deadlines further behind are
    skipped. The plant uses one period, so a step that ends a little after the next
    step's deadline costs lateness, not a step of sim time.
    """

    def __init__(
        self,
        period_s: float,
        spin_us: float = 0.0,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
        late_ok_s: float = 0.0,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if not late_ok_s >= 0:
            raise ValueError(f"late_ok_s must be >= 0, got {late_ok_s}")
        self.period_ns = round(period_s * 1e9)
        self.late_ok_ns = round(late_ok_s * 1e9)
        self.spin_ns = int(spin_us * 1e3)
        self._clock_ns = clock_ns
        self._sleep = sleep
        self.t0_ns = 0
        self.k = -1
        self.overruns = 0
        self.skipped = 0
        self.deadline_ns = 0

    def start(self, t0_ns: int | None = None) -> None:
        """Set deadline 0 to ``t0_ns`` (default: one period from now)."""
        self.t0_ns = self._clock_ns() + self.period_ns if t0_ns is None else int(t0_ns)
        self.k = -1
        self.overruns = 0
        self.skipped = 0

    def wait(self) -> int:
        """Sleep to the next deadline; return the wake-up lateness (ns, wake minus deadline)."""
        k = self.k + 1
        period = self.period_ns
        deadline = self.t0_ns + k * period
        now = self._clock_ns()
        if now > deadline:
            self.overruns += 1
            if now - deadline >= self.late_ok_ns:
                # skip to the first deadline that is in the future, or less than late_ok behind
                missed = (now - deadline - self.late_ok_ns) // period + 1
                k += missed
                deadline += missed * period
                self.skipped += missed
        remaining = deadline - now - self.spin_ns
        if remaining > 0:
            self._sleep(remaining * 1e-9)
        if self.spin_ns:
            clock = self._clock_ns
            while clock() < deadline:
                pass
        wake = self._clock_ns()
        self.k = k
        self.deadline_ns = deadline
        return wake - deadline


@dataclass(frozen=True)
class Percentiles:
    """p50, p99, p99.9, max and mean of one figure over ``n`` samples (units of the figure)."""

    n: int
    p50: float
    p99: float
    p999: float
    max: float
    mean: float

    def as_dict(self) -> dict[str, float]:
        return {"n": self.n, "p50": self.p50, "p99": self.p99, "p99.9": self.p999, "max": self.max, "mean": self.mean}


def deadline_misses(
    lateness_us: np.ndarray, compute_us: np.ndarray, overrun: np.ndarray, period_s: float, lockstep: bool = False
) -> np.ndarray:
    """Which ticks of a controller's timing record (:class:`TimingLog`, (n,) each) missed their deadline,
    (n,) bool: in real time, a tick whose torques went out more than one period ``period_s`` after its
    release (``lateness_us + compute_us``: release to wake-up to torques out, on the controller's clock)
    or that the controller flagged as an ``overrun`` (the same test on its ns clock); in ``lockstep``
    none (the plant waits for every period's torques: there is no deadline). The one definition of the
    ``handover up`` summary and the timing report."""
    flagged = np.asarray(overrun, dtype=bool)
    if lockstep:
        return np.zeros(flagged.shape, dtype=bool)
    return flagged | (np.asarray(lateness_us, dtype=np.float64) + np.asarray(compute_us) > period_s * 1e6)


def percentiles(values: np.ndarray) -> Percentiles:
    """Percentiles of a 1-D array (NaN figures when empty)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        nan = float("nan")
        return Percentiles(0, nan, nan, nan, nan, nan)
    p50, p99, p999 = np.percentile(v, PERCENTILES)
    return Percentiles(int(v.size), float(p50), float(p99), float(p999), float(v.max()), float(v.mean()))


FIGURES = ("lateness_us", "compute_us", "joint_age_ms", "tip_age_ms")


class TimingBatch(TypedDict):
    """The records of :meth:`TimingLog.drain`, one entry per tick (n,): the fields of a
    :class:`~shared.messages.ControllerTiming` but its header."""

    tick: np.ndarray
    overrun: np.ndarray
    lateness_us: np.ndarray
    compute_us: np.ndarray
    joint_age_ms: np.ndarray
    tip_age_ms: np.ndarray


@dataclass
class TimingLog:
    """Preallocated ring buffer of per-tick figures; ``record`` allocates nothing.

    Arrays (``capacity``,): ``tick`` int64, ``lateness_us``, ``compute_us``,
    ``joint_age_ms``, ``tip_age_ms`` float64 (ages -1 when no sample yet), ``overrun`` bool.
    Statistics cover the last ``min(count, capacity)`` ticks.
    """

    capacity: int = 100_000
    count: int = 0
    tick: np.ndarray = field(init=False)
    lateness_us: np.ndarray = field(init=False)
    compute_us: np.ndarray = field(init=False)
    joint_age_ms: np.ndarray = field(init=False)
    tip_age_ms: np.ndarray = field(init=False)
    overrun: np.ndarray = field(init=False)
    _drained: int = 0

    def __post_init__(self) -> None:
        if self.capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.tick = np.zeros(self.capacity, dtype=np.int64)
        for name in FIGURES:
            setattr(self, name, np.zeros(self.capacity, dtype=np.float64))
        self.overrun = np.zeros(self.capacity, dtype=np.bool_)

    def record(
        self,
        tick: int,
        lateness_us: float,
        compute_us: float,
        joint_age_ms: float = -1.0,
        tip_age_ms: float = -1.0,
        overrun: bool = False,
    ) -> None:
        i = self.count % self.capacity
        self.tick[i] = tick
        self.lateness_us[i] = lateness_us
        self.compute_us[i] = compute_us
        self.joint_age_ms[i] = joint_age_ms
        self.tip_age_ms[i] = tip_age_ms
        self.overrun[i] = overrun
        self.count += 1

    def _window(self, start: int) -> np.ndarray:
        """Ring indices of records ``start .. count-1`` (oldest first), clipped to capacity."""
        start = max(start, self.count - self.capacity)
        return np.arange(start, self.count) % self.capacity

    def values(self, name: str) -> np.ndarray:
        """The retained values of figure ``name``, oldest first (a copy)."""
        return getattr(self, name)[self._window(0)]

    def stats(self, name: str) -> Percentiles:
        v = self.values(name)
        if name.endswith("_age_ms"):
            v = v[v >= 0.0]
        return percentiles(v)

    def overruns(self) -> int:
        return int(self.overrun[self._window(0)].sum())

    def pending(self) -> int:
        """Records not yet returned by :meth:`drain`."""
        return self.count - self._drained

    def drain(self) -> TimingBatch:
        """Copies of the records since the last drain (for a ControllerTiming batch)."""
        idx = self._window(self._drained)
        self._drained = self.count
        return TimingBatch(
            tick=self.tick[idx],
            overrun=self.overrun[idx],
            lateness_us=self.lateness_us[idx],
            compute_us=self.compute_us[idx],
            joint_age_ms=self.joint_age_ms[idx],
            tip_age_ms=self.tip_age_ms[idx],
        )

    def summary(self) -> dict[str, object]:
        """Percentiles of every figure and the overrun count (JSON-ready)."""
        out: dict[str, object] = {name: self.stats(name).as_dict() for name in FIGURES}
        out["ticks"] = self.count
        out["overruns"] = self.overruns()
        return out


GIL_SWITCH_INTERVAL_S = 0.0005
"""Real-time services hand the GIL over every 0.5 ms instead of Python's 5 ms, so a Zenoh
callback thread (a command arriving) is not held up by a whole 5 ms slice of the main loop's
Python work: the baselines note measured that delay on this machine."""


def shorten_gil_switch_interval(interval_s: float = GIL_SWITCH_INTERVAL_S) -> float:
    """Set ``sys.setswitchinterval``; returns the previous value."""
    import sys

    previous = sys.getswitchinterval()
    sys.setswitchinterval(interval_s)
    return previous


STOP_PRIORITY = 90
"""SCHED_FIFO priority of a supervisor's stopping path: above every service (vision 60, plant 70,
controller 80), so a busy real-time child on a starved CPU can never keep its supervisor from
stopping it (on one CPU, ``taskset -c 0``, a supervisor at normal priority never got to)."""


class AboveServices:
    """A context that lifts the calling thread above the services (SCHED_FIFO ``priority``) for as
    long as it lasts, its policy coming back on exit.

    Only the calling thread: a thread of the process that kept running above the services (a
    subscriber still decoding) would starve the very children being stopped, which need the CPU to
    exit. The other side of that choice is a priority inversion on the GIL: a normal-priority thread
    preempted by a service while it holds the GIL holds up the lifted thread too, so the caller first
    ends every thread's Python work it can (undeclares its subscribers) and waits in blocking system
    calls that take the GIL once per wake-up.

    Never raises: a refusal (no permission) leaves the thread as it was and is kept in ``refused``;
    ``granted`` says whether the priority was granted.
    """

    def __init__(self, priority: int = STOP_PRIORITY) -> None:
        self.priority = int(priority)
        self.granted = False
        self.refused = ""
        self._previous: tuple[int, int] | None = None  # (policy, priority) to restore

    def __enter__(self) -> AboveServices:
        try:
            previous = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
            self._previous, self.granted = previous, True
        except (AttributeError, OSError, ValueError, OverflowError) as exc:
            self.refused = f"SCHED_FIFO {self.priority}: {type(exc).__name__}: {exc}"
        return self

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            with contextlib.suppress(AttributeError, OSError, ValueError, OverflowError):
                os.sched_setscheduler(0, self._previous[0], os.sched_param(self._previous[1]))
            self._previous = None


def lift_process(pid: int, priority: int = STOP_PRIORITY - 1) -> int:
    """Put every thread of process ``pid`` under SCHED_FIFO ``priority``; the threads changed (0 when
    refused or gone). For a child already SIGKILLed: its threads run no user code any more, only the
    kernel's exit, which a busier real-time process could otherwise starve without end."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return 0
    changed = 0
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(priority)))
            changed += 1
        except (AttributeError, OSError, ValueError, OverflowError):
            pass
    return changed
