"""The controller service: :meth:`Controller.step` every 3 ms on the rig's keys.

Inputs: both arms' :class:`~shared.messages.JointState` of each period's start ``t_k``
(``plant/period_state``, 333 Hz), the camera's :class:`~shared.messages.TipEstimate`, both grippers'
:class:`~shared.messages.GripStatus`, the plant's :class:`~shared.messages.Authority` (and
:class:`~shared.messages.PlantFault`, reported). Outputs: per arm :class:`~shared.messages.TorqueCommand`
(tagged with the period index ``k``, at this process's share) and, on events,
:class:`~shared.messages.GripCommand`; telemetry :class:`~shared.messages.ControllerState` (every 3rd
tick and on every phase change) and :class:`~shared.messages.ControllerTiming` (batches of
:data:`~shared.keys.TIMING_BATCH_TICKS` ticks). Never ground truth.

Its rooms: the loops (:mod:`~services.controller.realtime`, :mod:`~services.controller.lockstep`) drive
the node below through one publication (:meth:`_ControllerNode.publish_period`) and one booking
(:meth:`_ControllerNode.end_tick`); its authority is :class:`~services.controller.takeover.AuthorityShell`,
its record :class:`~services.controller.tick_record.ControllerLog`, its status
:func:`~services.controller.status.status_snapshot`. Start-up waits up to ``start_timeout_s`` for every
input of the first tick (:func:`~services.controller.guard.missing_start_inputs`), else exits with
:data:`EXIT_START_FAULT`. At phase ``done`` the per-tick record (:class:`~shared.records.ControllerRecord`)
is written before the ``done`` state is published. The design (the period key, the deadline, stale
inputs, lockstep, authority, start-up): docs/architecture.md.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from services.controller.build import build_controller, controller_config
from services.controller.controller import DONE, ControllerOutputs
from services.controller.guard import GuardDecision, InputGuard, Transition, missing_start_inputs
from services.controller.lockstep import run_lockstep
from services.controller.realtime import RealtimeLoop
from services.controller.release import PeriodRelease, period_inbox
from services.controller.status import status_snapshot
from services.controller.supervised import START_FAILED, SupervisedController
from services.controller.takeover import AuthorityShell
from services.controller.tick_record import ControllerLog
from services.controller.tips import TipGate
from shared import keys, rig
from shared.arms import Arm
from shared.config import DEFAULTS, RunConfig
from shared.errors import ConfigError
from shared.messages import (
    ABORTED_PHASE,
    ControllerState,
    ControllerTiming,
    GripCommand,
    GripStatus,
    JointState,
    PlantFault,
    TipEstimate,
)
from shared.model_error import nominal_rig_params
from shared.packers import MessagePacker
from shared.processes import CONTROLLERS, PRIMARY_CONTROLLER
from shared.records import ControllerRecord
from shared.rt import GcReport, RealtimeReport, enter_realtime
from shared.service_io import Inbox, Ports, Presence, RejectCounter, has_subscribers

log = logging.getLogger("handover.controller")

RECORD_CAPACITY_S = 120.0
"""Per-tick record capacity (s of run); the scenarios' budget is 40 s."""
EXIT_START_FAULT = 1
"""Exit code when an input of the first tick did not arrive within ``start_timeout_s``."""


@dataclass(frozen=True)
class ControllerServiceConfig:
    """Typed configuration of the controller service: the run (:class:`~shared.config.RunConfig`:
    scenario, switching, design, period, camera rate, ``tip_latency_s`` (lockstep), the real-time
    input age limits ``joint_stale_s``/``tip_stale_s``, lockstep, real time) and what only the
    controller needs. ``start_timeout_s``: every input of the first tick must be in within this
    long of start-up, else a start-up fault (exit :data:`EXIT_START_FAULT`). ``record_path``: where
    to write the per-tick record at ``done`` (None: not written). ``name``: which controller process
    this is (:data:`~shared.processes.CONTROLLERS`): its keys, status, liveliness token and
    design (:meth:`~shared.config.RunConfig.design_of`).
    """

    run: RunConfig = DEFAULTS
    rig: str = keys.DEFAULT_RIG_NAME
    rt_priority: int = 80
    record_path: str | None = None
    start_timeout_s: float = 30.0
    name: str = PRIMARY_CONTROLLER

    def __post_init__(self) -> None:
        if not self.start_timeout_s > 0.0:
            raise ConfigError(f"start_timeout_s must be > 0, got {self.start_timeout_s}")
        if self.name not in CONTROLLERS:
            raise ConfigError(f"controller name must be one of {', '.join(CONTROLLERS)}, got {self.name!r}")


