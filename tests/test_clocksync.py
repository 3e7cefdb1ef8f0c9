"""Round-trip timing across two clocks (issue 11): the NTP-style offset estimate and the plant's
view of the loop, with the controller's clock offset by +-100 s (as another host, or a time
namespace, would have it), and the controller's own deadline, which never reads the plant's clock.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from handover.live.harness import loop_summary
from services.controller.realtime import RealtimeLoop
from services.plant.looptiming import LoopTiming
from shared.arms import Arm
from shared.clocksync import ClockOffset, round_trip
from shared.config import DEFAULTS
from shared.messages import TorqueCommand

pytestmark = pytest.mark.unit

OFFSETS_NS = (100_000_000_000, -100_000_000_000)
"""The issue's experiment: the controller's CLOCK_MONOTONIC 100 s ahead of, or behind, the plant's."""


def _trips(offset_ns: int, n: int, rng: np.random.Generator, up_us=(150.0, 900.0), down_us=(150.0, 900.0)):
    """``n`` round trips: uplink and downlink delays drawn independently (queueing: a floor plus
    an exponential tail), a controller residence of 0.3-1.2 ms; t2/t3 on the offset clock."""
    t1 = 1_000_000_000 + np.arange(n, dtype=np.int64) * 3_000_000
    up = (up_us[0] + rng.exponential(up_us[1] - up_us[0], n)) * 1e3
    down = (down_us[0] + rng.exponential(down_us[1] - down_us[0], n)) * 1e3
    res = rng.uniform(300e3, 1200e3, n)
    t2 = t1 + up.astype(np.int64) + offset_ns
    t3 = t2 + res.astype(np.int64)
    t4 = t3 - offset_ns + down.astype(np.int64)
    return t1, t2, t3, t4, up, down


def _plant_trip(trips, i: int, offset_ns: int, up_ns: int, down_ns: int, residence_ns: int = 1_200_000):
    """Make round trip ``i`` of ``_trips``'s arrays one with the legs given (ns), in place; its
    NTP offset is off by exactly ``(up_ns - down_ns) / 2``, its delay ``up_ns + down_ns``."""
    t1, t2, t3, t4, up, down = trips
    t2[i] = t1[i] + up_ns + offset_ns
    t3[i] = t2[i] + residence_ns
    t4[i] = t3[i] - offset_ns + down_ns
    up[i], down[i] = up_ns, down_ns


def test_one_round_trip_is_exact_for_symmetric_legs():
    rt = round_trip(1_000, 101_000 + 7_000, 601_000 + 7_000, 701_000)  # legs 100 us each way, offset +7 us
    assert rt.offset == 7_000 and rt.delay == 200_000 and rt.residence == 500_000 and rt.rtt == 700_000


@pytest.mark.parametrize("offset_ns", OFFSETS_NS)
def test_offset_estimate_within_its_bound_and_one_way_legs_recovered(offset_ns):
    """Every random trip has legs of 150 us or more; one in the last window has 110 us up and 170 us
    down (and the longest residence, so the least round trip is another's): the estimate is that
    sample's, off by exactly half its asymmetry, -30 us, and the bound is half its delay, 140 us. An
    estimator taking another sample (the newest, the least round trip, a mean) is off by more."""
    rng = np.random.default_rng(3)
    clock = ClockOffset(window=333)
    trips = _trips(offset_ns, 2000, rng)
    _plant_trip(trips, 1900, offset_ns, 110_000, 170_000)
    t1, t2, t3, t4, up, down = trips
    assert np.argmin(t4 - t1) != 1900  # the least round trip is not the least delay
    for a, b, c, d in zip(t1, t2, t3, t4):
        clock.add(int(a), int(b), int(c), int(d))
    err = clock.offset_ns - offset_ns
    # the error of an NTP sample is half the asymmetry of its legs, never more than half its delay
    assert err == -30_000 and clock.bound_ns == 140_000
    assert abs(err) <= clock.bound_ns
    up_est = np.array([clock.uplink_ns(int(a), int(b)) for a, b in zip(t1, t2)])
    assert np.abs(up_est - up).max() <= clock.bound_ns + 1.0  # within the bound, +-100 s notwithstanding
    assert abs(clock.downlink_ns(int(t3[-1]), int(t4[-1])) - down[-1]) <= clock.bound_ns + 1.0


def test_asymmetric_legs_bias_the_offset_by_half_the_asymmetry_and_no_more():
    """A 5 ms uplink and a 2 ms downlink (the issue's netem case the other way round): the offset is
    off by (5 - 2) / 2 ms, which the bound (half the delay) covers."""
    rng = np.random.default_rng(4)
    clock = ClockOffset(window=333)
    t1, t2, t3, t4, *_ = _trips(OFFSETS_NS[0], 500, rng, up_us=(5000.0, 5050.0), down_us=(2000.0, 2050.0))
    for a, b, c, d in zip(t1, t2, t3, t4):
        clock.add(int(a), int(b), int(c), int(d))
    assert clock.offset_ns - OFFSETS_NS[0] == pytest.approx(1.5e6, abs=60e3)
    assert abs(clock.offset_ns - OFFSETS_NS[0]) <= clock.bound_ns


