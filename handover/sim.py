"""The whole hand-over in one process, deterministic for a given seed.

The same step functions the services run, called in the order the distributed rig
calls them within one control period ``k`` (period ``T`` = 3 ms):

1. the plant's encoder readings at ``t_k`` and, every camera period, a frame
   rendered from the plant state at ``t_k``; the tracker's estimate of that frame
   reaches the controller ``tip_latency_s`` later (exposure, read-out, tracking and
   transport of a real camera: :class:`~services.controller.tips.TipSchedule`);
2. the controller's period (:meth:`~services.controller.supervised.SupervisedController.period`,
   the same object the controller service runs): its input guard, then the controller step on the
   readings of ``t_k``, the newest tip estimate due and the grip status;
3. a grip or release request executed by the plant;
4. the plant advances ``T`` under the new torques (zero-order hold).

:class:`InProcessRig` holds these steps (:meth:`InProcessRig.control`, :meth:`InProcessRig.advance`);
:func:`run` records each period and ends the run. ``handover up --lockstep`` runs the same sequence
over Zenoh and must agree with this loop.

The controller service's input guard (:class:`services.controller.guard.InputGuard`)
judges every period on sim-time ages: the joint readings are those of ``t_k`` (age 0), the tip
estimate's age is the supervised controller's (``t_k`` minus the capture time of the newest estimate
delivered, found or not), the estimator's predicted theta std and, in the safe
state, the tilt of each new tip estimate. In the safe state the loop does what the service does:
it computes nothing (the last torques stay applied, zero-order hold) and the plant's watchdog holds
the arms once they are older than ``watchdog_s``; on leaving it the controller re-initialises its
estimator from the newest tip estimate (:meth:`~services.controller.controller.Controller.resume`).
The run does not stop on a fault; the summary reports the episodes (``safe_state_events``,
``last_fault``). ``SimConfig.tip_gap_s`` drops the tip estimates of a window (a paused vision service);
``SimConfig.torque_delay_periods`` delays the torque path by whole periods (fault injection for the
latency margin, :mod:`handover.commands.margin`).

With ``run.standby`` a second supervised controller (``standby``, design ``run.design_of("standby")``,
its own estimator) runs beside the first every period, on the same readings, tip estimates and grip
status; the plant applies the two outputs blended by the shares of a planned swap at ``run.swap_at_s``
(``run.swap_mode``: dbf, or the hard and both baselines) and executes the leader's grips
(:mod:`handover.swap`; the record gains ``shares`` and ``blend_step_Nm``, the summary ``swap``). Unlike
the live plant, this run does not refuse a pair whose blend is not certified: the summary's
``swap.certificate`` says why it is not. Without a standby the loop is the one controller's, bit for bit.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from handover.metrics import THETA_FALLEN_RAD, RunRecord, two_hand_internal_force_N
from handover.summary import run_summary
from handover.swap import SwapPlan, SwapRun
from services.controller.build import build_controller, controller_config
from services.controller.controller import DONE, ControllerConfig, ControllerOutputs
from services.controller.guard import InputGuard
from services.controller.supervised import SupervisedController
from services.controller.tips import DueTips, TipSchedule
from services.plant.plant import Watchdog, plant_from_run
from services.vision.camera import CameraConfig, camera_config
from services.vision.pipeline import VisionPipeline
from shared import rig
from shared.arms import ARMS
from shared.authority import pair_certificate
from shared.config import DEFAULTS, RunConfig
from shared.errors import ConfigError
from shared.model_error import true_rig_params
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
    old, the first one (the plant holds the first command it got)."""

    def __init__(self, delay: int) -> None:
        self._line: deque = deque(maxlen=delay + 1)

    def push(self, t_s: float, tau: np.ndarray) -> tuple[float, np.ndarray]:
        self._line.append((t_s, tau.copy()))  # a copy: the controller fills its torques in place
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