class _ControllerNode:
    """The controller service's inputs, state and publications; the loops
    (:func:`~services.controller.lockstep.run_lockstep`, :class:`~services.controller.realtime.RealtimeLoop`)
    drive it period by period."""

    def __init__(self, session: zenoh.Session, cfg: ControllerServiceConfig) -> None:
        self.cfg = cfg
        self.rejects = RejectCounter(log)
        self.js_q: queue.SimpleQueue = queue.SimpleQueue()
        self.tip_q: queue.SimpleQueue = queue.SimpleQueue()
        self.grip_q: queue.SimpleQueue = queue.SimpleQueue()
        lock = cfg.run.lockstep
        self.release_q: queue.SimpleQueue = queue.SimpleQueue()
        self.release = None if lock else PeriodRelease(self.release_q)
        self.js_inbox = period_inbox(self.release, self.rejects, self.js_q if lock else None, cfg.run.arms)
        self.tip_gate = TipGate(cfg.run.tip_stale_s)
        self.tip_inbox = Inbox(TipEstimate, self.rejects, self.tip_q if lock else None, check=self._check_tip)
        self.arms = cfg.run.rig_arms
        """The rig's arms, in row order (the paper's two; up to four in the relay)."""
        self.grip_inbox = [Inbox(GripStatus, self.rejects, self.grip_q) for _ in self.arms]
        self.plant_inbox = Inbox(PlantFault, self.rejects)
        self.ports = ports = Ports(session, cfg.name, cfg.rig, lockstep=lock)
        # every publisher with its wiring row's QoS (shared.keys.Qos; block for every row in lockstep)
        pub_tau = [ports.publisher("torque_cmd", arm) for arm in self.arms]
        self.authority = AuthorityShell(cfg.name, cfg.run, cfg.rt_priority, pub_tau, self.release, self.rejects)
        """Who leads, the torques at this process's share, the grip gate: all a takeover touches."""
        ports.subscribe("period_state", self.js_inbox)
        for arm, grip_ib in zip(self.arms, self.grip_inbox):
            ports.subscribe("grip_status", grip_ib, arm)
        ports.subscribe("tip_estimate", self.tip_inbox)
        ports.subscribe("plant_fault", self.plant_inbox)
        ports.subscribe("authority", self.authority.inbox)
        self.state_packer = MessagePacker(ControllerState)
        self.pub_grip = [ports.publisher("grip_cmd", arm) for arm in self.arms]
        self.pub_state = ports.publisher("controller_state")
        self.pub_timing = ports.publisher("controller_timing")
        self.sup = SupervisedController(InputGuard.from_run(cfg.run), first_step_always=cfg.run.lockstep)
        """The controller (once built), its input guard and the status phase."""
        self.waiting_for: list[str] = []
        """Start-up: what the first tick still lacks (:func:`~services.controller.guard.missing_start_inputs`)."""
        self.start_fault_text = ""
        """Set (for good) when an input of the first tick did not come within ``start_timeout_s``."""
        self.request_id = 0
        self.grip_closed = [False] * len(self.arms)
        self.rt_report: RealtimeReport | None = None
        self.gc_report: GcReport | None = None
        self.tick_log = ControllerLog(int(RECORD_CAPACITY_S / cfg.run.period_s), len(self.arms))
        """The computed ticks: outputs, timing, counts (the record's arrays are filled there only)."""
        self.record_written = False
        self._record_lock = threading.Lock()
        self._holding_states = False
        """Set while the done record is saved on its own thread (:meth:`finish`): no state goes out."""
        self.q2 = np.zeros((len(self.arms), rig.N_ARM_JOINTS))
        self.qd2 = np.zeros((len(self.arms), rig.N_ARM_JOINTS))
        self.seq = {"state": 0, "timing": 0, "grip": 0}
        self._last_phase = ""

    # ----- start-up ---------------------------------------------------------------------------------

    def build(self, home_q: np.ndarray) -> None:
        """Load the controller's arm models (start-up only)."""
        run = self.cfg.run
        self.sup.attach(
            build_controller(
                nominal_rig_params(run),
                run.scenario_spec,
                controller_config(run, controller=self.cfg.name),
                home_q,
            )
        )

    def wait_start(self, stop: threading.Event) -> JointState | None:
        """Block until every input of the first tick is in
        (:func:`~services.controller.guard.missing_start_inputs`; a found tip
        estimate in real time only: in lockstep the plant publishes the first scene only when period 0
        starts, and the loop waits for every estimate due). Returns the newest period message;
        None when ``stop`` is set, or after ``start_timeout_s`` (then :meth:`start_fault` has run)."""
        deadline = time.monotonic() + self.cfg.start_timeout_s
        while not stop.is_set():
            js = self.js_inbox.latest()[0]
            gs = [ib.latest()[0] for ib in self.grip_inbox]
            pubs_ok = all(has_subscribers(p) for p in self.authority.pub_tau)
            self.waiting_for = missing_start_inputs(
                js, gs, self.tip_inbox.latest()[0], pubs_ok, need_tip=not self.cfg.run.lockstep
            )
            if not self.waiting_for:
                self.grip_closed = [g.closed for g in gs if g is not None]  # all there: nothing is missing
                return js
            if time.monotonic() > deadline:
                self.start_fault(self.waiting_for)
                return None
            stop.wait(0.005)
        return None

    # ----- one tick ---------------------------------------------------------------------------------

    def readings(self, js: JointState) -> tuple[np.ndarray, np.ndarray]:
        """Every arm's readings ``js`` copied into the preallocated, writable ``q2``/``qd2`` (n, 6) (a reading of
        another arm count never reaches here: the period inbox refuses it, :func:`period_inbox`)."""
        self.q2[...] = js.q
        self.qd2[...] = js.qd
        return self.q2, self.qd2

    def grip(self) -> tuple[bool, ...]:
        return tuple(self.grip_closed)

    def publish_period(
        self,
        k: int,
        t_s: float,
        out: ControllerOutputs,
        t_recv_ns: int,
        computed: bool = True,
        await_reply: Callable[[Arm, int], None] | None = None,
    ) -> int:
        """Period ``k``'s publication, in lockstep and in real time: the grip request a computed period may
        send (:meth:`~services.controller.takeover.AuthorityShell.grip_to_send`; in lockstep its GripStatus
        reply awaited by ``await_reply(arm, request_id)``), then both arms' ``TorqueCommand(k)`` at this
        process's share (``t_recv_ns``: when period ``k``'s readings arrived). Returns the ns the grip
        request and its reply took (0 without)."""
        request = self.authority.grip_to_send(out, self.sup.controller.awaited_grip()) if computed else None
        wait_ns = 0
        if request is not None:
            t_w = time.monotonic_ns()
            rid = self.publish_grip(request[0], request[1], t_s)
            if await_reply is not None:
                await_reply(request[0], rid)
                wait_ns = time.monotonic_ns() - t_w
        self.authority.publish(k, t_s, out.tau, t_recv_ns)
        return wait_ns

    def end_tick(
        self, k: int, t_s: float, out: ControllerOutputs, timing: tuple[float, float, float, float, bool], mode: str
    ) -> None:
        """Book period ``k`` (:meth:`~services.controller.tick_record.ControllerLog.book`: its outputs, the
        grip status after it, its share and ``timing``); at phase ``done``, :meth:`finish`."""
        self.tick_log.book(k, t_s, out, self.grip(), self.authority.share, timing)
        if self.sup.just_done:
            self.finish(k, t_s, out, mode)

    def finish(self, k: int, t_s: float, out: ControllerOutputs, mode: str) -> None:
        """Phase ``done``: the record is written before the ``done`` state is published (a harness that
        sees ``done`` reads a complete file). With a standby (real time) the file is written on a thread
        of its own, the ``done`` state published after it, and the loop's states wait till then: writing
        it took the loop 2 periods and more, a silence the plant's failover rule took for a stalled
        leader (measured: a failover at the end of every swap-free run)."""
        if self.cfg.run.standby and self.cfg.record_path is not None and not self.record_written:
            record, state = self.build_record(), self.state_payload(k, t_s, out)
            self._holding_states = True
            threading.Thread(target=self._finish_after_saving, args=(record, state), daemon=True).start()
        else:
            self.write_record()
            self.publish_state(k, t_s, out)
        log.info("%s: hand-over done at t=%.3f s (k=%d)", mode, t_s, k)

    def _finish_after_saving(self, record: ControllerRecord, state: bytes) -> None:
        try:
            self.save_record(record)
        except Exception:  # a record that cannot be written must not hold the done state back (logged)
            log.exception("the record could not be written to %s", self.cfg.record_path)
        finally:
            self.pub_state.put(state)
            self._holding_states = False

    def on_transition(self, decision: GuardDecision) -> None:
        """A guard transition (the status phase and the log are the SupervisedController's): a fault
        for good ends the run, so its record is written now; the state says so (not on leaving)."""
        if decision.transition is Transition.LEFT:
            return
        if self.sup.guard.for_good:
            self.write_record()  # the run is over: its record must not wait for a clean shutdown
        if self.sup.out is not None:
            self.publish_state(self.tick_log.k, self.tick_log.t_s, self.sup.out)

    def start_fault(self, missing: list[str]) -> None:
        """Report inputs that never came: log, status, and a ControllerState carrying the fault."""
        self.start_fault_text = (
            f"start-up fault: after {self.cfg.start_timeout_s:g} s still missing {'; '.join(missing)}"
        )
        self.sup.fail_start()
        log.error("%s; no torques were sent (the plant has not started)", self.start_fault_text)
        self.pub_state.put(
            ControllerState(
                seq=self.seq["state"],
                t_sim_s=0.0,
                k=0,
                phase=START_FAILED,
                rho=np.zeros(len(self.arms)),
                f_W_hand=np.zeros((len(self.arms), 3)),
                theta_hat=np.zeros(2),
                p_W_base_hat=np.zeros(3),
                fault=self.start_fault_text,
            ).encode()
        )
        self.seq["state"] += 1

    # ----- publication ------------------------------------------------------------------------------

    def publish_grip(self, arm: Arm, close: bool, t_s: float) -> int:
        self.request_id += 1
        cmd = GripCommand(seq=self.seq["grip"], t_sim_s=t_s, arm=arm, close=close, request_id=self.request_id)
        self.seq["grip"] += 1
        self.pub_grip[arm].put(cmd.encode())
        return self.request_id

    def publish_state(self, k: int, t_s: float, out: ControllerOutputs) -> None:
        self.pub_state.put(self.state_payload(k, t_s, out))

    def state_payload(self, k: int, t_s: float, out: ControllerOutputs) -> bytes:
        """The next ControllerState's payload (its ``seq`` taken): the phase, or ``aborted`` for good."""
        guard = self.sup.guard
        phase = ABORTED_PHASE if guard.for_good else out.phase
        payload = self.state_packer.pack(
            seq=self.seq["state"],
            t_sim_s=t_s,
            k=k,
            phase=phase,
            rho=out.rho,
            f_W_hand=out.f_W_hand,
            theta_hat=out.theta_hat,
            p_W_base_hat=out.p_W_base_hat,
            fault=guard.fault,
        )
        self.seq["state"] += 1
        return payload

    def publish_timing(self, t_s: float, force: bool = False) -> None:
        timing = self.tick_log.timing
        if timing.pending() >= keys.TIMING_BATCH_TICKS or (force and timing.pending()):
            b = timing.drain()
            msg = ControllerTiming(seq=self.seq["timing"], t_sim_s=t_s, **b)
            self.pub_timing.put(msg.encode())
            self.seq["timing"] += 1

    def telemetry(self, k: int, t_s: float, out: ControllerOutputs) -> None:
        if self._holding_states:  # the done state goes out after the record (finish)
            self.publish_timing(t_s)
            return
        if out.phase != self._last_phase or self.tick_log.ticks % keys.STATE_EVERY_TICKS == 0:
            self._last_phase = out.phase
            self.publish_state(k, t_s, out)
        self.publish_timing(t_s)

    def _check_tip(self, msg: TipEstimate) -> None:
        """The tip inbox's check (a Zenoh thread): :class:`TipGate` against the newest period's time."""
        js = self.js_inbox.latest()[0]
        self.tip_gate.check(msg, time.monotonic_ns(), js.t_sim_s if js is not None else float("inf"))

    def write_record(self) -> None:
        """Write the :class:`~shared.records.ControllerRecord` (once; not without ``record_path``)."""
        if self.cfg.record_path is None or self.record_written:
            return
        self.save_record(self.build_record())

    def save_record(self, record: ControllerRecord) -> None:
        """Save ``record`` to ``record_path`` (once: a second call, from another thread too, does nothing)."""
        with self._record_lock:
            if self.record_written or self.cfg.record_path is None:
                return
            record.save(Path(self.cfg.record_path))
            self.record_written = True
        log.info("record of %d ticks written to %s", record.n, self.cfg.record_path)

    def build_record(self) -> ControllerRecord:
        """The record of the ticks so far (copies of the buffers the loop appends beyond)."""
        run = self.cfg.run
        return self.tick_log.to_record(
            facts=self.sup.facts(),
            mode=run.clock,
            scheduling=self.rt_report.summary() if self.rt_report else "not requested",
            tip_gate=self.tip_gate.counts(),
            run=run,
        )

    def status(self) -> dict:
        return status_snapshot(self)

    def undeclare(self) -> None:
        self.ports.undeclare()