def test_window_follows_a_drifting_clock_and_refuses_non_causal_trips():
    """A 20 ppm rate difference moves the offset 20 us per second: the 1 s window tracks it. The
    least-delay trip of the whole run is early (t = 0.03 s, symmetric 100 us legs), and the least of
    the last window (symmetric 120 us legs) is 0.3 s from the end: the estimate is the latter's offset,
    the drift then (194 us), exactly; the whole history's would be the drift at 0.03 s (0.6 us)."""
    rng = np.random.default_rng(5)
    clock = ClockOffset(window=333)
    trips = _trips(0, 3330, rng)  # 10 s
    early, late = 10, 3230
    _plant_trip(trips, early, 0, 100_000, 100_000)
    _plant_trip(trips, late, 0, 120_000, 120_000)
    t1, t2, t3, t4, *_ = trips
    drift = ((t2 - t1[0]) * 20e-6).astype(np.int64)
    t2, t3 = t2 + drift, t3 + drift
    for k, (a, b, c, d) in enumerate(zip(t1, t2, t3, t4)):
        clock.add(int(a), int(b), int(c), int(d))
        if k == early + 332:  # the early trip's last sample in the window
            assert clock.offset_ns == drift[early] and clock.bound_ns == 100_000
    assert clock.offset_ns == drift[late] and clock.bound_ns == 120_000
    assert drift[late] - drift[early] > 150e3  # what a whole-history least delay would be off by
    assert clock.add(10, 5, 4, 20) is None and clock.rejected == 1  # sent before it was received
    assert clock.samples == 3330


@pytest.mark.parametrize("offset_ns", OFFSETS_NS)
def test_plant_loop_timing_on_its_own_clock(offset_ns):
    """The plant's bookkeeping: round trip, residence, legs and in-time pairs do not see the offset."""
    loop = LoopTiming(100, offset_window=333)
    plant_ns = 5_000_000_000
    for k in range(1, 60):
        t1 = plant_ns + k * 3_000_000
        loop.sent(k, t1)
        t2 = t1 + 400_000 + offset_ns
        cmd = TorqueCommand(
            seq=k, t_sim_s=k * 0.003, arm=Arm.ARM1, k=k, tau=np.zeros(6), t_recv_ns=t2, t_mono_ns=t2 + 600_000
        )
        t4 = t1 + 1_400_000 + (2_500_000 if k % 10 == 0 else 0)  # every tenth pair late for its period
        loop.applied(k, k + 1 if k % 10 == 0 else k, cmd, t4)
    loop.sent(60, plant_ns + 60 * 3_000_000)  # period 60's pair overtaken by 61's
    loop.sent(61, plant_ns + 61 * 3_000_000)
    loop.applied(
        61,
        61,
        TorqueCommand(seq=61, t_sim_s=0.183, arm=Arm.ARM2, k=61, tau=np.zeros(6), t_recv_ns=0),
        plant_ns + 61 * 3_000_000 + 1_400_000,
    )  # no receive time given: timed, no NTP sample
    s = loop.summary()
    assert (s["pairs_in_time"], s["pairs_late"], s["pairs_overtaken"]) == (55, 5, 1)
    assert s["round_trips"] == 59 and s["rtt_us"]["n"] == 60
    assert s["rtt_us"]["p50"] == pytest.approx(1400.0) and s["rtt_us"]["max"] == pytest.approx(3900.0)
    assert s["residence_us"]["max"] == pytest.approx(600.0)
    assert s["clock_offset_ms"] == pytest.approx(offset_ns * 1e-6, abs=1e-3)
    assert s["uplink_us"]["p50"] == pytest.approx(400.0, abs=1.0)
    assert s["downlink_us"]["p50"] == pytest.approx(400.0, abs=1.0)
    record = loop.eval_record(np.zeros((62, 2, 6)), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0))
    assert record.applied_at[10] == 11 and record.applied_at[11] == 11 and record.applied_at[0] == -1
    # the harness's summary of that record, with the controller's ticks (lateness 50 us each)
    ticks = np.arange(0, 62)
    got = loop_summary(record, ticks, np.full(62, 50.0))
    assert (got["torque_pairs_late"], got["torque_pairs_timed"], got["torque_pairs_overtaken"]) == (5, 60, 1)
    assert got["clock_offset_ms"] == pytest.approx(offset_ns * 1e-6, abs=1e-3)
    assert got["joint_age_ms"]["p50"] == pytest.approx(0.45, abs=1e-3)  # uplink 400 us + lateness 50 us
    assert got["uplink_us"]["max"] == pytest.approx(400.0, abs=1.0)


def test_controller_deadline_is_one_period_after_the_release_on_its_clock():
    """The controller's tick bookkeeping reads only its own times (release, wake-up, end): a tick
    whose torques leave within one period of the release is in time, one later is an overrun.
    (With a real +-100 s clock offset: tests/test_rig_clocks.py.)"""
    period_ns = round(DEFAULTS.period_s * 1e9)
    node = SimpleNamespace(release_q=None, cfg=SimpleNamespace(run=DEFAULTS))
    loop = RealtimeLoop(node)
    here = 8_000_000_000_000  # the controller's clock
    got = []
    for k, (lateness, compute) in enumerate([(20_000, 600_000), (15_000, 2_900_000), (200_000, 2_900_000)]):
        r_ns = here + k * period_ns
        loop.wake_ns = r_ns + lateness
        loop.joint_age_ns = lateness
        got.append(loop.timing(r_ns, loop.wake_ns + compute, -1))
    lateness_us, compute_us, joint_age_ms, tip_age_ms, overran = (list(c) for c in zip(*got))
    assert overran == [False, False, True] and tip_age_ms == [-1.0] * 3
    assert joint_age_ms == pytest.approx([0.02, 0.015, 0.2])
    assert lateness_us == pytest.approx([20.0, 15.0, 200.0])
    assert compute_us == pytest.approx([600.0, 2900.0, 2900.0])
