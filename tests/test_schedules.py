"""A swap's share schedules in the plant's arbiter: the DBF's (the live rig's) and the in-process run's
``hard`` and ``both`` baselines (``run.swap_mode``), all begun by one rule, two periods after the
period at whose end the swap is decided."""

from __future__ import annotations

import numpy as np
import pytest

from services.plant.arbiter import Arbiter
from shared.arms import ARMS
from shared.authority import BothSchedule, HardSchedule, schedule_of, swap_schedule
from shared.config import DEFAULTS
from shared.errors import ConfigError
from shared.messages import TorqueCommand

pytestmark = pytest.mark.unit

T = DEFAULTS.period_s
A, B = 0xA1, 0xB2
"""The two controllers' process epochs."""


def _send(arb: Arbiter, k: int) -> None:
    """Both controllers' commands of period ``k``: controller 1 N m, standby 3 N m, each times its share."""
    for name, epoch, value in (("controller", A, 1.0), ("standby", B, 3.0)):
        share = arb.expected_share(name, epoch, k)
        for arm in ARMS:
            cmd = TorqueCommand(
                seq=k, t_sim_s=k * T, arm=arm, k=k, tau=np.full(6, share * value), share=share, epoch=epoch
            )
            assert arb.admit(name, cmd, k, k * 3_000_000) == ""


def _run(mode: str, until_k: int) -> list[tuple[int, tuple[float, ...], float]]:
    """An arbiter of ``mode``'s schedule: a swap asked at the end of period 10, then periods to ``until_k``;
    each period's (k, shares applied, arm 1 joint 1 torque)."""
    arb = Arbiter(T, 100_000_000, 34, lambda a, b: "", schedule_of(mode))
    arb.start(A, 0, 0.0)
    out = []
    for k in range(until_k + 1):
        _send(arb, k)
        blend = arb.blend(k - 1)
        assert blend is not None and blend.k == k, (mode, k)
        out.append((k, blend.shares, float(blend.tau[0][0])))
        arb.end_of_period(k, (k + 1) * T)
        if k == 10:
            assert arb.request_swap(k, (k + 1) * T, "standby", 0.5) == ""
            assert arb.now.swap_k0 == 12
    return out


def test_a_hard_swap_jumps_at_its_first_period_and_is_done_there():
    got = _run("hard", 14)
    assert [s for k, s, _ in got if k in (11, 12, 13)] == [(1.0, 0.0), (0.0, 1.0), (0.0, 1.0)]
    assert [tau for k, _, tau in got if k in (11, 12)] == [1.0, 3.0]


def test_both_at_full_output_sums_the_two_and_is_never_done():
    got = _run("both", 30)
    assert [s for k, s, _ in got if k in (11, 12, 30)] == [(1.0, 0.0), (1.0, 1.0), (1.0, 1.0)]
    assert got[-1][2] == 4.0  # 1 + 3 N m: the two outputs summed, not refused as a split brain
    assert BothSchedule(12, 0.5, T).done_k is None


def test_the_dbf_swap_moves_the_shares_from_the_period_after_its_first():
    got = _run("dbf", 16)
    assert [s for k, s, _ in got if k in (11, 12)] == [(1.0, 0.0), (1.0, 0.0)]
    s13 = swap_schedule(12, 0.5, T).shares(13)
    assert got[13][1] == pytest.approx(s13, abs=1e-15) and 0.0 < s13[1] < 0.01
    assert sum(got[16][1]) == pytest.approx(1.0, abs=1e-12)


def test_the_schedules_are_named_and_a_wrong_name_is_refused():
    assert schedule_of("dbf") is swap_schedule and schedule_of("hard") is HardSchedule
    assert HardSchedule(7, 0.5, T).done_k == 7 and HardSchedule(7, 0.5, T).shares(6) == (1.0, 0.0)
    with pytest.raises(ConfigError, match="swap mode must be one of dbf, hard, both"):
        schedule_of("soft")
    with pytest.raises(ConfigError, match="k0 >= 0"):
        HardSchedule(-1, 0.5, T)
