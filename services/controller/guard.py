"""The controller's input guard: when stale or orphaned inputs put it in its safe state.

A pure policy, no I/O, no clock: the caller measures the ages of its inputs on its own (the
receiver's) clock and passes them in; the guard says whether the controller may act on them and
what changed. Every runner drives it through
:class:`~services.controller.supervised.SupervisedController` (which also states the one definition
of the tip age given here).

The rule, in order of precedence: (1) the plant was restarted under the controller (a period message
of a new plant epoch) and (2) a grip changed that the controller did not ask for
(:func:`unexpected_grip`) are faults for good; (3) once the plant runs, joint states older than
``joint_stale_s``; (4) once a tip estimate has been seen, the estimator's predicted theta std beyond
``theta_std_max_rad`` (:data:`THETA_STD_MAX_RAD`, a ride-through of ~600 ms) or a tip estimate older
than ``tip_stale_s``. Entering the safe state counts an episode (``safe_state_events``); the fault
text stays that of the entry while the inputs stay stale.

Leaving it takes ``resume_tips`` consecutive new tip estimates that are upright enough (else "cannot
recover: ...", for good), consistent (:data:`RESUME_INNOVATION_MAX_RAD`), over a dwell
(:data:`RESUME_DWELL_S`) and within the ride-through bound; then the caller re-initialises the
estimator (:meth:`~services.controller.controller.Controller.resume`). The measurements behind the
bounds and the reasons of each rule: docs/faults.md, "The input guard".
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from shared.arms import arms_of
from shared.config import RunConfig
from shared.messages import GripStatus, JointState, TipEstimate


class Transition(enum.Enum):
    """What one :meth:`InputGuard.check` changed."""

    NONE = "none"
    ENTERED = "entered"
    """Fine before, faulted now: a new safe-state episode."""
    CHANGED = "changed"
    """Still in the safe state under another fault (the plant restarted meanwhile)."""
    LEFT = "left"
    """Inputs fresh again: the controller resumes."""


@dataclass(frozen=True)
class GuardDecision:
    """``fault``: why the controller is in its safe state ("" when it may act); ``transition``: what
    this check changed."""

    fault: str
    transition: Transition

    @property
    def safe_state(self) -> bool:
        return bool(self.fault)


_FINE = GuardDecision("", Transition.NONE)

THETA_STD_MAX_RAD = 0.025
"""Ride-through bound on the predicted theta std (rad); the measurement behind it: docs/faults.md."""
RESUME_TIPS = 3
"""Consecutive new tip estimates before resuming (50 ms at 60 Hz): one re-initialises, the others confirm."""
THETA_RESUME_MAX_RAD = 0.10
"""Largest tilt (rad) the controller resumes into: the 1.0 s ride-through reached 0.10 rad at 2 N, and
a resume into 0.177 rad lets the pendulum fall."""


RESUME_CAPTURE_AGE_MAX_S = 0.1
"""Oldest capture (s before the controller's newest period) of a tip estimate that counts towards
resuming. Why: a camera paused with SIGSTOP sends, when it continues, the scene it had before (its
inbox was paused too), so estimates of the tilt before the gap must not count. The nominal age is
the camera's latency, 20-40 ms."""


RESUME_INNOVATION_MAX_RAD = 0.01
"""Largest difference (rad) between a counted tip estimate's tilt and the straight line through the two
before it. Measured in-process (a tip gap of 0.8 and 1.0 s at 6.0 s, :func:`handover.sim.run`; both
recovered): the tilts on resuming grew by 0.0013-0.0037 rad per camera period and left that line by
0.0007 rad; 0.01 rad is the jump of a mistracked or stale tip, not a falling pendulum's tilt."""
RESUME_DWELL_S = 0.03
"""Shortest span (s) of the counted tip estimates' captures: two camera periods at 60 Hz, more
estimates when frames are dropped (a slow host)."""


def counts_for_resume(capture_age_s: float) -> bool:
    """Whether a new tip estimate captured ``capture_age_s`` before the newest period is fresh enough
    to count towards resuming (:data:`RESUME_CAPTURE_AGE_MAX_S`)."""
    return capture_age_s <= RESUME_CAPTURE_AGE_MAX_S


def unexpected_grip(closed: tuple[bool, ...], holding: tuple[bool, ...], pending: tuple[bool, ...]) -> str:
    """The fault of a grip the controller did not ask for ("" when every grip is as expected).

    ``closed``: the plant's newest GripStatus per arm; ``holding``: the arms the controller holds the
    base with; ``pending``: the arms whose grip change it has requested and awaits. An arm without a
    pending request must be closed exactly when it is held: held and open is a release nobody asked
    for, free and closed a grasp nobody asked for. Arm 1 is judged first (it holds at the start).
    """
    for arm in arms_of(len(closed)):
        if pending[arm] or closed[arm] == holding[arm]:
            continue
        if holding[arm]:
            return f"grip of {arm.key} opened without a release request"
        return f"grip of {arm.key} closed without a grasp request"
    return ""


class InputGuard:
    """Input-staleness and restart policy of the controller (see the module docstring).

    ``joint_stale_s``, ``tip_stale_s``: age limits (s, > 0), the run's
    :attr:`~shared.config.RunConfig.joint_stale_s` and :attr:`~shared.config.RunConfig.tip_stale_s`.
    State: ``fault`` (the current fault, "" when fine), ``last_fault`` (the latest fault entered,
    kept after leaving), ``safe_state_events`` (episodes entered). A check that changes nothing
    returns the previous decision object: the per-tick path allocates nothing.
    """

    def __init__(
        self,
        joint_stale_s: float,
        tip_stale_s: float,
        theta_std_max_rad: float = THETA_STD_MAX_RAD,
        resume_tips: int = RESUME_TIPS,
        theta_resume_max_rad: float = THETA_RESUME_MAX_RAD,
    ) -> None:
        if not (joint_stale_s > 0.0 and tip_stale_s > 0.0):
            raise ValueError(f"age limits must be > 0 s, got joint {joint_stale_s}, tip {tip_stale_s}")
        if not (theta_std_max_rad > 0.0 and theta_resume_max_rad > 0.0 and resume_tips >= 1):
            raise ValueError(
                f"theta limits must be > 0 rad and resume_tips >= 1, got {theta_std_max_rad}, "
                f"{theta_resume_max_rad}, {resume_tips}"
            )
        self.joint_stale_s = joint_stale_s
        self.tip_stale_s = tip_stale_s
        self.theta_std_max_rad = theta_std_max_rad
        self.resume_tips = resume_tips
        self.theta_resume_max_rad = theta_resume_max_rad
        self.fresh_tips = 0
        """New tip estimates counted since the inputs were last fresh in the safe state."""
        self._counted: list[tuple[float, float]] = []  # (capture s, tilt rad) of the counted estimates
        self._resumed = False  # left the safe state; the given std is the frozen estimate's until within bound
        self.recover_fault = ""
        """A failed recovery (kept for good)."""
        self.fault = ""
        self.last_fault = ""
        self.safe_state_events = 0
        self.grip_fault = ""
        """The first unexpected grip change given to :meth:`check` (kept for good)."""
        self.restart_fault = ""
        """The plant restart given to :meth:`check` (kept for good)."""
        self._decision = _FINE

    @classmethod
    def from_run(cls, run: RunConfig) -> InputGuard:
        """The guard with the run's age limits."""
        return cls(run.joint_stale_s, run.tip_stale_s)

    @property
    def for_good(self) -> str:
        """The fault that ends the run ("" while the safe state may still be left): a plant restart, an
        unexpected grip change or a failed recovery. The service then aborts (phase ``aborted``)."""
        return self.restart_fault or self.grip_fault or self.recover_fault

    @property
    def recovering(self) -> bool:
        """In the safe state with fresh inputs, counting new tip estimates before resuming."""
        return self.fresh_tips > 0

    def _fault_of(self, joint_age_s: float, tip_age_s: float | None, plant_running: bool, theta_std_rad: float) -> str:
        if self.restart_fault:
            return self.restart_fault
        if self.grip_fault:
            return self.grip_fault
        if self.recover_fault:
            return self.recover_fault
        if plant_running and joint_age_s > self.joint_stale_s:
            return f"joint state stale: {joint_age_s * 1e3:.1f} ms old (limit {self.joint_stale_s * 1e3:g} ms)"
        if tip_age_s is not None and tip_age_s > self.tip_stale_s:
            return f"tip estimate stale: {tip_age_s * 1e3:.1f} ms old (limit {self.tip_stale_s * 1e3:g} ms)"
        # in the safe state the estimate is frozen (nothing is computed) and is re-initialised on resuming;
        # after resuming, the std given is the frozen one's until the first tick on the resumed estimate
        if self._resumed and theta_std_rad <= self.theta_std_max_rad:
            self._resumed = False
        if tip_age_s is not None and theta_std_rad > self.theta_std_max_rad and not self.fault and not self._resumed:
            return (
                f"tip estimate stale: predicted theta std {theta_std_rad:.3f} rad "
                f"(limit {self.theta_std_max_rad:g} rad) after {tip_age_s * 1e3:.1f} ms"
            )
        return ""

    def check(
        self,
        joint_age_s: float,
        tip_age_s: float | None,
        plant_running: bool,
        restarted: str = "",
        grip_fault: str = "",
        theta_std_rad: float = 0.0,
        tip_theta_rad: float | None = None,
        tip_t_capture_s: float | None = None,
        resume_theta_std_rad: float | None = None,
    ) -> GuardDecision:
        """Judge one tick's inputs.

        ``joint_age_s``: age (s) of the staler arm's newest joint state; ``tip_age_s``: age (s) of
        the newest tip estimate, None if none has been seen; ``plant_running``: the plant has left
        its initial period (before that it re-publishes ``t_0`` slowly, so joint ages say nothing);
        ``restarted``: the fault text of a plant restart ("" if none), for good once given;
        ``grip_fault``: this tick's :func:`unexpected_grip` ("" if none), kept for good once given;
        ``theta_std_rad``: the estimator's predicted theta std (rad) at its newest tick;
        ``tip_theta_rad``: the largest |theta| (rad, over the axes) measured from a tip estimate new
        at this check, None when none is new; ``tip_t_capture_s``: its capture time (s, sim; None:
        the estimates are taken as evenly spaced and the dwell is not judged);
        ``resume_theta_std_rad``: the predicted theta std (rad) of the estimate re-initialised from it
        at the newest period (None: not judged).
        """
        if grip_fault and not self.grip_fault:
            self.grip_fault = grip_fault
        if restarted and not self.restart_fault:
            self.restart_fault = restarted
        fault = self._fault_of(joint_age_s, tip_age_s, plant_running, theta_std_rad)
        if self.fault and not fault:  # fresh inputs in the safe state: recover, or not at all
            fault = self._recover(tip_theta_rad, tip_t_capture_s, resume_theta_std_rad)
        else:
            self._count_again()
        if fault and not self.fault:
            self.fault = self.last_fault = fault
            self.safe_state_events += 1
            self._decision = GuardDecision(fault, Transition.ENTERED)
        elif fault and self.for_good and self.fault != fault:
            self.fault = self.last_fault = fault
            self._decision = GuardDecision(fault, Transition.CHANGED)
        elif not fault and self.fault:
            self.fault = ""
            self._resumed = True
            self._decision = GuardDecision("", Transition.LEFT)
        elif self._decision.transition is not Transition.NONE:
            self._decision = GuardDecision(self.fault, Transition.NONE) if self.fault else _FINE
        return self._decision

    def _count_again(self, first: tuple[float, float] | None = None) -> None:
        """Start the count of tip estimates towards resuming again (with ``first`` counted, if given)."""
        self._counted = [first] if first is not None else []
        self.fresh_tips = len(self._counted)

    def _recover(self, tip_theta_rad: float | None, t_capture_s: float | None, resume_std_rad: float | None) -> str:
        """The fault while recovering (the module doc's rule): the current one until ``resume_tips``
        consistent new tip estimates came over the dwell within the ride-through bound, "" then; a
        failed recovery (kept for good) if one of them is tilted beyond the limit."""
        if tip_theta_rad is None:
            return self.fault
        if tip_theta_rad > self.theta_resume_max_rad:
            self.recover_fault = (
                f"cannot recover: theta {tip_theta_rad:.2f} rad > {self.theta_resume_max_rad:.2f} rad "
                f"(after: {self.fault})"
            )
            self._count_again()
            return self.recover_fault
        t = t_capture_s if t_capture_s is not None else float(len(self._counted))  # evenly spaced
        if not self._consistent(t, tip_theta_rad):
            self._count_again((t, tip_theta_rad))
            return self.fault
        self._counted.append((t, tip_theta_rad))
        self.fresh_tips = len(self._counted)
        dwell_ok = t_capture_s is None or t - self._counted[0][0] >= RESUME_DWELL_S - 1e-9
        std_ok = resume_std_rad is None or resume_std_rad <= self.theta_std_max_rad
        if self.fresh_tips < self.resume_tips or not (dwell_ok and std_ok):
            return self.fault
        self._count_again()
        return ""

    def _consistent(self, t: float, theta: float) -> bool:
        """Whether tilt ``theta`` at ``t`` lies within :data:`RESUME_INNOVATION_MAX_RAD` of the line
        through the two counted estimates before it (of the one before it; any first one is)."""
        if not self._counted:
            return True
        if len(self._counted) == 1:
            return abs(theta - self._counted[0][1]) <= RESUME_INNOVATION_MAX_RAD
        (t1, th1), (t2, th2) = self._counted[-2:]
        predicted = th2 + (th2 - th1) * (t - t2) / (t2 - t1) if t2 > t1 else th2
        return abs(theta - predicted) <= RESUME_INNOVATION_MAX_RAD


def missing_start_inputs(
    js: JointState | None, gs: list[GripStatus | None], tip: TipEstimate | None, tau_matched: bool, need_tip: bool
) -> list[str]:
    """What the first tick still lacks ([] when it can run), each naming its source.

    ``js``: the newest period message (both arms' joint states, None before the first);
    ``gs``: the newest grip status per arm (None before the first);
    ``tip``: the newest tip estimate; ``tau_matched``: the torque publishers have subscribers
    (the plant); ``need_tip``: a tip estimate with ``found`` is required (real time).
    """
    missing = ["joint states of every arm (plant, period_state)"] if js is None else []
    missing += [f"grip status of {arm.key} (plant)" for arm, m in zip(arms_of(len(gs)), gs) if m is None]
    if not tau_matched:
        missing.append("a subscriber of the torque commands (plant)")
    if need_tip and tip is None:
        missing.append("tip estimate (vision)")
    elif need_tip and tip is not None and not tip.found:
        missing.append(
            f"tip estimate with the tip found (vision: the newest, of t={tip.t_capture_s:.3f} s, did not find it)"
        )
    return missing
