"""The controller's input guard: when stale or orphaned inputs put it in its safe state.

A pure policy, no I/O, no clock: the caller measures the ages of its inputs on its own (the
receiver's) clock and passes them in; the guard says whether the controller may act on them and
what changed. The real-time service (:mod:`services.controller.service`) stops publishing torques
while the guard reports a fault (the plant's watchdog then holds the arms); the in-process run
(:func:`handover.sim.run`) applies the same guard on sim-time ages and reports its episodes.

The rule, in order of precedence:

1. the plant was restarted under the controller (a period message of a new plant epoch): a fault for good,
   since the estimator and the hand-over sequence belong to the old run;
2. a grip changed that the controller did not ask for (:func:`unexpected_grip`: a hand it holds with
   opened without a release request, or a free hand closed without a grasp request): a fault for good,
   since the controller's laws assume the holds it knows (a forged release once let the base fall
   freely while the controller went on); only a restart replaces it;
3. once the plant runs, the joint states are older than ``joint_stale_s``;
4. once a tip estimate has been seen, it is older than ``tip_stale_s``.

Entering the safe state counts an episode (``safe_state_events``); the fault text stays that of
the entry while the inputs stay stale (only a restart or a grip fault replaces it). Fresh inputs
leave the safe state, except after a restart or a grip fault.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from shared import keys
from shared.config import RunConfig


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


def unexpected_grip(closed: tuple[bool, bool], holding: tuple[bool, bool], pending: tuple[bool, bool]) -> str:
    """The fault of a grip the controller did not ask for ("" when every grip is as expected).

    ``closed``: the plant's newest GripStatus per arm; ``holding``: the arms the controller holds the
    base with; ``pending``: the arms whose grip change it has requested and awaits. An arm without a
    pending request must be closed exactly when it is held: held and open is a release nobody asked
    for, free and closed a grasp nobody asked for. Arm 1 is judged first (it holds at the start).
    """
    for i in range(2):
        if pending[i] or closed[i] == holding[i]:
            continue
        if holding[i]:
            return f"grip of {keys.ARMS[i]} opened without a release request"
        return f"grip of {keys.ARMS[i]} closed without a grasp request"
    return ""


class InputGuard:
    """Input-staleness and restart policy of the controller (see the module docstring).

    ``joint_stale_s``, ``tip_stale_s``: age limits (s, > 0), the run's
    :attr:`~shared.config.RunConfig.joint_stale_s` and :attr:`~shared.config.RunConfig.tip_stale_s`.
    State: ``fault`` (the current fault, "" when fine), ``last_fault`` (the latest fault entered,
    kept after leaving), ``safe_state_events`` (episodes entered). A check that changes nothing
    returns the previous decision object: the per-tick path allocates nothing.
    """

    def __init__(self, joint_stale_s: float, tip_stale_s: float) -> None:
        if not (joint_stale_s > 0.0 and tip_stale_s > 0.0):
            raise ValueError(f"age limits must be > 0 s, got joint {joint_stale_s}, tip {tip_stale_s}")
        self.joint_stale_s = joint_stale_s
        self.tip_stale_s = tip_stale_s
        self.fault = ""
        self.last_fault = ""
        self.safe_state_events = 0
        self.grip_fault = ""
        """The first unexpected grip change given to :meth:`check` (kept for good)."""
        self._decision = _FINE

    @classmethod
    def from_run(cls, run: RunConfig) -> InputGuard:
        """The guard with the run's age limits."""
        return cls(run.joint_stale_s, run.tip_stale_s)

    def _fault_of(self, joint_age_s: float, tip_age_s: float | None, plant_running: bool, restarted: str) -> str:
        if restarted:
            return restarted
        if self.grip_fault:
            return self.grip_fault
        if plant_running and joint_age_s > self.joint_stale_s:
            return f"joint state stale: {joint_age_s * 1e3:.1f} ms old (limit {self.joint_stale_s * 1e3:g} ms)"
        if tip_age_s is not None and tip_age_s > self.tip_stale_s:
            return f"tip estimate stale: {tip_age_s * 1e3:.1f} ms old (limit {self.tip_stale_s * 1e3:g} ms)"
        return ""

    def check(self, joint_age_s: float, tip_age_s: float | None, plant_running: bool,
              restarted: str = "", grip_fault: str = "") -> GuardDecision:
        """Judge one tick's inputs.

        ``joint_age_s``: age (s) of the staler arm's newest joint state; ``tip_age_s``: age (s) of
        the newest tip estimate, None if none has been seen; ``plant_running``: the plant has left
        its initial period (before that it re-publishes ``t_0`` slowly, so joint ages say nothing);
        ``restarted``: the fault text of a plant restart ("" if none), for good once given;
        ``grip_fault``: this tick's :func:`unexpected_grip` ("" if none), kept for good once given.
        """
        if grip_fault and not self.grip_fault:
            self.grip_fault = grip_fault
        fault = self._fault_of(joint_age_s, tip_age_s, plant_running, restarted)
        if fault and not self.fault:
            self.fault = self.last_fault = fault
            self.safe_state_events += 1
            self._decision = GuardDecision(fault, Transition.ENTERED)
        elif fault and (restarted or self.grip_fault) and self.fault != fault:
            self.fault = self.last_fault = fault
            self._decision = GuardDecision(fault, Transition.CHANGED)
        elif not fault and self.fault:
            self.fault = ""
            self._decision = GuardDecision("", Transition.LEFT)
        elif self._decision.transition is not Transition.NONE:
            self._decision = GuardDecision(self.fault, Transition.NONE) if self.fault else _FINE
        return self._decision
