"""The whole hand-over in one process, deterministic for a given seed.

The same step functions the services run, called in the order the distributed rig
calls them within one control period ``k`` (period ``T`` = 3 ms):

1. the plant's encoder readings at ``t_k`` and, every camera period, a frame
   rendered from the plant state at ``t_k``; the tracker's estimate of that frame
   reaches the controller ``tip_latency_s`` later (exposure, read-out, tracking and
   transport of a real camera);
2. the controller step on the readings of ``t_k``, the newest tip estimate and the
   grip status;
3. a grip or release request executed by the plant;
4. the plant advances ``T`` under the new torques (zero-order hold).

``handover up --lockstep`` runs the same sequence over Zenoh and must agree with
this loop.

The controller service's input guard (:class:`services.controller.guard.InputGuard`)
judges every period on sim-time ages: the joint readings are those of ``t_k`` (age 0),
the tip estimate's age is ``t_k`` minus the capture time of the newest estimate delivered
(found or not, as the service sees them), the estimator's predicted theta std and, in the safe
state, the tilt of each new tip estimate. In the safe state the loop does what the service does:
it computes nothing (the last torques stay applied, zero-order hold) and the plant's watchdog holds
the arms once they are older than ``watchdog_s``; on leaving it the controller re-initialises its
estimator from the newest tip estimate (:meth:`~services.controller.controller.Controller.resume`).
The run does not stop on a fault; the summary reports the episodes (``safe_state_events``,
``last_fault``). ``SimConfig.tip_gap_s`` drops the tip estimates of a window (a paused vision service);
``SimConfig.torque_delay_periods`` delays the torque path by whole periods (fault injection for the
latency margin, :mod:`handover.commands.margin`).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from handover.metrics import THETA_FALLEN_RAD, RunRecord, summarise, two_hand_internal_force_N
from services.controller.controller import DONE, ControllerConfig, ControllerInputs
from services.controller.guard import InputGuard, Transition, counts_for_resume
from services.controller.setup import build_controller, controller_config
from services.plant.plant import Watchdog, plant_from_run
from services.vision.camera import CameraConfig, camera_config
from services.vision.pipeline import VisionPipeline
from shared import rig
from shared.config import DEFAULTS, RunConfig
from shared.errors import ConfigError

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
    return a[lo:lo + idx.size].reshape(idx.shape)


def run(config: SimConfig, progress: Callable[[float, str, float, float | None], None] | None = None) -> SimResult:
    """Run the hand-over in one process; the caller writes the files (:func:`handover.tools.record.write_run`).

    ``progress(t_s, phase, rho1, worst_f_int_N)`` is called at the first tick and at every phase
    change, with the worst internal force so far of the record
    (:func:`~handover.metrics.two_hand_internal_force_N`; None before the two-hand phase)."""
    params = rig.DEFAULT_PARAMS
    run_cfg = config.run
    sc = run_cfg.scenario_spec
    plant, states = plant_from_run(run_cfg)
    watchdog = Watchdog(plant, run_cfg.watchdog_s)
    home_q = np.array([s.q for s in states])
    ctrl_cfg = controller_config(run_cfg, config.controller)
    controller = build_controller(params, sc, ctrl_cfg, home_q)
    T = run_cfg.period_s
    cam_every = run_cfg.camera_every_periods
    vision = VisionPipeline(params, config.camera or camera_config(run_cfg))
    qacc_arms = _arms_view(plant.data.qacc, np.array([rig.arm_dof_adr(plant.model, arm) for arm in rig.ARMS]))
    in_flight: deque = deque()  # (t due at the controller, t_capture, p_W_tip_xy or None if not found)
    guard = InputGuard.from_run(run_cfg)
    gap = config.tip_gap_s
    t_cmd = 0.0  # sim time of the newest torques computed (the service's newest TorqueCommand)
    torque_line = TorqueDelayLine(config.torque_delay_periods) if config.torque_delay_periods else None
    t_tip_delivered = None  # capture time of the newest estimate delivered
    n_max = int(sc.max_duration_s / T) + 1
    record = RunRecord(n_max)
    fallen = False
    out = None
    phase = None
    worst_f_int = None
    i_checked = 0  # record ticks already in worst_f_int
    t_loop = time.perf_counter()
    try:
        for k in range(n_max):
            t = states[0].t_s
            if k % cam_every == 0 and not (gap is not None and gap[0] <= t < gap[1]):
                meas = vision.step(plant.data.qpos).tip
                in_flight.append((t + run_cfg.tip_latency_s, t, meas.p_W_tip_xy if meas.found else None))
            tip_t = tip_xy = None
            while in_flight and in_flight[0][0] <= t + 1e-9:
                _, t_tip_delivered, xy = in_flight.popleft()
                if xy is not None:
                    tip_t, tip_xy = t_tip_delivered, xy
            grip = plant.grip_status()
            judge_resume = guard.fault and tip_xy is not None and counts_for_resume(t - tip_t)
            tip_theta = float(np.abs(controller.tip_theta(tip_xy)).max()) if judge_resume else None
            decision = guard.check(0.0, None if t_tip_delivered is None else t - t_tip_delivered, True,
                                   grip_fault=controller.grip_fault(grip), theta_std_rad=controller.theta_std(),
                                   tip_theta_rad=tip_theta, tip_t_capture_s=tip_t if judge_resume else None,
                                   resume_theta_std_rad=controller.resumed_theta_std(t, tip_t) if judge_resume else None)
            if decision.transition is Transition.ENTERED:
                log.warning("t=%.3f s the controller service would enter its safe state: %s", t, decision.fault)
            elif decision.transition is Transition.LEFT:
                log.warning("t=%.3f s the controller service would leave its safe state", t)
                controller.resume(tip_t, tip_xy)
            elif decision.transition is Transition.CHANGED:
                log.warning("t=%.3f s the controller service's safe state: %s", t, decision.fault)
            if out is None or not decision.safe_state:  # the service computes nothing in its safe state
                # the readings of ``states`` as (2, 6) arrays (read-only, new each plant step)
                out = controller.step(ControllerInputs(t, plant.last_q, plant.last_qd, grip, tip_t, tip_xy))
                t_cmd = t
                if out.grip_request is not None:
                    arm_index, close = out.grip_request
                    result = plant.grip(arm_index + 1, close)
                    log.info("t=%.3f s grip arm %d %s: %s", t, arm_index + 1, "close" if close else "open", result.reason)
            gt = plant.ground_truth()
            record.append(t, out, gt.theta_rad, gt.p_W_base, gt.f_W_hand_on_base_N, plant.grip_status(),
                          qacc_arms)
            if progress is not None and out.phase != phase:
                phase = out.phase
                f_int = two_hand_internal_force_N(record.f_meas_N[i_checked:record.n], record.rho[i_checked:record.n],
                                                  record.holding[i_checked:record.n])
                i_checked = record.n
                if f_int.size:
                    worst_f_int = max(float(f_int.max()), worst_f_int or 0.0)
                progress(t, phase, float(out.rho[0]), worst_f_int)
            theta_x, theta_y = gt.theta_rad.tolist()
            if abs(theta_x) > THETA_FALLEN_RAD or abs(theta_y) > THETA_FALLEN_RAD:
                fallen = True
                break
            if out.phase == DONE:
                break
            # the service's watchdog path: the newest torques are of this period (age 0) unless the
            # controller is in its safe state, when they age until the watchdog holds
            tau_applied, t_applied = out.tau, t_cmd
            if torque_line is not None:
                t_applied, tau_applied = torque_line.push(t_cmd, out.tau)
            watchdog.update(t - t_applied, t - t_applied, k)
            tau = watchdog.torques() if watchdog.engaged else tau_applied
            states = plant.step(tau[0], tau[1], T)
    finally:
        vision.close()
    loop_wall_s = time.perf_counter() - t_loop
    grip = plant.grip_status()
    completed = (not fallen) and out is not None and out.phase == DONE and grip == (False, True)
    arrays = record.arrays()
    summary = summarise(arrays, controller.phase_times, completed)
    summary.update(
        {
            "scenario": run_cfg.scenario,
            "switching": run_cfg.switching,
            "design": run_cfg.design,
            "seed": run_cfg.seed,
            "fallen": fallen,
            "tip_updates": controller.estimator.tip_updates,
            "tip_outliers": controller.estimator.tip_outliers,
            "max_innovation_sigmas": round(controller.estimator.max_innovation_sigmas, 2),
            "tip_rejected_stale": controller.estimator.tip_rejected_stale,
            "safe_state_events": guard.safe_state_events,
            "last_fault": guard.last_fault,
        }
    )
    return SimResult(summary, arrays, loop_wall_s)
