"""The controller's input guard (services/controller/guard.py): when stale inputs, a restarted
plant or a grip change nobody asked for put the controller in its safe state, each transition, the
precedence and the limits."""

from __future__ import annotations

import numpy as np
import pytest

from services.controller import controller as ctl
from services.controller.build import build_controller, controller_config
from services.controller.guard import (
    RESUME_DWELL_S,
    RESUME_INNOVATION_MAX_RAD,
    RESUME_TIPS,
    THETA_RESUME_MAX_RAD,
    THETA_STD_MAX_RAD,
    InputGuard,
    Transition,
    unexpected_grip,
)
from shared import rig
from shared.arms import ARMS
from shared.config import DEFAULTS, RunConfig

pytestmark = pytest.mark.unit

RESTARTED = "plant restarted: arm1's period index went back from 40 to 0; restart the controller"


OPENED = "grip of arm1 opened without a release request"


def _guard() -> InputGuard:
    return InputGuard(joint_stale_s=0.050, tip_stale_s=0.200)


def test_fresh_inputs_are_fine_and_change_nothing():
    guard = _guard()
    for tip_age_s in (None, 0.0, 0.2):  # at the limit is not beyond it
        d = guard.check(0.05, tip_age_s, True)
        assert d.fault == "" and d.transition is Transition.NONE and not d.safe_state
    assert (guard.fault, guard.last_fault, guard.safe_state_events) == ("", "", 0)


def test_stale_joint_state_enters_then_fresh_inputs_leave():
    guard = _guard()
    d = guard.check(0.0613, 0.01, True)
    assert d.transition is Transition.ENTERED and d.safe_state
    assert d.fault == "joint state stale: 61.3 ms old (limit 50 ms)"
    assert (guard.fault, guard.safe_state_events) == (d.fault, 1)
    d = guard.check(0.0800, 0.01, True)
    assert d.transition is Transition.NONE
    assert d.fault == "joint state stale: 61.3 ms old (limit 50 ms)"  # the entry's text stays
    for _ in range(2):  # fresh inputs: still safe until three new tip estimates came
        d = guard.check(0.001, 0.01, True, tip_theta_rad=0.01)
        assert d.transition is Transition.NONE and d.safe_state and guard.recovering
    d = guard.check(0.001, 0.01, True, tip_theta_rad=0.01)
    assert d.transition is Transition.LEFT and d.fault == "" and not d.safe_state
    assert guard.fault == "" and not guard.recovering
    assert guard.last_fault == "joint state stale: 61.3 ms old (limit 50 ms)"
    assert guard.check(0.001, 0.01, True).transition is Transition.NONE


def test_joint_age_ignored_until_the_plant_runs():
    guard = _guard()
    assert guard.check(5.0, None, False).fault == ""
    assert guard.check(5.0, None, True).transition is Transition.ENTERED


def test_stale_tip_estimate_only_once_one_was_seen():
    guard = _guard()
    assert guard.check(0.0, None, True).fault == ""
    d = guard.check(0.0, 0.2504, True)
    assert d.transition is Transition.ENTERED
    assert d.fault == "tip estimate stale: 250.4 ms old (limit 200 ms)"


def test_joint_staleness_takes_precedence_over_tip_staleness():
    d = _guard().check(0.060, 0.300, True)
    assert d.fault.startswith("joint state stale: 60.0 ms")


def test_a_second_staleness_does_not_change_the_fault_or_count_an_episode():
    guard = _guard()
    guard.check(0.0, 0.300, True)
    d = guard.check(0.060, 0.300, True)
    assert d.transition is Transition.NONE
    assert d.fault.startswith("tip estimate stale")
    assert guard.safe_state_events == 1


def test_restart_takes_precedence_and_is_for_good():
    guard = _guard()
    d = guard.check(0.060, 0.300, True, RESTARTED)
    assert d.transition is Transition.ENTERED and d.fault == RESTARTED
    d = guard.check(0.0, 0.0, True, RESTARTED)  # fresh inputs do not leave
    assert d.transition is Transition.NONE and d.fault == RESTARTED
    assert (guard.fault, guard.last_fault, guard.safe_state_events) == (RESTARTED, RESTARTED, 1)


def test_restart_while_stale_changes_the_fault_within_the_episode():
    guard = _guard()
    guard.check(0.070, None, True)
    d = guard.check(0.070, None, True, RESTARTED)
    assert d.transition is Transition.CHANGED and d.fault == RESTARTED
    assert (guard.fault, guard.last_fault, guard.safe_state_events) == (RESTARTED, RESTARTED, 1)
    assert guard.check(0.070, None, True, RESTARTED).transition is Transition.NONE


