"""The whole hand-over in one process, deterministic for a given seed.

The same step functions the services run, called in the order the distributed rig
calls them within one control period ``k`` (period ``T`` = 3 ms):

1. the plant's encoder readings at ``t_k`` and, every camera period, a frame
   rendered from the plant state at ``t_k``; the tracker's estimate of that frame
   reaches the controller ``tip_latency_s`` later (:class:`~services.controller.tips.TipSchedule`);
2. the controller's period (:meth:`~services.controller.supervised.SupervisedController.period`,
   the same object the controller service runs): its input guard on sim-time ages, then the
   controller step on the readings of ``t_k``, the newest tip estimate due and the grip status;
3. its commands admitted by the plant's arbiter, a grip or release request executed;
4. the plant's period (:class:`~services.plant.period.PlantPeriod`, the object the plant service runs):
   the watchdog, the blend, ``T`` of physics under it (zero-order hold), the period end's decisions.

:class:`InProcessRig` holds these steps (:meth:`InProcessRig.control`, :meth:`InProcessRig.advance`);
:func:`run` records each period and ends the run. ``handover up --lockstep`` runs the same sequence
over Zenoh and must agree with this loop. ``SimConfig.tip_gap_s`` and
``SimConfig.torque_delay_periods`` inject a tip gap and a torque-path delay; with ``run.standby`` a
second controller runs beside the first and the plant's arbiter blends the two by a swap's shares,
decided by the live plant's rule (``run.swap_at_s``; ``run.swap_mode``'s baselines as share schedules,
:func:`shared.authority.schedule_of`). The safe state in-process, the standby run and their reasons:
docs/architecture.md, "The in-process run".
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from handover.metrics import THETA_FALLEN_RAD, RunRecord, two_hand_internal_force_N
from handover.summary import run_summary
from services.controller.build import build_controller, controller_config
from services.controller.controller import DONE, ControllerConfig, ControllerOutputs
from services.controller.guard import InputGuard
from services.controller.supervised import SupervisedController
from services.controller.tips import DueTips, TipSchedule
from services.plant.period import PlantPeriod
from services.vision.camera import CameraConfig
from services.vision.pipeline import VisionPipeline
from services.vision.tracker import TipMeasurement
from shared import rig
from shared.arms import ARMS
from shared.authority import pair_certificate
from shared.config import DEFAULTS, RunConfig
from shared.errors import ConfigError
from shared.messages import GripCommand, TorqueCommand
from shared.model_error import nominal_rig_params
from shared.processes import CONTROLLERS

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimConfig:
    """One in-process run: the run settings, and optionally the step functions' own tuning.

    ``controller`` and ``camera`` default to their dataclass defaults; the run's settings
    (period, switching, design, camera period, seed) are applied on top, so a run setting has
    one value whichever way it is given.
    """

    run: RunConfig = DEFAULTS
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    camera: CameraConfig | None = None
    """None: :func:`services.vision.camera.camera_config` of the run."""
    tip_gap_s: tuple[float, float] | None = None
    """Sim-time window ``[t_start, t_end)`` (s) whose camera frames yield no tip estimate at all (a
    paused or dead vision service: nothing is delivered, not even "not found"); None: no gap."""
    torque_delay_periods: int = 0
    """Whole control periods between a torque command's computation and the plant applying it (a
    slow torque path; grip requests are not delayed). Until the first command is that old the plant
    holds the first one; the watchdog sees the applied command's age. 0: the rig's loop."""

    def __post_init__(self) -> None:
        if self.torque_delay_periods < 0:
            raise ConfigError(f"torque_delay_periods must be >= 0, got {self.torque_delay_periods}")


class TorqueDelayLine:
    """The torque path ``delay`` whole periods long: :meth:`push` the newest command ``(t_s, tau)`` each
    period and get the one the plant applies, ``delay`` periods older; until the first command is that
    old, the first one (the plant holds the first command it got). ``tau`` is copied when it is an array
    (the controller fills its torques in place)."""

    def __init__(self, delay: int) -> None:
        self._line: deque = deque(maxlen=delay + 1)

    def push(self, t_s: float, tau: Any) -> tuple[float, Any]:
        self._line.append((t_s, tau.copy() if isinstance(tau, np.ndarray) else tau))
        return self._line[0]


@dataclass(frozen=True)
class SimResult:
    """What a run computed: the JSON summary, the per-tick arrays (:meth:`RunRecord.arrays`) and the
    wall time of the control loop (s; model building and the summary excluded)."""

    summary: dict
    arrays: dict[str, np.ndarray]
    loop_wall_s: float


def _arms_view(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``a[idx]`` (2, 6) as a view of ``a`` (an array MuJoCo updates in place, read live by the
    loop); ConfigError unless the arms' indices ``idx`` (2, 6) are consecutive (the rig's are)."""
    lo = int(idx.flat[0])
    if not np.array_equal(idx.ravel(), np.arange(lo, lo + idx.size)):
        raise ConfigError(f"the arms' dofs must be consecutive, got {idx.tolist()}")
    return a[lo : lo + idx.size].reshape(idx.shape)


