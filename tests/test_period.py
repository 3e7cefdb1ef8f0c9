"""The pieces of one control period every runner composes: the tip schedule (which tip estimates
are due at t_k), the supervised controller (the guard glue and the status phase) and the summary's
completed rule. The runners' agreement is tests/test_up.py's lockstep-equals-simulate."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from handover.summary import DONE_PHASE, completed
from services.controller import controller as ctl
from services.controller.guard import RESUME_TIPS, InputGuard, Transition
from services.controller.supervised import (
    ABORTED,
    DONE,
    RUNNING,
    SAFE_STATE,
    START_FAILED,
    STARTING,
    SupervisedController,
)
from services.controller.tips import NO_TIPS, DueTips, TipSchedule
from shared.config import DEFAULTS

pytestmark = pytest.mark.unit

T = DEFAULTS.period_s


# ----- tip schedule --------------------------------------------------------------------------------


def _periods(schedule: TipSchedule, n: int, found=lambda t: True) -> list[DueTips]:
    """Run ``n`` periods of the default timing: every camera period's estimate expected, each
    found unless ``found(t_capture)`` says not; the tips due at each period."""
    xy = {}
    out = []
    t = 0.0
    for k in range(n):
        if schedule.is_camera_period(k):
            schedule.expect(t)
            xy[t] = np.array([t, 0.0]) if found(t) else None
        out.append(schedule.take(t, xy.pop))
        t += T  # sim time as the plant sums it
    return out


def test_an_estimate_is_due_at_the_first_period_its_latency_after_its_capture():
    schedule = TipSchedule.from_run(DEFAULTS)  # 60 Hz camera: every 6th period of 3 ms; latency 20 ms
    assert schedule.camera_every_periods == 6 and schedule.tip_latency_s == pytest.approx(0.02)
    due = _periods(schedule, 30)
    got = [k for k, d in enumerate(due) if d.t_delivered_s is not None]
    # captures at periods 0, 6, 12, 18 (0, 18, 36, 54 ms), each due 20 ms later: periods 7, 13, 19, 25
    assert got == [7, 13, 19, 25]
    assert due[7].t_capture_s == 0.0 and due[13].t_capture_s == pytest.approx(6 * T)
    np.testing.assert_array_equal(due[13].p_W_tip_xy, [due[13].t_capture_s, 0.0])
    assert all(d == NO_TIPS for k, d in enumerate(due) if k not in got)


def test_of_the_estimates_due_together_the_newest_found_is_used_and_the_newest_delivered_counted():
    schedule = TipSchedule(1, 0.02)
    for t in (0.0, 0.003, 0.006):
        schedule.expect(t)
    asked = []

    def estimate_of(t: float):
        asked.append(t)
        return None if t == 0.006 else np.array([t, 1.0])

    due = schedule.take(0.03, estimate_of)
    assert asked == [0.0, 0.003, 0.006]  # every due estimate is taken, oldest first
    assert due.t_delivered_s == 0.006 and due.t_capture_s == 0.003
    np.testing.assert_array_equal(due.p_W_tip_xy, [0.003, 1.0])
    assert schedule.take(1.0, estimate_of) == NO_TIPS


def test_the_due_rule_allows_the_rounding_of_summed_periods_only():
    schedule = TipSchedule(1, 0.02)
    schedule.expect(0.0)
    assert schedule.take(0.02 - 1e-8, lambda t: None) == NO_TIPS  # 10 ns early: not due
    assert schedule.take(0.02 - 1e-10, lambda t: None).t_delivered_s == 0.0  # float noise: due


def test_bad_schedules_are_refused():
    with pytest.raises(ValueError, match="camera_every_periods"):
        TipSchedule(0, 0.02)
    with pytest.raises(ValueError, match="tip_latency_s"):
        TipSchedule(6, -0.001)


# ----- supervised controller -----------------------------------------------------------------------


class _StubController:
    """What the SupervisedController asks of a Controller, with a settable phase and grip fault."""

    def __init__(self) -> None:
        self.phase = ctl.STABILISE_1
        self.fault = ""
        self.resumed: tuple | None = None
        self.inputs: list[ctl.ControllerInputs] = []

    def grip_fault(self, grip_closed):
        return self.fault

    def theta_std(self) -> float:
        return 0.0

    def tip_theta(self, p_W_tip_xy):
        return np.asarray(p_W_tip_xy) / 0.8

    def resumed_theta_std(self, t_s, t_capture_s) -> float:
        return 0.0

    def resume(self, t_capture_s, p_W_tip_xy) -> None:
        self.resumed = (t_capture_s, p_W_tip_xy)

    def step(self, inp):
        self.inputs.append(inp)
        return SimpleNamespace(phase=self.phase, tau=np.full((2, 6), float(len(self.inputs))))


Q = np.zeros((2, 6))
GRIP = (True, False)


def _supervised() -> tuple[SupervisedController, _StubController]:
    stub = _StubController()
    sup = SupervisedController(InputGuard.from_run(DEFAULTS), stub)  # type: ignore[arg-type]
    assert sup.status_phase == STARTING
    sup.start()
    return sup, stub


def _found(t_capture_s: float) -> DueTips:
    return DueTips(t_capture_s, t_capture_s, np.array([0.0, 0.0]))


def test_a_period_judges_then_steps_and_holds_in_the_safe_state_until_fresh_tips_resume_it():
    sup, stub = _supervised()
    assert sup.status_phase == RUNNING
    stale = DEFAULTS.joint_stale_s * 2
    decision, computed = sup.period(0.0, stale, NO_TIPS, Q, Q, GRIP)
    assert decision.transition is Transition.ENTERED and sup.status_phase == SAFE_STATE
    assert computed and len(stub.inputs) == 1  # the first period always computes: torques to hold
    decision, computed = sup.period(T, stale, NO_TIPS, Q, Q, GRIP)
    assert not computed and sup.outputs.tau[0, 0] == 1.0 and len(stub.inputs) == 1  # held
    # fresh joints; new found estimates over the dwell: the third resumes, and that period computes on it
    for i, t in enumerate((0.05, 0.0667, 0.0833)):
        decision, computed = sup.period(t, 0.0, _found(t - 0.02), Q, Q, GRIP)
        if i < RESUME_TIPS - 1:
            assert not computed and sup.status_phase == SAFE_STATE
    assert decision.transition is Transition.LEFT and sup.status_phase == RUNNING
    assert stub.resumed is not None and stub.resumed[0] == pytest.approx(0.0633)
    assert computed and stub.inputs[-1].tip_t_capture_s == pytest.approx(0.0633)
    assert sup.guard.safe_state_events == 1


def test_a_tip_judged_without_a_period_is_used_by_the_next_step_once():
    sup, stub = _supervised()
    sup.period(0.0, 0.0, NO_TIPS, Q, Q, GRIP)
    _, computed = sup.period(0.0, 0.0, _found(0.001), Q, Q, GRIP, compute=False)  # a real-time wake-up, no release
    assert not computed and len(stub.inputs) == 1
    sup.period(T, 0.0, DueTips(0.002, None, None), Q, Q, GRIP)  # a newer one, not found: the found one is used
    assert stub.inputs[-1].tip_t_capture_s == 0.001
    sup.period(2 * T, 0.0, NO_TIPS, Q, Q, GRIP)
    assert stub.inputs[-1].tip_t_capture_s is None and stub.inputs[-1].p_W_tip_xy is None


def test_without_first_step_always_a_safe_state_computes_nothing_at_all():
    stub = _StubController()
    sup = SupervisedController(InputGuard.from_run(DEFAULTS), stub, first_step_always=False)  # type: ignore[arg-type]
    sup.start()
    stub.fault = "grip of arm2 closed without a grasp request"
    _, computed = sup.period(0.0, 0.0, NO_TIPS, Q, Q, GRIP)
    assert not computed and stub.inputs == [] and sup.out is None
    with pytest.raises(RuntimeError, match="no period computed"):
        _ = sup.outputs


def test_the_tip_age_is_counted_from_the_capture_of_the_newest_estimate_delivered_found_or_not():
    """Each estimate arrives 30 ms after its capture: the age runs from the capture, so the 800 ms
    limit is passed 770 ms after the delivery (a clock started at the delivery would wait 800 ms)."""
    assert DEFAULTS.tip_stale_s == 0.8
    sup, _ = _supervised()
    sup.period(0.03, 0.0, _found(0.0), Q, Q, GRIP)  # captured at 0, delivered at 30 ms
    assert sup.tip_age_s(0.03) == pytest.approx(0.03)
    sup.period(0.13, 0.0, DueTips(0.1, None, None), Q, Q, GRIP)  # captured at 100 ms, delivered at 130, not found
    assert sup.tip_age_s(0.5) == pytest.approx(0.4)  # 0.37 s after the delivery
    decision, _ = sup.period(0.89, 0.0, NO_TIPS, Q, Q, GRIP)  # 790 ms after the capture
    assert decision.fault == ""
    decision, _ = sup.period(0.91, 0.0, NO_TIPS, Q, Q, GRIP)  # 810 ms after the capture, 780 after the delivery
    assert decision.fault == "tip estimate stale: 810.0 ms old (limit 800 ms)"


def test_the_status_phase_is_done_from_the_first_done_step_and_again_after_a_safe_state():
    sup, stub = _supervised()
    sup.period(0.0, 0.0, NO_TIPS, Q, Q, GRIP)
    assert not sup.just_done
    stub.phase = ctl.DONE
    sup.period(T, 0.0, NO_TIPS, Q, Q, GRIP)
    assert sup.just_done and sup.status_phase == DONE
    sup.period(2 * T, 0.0, NO_TIPS, Q, Q, GRIP)
    assert not sup.just_done and sup.status_phase == DONE
    sup.period(3 * T, 1.0, NO_TIPS, Q, Q, GRIP)
    assert sup.status_phase == SAFE_STATE
    for t in (0.05, 0.0667, 0.0833):
        sup.period(t, 0.0, _found(t - 0.02), Q, Q, GRIP)
    assert sup.status_phase == DONE and not sup.just_done


def test_a_fault_for_good_aborts_and_a_missing_input_fails_the_start():
    sup, stub = _supervised()
    stub.fault = "grip of arm1 opened without a release request"
    decision, _ = sup.period(0.0, 0.0, NO_TIPS, Q, Q, GRIP)
    assert decision.fault == stub.fault and sup.status_phase == ABORTED and sup.guard.for_good == stub.fault
    sup, _ = _supervised()
    sup.fail_start()
    assert sup.status_phase == START_FAILED
    with pytest.raises(RuntimeError, match="no controller"):
        _ = SupervisedController(InputGuard.from_run(DEFAULTS)).controller


# ----- the completed rule --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "fallen, phase, grips, done",
    [
        (False, DONE_PHASE, (False, True), True),
        (True, DONE_PHASE, (False, True), False),
        (False, ctl.STABILISE_2, (False, True), False),
        (False, DONE_PHASE, (True, True), False),
    ],
)
def test_a_run_completed_when_done_with_arm_2_alone_holding_and_not_fallen(fallen, phase, grips, done):
    assert completed(fallen, phase, grips) is done
    assert DONE_PHASE == ctl.DONE
