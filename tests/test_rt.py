"""Deadline clock (no drift, overrun skipping), timing log statistics, graceful RT requests."""

from __future__ import annotations

import gc
import os
import time
from pathlib import Path

import numpy as np
import pytest

from shared import rt


class FakeTime:
    """Monotonic clock in ns whose sleep advances it by exactly the requested time plus a wake cost."""

    def __init__(self, start_ns: int = 1_000_000_000, wake_cost_ns: int = 0) -> None:
        self.now = start_ns
        self.wake_cost_ns = wake_cost_ns

    def clock_ns(self) -> int:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += round(s * 1e9) + self.wake_cost_ns


@pytest.mark.unit
def test_deadlines_are_absolute_with_fake_clock():
    ft = FakeTime(wake_cost_ns=70_000)
    clock = rt.DeadlineClock(0.003, clock_ns=ft.clock_ns, sleep=ft.sleep)
    clock.start(t0_ns=ft.now + 3_000_000)
    t0 = clock.t0_ns
    for k in range(1000):
        lateness = clock.wait()
        assert clock.k == k
        assert clock.deadline_ns == t0 + k * 3_000_000  # no accumulation of the wake cost
        assert lateness == 70_000
        ft.now += 500_000  # the tick's work
    assert clock.overruns == 0 and clock.skipped == 0


@pytest.mark.unit
def test_overrun_skips_to_next_future_deadline_and_counts():
    ft = FakeTime()
    clock = rt.DeadlineClock(0.003, clock_ns=ft.clock_ns, sleep=ft.sleep)
    clock.start(t0_ns=ft.now)
    clock.wait()  # k = 0
    ft.now += 7_500_000  # work overran 2.5 periods: deadlines 1 and 2 are gone
    lateness = clock.wait()
    assert clock.k == 3 and clock.deadline_ns == clock.t0_ns + 3 * 3_000_000
    assert lateness == 0
    assert clock.overruns == 1 and clock.skipped == 2
    clock.wait()
    assert clock.k == 4 and clock.overruns == 1


@pytest.mark.unit
def test_late_ok_serves_a_deadline_passed_less_than_that_ago():
    ft = FakeTime()
    clock = rt.DeadlineClock(0.001, clock_ns=ft.clock_ns, sleep=ft.sleep, late_ok_s=0.001)
    clock.start(t0_ns=ft.now)
    clock.wait()  # k = 0
    ft.now += 1_300_000  # the step's work ran 0.3 ms into deadline 1
    lateness = clock.wait()
    assert clock.k == 1 and lateness == 300_000  # served late, not skipped
    assert clock.overruns == 1 and clock.skipped == 0
    ft.now += 200_000
    assert clock.wait() == 0 and clock.k == 2  # back on the grid: deadline 2 at 2 ms
    ft.now += 3_500_000  # a stall: now 5.5 ms, deadlines 3 and 4 are more than 1 ms behind
    lateness = clock.wait()
    assert clock.k == 5 and lateness == 500_000
    assert clock.overruns == 2 and clock.skipped == 2
    with pytest.raises(ValueError):
        rt.DeadlineClock(0.001, late_ok_s=-1.0)


@pytest.mark.unit
def test_spin_wait_wakes_at_the_deadline_with_fake_clock():
    ft = FakeTime()
    calls = []

    def clock_ns() -> int:
        calls.append(ft.now)
        ft.now += 1_000  # every clock read costs 1 us, so the spin ends
        return ft.now

    clock = rt.DeadlineClock(0.003, spin_us=200.0, clock_ns=clock_ns, sleep=ft.sleep)
    clock.start(t0_ns=ft.now + 3_000_000)
    lateness = clock.wait()
    assert 0 <= lateness <= 2_000  # spin resolution: one clock read (plus the final read)
    assert len(calls) > 100  # it did spin for ~200 us


@pytest.mark.unit
def test_real_clock_has_no_drift():
    """Mean period over N ticks equals the period: wake_N - wake_0 = N P + (lateness_N - lateness_0)."""
    period_s, n = 0.003, 400
    clock = rt.DeadlineClock(period_s)
    clock.start()
    lateness_ns = np.empty(n, dtype=np.int64)
    wake_ns = np.empty(n, dtype=np.int64)
    for i in range(n):
        lateness_ns[i] = clock.wait()
        wake_ns[i] = time.monotonic_ns()
    ticks = clock.k  # skipped deadlines (host stalls) count as periods
    mean_period_s = (wake_ns[-1] - wake_ns[0]) / ticks * 1e-9
    # the only deviation allowed is the difference of two wake-up latenesses spread over N ticks
    bound_s = (abs(int(lateness_ns[-1]) - int(lateness_ns[0])) + 200_000) / ticks * 1e-9
    assert abs(mean_period_s - period_s) <= bound_s
    assert abs(mean_period_s - period_s) / period_s < 0.02  # a relative sleep(period) drifts ~8% here
    assert np.all(lateness_ns >= 0)
    assert clock.k == n - 1 + clock.skipped