SIM_EPOCHS = (1, 2)
"""The process epochs of the in-process controllers (:data:`~shared.processes.CONTROLLERS` order): the
arbiter binds each name's slot to one."""


class CameraFeed:
    """The camera of an in-process run (``config``'s): each camera period's frame rendered and tracked
    (:class:`~services.vision.pipeline.VisionPipeline`), unless inside ``config.tip_gap_s``, its estimate due
    ``tip_latency_s`` later (:class:`~services.controller.tips.TipSchedule`). :attr:`last` is this period's
    measurement (None: no frame this period)."""

    def __init__(self, config: SimConfig) -> None:
        self.vision = VisionPipeline.of_run(config.run, config.camera)
        self.schedule = TipSchedule.from_run(config.run)
        self.estimates: deque = deque()  # p_W_tip_xy (None: not found) of each expected capture, in order
        self.gap = config.tip_gap_s
        self.last: TipMeasurement | None = None

    def tips(self, k: int, t: float, qpos: np.ndarray) -> DueTips:
        """Period ``k``'s frame of the scene at ``qpos`` (a camera period outside the gap) and the tip
        estimates due at ``t``."""
        gap = self.gap
        self.last = None
        if self.schedule.is_camera_period(k) and not (gap is not None and gap[0] <= t < gap[1]):
            self.last = meas = self.vision.step(qpos).tip
            self.schedule.expect(t)
            self.estimates.append(meas.p_W_tip_xy if meas.found else None)
        return self.schedule.take(t, lambda _t_capture_s: self.estimates.popleft())


