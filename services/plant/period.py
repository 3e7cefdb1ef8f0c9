"""The plant's half of one control period, as one pure object that every runner drives.

:class:`PlantPeriod` owns the plant, its watchdog, the :class:`~services.plant.arbiter.Arbiter` and
the evaluation rows (:class:`EvalLog`). A runner hands it what came and when (times in ns: the
real-time shell's monotonic clock, the in-process run's sim time) and gets back what to apply and
what to publish, in the order of period ``k``:

1. :meth:`PlantPeriod.grip`: a grip command, executed if the arbiter obeys its sender (the active's epoch);
2. :meth:`PlantPeriod.admit`: a torque command put to the arbiter (epoch, share), with one controller too;
3. :meth:`PlantPeriod.torques`: the watchdog fed each arm's newest command age (not in lockstep, where
   nothing advances without commands), the newest complete blend taken into the held pair (its eval
   row), and the torques to hold over the next physics step (the watchdog's while it holds, computed
   once per period);
4. :meth:`PlantPeriod.step`: physics (one 1 ms step, or the whole period at once); the readings to
   publish are then :attr:`PlantPeriod.states` and the plant's ``last_q``/``last_qd``;
5. :meth:`PlantPeriod.truth`: the ground truth and its eval row (the true joint accelerations);
6. :meth:`PlantPeriod.end`: the decisions at the period's end (the arbiter's failover and swap done, the
   operator's swap requests, ``run.swap_at_s``), one rule for every runner: a swap decided at the end of
   period ``k`` begins at ``k +`` :data:`~shared.authority.SWAP_LEAD_PERIODS`.

No I/O and no clock. The in-process run (:mod:`handover.sim`), the plant service's lockstep and
real-time shells (:mod:`services.plant.service`) are its callers.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from services.plant.arbiter import PRIMARY, Arbiter, Blend, Received
from services.plant.command_gate import TorquePair, lag_periods
from services.plant.plant import GripResult, Plant, PlantTruth, Watchdog, WatchdogEvent, plant_from_run
from shared import rig
from shared.authority import schedule_of
from shared.config import PHYSICS_STEP_S, RunConfig
from shared.messages import GripCommand, SwapRequest, TorqueCommand
from shared.processes import CONTROLLERS

SWAP_AT_WAIT_S = 1.0
"""``run.swap_at_s``: a swap that cannot begin yet (a standby not in step, none bound after a failover
until it rejoins, a swap under way) is asked again every period for this long (sim s), then asked once
more and refused with the reason; a refusal by the certificate is at once (measured: a swap at 6.0 s
refused because a stalled leader had failed over 0.4 s before)."""
SWAP_AT_TOL_S = 1e-9
"""A period end at ``t`` reaches ``run.swap_at_s`` when ``t >= swap_at_s - SWAP_AT_TOL_S`` (summed periods)."""


class EvalLog:
    """The plant's evaluation rows by period ``k`` for ``n`` periods, the one place they are filled:
    ``qacc`` (n, arms, 6) rad/s^2, the arms' true joint accelerations at each period's ground truth;
    ``qpos`` (n, nq) the whole MuJoCo state at that ground truth (the recording's 3D scene; NaN:
    never reached); ``shares`` (n, controllers) and ``tau`` (n, arms, 6) N m of the blend of period ``k``
    when it was applied (NaN: never). A period outside the ``n`` is not kept."""

    def __init__(self, n: int, nq: int = 0, n_arms: int = 2) -> None:
        self.qacc = np.zeros((n, n_arms, rig.N_ARM_JOINTS))
        self.qpos = np.full((n, nq), np.nan)
        self.shares = np.full((n, len(CONTROLLERS)), np.nan)
        self.tau = np.full((n, n_arms, rig.N_ARM_JOINTS), np.nan)

    def pair(self, blend: Blend) -> None:
        if 0 <= blend.k < self.shares.shape[0]:
            self.shares[blend.k] = blend.shares
            self.tau[blend.k] = blend.tau

    def truth(self, k: int, qacc_arms: np.ndarray, qpos: np.ndarray) -> None:
        if 0 <= k < self.qacc.shape[0]:
            self.qacc[k] = qacc_arms
            self.qpos[k] = qpos


class PlantPeriod:
    """The plant's period (see the module docstring) of run ``run``: ``certify(from, to)`` is the
    arbiter's certificate question ("" when the pair's blend is certified); ``n_eval``: the periods the
    :class:`EvalLog` keeps (0: none)."""

    def __init__(self, run: RunConfig, certify: Callable[[str, str], str], n_eval: int = 0) -> None:
        self.run = run
        self.plant: Plant
        self.plant, self.states = plant_from_run(run)  # as every runner builds it
        self.watchdog = Watchdog(self.plant, run.watchdog_s)
        """The hold when torque commands stop (pure; :meth:`torques` feeds it the commands' ages)."""
        self.arbiter = Arbiter(
            run.period_s,
            round(run.watchdog_s * 1e9),
            lag_periods(run.watchdog_s, run.period_s),
            certify,
            schedule_of(run.swap_mode),
            len(self.plant.arms),
        )
        self.feeds_watchdog = not run.lockstep
        self.steps = run.steps_per_period
        """Physics steps per control period (3 at the defaults)."""
        self.n = 0
        """Physics steps taken; the current sample's period is ``k = n // steps``."""
        self.k = 0
        self.pair: TorquePair | None = None
        """The held torques (None before the first blend or start-up pair)."""
        self.pairs_applied = 0
        """Blends (every arm, one period) switched in."""
        self.arms = self.plant.arms
        """The rig's arms, in row order (the paper's two; up to four in the relay)."""
        self.eval = EvalLog(n_eval, self.plant.model.nq, len(self.arms))
        self.arm_dofs = np.array([rig.arm_dof_adr(self.plant.model, arm) for arm in self.arms])
        self.last_grip: GripResult | None = None
        """The plant's answer to the newest grip command executed."""
        self._hold_tau: tuple[np.ndarray, ...] | None = None
        self._swap_at_pending = run.swap_at_s >= 0.0

    # ----- commands ---------------------------------------------------------------------------------

    def start(self, *received: Received) -> tuple[TorquePair, list[str]]:
        """The start-up commands ``(TorqueCommand, receive time ns)`` of every arm of :data:`PRIMARY`, in
        row order: event ``start`` (bound to its epoch), each admitted, and held until the first blend.
        The held torques and the refusals ("" each when admitted)."""
        if len(received) != len(self.arms):
            raise ValueError(f"the start-up pair needs {len(self.arms)} arms' commands, got {len(received)}")
        self.arbiter.start(received[0][0].epoch, self.k, float(self.plant.data.time))
        refusals = [self.admit(PRIMARY, cmd, r) for cmd, r in received]
        self.pair = TorquePair(*(cmd for cmd, _ in received))
        return self.pair, refusals

    def admit(self, name: str, cmd: TorqueCommand, r_ns: int) -> str:
        """Controller ``name``'s command received at ``r_ns`` put to the arbiter: "" or the refusal."""
        return self.arbiter.admit(name, cmd, self.k, r_ns)

    def grip(self, name: str, cmd: GripCommand) -> str:
        """Controller ``name``'s grip command executed, if the arbiter obeys its sender
        (:meth:`Arbiter.grip_verdict`): "" then (:attr:`last_grip` the plant's answer), else the refusal.
        A grip of an arm this rig does not have is refused."""
        if cmd.arm not in self.arms:
            return f"GripCommand.arm: {cmd.arm} is not one of this rig's {len(self.arms)} arms"
        verdict = self.arbiter.grip_verdict(name, cmd)
        if not verdict:
            self.last_grip = self.plant.grip(cmd.arm, cmd.close)
        return verdict

    def has_all(self, names: Iterable[str], k: int) -> bool:
        """Lockstep: whether every controller of ``names`` has every arm's command of period ``k`` in."""
        slots = self.arbiter.slots
        return all(slots[n].has(k) for n in names)

    # ----- torques and physics -----------------------------------------------------------------------

    def new_period(self) -> None:
        """A period's first step is next: the watchdog's hold torques are computed afresh."""
        self._hold_tau = None

    def torques(self, now_ns: int) -> tuple[tuple[np.ndarray, ...], Blend | None, WatchdogEvent | None]:
        """The torques to hold over the next step at ``now_ns``: the watchdog fed (unless lockstep), the
        newest complete blend taken (and its eval row); returns the torques, the blend taken (None: the
        held pair stays) and the watchdog's transition (None: none). Needs a held pair or a blend."""
        event = None
        if self.feeds_watchdog:
            arb = self.arbiter
            event = self.watchdog.update([(now_ns - arb.fresh_ns(arm)) * 1e-9 for arm in self.arms], self.k)
        pair = self.pair
        blend = self.arbiter.blend(pair.k if pair is not None else -1)
        if blend is not None:
            if pair is None:
                pair = self.pair = TorquePair.of_blend(blend)
            else:
                pair.take(blend)
            self.pairs_applied += 1
            self.eval.pair(blend)
        if pair is None:
            raise RuntimeError("no torques to hold: neither a start-up pair nor a blend")
        if not self.watchdog.engaged:
            return pair.tau, blend, event
        if self._hold_tau is None:  # computed once per period and held over its remaining steps
            self._hold_tau = self.watchdog.torques()
        return self._hold_tau, blend, event

    def step(self, taus: tuple[np.ndarray, ...], whole_period: bool = False) -> None:
        """Physics under each arm's torques (6,) N m held over it: one step (:data:`~shared.config.PHYSICS_STEP_S`)
        or, ``whole_period``, the period's steps in one call (the in-process run); the readings after it in
        :attr:`states`, the step count ``n`` and the period ``k = n // steps`` advanced."""
        if whole_period:
            self.states = self.plant.step_arms(taus, self.run.period_s)
            self.n += self.steps
        else:
            self.states = self.plant.step_arms(taus, PHYSICS_STEP_S)
            self.n += 1
        self.k = self.n // self.steps

    def truth(self) -> PlantTruth:
        """The ground truth now, and its eval row (the arms' true joint accelerations, after its forward pass)."""
        gt = self.plant.ground_truth()
        if self.eval.qacc.shape[0]:
            self.eval.truth(self.k, self.plant.data.qacc[self.arm_dofs], self.plant.data.qpos)
        return gt

    # ----- the period's end ----------------------------------------------------------------------------

    def end(self, k: int, due_k: int | None = None, requests: Iterable[SwapRequest] = ()) -> list[tuple[int, str]]:
        """The decisions at the end of period ``k`` (the plant's sim time now): the arbiter's
        (:meth:`Arbiter.end_of_period`, judging up to ``due_k``), then the operator's swap ``requests``
        and ``run.swap_at_s`` once a period end reaches it (asked again every period while it cannot begin,
        for :data:`SWAP_AT_WAIT_S`). Returns ``(request_id, refusal)`` of every swap asked (-1: swap_at_s;
        refusal "" when begun)."""
        t_sim_s = float(self.plant.data.time)
        arb = self.arbiter
        arb.end_of_period(k, t_sim_s, due_k)
        asked = [(r.request_id, arb.request_swap(k, t_sim_s, r.to, r.omega, r.request_id)) for r in requests]
        run = self.run
        if self._swap_at_pending and t_sim_s >= run.swap_at_s - SWAP_AT_TOL_S:
            to = next(n for n in CONTROLLERS if n != arb.now.active)
            if not arb.swap_blocker(k, to) or t_sim_s >= run.swap_at_s + SWAP_AT_WAIT_S:
                self._swap_at_pending = False
                asked.append((-1, arb.request_swap(k, t_sim_s, to, run.swap_omega)))
        return asked
