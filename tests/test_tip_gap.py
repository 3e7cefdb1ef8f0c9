"""A gap of tip estimates in the two-hand phase, in-process (:func:`handover.sim.run` with
``tip_gap_s``; the sim models the service's safe state: nothing computed, the plant's watchdog holds):
a short gap is ridden through on the estimator's prediction, a long one ends recovered with bounded
internal force or in the guard's clean abort, never in a push into an unrecoverable state (issue 10:
1,057 N and 1,471 N after vision paused 1.5 s)."""

from __future__ import annotations

import pytest
from builders import INTERNAL_FORCE_BOUND_N

from handover import sim
from handover.metrics import two_hand_internal_force_N
from shared.config import RunConfig

pytestmark = pytest.mark.inprocess

T_GAP_S = 6.0
"""Start of the gap: both hands hold from 4.10 s, arm 1 lets go at 10.64 s."""
RIDE_THROUGH_F_MAX_N = INTERNAL_FORCE_BOUND_N
RECOVERED_F_MAX_N = INTERNAL_FORCE_BOUND_N
"""A resumed run's bound, the paper's: 0.99 N measured after a 1.0 s gap with the 50 ms force ramp
(``ControllerConfig.resume_ramp_s``; 17.8 N without it)."""


def _gap_run(gap_s: float, max_duration_s: float) -> tuple[dict, float]:
    """The summary and the worst two-hand internal force (N) from the gap's start on."""
    r = sim.run(sim.SimConfig(RunConfig(max_duration_s=max_duration_s), tip_gap_s=(T_GAP_S, T_GAP_S + gap_s)))
    a = r.arrays
    m = a["t_s"] >= T_GAP_S
    f = two_hand_internal_force_N(a["f_meas_N"][m], a["rho"][m], a["holding"][m])
    return r.summary, float(f.max())


def test_a_250_ms_gap_is_ridden_through_without_a_safe_state():
    summary, f_max = _gap_run(0.25, RunConfig().scenario_spec.max_duration_s)
    assert summary["safe_state_events"] == 0 and summary["last_fault"] == ""
    assert f_max < RIDE_THROUGH_F_MAX_N
    assert summary["completed"] and not summary["fallen"]


@pytest.mark.parametrize("gap_s", [1.0, 1.5])
def test_a_long_gap_recovers_with_bounded_force_or_aborts_cleanly(gap_s):
    summary, f_max = _gap_run(gap_s, 8.5)
    assert summary["safe_state_events"] == 1
    assert summary["last_fault"].startswith(("tip estimate stale: predicted theta std", "cannot recover: theta"))
    if summary["last_fault"].startswith("cannot recover"):
        assert f_max < RIDE_THROUGH_F_MAX_N  # held by the watchdog, never pushed
    else:
        assert f_max < RECOVERED_F_MAX_N and not summary["fallen"]
    # what the measurement in services/controller/guard.py found: 1.0 s recovers, 1.5 s aborts
    assert summary["last_fault"].startswith("cannot recover") == (gap_s == 1.5)