def test_episodes_are_counted():
    guard = _guard()
    for episode in (1, 2, 3):
        assert guard.check(0.0, 0.5, True).transition is Transition.ENTERED
        for _ in range(guard.resume_tips - 1):
            assert guard.check(0.0, 0.1, True, tip_theta_rad=0.0).transition is Transition.NONE
        assert guard.check(0.0, 0.1, True, tip_theta_rad=0.0).transition is Transition.LEFT
        assert guard.safe_state_events == episode
    assert guard.last_fault == "tip estimate stale: 500.0 ms old (limit 200 ms)"


def test_limits_come_from_the_run_config():
    run = RunConfig(joint_stale_s=0.010, tip_stale_s=0.030)
    assert (run.joint_stale_s, run.tip_stale_s) != (DEFAULTS.joint_stale_s, DEFAULTS.tip_stale_s)
    guard = InputGuard.from_run(run)
    assert guard.check(0.020, None, True).fault == "joint state stale: 20.0 ms old (limit 10 ms)"
    guard = InputGuard.from_run(run)
    assert guard.check(0.0, 0.040, True).fault == "tip estimate stale: 40.0 ms old (limit 30 ms)"
    default = InputGuard.from_run(DEFAULTS)
    assert default.check(0.020, 0.040, True).fault == ""


# ----- riding through a gap of tip estimates, and recovering from one ------------------------------


def test_a_tip_gap_is_ridden_through_while_the_predicted_std_is_within_the_bound():
    guard = _guard()
    assert guard.theta_std_max_rad == THETA_STD_MAX_RAD == 0.025
    d = guard.check(0.0, 0.150, True, theta_std_rad=0.025)  # at the bound is not beyond it
    assert d.fault == "" and guard.safe_state_events == 0
    d = guard.check(0.0, None, True, theta_std_rad=1.0)  # no tip seen yet: the rule does not apply
    assert d.fault == ""
    d = guard.check(0.0, 0.1805, True, theta_std_rad=0.0251)
    assert d.transition is Transition.ENTERED
    assert d.fault == "tip estimate stale: predicted theta std 0.025 rad (limit 0.025 rad) after 180.5 ms"


def test_the_tip_age_caps_the_covariance_bound():
    d = _guard().check(0.0, 0.2004, True, theta_std_rad=0.001)
    assert d.fault == "tip estimate stale: 200.4 ms old (limit 200 ms)"


def test_the_default_bounds_ride_through_600_ms_of_the_filters_prediction(controller):
    """The defaults agree with the measurement in the guard's docstring: the estimator's predicted
    std crosses the bound between 500 and 700 ms after the newest capture, within the 800 ms cap."""
    std = controller.estimator.theta_std_rad
    T = DEFAULTS.period_s
    assert np.all(np.diff(std) > 0.0)
    assert std[round(0.5 / T)] < THETA_STD_MAX_RAD < std[round(0.7 / T)]
    assert DEFAULTS.tip_stale_s == 0.8
    guard = InputGuard.from_run(DEFAULTS)
    assert guard.check(0.0, 0.5, True, theta_std_rad=float(std[round(0.5 / T)])).fault == ""
    assert guard.check(0.0, 0.7, True, theta_std_rad=float(std[round(0.7 / T)])).safe_state


def test_recovery_waits_for_consecutive_new_tips_and_restarts_the_count_on_staleness():
    guard = _guard()
    guard.check(0.0, 0.3, True)
    assert guard.check(0.0, 0.01, True, tip_theta_rad=0.02).safe_state  # 1 of 3
    assert guard.check(0.0, 0.01, True).safe_state  # no new estimate: does not count
    assert guard.fresh_tips == 1
    assert guard.check(0.0, 0.3, True).safe_state  # stale again: the count starts over
    assert guard.fresh_tips == 0 and guard.safe_state_events == 1
    for theta in (THETA_RESUME_MAX_RAD - 0.01, THETA_RESUME_MAX_RAD - 0.005):  # a consistent line of tilts
        assert guard.check(0.0, 0.01, True, tip_theta_rad=theta).transition is Transition.NONE
    d = guard.check(0.0, 0.01, True, tip_theta_rad=THETA_RESUME_MAX_RAD)  # at the limit is not beyond it
    assert d.transition is Transition.LEFT and guard.recover_fault == ""


CAMERA_S = 1.0 / 60.0
TICK_S = 0.003