class InProcessRig:
    """The plant's period (:class:`~services.plant.period.PlantPeriod`, the object the plant service
    runs), the camera and the supervised controllers of one in-process run, and the steps of one period
    (the module docstring's order): :meth:`control` (the camera's frame of ``t_k`` and the tip estimates
    due, :class:`~services.controller.tips.TipSchedule`; every controller's period on sim-time ages, joint
    age 0; their commands sent to the plant's arbiter, :meth:`send`, the leader's grip request executed),
    then :meth:`advance` (the watchdog, the blend, the physics, the period end's authority decisions).
    Receive times are the sim time (ns) a command was computed at, so the watchdog sees its age."""

    def __init__(self, config: SimConfig) -> None:
        run_cfg = config.run
        self.period = PlantPeriod(run_cfg, _certified)
        self.plant = self.period.plant
        self.watchdog = self.period.watchdog
        self.arbiter = self.period.arbiter
        states = self.period.states
        self.t_s = states[0].t_s
        """Sim time (s) of the plant's newest readings: the period to compute."""
        home_q = np.array([s.q for s in states])
        self.names = CONTROLLERS if run_cfg.standby else CONTROLLERS[:1]
        self.sups = [_supervised(config, run_cfg.design_of(name), home_q) for name in self.names]
        """The supervised controllers in :data:`~shared.processes.CONTROLLERS` order (the standby's only
        with ``run.standby``)."""
        self.arbiter.start(SIM_EPOCHS[0], 0, self.t_s)
        if run_cfg.standby and run_cfg.swap_at_s >= 0.0 and (reason := pair_certificate(run_cfg)):
            log.warning("swap simulated although the live plant would refuse it: %s", reason)
        self.shares: list[tuple[float, ...]] = []
        """With a standby: the shares of each period (:data:`~shared.processes.CONTROLLERS` order)."""
        self.blend_step_Nm: list[float] = []
        """With a standby: each period's part of the commanded-torque jump that is the shares' change,
        ``max |dsigma_a tau_a + dsigma_b tau_b|`` (N m; 0 while they stay)."""
        self.camera = CameraFeed(config)
        self.vision = self.camera.vision
        self.torque_line = TorqueDelayLine(config.torque_delay_periods) if config.torque_delay_periods else None
        self._sent: list[tuple[str, TorqueCommand, TorqueCommand, int]] = []
        """The newest commands sent, per controller: (name, arm 1, arm 2, receive time ns)."""
        self._seq = 0
        self.qacc_arms = _arms_view(
            self.plant.data.qacc, np.array([rig.arm_dof_adr(self.plant.model, arm) for arm in ARMS])
        )

    def tips(self, k: int, t: float) -> DueTips:
        """Period ``k``'s frame (a camera period outside the gap) and the tip estimates due at ``t``."""
        return self.camera.tips(k, t, self.plant.data.qpos)

    @property
    def leader(self) -> int:
        """The index of the controller the plant obeys now (its grips executed): the arbiter's active."""
        return self.names.index(self.arbiter.now.active)

    @property
    def sup(self) -> SupervisedController:
        """The supervised controller whose grips the plant executes now (``controller`` until a swap is
        done): the one whose facts the summary gives."""
        return self.sups[self.leader]

    def control(self, k: int, t: float) -> ControllerOutputs:
        """The controllers' side of period ``k`` at ``t`` (s): every controller's period on the same
        readings, tip estimates and grip status (a controller that does not lead follows the grip
        status first, :meth:`~services.controller.controller.Controller.follow_grips`), each computed
        one's commands with its share of the plant's authority sent (:meth:`send`), then the leader's
        grip request executed; returns the outputs the record keeps: the one controller's (held in the
        safe state, where the service computes nothing), with a standby the share-weighted blend of both
        (:func:`record_outputs`)."""
        plant = self.plant
        tips, grips = self.tips(k, t), plant.grip_status()
        leader = self.leader
        computed = []
        for i, sup in enumerate(self.sups):
            if i != leader:
                sup.controller.follow_grips(grips)
            computed.append(sup.period(t, 0.0, tips, plant.last_q, plant.last_qd, grips)[1])
        outs = [sup.outputs for sup in self.sups]
        arb = self.arbiter
        shares = tuple(arb.expected_share(name, epoch, k) for name, epoch in zip(self.names, SIM_EPOCHS))
        sent = [self.command(i, k, t, outs[i].tau, shares[i]) for i, c in enumerate(computed) if c]
        self.send(t, sent)
        request = outs[leader].grip_request
        if computed[leader] and request is not None:
            arm, close = request
            grip = GripCommand(seq=k, t_sim_s=t, arm=arm, close=close, request_id=k, epoch=SIM_EPOCHS[leader])
            refusal = self.period.grip(self.names[leader], grip)
            result = refusal or (self.period.last_grip.reason if self.period.last_grip is not None else "")
            log.info("t=%.3f s grip %s %s: %s", t, arm.key, "close" if close else "open", result)
        if len(self.sups) == 1:
            return outs[0]
        prev = self.shares[-1] if self.shares else shares
        dsig = [a - b for a, b in zip(shares, prev)]
        step = 0.0 if shares == prev else float(np.abs(dsig[0] * outs[0].tau + dsig[1] * outs[1].tau).max())
        self.shares.append(shares)
        self.blend_step_Nm.append(step)
        return record_outputs(outs, shares, leader)

    def command(self, i: int, k: int, t: float, tau: np.ndarray, share: float) -> tuple:
        """Controller ``i``'s commands of period ``k`` (``share * tau``, a new array), received at ``t``."""
        tau_shared = share * tau
        self._seq += 1
        c1, c2 = (
            TorqueCommand(seq=self._seq, t_sim_s=t, arm=arm, k=k, tau=tau_shared[arm], share=share, epoch=SIM_EPOCHS[i])
            for arm in ARMS
        )
        return (self.names[i], c1, c2, round(t * 1e9))

    def send(self, t: float, sent: list[tuple[str, TorqueCommand, TorqueCommand, int]]) -> None:
        """The period's commands ``(name, arm 1, arm 2, receive time ns)`` to the plant's arbiter, through
        the torque path (delayed by whole periods if so configured; a period with none sends the newest
        again, whose age then grows); refusals are logged."""
        if sent:
            self._sent = sent
        cmds = self._sent
        if self.torque_line is not None:
            cmds = self.torque_line.push(t, cmds)[1]
        for name, c1, c2, r_ns in cmds:
            for cmd in (c1, c2):
                if refusal := self.period.admit(name, cmd, r_ns):
                    log.warning("t=%.3f s: %s", t, refusal)

    def advance(self, k: int, t: float) -> None:
        """The plant's side of period ``k`` at ``t``: the watchdog on the applied commands' ages, the
        newest blend (or the held pair), one period of physics, the period end's authority decisions
        (:meth:`~services.plant.period.PlantPeriod.end`: a swap at ``run.swap_at_s`` by the live rule)."""
        period = self.period
        period.new_period()
        tau, _, _ = period.torques(round(t * 1e9))
        period.step(tau, whole_period=True)
        self.t_s = period.states[0].t_s
        for request_id, refusal in period.end(k):
            if refusal:
                log.warning("t=%.3f s: swap (request %d) refused: %s", self.t_s, request_id, refusal)

    def swap_span(self) -> tuple[int | None, int | None]:
        """The swap's ``(k0, done_k)`` by the arbiter's events (None each: none begun / never done)."""
        swap = next((e for e in self.arbiter.events if e["event"] == "swap"), None)
        if swap is None:
            return None, None
        return swap["swap_k0"], swap.get("done_k")


