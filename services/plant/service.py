"""The plant service: the plant's period (:class:`~services.plant.period.PlantPeriod`) behind the rig's Zenoh keys.

Hardware-shaped (:mod:`shared.keys` for every key and rate): it publishes both arms' encoder readings
(``joint_state`` at 1 kHz of sim time, ``period_state`` once per period), the grippers' state, the
scene for the camera, its health (``plant/fault``), the Authority (who leads, a swap under way) and, on
the evaluation-only key, the ground truth; it listens for each controller process's torque and grip
commands (``controller``, and ``standby`` with ``run.standby``) and for swap requests.

This module is the shell: Zenoh in and out, the clocks and the status. What a period does (the grips
executed, the commands admitted through the :class:`~services.plant.arbiter.Arbiter`, the watchdog fed,
the blend held over the 1 ms physics steps, the ground truth's eval row, the period end's failover and
swap decisions) is :class:`~services.plant.period.PlantPeriod`, the object ``handover simulate`` drives too.

* real time (default): one wake-up at the end of each period (:class:`~shared.rt.DeadlineClock`); its
  three steps each under what had arrived by that step's own deadline
  (:class:`~services.plant.command_gate.Arrivals`), then the Authority on a change, then the period's
  readings, the scene when due and the ground truth. A late wake-up is not caught up: sim time slips.
* lockstep (``--lockstep``): period ``k`` advances once every listened controller's commands of ``k``
  are in; no watchdog (nothing advances without commands).

The status a query receives is the loop's snapshot (every :data:`STATUS_SNAPSHOT_S` and at every
change), so a query never waits for the plant. On MuJoCo's divergence the plant publishes the fault and
exits with :data:`EXIT_DIVERGED`. The design notes and measurements behind these rules: docs/architecture.md
(The plant service, period by period) and docs/timing.md.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from services.plant.arbiter import PRIMARY, Arbiter
from services.plant.authority import AuthorityShell
from services.plant.command_gate import Arrivals, CommandGate, TorquePair, lag_periods
from services.plant.loops import GRIP_HEARTBEAT_S, row_period_s, run_lockstep, run_realtime
from services.plant.looptiming import LoopTiming
from services.plant.period import PlantPeriod
from services.plant.plant import Plant, Watchdog, WatchdogEvent
from services.plant.publish import Publications
from services.plant.status import STATUS_SNAPSHOT_S, rates_hz, snapshot
from shared import keys
from shared.config import DEFAULTS, PHYSICS_STEP_S, RunConfig
from shared.errors import ConfigError, MessageError, SimulationDiverged
from shared.messages import GripCommand, SwapRequest, TorqueCommand
from shared.processes import CONTROLLERS
from shared.rt import DeadlineClock, RealtimeReport, TimingLog, enter_realtime, freeze_gc
from shared.service_io import Inbox, Ports, Presence, RejectCounter, has_subscribers

log = logging.getLogger("handover.plant")


SCENE_PERIOD_S = row_period_s("scene_state")
"""Real-time scene publication period (s), 8 ms (wiring table)."""

FAULT_HEARTBEAT_S = row_period_s("plant_fault")
AUTHORITY_HEARTBEAT_S = row_period_s("authority")
"""The Authority is re-published this often (0.1 s), and on every change."""

EXIT_DIVERGED = 3
"""Exit code of the plant when MuJoCo found the physics unstable (:class:`~shared.errors.SimulationDiverged`)."""

STEP_NS = round(PHYSICS_STEP_S * 1e9)
"""The physics step (ns): the real-time loop's steps' deadlines are this far apart."""

LOOP_SUMMARY_S = 1.0
"""The snapshot's ``loop_timing`` percentiles are recomputed at this interval ..."""
LOOP_SUMMARY_PERIODS = 1000
"""... over the newest this many periods (3 s at 3 ms; the whole run is in the evaluation record)."""