def _after_a_pause(
    guard: InputGuard, tilts, t0: float = 7.0, frozen_std: float = 0.03, resume_std: float = 0.004
) -> list[Transition]:
    """The service's checks after a camera pause that ended the ride-through: one check per 3 ms tick,
    a new tip estimate (tilt from ``tilts``) every camera period; the std given is the frozen
    estimate's (``frozen_std``) in the safe state and until the tick after a resume, then the resumed
    one's. Returns every transition but NONE."""
    assert guard.check(0.0, 0.606, True, theta_std_rad=frozen_std).transition is Transition.ENTERED
    seen, std, t, i = [], frozen_std, t0, 0
    next_tip = t0
    while i < len(tilts):
        new = t >= next_tip - 1e-9
        d = guard.check(
            0.0,
            0.002,
            True,
            theta_std_rad=std,
            tip_theta_rad=tilts[i] if new else None,
            tip_t_capture_s=next_tip if new else None,
            resume_theta_std_rad=resume_std if new else None,
        )
        if new:
            i, next_tip = i + 1, next_tip + CAMERA_S
        if d.transition is not Transition.NONE:
            seen.append(d.transition)
        elif seen and seen[-1] is Transition.LEFT and std == frozen_std:
            std = resume_std  # this tick computed on the resumed estimate (not the first after the LEFT)
        t += TICK_S
    return seen


def test_after_a_pause_the_guard_resumes_once_and_never_flaps_on_the_frozen_estimate():
    """Issue 16: after a 1.5 s camera pause the service flapped five times in 0.4 s, the ride-through
    judging the frozen estimate 2.7 ms after each resume. The tilts are those measured on resuming
    after a 1.0 s gap in-process (0.039, 0.042, 0.046 rad), then the pendulum held upright."""
    guard = _guard()
    seen = _after_a_pause(guard, [0.039, 0.042, 0.046] + [0.046] * 20)
    assert seen == [Transition.LEFT] and guard.safe_state_events == 1 and guard.fault == ""
    # the ride-through rule judges the resumed estimate again: its std beyond the bound re-enters
    assert guard.check(0.0, 0.61, True, theta_std_rad=THETA_STD_MAX_RAD + 1e-3).transition is Transition.ENTERED


def test_inconsistent_tilts_start_the_count_again():
    """A jump beyond the innovation bound (a mistracked or stale tip) is not counted with the ones before."""
    guard = _guard()
    jump = 0.02 + 2 * RESUME_INNOVATION_MAX_RAD
    seen = _after_a_pause(guard, [0.02, 0.021, jump, jump + 0.001])
    assert seen == [] and guard.fault and guard.fresh_tips == 2  # the jump and the one after it
    assert _after_a_pause(_guard(), [0.02, 0.021, 0.022]) == [Transition.LEFT]


def test_resuming_needs_the_dwell_and_the_ride_through_bound():
    guard = _guard()
    t = 7.0
    guard.check(0.0, 0.606, True, theta_std_rad=0.03)
    for j in range(RESUME_TIPS):  # three estimates 5 ms apart: shorter than the dwell
        d = guard.check(0.0, 0.002, True, theta_std_rad=0.03, tip_theta_rad=0.02, tip_t_capture_s=t + 0.005 * j)
        assert d.safe_state
    d = guard.check(0.0, 0.002, True, theta_std_rad=0.03, tip_theta_rad=0.02, tip_t_capture_s=t + RESUME_DWELL_S)
    assert d.transition is Transition.LEFT
    stale = _guard()  # the estimate resumed on would be beyond the ride-through bound: stays safe
    assert _after_a_pause(stale, [0.02] * 6, resume_std=THETA_STD_MAX_RAD + 1e-3) == [] and stale.fault


def test_resuming_into_a_tilt_beyond_the_limit_aborts_for_good():
    guard = _guard()
    assert THETA_RESUME_MAX_RAD == 0.10 and RESUME_TIPS == 3
    guard.check(0.0, 1.5, True)
    guard.check(0.0, 0.02, True, tip_theta_rad=0.05)
    d = guard.check(0.0, 0.02, True, tip_theta_rad=0.177)
    assert d.transition is Transition.CHANGED
    assert d.fault == (
        "cannot recover: theta 0.18 rad > 0.10 rad (after: tip estimate stale: 1500.0 ms old (limit 200 ms))"
    )
    for theta in (0.0, 0.0, 0.0, 0.0):  # fresh, upright estimates do not leave
        d = guard.check(0.0, 0.01, True, tip_theta_rad=theta)
        assert d.safe_state and d.transition is Transition.NONE
    assert guard.check(0.0, 0.01, True, RESTARTED).fault == RESTARTED  # a restart still outranks it
    assert guard.safe_state_events == 1


