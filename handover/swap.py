"""A controller swap in the in-process run (``handover simulate --standby``): who holds which share at
each period, who grips, and the outputs the plant applies.

The deterministic counterpart of the live rig's swap (:mod:`shared.authority`, the plant's arbiter):
two :class:`~services.controller.supervised.SupervisedController` run every period on the same
readings, tip estimates and grip status, ``controller`` (index 0) and ``standby`` (index 1, design
``run.design_of("standby")``). From ``k0``, the first period at or after ``run.swap_at_s``, the plant
applies ``sigma_a tau_a + sigma_b tau_b`` (:func:`blend_outputs`) with the shares of
:class:`SwapPlan`, by ``run.swap_mode``:

* ``dbf``: :func:`shared.authority.swap_schedule` ``(k0, swap_omega, period_s)``, done at its ``done_k``;
* ``hard``: ``(1, 0)`` before ``k0``, ``(0, 1)`` from it (done at ``k0``);
* ``both``: ``(1, 1)`` from ``k0`` on, both at full output and summed (§1's "reliable control"; never
  done: ``controller`` keeps the grips).

Grips are the leader's (``controller`` until the swap is done, then ``standby``); the other follows the
grip status (:meth:`~services.controller.controller.Controller.follow_grips`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.controller.controller import ControllerOutputs
from shared.authority import swap_schedule
from shared.config import RunConfig

DUE_TOL_S = 1e-9
"""A period at ``t_k`` counts as at or after ``swap_at_s`` when ``t_k >= swap_at_s - DUE_TOL_S``."""


@dataclass(frozen=True)
class SwapPlan:
    """The shares of the two controllers of a run with a standby, per period ``k``. ``k0``: the swap's
    first period (None: no swap, ``controller`` holds 1 throughout); ``mode``: ``run.swap_mode``."""

    mode: str
    k0: int | None
    omega: float
    period_s: float

    @classmethod
    def from_run(cls, run: RunConfig, t0_s: float) -> SwapPlan:
        """The plan of ``run`` whose period 0 is at sim time ``t0_s`` (s)."""
        k0 = None
        if run.swap_at_s >= 0.0:
            k0 = max(0, math.ceil((run.swap_at_s - t0_s - DUE_TOL_S) / run.period_s))
        return cls(run.swap_mode, k0, run.swap_omega, run.period_s)

    @property
    def done_k(self) -> int | None:
        """The first period at which ``standby`` alone leads (None: never, no swap or ``both``)."""
        if self.k0 is None or self.mode == "both":
            return None
        return swap_schedule(self.k0, self.omega, self.period_s).done_k if self.mode == "dbf" else self.k0

    def shares(self, k: int) -> tuple[float, float]:
        """``(sigma_controller, sigma_standby)`` at period ``k``."""
        if self.k0 is None or k < self.k0:
            return 1.0, 0.0
        if self.mode == "dbf":
            return swap_schedule(self.k0, self.omega, self.period_s).shares(k)
        return (0.0, 1.0) if self.mode == "hard" else (1.0, 1.0)

    def leader(self, k: int) -> int:
        """The index of the controller whose grip requests the plant executes at period ``k``."""
        done = self.done_k
        return 1 if done is not None and k >= done else 0


def blend_outputs(outs: list[ControllerOutputs], shares: tuple[float, float], leader: int) -> ControllerOutputs:
    """What the plant applies and the record keeps of one period: the commands (``tau``, ``f_W_hand``,
    ``qdd_cmd``, ``u_N``) summed with their ``shares``, the arm sharing ``rho`` their share-weighted mean
    (each controller's own sum to 1, so this does too), the estimates, the phase and the grip request
    the ``leader``'s. New arrays (the controllers fill theirs in place)."""
    sa, sb = shares
    a, b = outs
    lead = outs[leader]
    return ControllerOutputs(
        tau=sa * a.tau + sb * b.tau,
        grip_request=lead.grip_request,
        phase=lead.phase,
        rho=(sa * a.rho + sb * b.rho) / (sa + sb),
        u_N=sa * a.u_N + sb * b.u_N,
        f_W_hand=sa * a.f_W_hand + sb * b.f_W_hand,
        theta_hat=np.array(lead.theta_hat),
        p_W_base_hat=np.array(lead.p_W_base_hat),
        qdd_cmd=sa * a.qdd_cmd + sb * b.qdd_cmd,
    )


class SwapRun:
    """The swap's bookkeeping over one run, period by period: :meth:`begin` (the shares and the leader
    of period ``k``), then :meth:`apply` (the outputs the plant applies). ``shares``: the shares of each
    period; ``blend_step_Nm``: each period's part of the commanded-torque jump that is the shares'
    change, ``max |dsigma_a tau_a + dsigma_b tau_b|`` (N m; 0 while they stay), the bump the swap itself
    adds (a hard swap's is the whole output gap at ``k0``)."""

    def __init__(self, plan: SwapPlan) -> None:
        self.plan = plan
        self.leader = 0
        """Index of the controller whose grips the plant executes at the newest period."""
        self.shares: list[tuple[float, float]] = []
        self.blend_step_Nm: list[float] = []

    def begin(self, k: int) -> int:
        """Period ``k`` starts: record its shares; returns its leader."""
        self.shares.append(self.plan.shares(k))
        self.leader = self.plan.leader(k)
        return self.leader

    def apply(self, outs: list[ControllerOutputs]) -> ControllerOutputs:
        """The period's outputs in force of the two controllers, blended (:func:`blend_outputs`)."""
        (sa, sb), (pa, pb) = self.shares[-1], self.shares[-2] if len(self.shares) > 1 else self.shares[-1]
        step = 0.0 if (sa, sb) == (pa, pb) else float(np.abs((sa - pa) * outs[0].tau + (sb - pb) * outs[1].tau).max())
        self.blend_step_Nm.append(step)
        return blend_outputs(outs, (sa, sb), self.leader)

    def arrays(self) -> dict[str, np.ndarray]:
        """``shares`` (n, 2) and ``blend_step_Nm`` (n,) of the periods computed."""
        return {"shares": np.array(self.shares).reshape(-1, 2), "blend_step_Nm": np.array(self.blend_step_Nm)}