@dataclass(frozen=True)
class PlantServiceConfig:
    """Typed configuration of the plant service: the run (:class:`~shared.config.RunConfig`: the
    scenario's start offset, the initial tilt, seed, period, camera rate, lockstep, real time,
    ``watchdog_s``) and what only the plant needs. ``await_harness``: do not start before a
    ground-truth subscriber (the evaluation harness) is matched.
    """

    run: RunConfig = DEFAULTS
    rig: str = keys.DEFAULT_RIG_NAME
    await_harness: bool = False
    rt_priority: int = 70
    eval_record_path: str | None = None
    """Write the arms' true joint accelerations per period here on exit (evaluation only, npz)."""
    start_timeout_s: float | None = None
    """Give up (exit 1) when the run has not started after this long; None: wait forever."""

    def __post_init__(self) -> None:
        if self.start_timeout_s is not None and not self.start_timeout_s > 0:
            raise ConfigError(f"start_timeout_s must be > 0, got {self.start_timeout_s}")


class _PlantNode(AuthorityShell, Publications):
    """State shared by the loop and the status callback (the loop writes, the callback reads)."""

    def __init__(self, session: zenoh.Session, cfg: PlantServiceConfig) -> None:
        self.session = session
        self.cfg = cfg
        run = cfg.run
        self.certificate: str | None = None
        """Why the blend of the two controllers' designs is not certified ("" when it is; None: not known)."""
        self.period = PlantPeriod(
            run, self._certificate, int(run.scenario_spec.max_duration_s * 1.5 / run.period_s) + 1
        )
        """The plant's period (pure): the plant, its watchdog, the arbiter, the held pair and the eval rows."""
        self.fault = ""
        """Set when the physics diverged: reported as an engaged hold with this reason."""
        self.cam_every = run.camera_every_periods
        self.steps = run.steps_per_period
        """Physics steps per control period (3 at the defaults)."""
        self.status_phase = "waiting"
        self.rt_report: RealtimeReport | None = None
        self.clock: DeadlineClock | None = None
        """Real time: the 1 ms step clock; its overruns and skipped deadlines are the status's figures."""
        self.arms = self.period.arms
        """The rig's arms, in row order (the paper's two; up to four in the relay)."""
        self.grip_requests = 0
        self.last_request_id = [-1] * len(self.arms)
        self.last_grip = [(True, "")] * len(self.arms)
        self.counts = {"joint_state": 0, "period_state": 0, "scene_state": 0, "ground_truth": 0}
        """Messages published, per key."""
        self.seq = {"js": 0, "grip": 0, "scene": 0, "gt": 0, "fault": 0, "authority": 0}
        self._t_grip_beat = 0.0
        self._t_fault_beat = 0.0
        self._t_next_scene = 0.0
        self.controllers = CONTROLLERS if run.standby else (PRIMARY,)
        """The controllers the plant listens to: ``controller``, and ``standby`` with ``run.standby``."""
        self.cmd_arrivals = {name: [Arrivals() for _ in self.arms] for name in self.controllers}
        """Real time: each controller's and arm's torque commands in the window with their receive times, until
        the loop replays them to the arbiter."""
        self.grip_arrivals = Arrivals()
        """Real time: ``(controller, GripCommand)`` with their receive times."""
        self._init_authority()
        self._samples: list = []
        """Real time: the readings (t, k, q (n, 6), qd (n, 6)) of the period being stepped, published at its end."""
        self._js_matched = False
        """Whether ``joint_state`` has a subscriber (its messages are encoded only then)."""
        self._declare_ports()
        self._allocate_eval_record(int(run.scenario_spec.max_duration_s * 1.5 / run.period_s) + 1)
        self._status_fixed = {
            "mode": run.clock,
            "run": run.as_dict(),
            "declared": self.ports.declared(),
            "rates_hz": rates_hz(self),
            "command_window_lag": self.gate.lag,
            "controllers": list(self.controllers),
        }
        self._loop_summary = self.loop.summary(LOOP_SUMMARY_PERIODS)
        self._t_snapshot = self._t_loop_summary = 0.0
        self.refresh_status()

    # the period's state, as the shells and the status read it
    plant: Plant = property(lambda self: self.period.plant)  # type: ignore[assignment]
    watchdog: Watchdog = property(lambda self: self.period.watchdog)  # type: ignore[assignment]
    arbiter: Arbiter = property(lambda self: self.period.arbiter)  # type: ignore[assignment]
    k: int = property(lambda self: self.period.k)  # type: ignore[assignment]
    n: int = property(lambda self: self.period.n)  # type: ignore[assignment]
    states = property(lambda self: self.period.states)
    pairs_applied: int = property(lambda self: self.period.pairs_applied)  # type: ignore[assignment]
    eval_shares: np.ndarray = property(lambda self: self.period.eval.shares)  # type: ignore[assignment]

    @property
    def pair(self) -> TorquePair | None:
        """The held torques (the period's)."""
        return self.period.pair

    @pair.setter
    def pair(self, pair: TorquePair) -> None:
        self.period.pair = pair

    def _declare_ports(self) -> None:
        """The inboxes, publishers and subscribers of the wiring table's plant rows."""
        self.rejects = RejectCounter(log)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        """Lockstep: ``(controller, TorqueCommand or GripCommand)`` in the order they came."""
        run = self.cfg.run
        self.gate = CommandGate(lag_periods(run.watchdog_s, run.period_s))
        """Which torque commands are obeyed (window about ``self.k``, controller epoch), checked on arrival."""
        realtime = not run.lockstep
        self.torque_inbox = {
            name: [
                Inbox(
                    TorqueCommand,
                    self.rejects,
                    check=self._check_torque,
                    on_message=self._on_torque(name, i) if realtime else self._on_lockstep(name),
                )
                for i in range(len(self.arms))
            ]
            for name in self.controllers
        }
        self.grip_inbox = {
            name: Inbox(
                GripCommand, self.rejects, on_message=self._on_grip(name) if realtime else self._on_lockstep(name)
            )
            for name in self.controllers
        }
        self.swap_inbox = Inbox(SwapRequest, self.rejects, self.swap_requests)
        # every publisher with its wiring row's QoS (shared.keys.Qos; block for every row in lockstep)
        self.ports = ports = Ports(self.session, "plant", self.cfg.rig, lockstep=self.cfg.run.lockstep)
        self.pub_js = ports.publisher("joint_state")
        self._js_listener = self.pub_js.declare_matching_listener(self._on_js_matching)
        self._js_matched = has_subscribers(self.pub_js)
        self.pub_period = ports.publisher("period_state")
        self.pub_grip = [ports.publisher("grip_status", arm) for arm in self.arms]
        self.pub_scene = ports.publisher("scene_state")
        self.pub_gt = ports.publisher("ground_truth")
        self.pub_fault = ports.publisher("plant_fault")
        self.pub_authority = ports.publisher("authority")
        for name in self.controllers:
            for inbox, arm in zip(self.torque_inbox[name], self.arms):
                ports.subscribe("torque_cmd", inbox, arm, controller=name)
            ports.subscribe("grip_cmd", self.grip_inbox[name], all_arms=True, controller=name)
        ports.subscribe("swap_request", self.swap_inbox)
        self.liveliness: queue.SimpleQueue[tuple[str, bool]] = queue.SimpleQueue()
        """``(controller, token there)`` as the Zenoh thread heard them, in order, handed to the arbiter by the loop."""
        for name in self.controllers:
            ports.watch_alive(name, self._on_alive(name))

    def _on_torque(self, name: str, i: int) -> Callable[[TorqueCommand], None]:
        """Real time, Zenoh thread: controller ``name``'s command of arm ``i`` (in the window) into its arrival
        log, with its receive time."""
        log_ = self.cmd_arrivals[name][i]
        return lambda cmd: log_.add(self.torque_inbox[name][i].latest()[1], cmd)

    def _on_lockstep(self, name: str) -> Callable[[TorqueCommand | GripCommand], None]:
        """Lockstep, Zenoh thread: controller ``name``'s command into the loop's queue, in the order they came."""
        return lambda cmd: self.q.put((name, cmd))

    def _on_grip(self, name: str) -> Callable[[GripCommand], None]:
        return lambda cmd: self.grip_arrivals.add(self.grip_inbox[name].latest()[1], (name, cmd))

    def _on_js_matching(self, status: zenoh.MatchingStatus) -> None:
        self._js_matched = status.matching

    @property
    def js_matched(self) -> bool:
        """Whether ``joint_state`` has a subscriber (a recorder): its readings are encoded and put only then."""
        return self._js_matched

    def _check_torque(self, cmd: TorqueCommand) -> None:
        """Inbox check (Zenoh threads): the gate's rule at the plant's current period."""
        self.gate.check(cmd, self.k)

    def _allocate_eval_record(self, n_eval: int) -> None:
        """The timing records, by period k, for ``n_eval`` periods (1.5 x the scenario's budget; the eval
        rows are the period's, :class:`~services.plant.period.EvalLog`)."""
        self.loop = LoopTiming(n_eval, offset_window=round(1.0 / self.cfg.run.period_s))
        """Real time, by k, on this clock: JointState(k) published to TorqueCommand(k) of both arms
        received (the loop's round trip), the controller's residence, the clock offset from those
        round trips and the one-way legs, and whether each pair came in time for its period."""
        self.step_timing = TimingLog(capacity=n_eval)
        """Real time, per period (one wake-up): wake-up lateness and the work of its steps and puts (us)."""

    # ----- publication --------------------------------------------------------------------------

    @property
    def overruns(self) -> int:
        """Real time: periods (wake-ups) that started after their deadline."""
        return self.clock.overruns if self.clock is not None else 0

    @property
    def slipped_steps(self) -> int:
        """Real time: physics steps the wall clock asked for but a stall made the plant skip (whole periods)."""
        return self.clock.skipped * self.steps if self.clock is not None else 0

    @property
    def hold_state(self) -> tuple[bool, str]:
        """Whether the arms are held, and why, as PlantFault reports it (``watchdog_engaged``,
        ``reason``): a divergence fault, else the watchdog's hold."""
        if self.fault:
            return True, self.fault
        return self.watchdog.engaged, self.watchdog.reason

    def run_period(self, pair: TorquePair, deadline_ns: int, wake_ns: int) -> None:
        """Real time, one wake-up at the end of period ``k`` (``deadline_ns``): its physics steps, each
        under what it would have had computed at its own 1 ms deadline (the grips and the newest
        blend received by then; the last step: by the wake-up), the authority decisions of the period's end
        (:meth:`decide_authority`, an Authority out on a change), then the period's readings out
        (:meth:`publish_period`), the scene when due and the ground truth of ``t_{k+1}``."""
        steps = self.steps
        self.period.pair = pair
        self.period.new_period()
        for j in range(steps):
            cut = wake_ns if j == steps - 1 else min(wake_ns, deadline_ns - (steps - 1 - j) * STEP_NS)
            for _, (name, cmd) in self.grip_arrivals.until(cut):
                self.execute_grip(name, cmd)
            self.physics_step(self.realtime_torques(pair, cut))
            self._samples.append((self.states[0].t_s, self.k, self.plant.last_q, self.plant.last_qd))
        self.decide_authority(self.k - 1, wake_ns)  # the controllers learn of a change before the readings of t_{k+1}
        self._sent.append((self.k, wake_ns))  # this wake-up publishes the readings of period k (see due_period)
        self.publish_period()
        if self.plant.data.time >= self._t_next_scene - 1e-9:
            self.publish_scene()
            self._t_next_scene += SCENE_PERIOD_S
        # evaluation after the control path: the ground truth's forward pass must not delay the readings
        self.publish_ground_truth()

    def physics_step(self, taus: tuple[np.ndarray, ...]) -> None:
        """One physics step under each arm's torques (:meth:`~services.plant.period.PlantPeriod.step`),
        both modes' only one."""
        self.period.step(taus)

    def heartbeats(self, now_s: float) -> None:
        """The grip and ``plant_fault`` heartbeats and the status snapshot, each when its interval passed."""
        if now_s - self._t_snapshot >= STATUS_SNAPSHOT_S:
            if now_s - self._t_loop_summary >= LOOP_SUMMARY_S:
                self._t_loop_summary = now_s
                self._loop_summary = self.loop.summary(LOOP_SUMMARY_PERIODS)
            self.refresh_status(now_s)
        if now_s - self._t_grip_beat >= GRIP_HEARTBEAT_S:
            self._t_grip_beat = now_s
            for arm in self.arms:
                self.publish_grip_status(arm)
        if now_s - self._t_fault_beat >= FAULT_HEARTBEAT_S:
            self._t_fault_beat = now_s
            self.publish_fault()
        if self.arbiter.started and now_s - self._t_authority_beat >= AUTHORITY_HEARTBEAT_S:
            self.publish_authority(now_s)

    # ----- authority ------------------------------------------------------------------------------

    # ----- commands -------------------------------------------------------------------------------

    def execute_grip(self, name: str, cmd: GripCommand) -> None:
        """Execute one grip command of controller ``name`` and answer with the arm's GripStatus (request id
        echoed), if the arbiter obeys its sender (:meth:`Arbiter.grip_verdict`: the active's epoch only); a
        refused one is counted and logged (``rejected_grip_epoch``, ``rejected``), never executed nor
        answered: the forger gets no reply."""
        reason = self.period.grip(name, cmd)
        if reason or self.period.last_grip is None:
            self.rejects.reject(keys.key("grip_cmd", self.cfg.rig, cmd.arm, controller=name), MessageError(reason))
            return
        arm, result = cmd.arm, self.period.last_grip
        self.grip_requests += 1
        self.last_request_id[arm] = cmd.request_id
        self.last_grip[arm] = (result.accepted, result.reason)
        log.info(
            "t=%.3f s grip %s %s (request %d): %s",
            self.plant.data.time,
            cmd.arm,
            "close" if cmd.close else "open",
            cmd.request_id,
            result.reason,
        )
        self.publish_grip_status(arm)

    def start_commands(self) -> TorquePair:
        """Real time, at the start of physics: the start-up pair (the controller's newest commands as of
        now) binds the arbiter and is the held pair, fresh from now for the watchdog (no physics ran while
        the plant waited for every controller's first pair: beside two busy loops the start-up pair was
        older than 100 ms at the first step, and the watchdog engaged at t = 0); older arrivals are dropped."""
        now_ns = time.monotonic_ns()
        for arrivals in self.cmd_arrivals.values():
            for a in arrivals:
                a.until(now_ns)
        pair = self.start_pair(*((inbox.latest()[0], now_ns) for inbox in self.torque_inbox[PRIMARY]))
        for name in self.controllers[1:]:  # the standby's heartbeat of t_0 binds it from the start
            for inbox in self.torque_inbox[name]:
                cmd, r = inbox.latest()
                if cmd is not None:
                    self.admit_torque(name, cmd, r)
        return pair

    def start_pair(self, *received: tuple) -> TorquePair:
        """The start-up commands ``(TorqueCommand, receive time ns)`` of every arm, in row order: event
        ``start`` (the controller bound to its epoch), each admitted, and the torques the plant holds until
        the first blend."""
        pair, refusals = self.period.start(*received)
        for (cmd, _), reason in zip(received, refusals):
            self._refused(PRIMARY, cmd, reason)
        return pair

    def admit_torque(self, name: str, cmd: TorqueCommand, r_ns: int) -> bool:
        """The arbiter's verdict on controller ``name``'s command received at ``r_ns``; a refusal is counted
        and logged on the command's key (``rejected``) as well as by reason (:attr:`Arbiter.refused`)."""
        return self._refused(name, cmd, self.period.admit(name, cmd, r_ns))

    def _refused(self, name: str, cmd: TorqueCommand, reason: str) -> bool:
        """Count and log the arbiter's refusal ``reason`` of ``name``'s command (none: ""); whether it was taken."""
        if reason:
            self.rejects.reject(keys.key("torque_cmd", self.cfg.rig, cmd.arm, controller=name), MessageError(reason))
        return not reason

    def realtime_torques(self, pair: TorquePair, cut_ns: int) -> tuple[np.ndarray, ...]:
        """Real time, per step: the commands received by ``cut_ns`` (the step's deadline, or the wake-up)
        judged by the arbiter in the order they came, the watchdog fed the ages at ``cut_ns`` of each arm's
        newest command with share > 0, the newest complete blend taken; the torques to hold
        (while the watchdog holds: its torques, computed at the first held step of the period and held
        over the period's remaining steps, as the in-process loop holds them over a period)."""
        came = [(r, name, cmd) for name, arms in self.cmd_arrivals.items() for a in arms for r, cmd in a.until(cut_ns)]
        for r, name, cmd in sorted(came, key=lambda c: c[0]):
            self.admit_torque(name, cmd, r)
        tau, blend, event = self.period.torques(cut_ns)
        if event is not None:
            self.report_watchdog(event)
        if blend is not None:  # the pair's period against the plant's: the steps of period k use it from now on
            self.loop.applied(blend.k, self.k, *blend.timing)
        return tau

    def report_watchdog(self, event: WatchdogEvent) -> None:
        """Log a watchdog transition and publish the PlantFault that says so."""
        if event.engaged:
            log.warning("watchdog engaged at t=%.3f s: %s; arms hold position", event.t_s, event.reason)
        else:
            log.warning(
                "watchdog released at t=%.3f s: torque commands of every arm are back (was: %s)",
                event.t_s,
                event.reason,
            )
        self.refresh_status()
        self.publish_fault()

    # ----- status -------------------------------------------------------------------------------

    def status(self) -> dict:
        """The status a query receives (Zenoh thread): the loop's newest snapshot, computed nothing."""
        return self._status

    def set_status_phase(self, phase: str) -> None:
        """The status phase: waiting (for the first pair), running, diverged."""
        self.status_phase = phase
        self.refresh_status()

    def refresh_status(self, now_s: float | None = None) -> None:
        """Take the status snapshot (the loop's thread): counters and states now, ``loop_timing`` as of
        its last recomputation (:data:`LOOP_SUMMARY_S`)."""
        self._t_snapshot = time.monotonic() if now_s is None else now_s
        self._status = snapshot(self)

    def write_eval_record(self) -> None:
        if self.cfg.eval_record_path is None:
            return
        ev = self.period.eval
        n = min(self.k + 1, ev.qacc.shape[0])
        self.loop.eval_record(
            ev.qacc[:n],
            qpos=ev.qpos[:n],
            shares=ev.shares[:n],
            tau_applied=ev.tau[:n],
            authority_events=tuple(dict(e) for e in self.arbiter.events),
            step_tick=self.step_timing.values("tick"),
            step_lateness_us=self.step_timing.values("lateness_us"),
            step_work_us=self.step_timing.values("compute_us"),
        ).save(self.cfg.eval_record_path)
        log.info("evaluation record of %d periods written to %s", n, self.cfg.eval_record_path)

    def undeclare(self) -> None:
        self._js_listener.undeclare()
        self.ports.undeclare()