def test_the_resume_tilt_is_measured_over_the_base(controller):
    two_l = 2.0 * controller.geom.pendulum_half_length_m
    theta = controller.tip_theta(controller.p_W_base[:2] + np.array([0.01, -0.02]))
    np.testing.assert_allclose(theta, [0.01 / two_l, -0.02 / two_l], rtol=1e-12)


@pytest.mark.parametrize("joint_stale_s, tip_stale_s", [(0.0, 0.2), (0.05, -1.0)])
def test_non_positive_limits_are_refused(joint_stale_s, tip_stale_s):
    with pytest.raises(ValueError, match="age limits must be > 0"):
        InputGuard(joint_stale_s, tip_stale_s)


# ----- a grip change the controller did not ask for --------------------------------------------


@pytest.mark.parametrize(
    "closed, holding, pending, fault",
    [
        ((True, False), (True, False), (False, False), ""),  # the start: arm 1 holds
        ((False, False), (True, False), (False, False), OPENED),  # the forged release
        ((True, True), (True, False), (False, False), "grip of arm2 closed without a grasp request"),
        ((True, True), (True, False), (False, True), ""),  # arm 2's grasp requested: closing is expected
        ((True, False), (True, False), (False, True), ""),  # ... and not yet closed too
        ((False, True), (True, True), (True, False), ""),  # arm 1's release requested
        ((False, True), (True, True), (False, False), OPENED),  # the switch, no release asked for
        ((True, False), (True, True), (False, False), "grip of arm2 opened without a release request"),
        ((False, True), (False, True), (False, False), ""),  # after the hand-over
        ((False, False), (True, True), (False, False), OPENED),  # arm 1 is judged first
    ],
)
def test_a_grip_is_expected_only_where_the_controller_holds_or_asked(closed, holding, pending, fault):
    assert unexpected_grip(closed, holding, pending) == fault


def test_a_grip_fault_is_for_good_and_outranks_staleness():
    guard = _guard()
    d = guard.check(0.0, 0.0, True, grip_fault=OPENED)
    assert d.transition is Transition.ENTERED and d.fault == OPENED
    d = guard.check(0.0, 0.0, True)  # the grip closed again, inputs fresh: still faulted
    assert d.transition is Transition.NONE and d.fault == OPENED
    d = guard.check(0.070, 0.5, True)  # stale inputs do not replace it
    assert d.fault == OPENED
    assert (guard.fault, guard.last_fault, guard.grip_fault, guard.safe_state_events) == (OPENED, OPENED, OPENED, 1)


def test_a_grip_fault_while_stale_changes_the_fault_and_a_restart_outranks_it():
    guard = _guard()
    assert guard.check(0.070, None, True).fault.startswith("joint state stale")
    d = guard.check(0.070, None, True, grip_fault=OPENED)
    assert d.transition is Transition.CHANGED and d.fault == OPENED
    d = guard.check(0.0, None, True, RESTARTED, grip_fault=OPENED)
    assert d.transition is Transition.CHANGED and d.fault == RESTARTED
    assert guard.safe_state_events == 1


def test_a_later_grip_fault_does_not_replace_the_first():
    guard = _guard()
    guard.check(0.0, None, True, grip_fault=OPENED)
    d = guard.check(0.0, None, True, grip_fault="grip of arm2 closed without a grasp request")
    assert d.transition is Transition.NONE and d.fault == OPENED


@pytest.fixture(scope="module")
def controller() -> ctl.Controller:
    """A controller at the start of the hand-over (arm 1 holds, nothing requested)."""
    _, model = rig.build_rig()
    qpos = rig.initial_state(model=model)
    home_q = np.array([qpos[rig.arm_qpos_adr(model, arm)] for arm in ARMS])
    return build_controller(rig.DEFAULT_PARAMS, DEFAULTS.scenario_spec, controller_config(DEFAULTS), home_q)


def test_the_controller_knows_which_grips_it_holds_and_requested(controller):
    assert controller.phase == ctl.STABILISE_1
    assert controller.grip_fault((True, False)) == ""
    assert controller.grip_fault((False, False)) == OPENED
    assert controller.grip_fault((True, True)) == "grip of arm2 closed without a grasp request"
    try:
        controller.phase = ctl.GRIP_2  # arm 2's grasp requested: closing or not yet, both expected
        assert controller.grip_fault((True, True)) == controller.grip_fault((True, False)) == ""
        assert controller.grip_fault((False, True)) == OPENED
        controller.phase = ctl.RELEASE_1  # (arm 2 would hold by now; arm 1's release requested)
        assert controller.grip_fault((False, False)) == ""
    finally:
        controller.phase = ctl.STABILISE_1
