"""The paper's two open questions (§5), in-process: "an experiment with shorter control rate to see the
internal force" (the hand-over at other periods than 3 ms, the K re-designed at each) and "there is no
best way to find a suitable value for the initial value of Double Bracket Flow" (H(0)'s off-diagonal
entry). The sweeps' tables and figures are in docs/switching.md; these hold what they found."""

from __future__ import annotations

import pytest
from builders import INTERNAL_FORCE_BOUND_N

from services.controller.build import controller_config
from shared.config import RunConfig


@pytest.mark.unit
@pytest.mark.parametrize(("period_s", "expected_s"), [(0.001, 0.003), (0.002, 0.003), (0.003, 0.0), (0.008, 0.0)])
def test_encoder_velocities_are_filtered_at_3_ms_below_the_papers_period_only(period_s, expected_s):
    """Below 3 ms the encoders' differenced velocity is low-passed with a 3 ms time constant (its noise
    grows as 1 / T); at 3 ms and above not at all; a filter the caller set is kept."""
    from services.controller.controller import ControllerConfig

    run = RunConfig(design="redesign", period_s=period_s)
    assert controller_config(run).qd_filter_s == expected_s
    assert controller_config(run, ControllerConfig(qd_filter_s=0.01)).qd_filter_s == 0.01


@pytest.mark.inprocess
def test_the_hand_over_at_a_1_ms_period_grasps_and_completes_below_4_n():
    """``--design redesign --period-s 0.001``, seed 0: the grasp closes (without the filter, arm 2's hand
    velocity check never passed and the run ended in ``track_2`` at the 40 s budget), the hand-over
    completes, the internal force below the paper's 4 N (1.21 N here) and the switch takes the flow's
    ~5 s as at 3 ms."""
    from handover.sim import SimConfig, run

    s = run(SimConfig(RunConfig(design="redesign", period_s=0.001))).summary
    assert s["completed"] is True, s["phase_times"]
    assert s["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
    assert 4.5 < s["t_rho1_below_0.1_s"] < 5.5


@pytest.mark.inprocess
def test_h0_off_diagonal_0_3_switches_in_under_half_the_time_without_a_larger_force_jump():
    """Seed 0, the paper's K: H(0) with off-diagonal 0.3 (its first share 0.9, a step of 0.1) brings rho_1
    below 0.1 in 2.09 s against the paper's diag(1, 0) 4.96 s, while the largest tick-to-tick force jump
    stays within 0.5 N of the paper's (the encoders' noise floor, ~1.3 N) and the internal force while
    sharing stays below 0.5 N; H(0) off-diagonal 0.5 (its first share 0.5) steps the force by > 4 N."""
    from handover.sim import SimConfig, run

    paper_h0, h03, h05 = (run(SimConfig(RunConfig(dbf_h0_offdiag=h))).summary for h in (0.0, 0.3, 0.5))
    assert 4.8 < paper_h0["t_rho1_below_0.1_s"] < 5.1
    assert h03["t_rho1_below_0.1_s"] < 0.5 * paper_h0["t_rho1_below_0.1_s"]
    assert abs(h03["max_force_jump_N"] - paper_h0["max_force_jump_N"]) < 0.5
    assert h03["max_internal_force_sharing_N"] < 0.5 and h03["completed"] is True
    assert h05["max_force_jump_N"] > 4.0
