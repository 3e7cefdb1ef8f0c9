"""The controller under its input guard, with the controller service's status phase: one object
that every runner drives (:func:`handover.sim.run`, the controller service's lockstep and
real-time loops), so the guard glue and the status phase are written once.

A pure policy around the pure step (no I/O, no clock): the runner measures what only it can
(the joint readings' age on its clock), and gives each period's time ``t_k`` and the tip estimates
delivered to it (:class:`~services.controller.tips.DueTips`).

**The tip age the guard judges** (one definition for every runner): ``t_k`` minus the capture time
of the newest tip estimate delivered so far, found or not, in sim seconds, ``t_k`` the period being
judged (in real time: the newest period message's). It counts the camera's latency and the
transport in, as the estimator does (it applies an estimate at its capture time).

**The order of one period**, written here only (:meth:`SupervisedController.period`): judge the
inputs (:meth:`~SupervisedController.judge`: a new, found, fresh tip estimate's tilt while in the
safe state, the guard's check, and on leaving the safe state the estimator re-initialised from that
estimate), then, unless in the safe state, the controller step on the readings of ``t_k`` and the
newest found tip estimate no step has used yet. In the safe state nothing is computed: the newest
outputs stay (zero-order hold), except, for runners that need torques every period, before the
first step. The real-time loop judges on every wake-up, also one without a new period
(``compute=False``: a tip estimate judged then is used by the next step).

**The status phase** (:attr:`SupervisedController.status_phase`, the service's ``status_phase`` in its
status): :data:`STARTING` until :meth:`~SupervisedController.start` (:data:`START_FAILED` after
:meth:`~SupervisedController.fail_start`), then :data:`RUNNING`; :data:`SAFE_STATE` while the guard
reports a fault; :data:`ABORTED` once the fault is for good; :data:`DONE` from the step whose
hand-over phase is ``done`` (and again on leaving a safe state entered after it).
"""

from __future__ import annotations

import logging

import numpy as np

from services.controller.controller import DONE, Controller, ControllerInputs, ControllerOutputs
from services.controller.guard import GuardDecision, InputGuard, Transition, counts_for_resume
from services.controller.tips import DueTips
from shared.messages import ABORTED_PHASE
from shared.records import ControllerFacts

log = logging.getLogger("handover.controller")

STARTING = "starting"
"""Status phase before the first tick's inputs are in."""
START_FAILED = "failed"
"""Status phase after a start-up fault (an input of the first tick never came)."""
RUNNING = "running"
SAFE_STATE = "safe_state"
ABORTED = ABORTED_PHASE
"""Status phase after a fault for good (:attr:`InputGuard.for_good`): the run is over."""