def _certified(active: str, to: str) -> str:
    """The in-process arbiter's certificate: every pair (the summary's ``swap.certificate`` says why the
    live plant would refuse one)."""
    return ""


def record_outputs(outs: list[ControllerOutputs], shares: tuple[float, ...], leader: int) -> ControllerOutputs:
    """What the record keeps of a period with two controllers: the commands (``tau``, ``f_W_hand``,
    ``qdd_cmd``, ``u_N``) summed with their ``shares`` (the arbiter's, as the plant applies them), the arm
    sharing ``rho`` their share-weighted mean, the estimates, the phase and the grip request the
    ``leader``'s. New arrays (the controllers fill theirs in place)."""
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


def _supervised(config: SimConfig, design: str, home_q: np.ndarray) -> SupervisedController:
    """A started supervised controller of design ``design`` for ``config``'s run (arms parked at
    ``home_q`` (2, 6) rad)."""
    run_cfg = config.run
    controller_cfg = replace(controller_config(run_cfg, config.controller), design=design)
    controller = build_controller(nominal_rig_params(run_cfg), run_cfg.scenario_spec, controller_cfg, home_q)
    sup = SupervisedController(InputGuard.from_run(run_cfg), controller)
    sup.start()
    return sup


class _PhaseProgress:
    """Calls ``progress(t_s, phase, rho1, worst_f_int_N)`` at the first tick and at every phase
    change, with the worst internal force so far of the record (None before the two-hand phase)."""

    def __init__(self, progress: Callable[[float, str, float, float | None], None] | None) -> None:
        self.progress = progress
        self.phase: str | None = None
        self.worst: float | None = None
        self.i_checked = 0  # record ticks already in worst

    def update(self, t: float, out: ControllerOutputs, record: RunRecord) -> None:
        if self.progress is None or out.phase == self.phase:
            return
        self.phase = out.phase
        i, n = self.i_checked, record.n
        f_int = two_hand_internal_force_N(record.f_meas_N[i:n], record.rho[i:n], record.holding[i:n])
        self.i_checked = n
        if f_int.size:
            self.worst = max(float(f_int.max()), self.worst or 0.0)
        self.progress(t, out.phase, float(out.rho[0]), self.worst)


def run(config: SimConfig, progress: Callable[[float, str, float, float | None], None] | None = None) -> SimResult:
    """Run the hand-over in one process; the caller writes the files (:func:`handover.tools.mcap.writer.write_run`).

    ``progress(t_s, phase, rho1, worst_f_int_N)`` is called at the first tick and at every phase
    change, with the worst internal force so far of the record
    (:func:`~handover.metrics.two_hand_internal_force_N`; None before the two-hand phase)."""
    if config.run.scenario == "relay":
        raise ConfigError("the relay runs through handover.relay.run_relay (handover simulate --scenario relay)")
    rig_ = InProcessRig(config)
    plant = rig_.plant
    n_max = int(config.run.scenario_spec.max_duration_s / config.run.period_s) + 1
    record = RunRecord(n_max)
    phases = _PhaseProgress(progress)
    fallen = False
    out = None
    t_loop = time.perf_counter()
    try:
        for k in range(n_max):
            t = rig_.t_s
            out = rig_.control(k, t)
            gt = plant.ground_truth()
            record.append(
                t,
                out,
                gt.theta_rad,
                gt.p_W_base,
                gt.f_W_hand_on_base_N,
                plant.grip_status(),
                rig_.qacc_arms,
                plant.data.qpos,
            )
            phases.update(t, out, record)
            theta_x, theta_y = gt.theta_rad.tolist()
            if abs(theta_x) > THETA_FALLEN_RAD or abs(theta_y) > THETA_FALLEN_RAD:
                fallen = True
                break
            if out.phase == DONE:
                break
            rig_.advance(k, t)
    finally:
        rig_.vision.close()
    loop_wall_s = time.perf_counter() - t_loop
    arrays = record.arrays()
    swap = None
    if len(rig_.sups) > 1:
        arrays["shares"] = np.array(rig_.shares).reshape(-1, 2)
        arrays["blend_step_Nm"] = np.array(rig_.blend_step_Nm)
        swap = rig_.swap_span()
    last_phase = out.phase if out is not None else ""
    summary = run_summary(arrays, config.run, rig_.sup.facts(), fallen, last_phase, plant.grip_status(), swap)
    return SimResult(summary, arrays, loop_wall_s)