class InProcessRig:
    """The plant, the camera and the supervised controller of one in-process run, and the steps of
    one period (the module docstring's order): :meth:`control` (the camera's frame of ``t_k`` and the
    tip estimates due, :class:`~services.controller.tips.TipSchedule`; the period of the
    :class:`~services.controller.supervised.SupervisedController` on sim-time ages, joint age 0; its
    grip request executed), then :meth:`advance` (the torque path, the watchdog, the physics)."""

    def __init__(self, config: SimConfig) -> None:
        run_cfg = config.run
        self.plant, states = plant_from_run(run_cfg)
        self.t_s = states[0].t_s
        """Sim time (s) of the plant's newest readings: the period to compute."""
        self.watchdog = Watchdog(self.plant, run_cfg.watchdog_s)
        home_q = np.array([s.q for s in states])
        names = CONTROLLERS if run_cfg.standby else CONTROLLERS[:1]
        self.sups = [_supervised(config, run_cfg.design_of(name), home_q) for name in names]
        """The supervised controllers in :data:`~shared.processes.CONTROLLERS` order (the standby's only
        with ``run.standby``)."""
        self.swap = SwapRun(SwapPlan.from_run(run_cfg, self.t_s)) if run_cfg.standby else None
        """The swap's plan and per-period record (with a standby)."""
        if self.swap is not None and self.swap.plan.k0 is not None and (reason := pair_certificate(run_cfg)):
            log.warning("swap simulated although the live plant would refuse it: %s", reason)
        self.period_s = run_cfg.period_s
        self.vision = VisionPipeline(
            true_rig_params(run_cfg), config.camera or camera_config(run_cfg), calibration=rig.DEFAULT_PARAMS
        )
        self.schedule = TipSchedule.from_run(run_cfg)
        self.estimates: deque = deque()  # p_W_tip_xy (None: not found) of each expected capture, in order
        self.gap = config.tip_gap_s
        self.t_cmd = 0.0  # sim time of the newest torques computed (the service's newest TorqueCommand)
        self.torque_line = TorqueDelayLine(config.torque_delay_periods) if config.torque_delay_periods else None
        self.qacc_arms = _arms_view(
            self.plant.data.qacc, np.array([rig.arm_dof_adr(self.plant.model, arm) for arm in ARMS])
        )

    def tips(self, k: int, t: float) -> DueTips:
        """Period ``k``'s frame (a camera period outside the gap) and the tip estimates due at ``t``."""
        gap = self.gap
        if self.schedule.is_camera_period(k) and not (gap is not None and gap[0] <= t < gap[1]):
            meas = self.vision.step(self.plant.data.qpos).tip
            self.schedule.expect(t)
            self.estimates.append(meas.p_W_tip_xy if meas.found else None)
        return self.schedule.take(t, lambda _t_capture_s: self.estimates.popleft())

    @property
    def sup(self) -> SupervisedController:
        """The supervised controller whose grips the plant executes now (``controller`` until a swap is
        done): the one whose facts the summary gives."""
        return self.sups[self.swap.leader if self.swap is not None else 0]

    def control(self, k: int, t: float) -> ControllerOutputs:
        """The controllers' side of period ``k`` at ``t`` (s): every controller's period on the same
        readings, tip estimates and grip status (a controller that does not lead follows the grip
        status first, :meth:`~services.controller.controller.Controller.follow_grips`), then the
        leader's grip request executed; returns the outputs in force (held in the safe state, where
        the service computes nothing; with a standby the two blended, :meth:`~handover.swap.SwapRun.apply`).
        The commands count as new (:attr:`t_cmd`) when every controller with a share computed."""
        plant = self.plant
        tips, grips = self.tips(k, t), plant.grip_status()
        leader = self.swap.begin(k) if self.swap is not None else 0
        computed = []
        for i, sup in enumerate(self.sups):
            if i != leader:
                sup.controller.follow_grips(grips)
            computed.append(sup.period(t, 0.0, tips, plant.last_q, plant.last_qd, grips)[1])
        outs = [sup.outputs for sup in self.sups]
        shares = self.swap.shares[-1] if self.swap is not None else (1.0,)
        if all(c for c, share in zip(computed, shares) if share > 0.0):
            self.t_cmd = t
        request = outs[leader].grip_request
        if computed[leader] and request is not None:
            arm, close = request
            result = plant.grip(arm, close)
            log.info("t=%.3f s grip %s %s: %s", t, arm.key, "close" if close else "open", result.reason)
        return outs[0] if self.swap is None else self.swap.apply(outs)

    def advance(self, k: int, t: float, tau_cmd: np.ndarray) -> None:
        """The plant's side: the torque path (delayed by whole periods if so configured), the
        watchdog on the applied command's age, one period of physics."""
        # the service's watchdog path: the newest torques are of this period (age 0) unless the
        # controller is in its safe state, when they age until the watchdog holds
        tau_applied, t_applied = tau_cmd, self.t_cmd
        if self.torque_line is not None:
            t_applied, tau_applied = self.torque_line.push(self.t_cmd, tau_cmd)
        self.watchdog.update(t - t_applied, t - t_applied, k)
        tau = self.watchdog.torques() if self.watchdog.engaged else tau_applied
        self.t_s = self.plant.step(tau[0], tau[1], self.period_s)[0].t_s


def _supervised(config: SimConfig, design: str, home_q: np.ndarray) -> SupervisedController:
    """A started supervised controller of design ``design`` for ``config``'s run (arms parked at
    ``home_q`` (2, 6) rad)."""
    run_cfg = config.run
    controller_cfg = replace(controller_config(run_cfg, config.controller), design=design)
    controller = build_controller(rig.DEFAULT_PARAMS, run_cfg.scenario_spec, controller_cfg, home_q)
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
    """Run the hand-over in one process; the caller writes the files (:func:`handover.tools.mcap_io.write_run`).

    ``progress(t_s, phase, rho1, worst_f_int_N)`` is called at the first tick and at every phase
    change, with the worst internal force so far of the record
    (:func:`~handover.metrics.two_hand_internal_force_N`; None before the two-hand phase)."""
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
            rig_.advance(k, t, out.tau)
    finally:
        rig_.vision.close()
    loop_wall_s = time.perf_counter() - t_loop
    arrays = record.arrays()
    swap = None
    if rig_.swap is not None:
        arrays.update(rig_.swap.arrays())
        swap = (rig_.swap.plan.k0, rig_.swap.plan.done_k)
    last_phase = out.phase if out is not None else ""
    summary = run_summary(arrays, config.run, rig_.sup.facts(), fallen, last_phase, plant.grip_status(), swap)
    return SimResult(summary, arrays, loop_wall_s)