class SupervisedController:
    """A :class:`~services.controller.controller.Controller` (given by :meth:`attach`, once built)
    and its :class:`~services.controller.guard.InputGuard`; see the module docstring for the period
    and the status phase. ``out``: the newest outputs computed (None before the first step);
    ``just_done``: the latest step is the first whose hand-over phase is ``done``.
    ``first_step_always``: compute the first period even in the safe state (runners whose plant
    needs torques every period: in-process, lockstep); the real-time service publishes none then."""

    def __init__(self, guard: InputGuard, controller: Controller | None = None, first_step_always: bool = True) -> None:
        self.guard = guard
        self._controller = controller
        self.first_step_always = first_step_always
        self.status_phase = STARTING
        self.out: ControllerOutputs | None = None
        self.just_done = False
        self._tip: tuple[float, np.ndarray] | None = None  # the newest found tip estimate no step has used yet
        self._led = True  # whether the newest step was a leader's
        self.t_tip_delivered_s: float | None = None
        """Capture time (s, sim) of the newest tip estimate delivered, found or not (None: none yet)."""

    @property
    def controller(self) -> Controller:
        if self._controller is None:
            raise RuntimeError("SupervisedController: no controller attached yet")
        return self._controller

    def attach(self, controller: Controller) -> None:
        self._controller = controller

    @property
    def attached(self) -> bool:
        return self._controller is not None

    def facts(self) -> ControllerFacts:
        """What the controller and its guard know of the run so far (for the summary and the record)."""
        c, g = self.controller, self.guard
        est = c.estimator
        return ControllerFacts(
            dict(c.phase_times),
            est.tip_updates,
            est.tip_outliers,
            est.tip_rejected_stale,
            round(est.max_innovation_sigmas, 2),
            g.safe_state_events,
            g.last_fault,
            g.fault,
            [dict(h) for h in c.handovers],
        )

    def start(self) -> None:
        """The first tick's inputs are in: the run starts."""
        self.status_phase = RUNNING

    def fail_start(self) -> None:
        """An input of the first tick never came: the service exits."""
        self.status_phase = START_FAILED

    def tip_age_s(self, t_s: float) -> float | None:
        """The guard's tip age at period time ``t_s`` (the module docstring's definition)."""
        return None if self.t_tip_delivered_s is None else t_s - self.t_tip_delivered_s

    def judge(
        self,
        t_s: float,
        joint_age_s: float,
        tips: DueTips,
        grip_closed: tuple[bool, ...],
        plant_running: bool = True,
        restarted: str = "",
        lead: bool = True,
    ) -> GuardDecision:
        """The guard's decision at period time ``t_s`` (s, sim) on the joint readings' age
        ``joint_age_s`` (s, the runner's clock), the tip estimates ``tips`` new at this check, the
        newest grip status ``grip_closed`` (arm 1, arm 2), whether the plant has left its initial
        period and a plant restart's fault text (""); updates the status phase, and on leaving the
        safe state has the controller re-initialise its estimator from the new found estimate. A grip
        change the controller did not ask for is a fault only when it leads (``lead``; a shadow follows
        the leader's: :meth:`period`)."""
        if tips.t_delivered_s is not None:
            self.t_tip_delivered_s = tips.t_delivered_s
        guard, c = self.guard, self.controller
        tip_t, tip_xy = tips.t_capture_s, tips.p_W_tip_xy
        if tip_t is not None and tip_xy is not None:
            self._tip = (tip_t, tip_xy)
        tip_theta = resume_std = resume_t = None  # judged only in the safe state, on a new, fresh, found estimate
        if guard.fault and tip_t is not None and tip_xy is not None and counts_for_resume(t_s - tip_t):
            tip_theta = float(np.abs(c.tip_theta(tip_xy)).max())
            resume_t, resume_std = tip_t, c.resumed_theta_std(t_s, tip_t)
        decision = guard.check(
            joint_age_s,
            self.tip_age_s(t_s),
            plant_running,
            restarted,
            c.grip_fault(grip_closed) if lead else "",
            c.theta_std(),
            tip_theta,
            resume_t,
            resume_std,
        )
        if decision.transition is not Transition.NONE:
            self._on_transition(t_s, decision, tip_t, tip_xy)
        return decision

    def _on_transition(
        self, t_s: float, decision: GuardDecision, tip_t: float | None, tip_xy: np.ndarray | None
    ) -> None:
        if decision.transition is Transition.LEFT and tip_t is not None and tip_xy is not None:
            self.controller.resume(tip_t, tip_xy)  # LEFT comes with a new found estimate
            self.status_phase = DONE if self.out is not None and self.out.phase == DONE else RUNNING
            log.warning("t=%.3f s inputs fresh again, leaving the safe state (was: %s)", t_s, self.guard.last_fault)
            return
        if decision.transition is Transition.ENTERED:
            self.status_phase = SAFE_STATE
            log.error(
                "t=%.3f s safe state: %s; nothing computed, the last torques stay until the plant's watchdog holds",
                t_s,
                decision.fault,
            )
        else:  # changed, e.g. stale while the plant restarted
            log.error("t=%.3f s safe state: %s", t_s, decision.fault)
        if self.guard.for_good:
            self.status_phase = ABORTED
            log.error("run aborted: %s", self.guard.for_good)

    @property
    def outputs(self) -> ControllerOutputs:
        """The outputs in force: the newest computed (held in the safe state)."""
        if self.out is None:
            raise RuntimeError("SupervisedController: no period computed yet")
        return self.out

    def _step(self, t_s: float, q: np.ndarray, qd: np.ndarray, grip_closed: tuple[bool, ...]) -> None:
        """The controller step on the newest found tip estimate not used yet; the status phase
        becomes ``done`` with the first ``done`` output."""
        tip_t, tip_xy = self._tip if self._tip is not None else (None, None)
        self._tip = None
        self.out = out = self.controller.step(ControllerInputs(t_s, q, qd, grip_closed, tip_t, tip_xy))
        self.just_done = out.phase == DONE and self.status_phase == RUNNING
        if self.just_done:
            self.status_phase = DONE

    def period(
        self,
        t_s: float,
        joint_age_s: float,
        tips: DueTips,
        q: np.ndarray,
        qd: np.ndarray,
        grip_closed: tuple[bool, ...],
        plant_running: bool = True,
        restarted: str = "",
        compute: bool = True,
        lead: bool = True,
    ) -> tuple[GuardDecision, bool]:
        """One period (the module docstring's order): :meth:`judge`, then, if ``compute`` (the
        real-time loop judges on wake-ups without a new period too), the controller step on the
        readings ``q``, ``qd`` ((2, 6) rad, rad/s, of ``t_s``) and the newest found tip estimate not
        used yet, unless in the safe state (:attr:`first_step_always`). ``lead``: whether this controller
        leads now; unless the newest step was a leader's too, the grip status is first followed
        (:meth:`~services.controller.controller.Controller.follow_grips`: the leader's grasp and
        release taken as this sequence's own) and a grip change it did not expect is no fault (the
        step that takes over from a shadow's state follows the old leader's grips once more). Returns
        the guard's decision and whether the outputs were computed (:attr:`outputs`: those in force)."""
        as_leader = lead and self._led  # the state judged, and stepped from, is a leader's
        if not as_leader:
            self.controller.follow_grips(grip_closed)
        decision = self.judge(t_s, joint_age_s, tips, grip_closed, plant_running, restarted, as_leader)
        if not compute or (decision.safe_state and (self.out is not None or not self.first_step_always)):
            self.just_done = False
            return decision, False
        self._step(t_s, q, qd, grip_closed)
        self._led = lead
        return decision, True