@pytest.mark.unit
def test_timing_log_percentiles_and_ring():
    log = rt.TimingLog(capacity=1000)
    values = np.arange(1500, dtype=np.float64)
    for i, v in enumerate(values):
        log.record(
            i,
            lateness_us=v,
            compute_us=2 * v,
            joint_age_ms=0.5,
            tip_age_ms=-1.0 if i < 1200 else 10.0,
            overrun=(i % 100 == 0),
        )
    kept = values[-1000:]
    s = log.stats("lateness_us")
    assert s.n == 1000
    np.testing.assert_allclose([s.p50, s.p99, s.p999, s.max], np.percentile(kept, [50, 99, 99.9, 100]), rtol=1e-12)
    assert log.stats("compute_us").max == pytest.approx(2 * 1499)
    assert log.stats("tip_age_ms").n == 300  # "-1: no sample yet" is excluded
    assert log.overruns() == 10
    np.testing.assert_array_equal(log.values("lateness_us"), kept)


@pytest.mark.unit
def test_timing_log_drain_returns_each_record_once():
    log = rt.TimingLog(capacity=64)
    for i in range(30):
        log.record(i, float(i), 1.0)
    batch = log.drain()
    np.testing.assert_array_equal(batch["tick"], np.arange(30))
    assert log.pending() == 0
    for i in range(30, 40):
        log.record(i, float(i), 1.0)
    np.testing.assert_array_equal(log.drain()["tick"], np.arange(30, 40))
    assert len(log.drain()["tick"]) == 0


@pytest.mark.unit
def test_try_realtime_reports_refusal_without_raising():
    before = (os.sched_getscheduler(0), tuple(sorted(os.sched_getaffinity(0))))
    report = rt.try_realtime(priority=1000, cpu=4095)
    assert not report.fifo_granted and report.priority is None
    assert not report.affinity_granted
    assert len(report.errors) == 2
    assert "priority 1000" in report.errors[0] and "cpu 4095" in report.errors[1]
    assert (os.sched_getscheduler(0), tuple(sorted(os.sched_getaffinity(0)))) == before
    assert "refused" in report.summary()


@pytest.mark.unit
def test_try_realtime_affinity_granted_and_restored():
    cpus = tuple(sorted(os.sched_getaffinity(0)))
    try:
        report = rt.try_realtime(priority=None, cpu=cpus[-1])
        assert report.affinity_granted and report.cpus == (cpus[-1],)
        assert report.errors == ()
    finally:
        rt.reset_scheduling(cpus)
    assert tuple(sorted(os.sched_getaffinity(0))) == cpus


@pytest.mark.live
def test_threads_to_fifo_reaches_threads_started_before(tmp_path):
    """Threads that exist before the call (Zenoh's, where callbacks run) are put under SCHED_FIFO
    too; refusals are counted, never raised. In a child process: the test runner stays as it is."""
    import subprocess
    import sys

    code = (
        "import os, threading, time\n"
        "from shared import rt\n"
        "ev = threading.Event(); ids = []\n"
        "t = threading.Thread(target=lambda: (ids.append(threading.get_native_id()), ev.wait(10))); t.start()\n"
        "while not ids: time.sleep(0.001)\n"
        "print(*rt.threads_to_fifo(5000))\n"
        "changed, refused = rt.threads_to_fifo(10)\n"
        "print(changed, refused, os.sched_getscheduler(ids[0]) == os.SCHED_FIFO)\n"
        "ev.set(); t.join()\n"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    bad, ok = out.stdout.splitlines()
    assert bad.split()[0] == "0" and int(bad.split()[1]) >= 2  # an invalid priority: every thread refused
    changed, refused, helper_fifo = ok.split()
    assert int(changed) + int(refused) >= 2
    if int(changed) == 0:
        pytest.skip("SCHED_FIFO not permitted here")
    assert helper_fifo == "True"


@pytest.mark.unit
def test_freeze_gc_moves_objects_to_permanent_generation():
    try:
        report = rt.freeze_gc(disable=True)
        assert report.frozen_objects > 1000 and not gc.isenabled()
    finally:
        rt.unfreeze_gc()
    assert gc.isenabled() and gc.get_freeze_count() == 0


@pytest.mark.unit
def test_percentiles_of_empty_is_nan():
    p = rt.percentiles(np.array([]))
    assert p.n == 0 and np.isnan(p.p50)