def main(conf: zenoh.Config, cfg: ControllerServiceConfig, stop: threading.Event | None = None) -> int:
    """Run the controller service until ``stop`` is set; returns the exit code."""
    stop = stop or threading.Event()
    with zenoh.open(conf) as session:
        node = _ControllerNode(session, cfg)
        presence = Presence(session, cfg.name, cfg.rig, node.status, log)
        code = 0
        try:
            log.info(
                "%s up (design %s, %s, scenario %s, switching %s, rig %s); waiting up to %g s for the first inputs",
                cfg.name,
                cfg.run.design_of(cfg.name),
                cfg.run.clock,
                cfg.run.scenario,
                cfg.run.switching,
                cfg.rig,
                cfg.start_timeout_s,
            )
            first = node.wait_start(stop)
            if first is not None:
                node.build(np.array(first.q))
                if cfg.run.realtime:
                    node.rt_report = node.authority.rt_report = enter_realtime(cfg.rt_priority, log)
                code = run_lockstep(node, stop) if cfg.run.lockstep else RealtimeLoop(node).run(stop)
            elif node.sup.status_phase == START_FAILED:
                code = EXIT_START_FAULT
        finally:
            if node.sup.attached and node.sup.status_phase != DONE:
                node.write_record()
            presence.undeclare()
            node.undeclare()
    log.info("%s stopped at k=%d after %d ticks", cfg.name, node.tick_log.k, node.tick_log.ticks)
    return code