def main(conf: zenoh.Config, cfg: PlantServiceConfig, stop: threading.Event | None = None) -> int:
    """Run the plant service until ``stop`` is set (SIGTERM/SIGINT in the command); returns the exit code."""
    stop = stop or threading.Event()
    with zenoh.open(conf) as session:
        node = _PlantNode(session, cfg)
        presence = Presence(session, "plant", cfg.rig, node.status, log)
        try:
            if cfg.run.realtime:
                node.rt_report = enter_realtime(cfg.rt_priority, log)
                freeze_gc()
            log.info(
                "plant up (%s, scenario %s, seed %d, rig %s)",
                cfg.run.clock,
                cfg.run.scenario,
                cfg.run.seed,
                cfg.rig,
            )
            try:
                code = run_lockstep(node, stop) if cfg.run.lockstep else run_realtime(node, stop)
            except SimulationDiverged as exc:
                # the drive electronics' equivalent of a fault stop: say why, then power down
                node.fault = f"physics diverged: {exc}"
                node.set_status_phase("diverged")
                node.publish_fault()
                log.error("%s; the plant stops (exit %d)", exc, EXIT_DIVERGED)
                code = EXIT_DIVERGED
        finally:
            presence.undeclare()
            node.undeclare()
            node.write_eval_record()
    log.info(
        "plant stopped at k=%d, t=%.3f s (%d steps slipped behind the wall clock)",
        node.k,
        node.plant.data.time,
        node.slipped_steps,
    )
    return code
