"""The controller service: :meth:`Controller.step` every 3 ms on the rig's keys.

Inputs: both arms' :class:`~shared.messages.JointState` of each period's start ``t_k``
(``plant/period_state``, 333 Hz; not the 1 kHz ``plant/joint_state``), the camera's
:class:`~shared.messages.TipEstimate`, both grippers' :class:`~shared.messages.GripStatus`
(and :class:`~shared.messages.PlantFault`, reported). Outputs: per arm
:class:`~shared.messages.TorqueCommand` (tagged with the period index ``k``) and, on
events, :class:`~shared.messages.GripCommand`; telemetry :class:`~shared.messages.ControllerState`
(every 3rd tick and on every phase change) and :class:`~shared.messages.ControllerTiming`
(batches of :data:`~shared.keys.TIMING_BATCH_TICKS` ticks). Never ground truth.

Why the period key: the loop uses one reading per period, that of ``t_k``. Subscribed to the
per-arm 1 kHz readings, the controller used 62-74 % of a core, of which the 3 ms loop was only
~26 %: the rest was the Zenoh callbacks decoding 2,000 messages a second, two thirds of which
the loop never used. Now it decodes one message (both arms) per period.

* real time (default): the plant's period messages set the pace. Period ``k`` is
  *released* (:class:`~services.controller.release.PeriodRelease`) when its period message
  (both arms' readings of ``t_k``) arrives, as a fieldbus sync releases a
  drive controller: the loop thread wakes on
  that release, takes the tip estimate if a new one arrived and the newest grip
  status, steps the controller and publishes the torques at once. The plant paces
  its steps on absolute deadlines, so the ticks cannot drift. **The controller's deadline
  is its own, on its own clock**: a tick must have published its torques within one period
  of the release (the arrival of period ``k``'s readings, ``end - release <= 3 ms``); later,
  the next period's readings arrive before this one's torques left and the loop falls behind
  (an overrun). Nothing here compares the plant's clock with this one: the plant may be on
  another host or in another time namespace (a +-100 s offset once made every tick a miss, or
  none). Whether the torques were in time *for the plant* (the loop's round trip, the network
  included) the plant measures on its clock, with the receive time this tick carries back
  (``TorqueCommand.t_recv_ns``, :mod:`shared.clocksync`). When the loop falls behind it
  computes only the newest released period and counts the skipped ones. Waking on the data instead of on a timer
  of its own saves the
  phase between the two clocks (up to a period) from every round trip; the
  measurement is in the README. SCHED_FIFO when the kernel grants it (reported in
  the status), gc frozen after start-up. Per tick the
  :class:`~shared.rt.TimingLog` records lateness (wake-up minus release: the
  scheduling delay of the loop thread), compute time (wake-up to last publication),
  the time since the newest period message arrived (the joint age the guard judges) and since the
  newest tip estimate arrived (transport; the guard judges the tip's age from its capture), and
  overruns, all on this clock. **Stale inputs**, judged every wake-up by the pure
  :class:`~services.controller.guard.InputGuard` through the
  :class:`~services.controller.supervised.SupervisedController` (its tip age: the newest period's
  time minus the newest tip estimate's capture time, sim s, as in-process): a newest period
  message that arrived longer than the run's ``joint_stale_s`` (50 ms, ~17 periods) ago or,
  once one has been seen, tip estimates missing for longer than the estimator's prediction
  can be trusted (predicted theta std beyond the guard's bound, ~600 ms; ``tip_stale_s``, 800 ms,
  caps it) put the controller in its safe state:
  torques are no longer published (the plant's watchdog then holds the arms) and
  ``ControllerState.fault`` and the status say why; when fresh inputs return, the
  controller resumes after the guard's recovery rule (a few new tip estimates, none tilted beyond
  its limit; the estimator re-initialised from the newest), or aborts for good ("cannot recover:
  ...") (``safe_state_events`` counts the episodes). A plant restarted
  under a running controller (a period message of a new plant epoch) is a safe state for good,
  with a fault that says to restart the controller: its estimator and hand-over
  sequence belong to the old run. A **grip change it did not ask for** (the newest GripStatus says a
  hand it holds with is open and no release was requested, or a free hand closed without a grasp
  request: :meth:`~services.controller.controller.Controller.grip_fault`) is a safe state for good
  too, e.g. "grip of arm1 opened without a release request". A period message of the plant's own
  epoch whose index goes back (a replay, a late duplicate) is dropped and counted (``stale_period_messages``), never a
  fault. The shell logs and publishes on the guard's transitions only.
* lockstep (``--lockstep``): period ``k`` is computed when its period message ``JointState(k)``
  is in (they come in order, one per period) and every tip estimate due by ``t_k`` (captured at a camera period
  ``t_j``, ``k - j`` a multiple of ``cam_every``, with ``t_j + tip_latency_s <= t_k``)
  has arrived (:class:`~services.controller.tips.TipSchedule`); the period is that of
  :meth:`~services.controller.supervised.SupervisedController.period` on sim-time ages (joint
  age 0), as in :func:`handover.sim.run`; a grip request is sent and its GripStatus reply (same
  request id) awaited, then ``TorqueCommand(k)`` of both arms is published (in the safe state the
  held torques: the lockstep plant waits for every period's). So the run is the same, number for number.

**Authority** (issue 20): the program runs as ``controller`` or, beside it, as ``standby``
(``handover controller --as standby``: its own keys, status, liveliness token, identity and design,
:meth:`~shared.config.RunConfig.design_of`; real time only). Every computed period ``k`` it publishes
``TorqueCommand(k)`` with its share of the plant's newest :class:`~shared.messages.Authority` (of the
bound plant epoch; another epoch's is refused and counted) and ``share * tau``; the standby's share-0
zero torques are its heartbeat. Only the leader sends grip commands; a standby steps its estimator
and sequence every period in shadow and follows the leader's grips
(:mod:`services.controller.authority`, :meth:`~services.controller.controller.Controller.follow_grips`).
The status says ``name``, ``design``, ``role``, ``share``, ``authority_events`` and
``authority_rejected``; the record has the ``share`` of every tick.

**Start-up**: the first torques (and with them the plant's physics, which waits for them)
are sent only when every input the first tick needs is in (:func:`~services.controller.guard.missing_start_inputs`):
a period message (both arms' joint states), both grip statuses, the plant's torque
subscribers and, in real time, a tip estimate with ``found`` (vision declares itself
alive only after its first frame, but the controller does not rely on that). An input
still missing after ``start_timeout_s`` is a start-up fault: logged, published as
``ControllerState.fault`` (phase ``failed``) and in the status, and the controller exits
with :data:`EXIT_START_FAULT`. In real time a tip estimate has thus been seen at the
first tick, and the tip staleness limit covers the whole run.

At phase ``done`` the controller writes its per-tick record
(:class:`~shared.records.ControllerRecord` at ``record_path``, npz:
outputs, grip status after the tick, phase times, tip counts, timing log) *before* publishing the
``done`` state, so a harness that sees ``done`` can read a complete file.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import msgpack
import numpy as np
import zenoh

from services.controller.authority import AuthorityFollower, GripGate
from services.controller.build import build_controller, controller_config
from services.controller.controller import DONE, ControllerOutputs
from services.controller.guard import GuardDecision, InputGuard, Transition, missing_start_inputs
from services.controller.release import PeriodRelease, period_inbox
from services.controller.supervised import START_FAILED, SupervisedController
from services.controller.tick_record import TickRecord
from services.controller.tips import NO_TIPS, DueTips, TipGate, TipSchedule
from shared import keys, rig
from shared.arms import ARMS, Arm
from shared.authority import share_of, swap_schedule
from shared.config import DEFAULTS, RunConfig
from shared.errors import ConfigError, MessageError
from shared.messages import (
    ABORTED_PHASE,
    PROCESS_EPOCH,
    SCHEMA_VERSION,
    Authority,
    ControllerState,
    ControllerTiming,
    GripCommand,
    GripStatus,
    JointState,
    Message,
    PlantFault,
    TipEstimate,
    TorqueCommand,
)
from shared.processes import CONTROLLERS
from shared.records import ControllerRecord
from shared.rt import GcReport, RealtimeReport, TimingLog, enter_realtime, freeze_gc, threads_to_fifo
from shared.scenario import scenario as named_scenario
from shared.service_io import Inbox, Ports, Presence, RejectCounter, has_subscribers

log = logging.getLogger("handover.controller")

WAIT_POLL_S = 0.1
"""Blocking waits wake up this often to look at the stop flag."""
RECORD_CAPACITY_S = 120.0
"""Per-tick record capacity (s of run); the scenarios' budget is 40 s."""
STANDBY_PRIORITY_DROP = 15
"""A controller process that holds no share runs this much below ``rt_priority`` (SCHED_FIFO 65 at the
default 80: below the plant's 70, above vision's 60), and returns to ``rt_priority`` when a share
reaches it. Why: both controllers wake on the same period message; at one priority, the shadow's
~0.5 ms of compute took a core from the plant and the leader every period on a 2-core host (measured,
``handover up --standby``: the plant slipped 2,121 steps, 20 deadline misses and seven failovers back
and forth, each a late leader tick while the standby's came)."""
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
    design (:meth:`~shared.config.RunConfig.design_of`); ``standby`` runs in real time only.
    """

    run: RunConfig = DEFAULTS
    rig: str = keys.DEFAULT_RIG_NAME
    rt_priority: int = 80
    record_path: str | None = None
    start_timeout_s: float = 30.0
    name: str = "controller"

    def __post_init__(self) -> None:
        if not self.start_timeout_s > 0.0:
            raise ConfigError(f"start_timeout_s must be > 0, got {self.start_timeout_s}")
        if self.name not in CONTROLLERS:
            raise ConfigError(f"controller name must be one of {', '.join(CONTROLLERS)}, got {self.name!r}")
        if self.name != "controller" and self.run.lockstep:
            raise ConfigError(
                f"{self.name}: a standby controller runs in real time only (lockstep advances on one "
                f"controller's commands); drop --lockstep"
            )


class MessagePacker:
    """Payloads of one message type, byte for byte what ``msg_cls(...).encode()`` gives
    (``tests/test_controller_parts.py``), packed from a map kept for the purpose: the generic encode
    builds a frozen dataclass and converts and checks every field (a TorqueCommand 11 us, a
    ControllerState 13 us, measured; 1.7 and ~4 us so). For the controller's own messages of every
    tick, whose fields are of known type: Python ints, floats and strings, and float64 arrays (passed
    as arrays or as flat lists of floats, sent as flat lists, as the generic encode does). ``constant``
    fields are set once."""

    def __init__(self, msg_cls: type[Message], **constant: object) -> None:
        self._pack = msgpack.Packer(use_bin_type=True, autoreset=True).pack
        self._map: dict = {"type": msg_cls._tag, "schema": SCHEMA_VERSION}
        self._map.update({c[0]: None for c in msg_cls._codecs})  # the wire order of the generic encode
        self._map.update(epoch=PROCESS_EPOCH, **constant)

    def pack(self, **fields: object) -> bytes:
        """The payload with ``fields`` (every field not constant; ``t_mono_ns`` is taken now)."""
        m = self._map
        m.update(fields)
        m["t_mono_ns"] = time.monotonic_ns()
        for name, v in fields.items():
            if type(v) is np.ndarray:
                m[name] = v.ravel().tolist()
        return self._pack(m)


class TorqueEncoder:
    """Both arms' :class:`~shared.messages.TorqueCommand` payloads of one tick (:class:`MessagePacker`)."""

    def __init__(self) -> None:
        self._packers = [MessagePacker(TorqueCommand, arm=arm.key) for arm in ARMS]  # packed as on the wire

    def encode(self, seq: int, t_s: float, k: int, tau: np.ndarray, t_recv_ns: int, share: float = 1.0) -> list[bytes]:
        """The payloads of ``TorqueCommand(seq, t_s, arm, k, tau[i], t_recv_ns, share)`` for both arms, in
        the order of :data:`~shared.arms.ARMS`; ``tau`` (2, 6) float64, already scaled by ``share``."""
        return [
            p.pack(seq=seq, t_sim_s=t_s, k=k, tau=row, t_recv_ns=t_recv_ns, share=float(share))
            for p, row in zip(self._packers, tau.tolist())
        ]


class _ControllerNode:
    def __init__(self, session: zenoh.Session, cfg: ControllerServiceConfig) -> None:
        self.cfg = cfg
        self.rejects = RejectCounter(log)
        self.js_q: queue.SimpleQueue = queue.SimpleQueue()
        self.tip_q: queue.SimpleQueue = queue.SimpleQueue()
        self.grip_q: queue.SimpleQueue = queue.SimpleQueue()
        lock = cfg.run.lockstep
        self.release_q: queue.SimpleQueue = queue.SimpleQueue()
        self.release = None if lock else PeriodRelease(self.release_q)
        self.js_inbox = period_inbox(self.release, self.rejects, self.js_q if lock else None)
        self.tip_gate = TipGate(cfg.run.tip_stale_s)
        self.tip_inbox = Inbox(TipEstimate, self.rejects, self.tip_q if lock else None, check=self._check_tip)
        self.grip_inbox = [Inbox(GripStatus, self.rejects, self.grip_q) for _ in ARMS]
        self.plant_inbox = Inbox(PlantFault, self.rejects)
        self._init_authority()
        self.ports = ports = Ports(session, cfg.name, cfg.rig)
        ports.subscribe("period_state", self.js_inbox)
        for arm, grip_ib in zip(ARMS, self.grip_inbox):
            ports.subscribe("grip_status", grip_ib, arm)
        ports.subscribe("tip_estimate", self.tip_inbox)
        ports.subscribe("plant_fault", self.plant_inbox)
        ports.subscribe("authority", self.authority_inbox)
        # congestion control BLOCK on every control key (see the plant service: DROP lost messages for seconds)
        self.pub_tau = [ports.publisher("torque_cmd", arm, block=True) for arm in ARMS]
        self.torque_encoder = TorqueEncoder()
        self.state_packer = MessagePacker(ControllerState)
        self.pub_grip = [ports.publisher("grip_cmd", arm, block=True) for arm in ARMS]
        self.pub_state = ports.publisher("controller_state", block=True)
        self.pub_timing = ports.publisher("controller_timing", express=False, block=True)
        self.sup = SupervisedController(InputGuard.from_run(cfg.run), first_step_always=cfg.run.lockstep)
        """The controller (once built), its input guard and the status phase."""
        self.waiting_for: list[str] = []
        """Start-up: what the first tick still lacks (:func:`~services.controller.guard.missing_start_inputs`)."""
        self.start_fault_text = ""
        """Set (for good) when an input of the first tick did not come within ``start_timeout_s``."""
        self.k = 0
        self.t_s = 0.0
        """Period index and time (s, sim) of the newest computed tick."""
        self.ticks = 0
        self.request_id = 0
        self.grip_closed = [False, False]
        self.rt_report: RealtimeReport | None = None
        self._rt_holds_share: bool | None = None
        """Real time: whether the threads are at the priority of a process that holds a share (None: not set)."""
        self.gc_report: GcReport | None = None
        self.timing = TimingLog(capacity=int(RECORD_CAPACITY_S / cfg.run.period_s))
        self.record = TickRecord(int(RECORD_CAPACITY_S / cfg.run.period_s))
        self.record_written = False
        self._record_lock = threading.Lock()
        self._holding_states = False
        """Set while the done record is saved on its own thread (:meth:`finish`): no state goes out."""
        self.overruns = 0
        """Real time: ticks that ended after their deadline (the next period's readings due)."""
        self.skipped = 0
        """Real time: released periods not computed because the loop was behind."""
        self.tau_shared = np.zeros((2, rig.N_ARM_JOINTS))  # share * tau, the published torques
        self.q2 = np.zeros((2, rig.N_ARM_JOINTS))
        self.qd2 = np.zeros((2, rig.N_ARM_JOINTS))
        self.seq = {"tau": 0, "state": 0, "timing": 0, "grip": 0}
        self._last_phase = ""

    def _init_authority(self) -> None:
        """Who leads (the plant's Authority, followed), the grip gate and the re-send of a raised share."""
        cfg = self.cfg
        self.authority = AuthorityFollower(cfg.name, PROCESS_EPOCH, cfg.run.period_s)
        self.authority_rejected = 0  # Authority messages refused: not of the plant epoch bound to
        self.authority_inbox = Inbox(
            Authority, self.rejects, check=self._check_authority, on_message=self._on_authority
        )
        self._last_sent: tuple | None = None
        """With a standby: the newest period published (k, t_s, own output (2, 6), t_recv_ns, share, seq)."""
        self._resend_lock = threading.Lock()
        self._resend_encoder = TorqueEncoder()
        self.resent = 0
        """Periods re-sent at a share that an Authority raised after they were computed."""
        self.grip_gate = GripGate()
        self._role_change = ""
        """A change of role taken before a period, logged after its publication (:meth:`after_role_change`)."""
        if cfg.run.standby:  # the flow's shares (~10 ms) before the loop, not in its first swap period
            swap_schedule(0, cfg.run.swap_omega, cfg.run.period_s)
        self.share = self.authority.share(0)  # the share of the newest computed period's TorqueCommand

    # ----- start-up ---------------------------------------------------------------------------------

    def build(self, home_q: np.ndarray) -> None:
        """Load the controller's arm models (start-up only)."""
        run = self.cfg.run
        self.sup.attach(
            build_controller(
                rig.DEFAULT_PARAMS,
                named_scenario(run.scenario),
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
            pubs_ok = all(has_subscribers(p) for p in self.pub_tau)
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
        """Both arms' readings ``js`` copied into the preallocated, writable ``q2``/``qd2`` (2, 6)."""
        self.q2[...] = js.q
        self.qd2[...] = js.qd
        return self.q2, self.qd2

    def grip(self) -> tuple[bool, bool]:
        return self.grip_closed[0], self.grip_closed[1]

    def count_tick(self, k: int, t_s: float, out: ControllerOutputs) -> None:
        """Book a computed tick: the per-tick record (grip status after the tick), ``k`` and ``ticks``."""
        self.record.append(k, t_s, out, self.grip(), self.share)
        self.k, self.t_s = k, t_s
        self.ticks += 1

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
            self.publish_state(self.k, self.t_s, self.sup.out)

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
                rho=np.zeros(2),
                f_W_hand=np.zeros((2, 3)),
                theta_hat=np.zeros(2),
                p_W_base_hat=np.zeros(3),
                fault=self.start_fault_text,
            ).encode()
        )
        self.seq["state"] += 1

    # ----- authority --------------------------------------------------------------------------------

    def take_authority(self, first_k: int | None = None) -> bool:
        """Take the plant's newest Authority (:class:`~services.controller.authority.AuthorityFollower`;
        one of another plant epoch than the bound one is not taken) before judging and computing a
        period; ``first_k``: the period about to be computed when it is this process's first. Logs a
        change of role (a demotion once, as a warning). Returns whether this process leads."""
        follower = self.authority
        if first_k is not None and self.ticks == 0:
            follower.joined(first_k)
        auth = self.authority_inbox.latest()[0]
        bound = self.release.epoch if self.release is not None else None
        role = follower.take(auth if auth is None or bound is None or auth.epoch == bound else None)
        if role:
            self._role_change = role  # logged, and the priority set, once the period's torques are out
        return follower.leads

    def after_role_change(self) -> None:
        """After a period's publication: log a change of role (a demotion as a warning) and set the threads'
        priority for it (:meth:`prioritise`). Not before the period is computed: at a takeover the log line and
        the priority change of every thread delayed the new leader's first command."""
        role, self._role_change = self._role_change, ""
        follower = self.authority
        if not role:
            pass
        elif role == "demoted" and follower.auth is not None:
            a = follower.auth
            log.warning(
                "%s demoted: the plant names %s (epoch %#018x) the leader from period %d (%s%s); share 0 from now, "
                "standing by",
                self.cfg.name,
                a.active,
                a.active_epoch,
                a.k,
                a.event,
                f": {a.reason}" if a.reason else "",
            )
        else:
            log.info("%s is now %s (authority event %d)", self.cfg.name, role, follower.events)
        self.prioritise(follower.role in ("active", "incoming"))  # a no-op unless it changes

    def prioritise(self, holds_share: bool) -> None:
        """Real time: every thread at ``rt_priority`` while this process holds a share, else
        :data:`STANDBY_PRIORITY_DROP` below it; only on a change, and only when SCHED_FIFO was granted."""
        report = self.rt_report
        if report is None or not report.fifo_granted or holds_share is self._rt_holds_share:
            return
        self._rt_holds_share = holds_share
        prio = self.cfg.rt_priority if holds_share else self.cfg.rt_priority - STANDBY_PRIORITY_DROP
        changed, refused = threads_to_fifo(prio)
        log.info(
            "%s: SCHED_FIFO %d for %d threads (%d refused): %s",
            self.cfg.name,
            prio,
            changed,
            refused,
            "it holds a share" if holds_share else "it stands by",
        )

    def _check_authority(self, msg: Authority) -> None:
        """The authority inbox's check (a Zenoh thread): once bound to a plant epoch (the first period
        message's), an Authority of another is refused and counted."""
        bound = self.release.epoch if self.release is not None else None
        if bound is not None and msg.epoch != bound:
            self.authority_rejected += 1
            raise MessageError(f"authority of plant epoch {msg.epoch:#018x}; bound to plant epoch {bound:#018x}")
        if msg.swap_k0 >= 0:  # a swap of another omega: its shares built here, not in the loop's period
            try:
                swap_schedule(msg.swap_k0, msg.omega, self.cfg.run.period_s)
            except ConfigError as exc:
                raise MessageError(f"Authority.omega: {exc}") from None

    def grip_to_send(self, out: ControllerOutputs) -> tuple[Arm, bool] | None:
        """The grip request to publish this computed period (:class:`~services.controller.authority.GripGate`:
        only a leader's; one made in shadow once this process leads while its sequence awaits it)."""
        return self.grip_gate.to_send(out.grip_request, self.sup.controller.awaited_grip(), self.authority.leads)

    # ----- publication ------------------------------------------------------------------------------

    def publish_torques(self, k: int, t_s: float, tau: np.ndarray, t_recv_ns: int) -> None:
        """Both arms' TorqueCommand(k) with this process's share of period ``k`` (``share * tau``);
        ``t_recv_ns``: when period ``k``'s readings arrived (this clock)."""
        self.share = share = self.authority.share(k)
        own = tau
        if share != 1.0:
            np.multiply(tau, share, out=self.tau_shared)
            tau = self.tau_shared
        s = self.seq["tau"]
        for pub, payload in zip(self.pub_tau, self.torque_encoder.encode(s, t_s, k, tau, t_recv_ns, share)):
            pub.put(payload)
        self.seq["tau"] = s + 1
        if self.cfg.run.standby:
            self._last_sent = (k, t_s, np.array(own), t_recv_ns, share, s)
        if self._role_change or self._rt_holds_share is None:
            self.after_role_change()
            newest = self.authority_inbox.latest()[0]
            if newest is not None and newest is not self.authority.auth:
                self._on_authority(newest)  # it came while this period was computed

    def _on_authority(self, auth: Authority) -> None:
        """An Authority arrived (a Zenoh thread; also the loop after a publication): when it raises this
        process's share of the newest period already published (a failover names it the leader from that
        period, which it computed at share 0 a moment before the word came), that period is sent again at
        the new share, so the takeover is not a period later. A share that falls is not re-sent: the plant
        refuses the old one itself."""
        last = self._last_sent
        if last is None or auth.events < self.authority.events:
            return
        k, t_s, own, t_recv_ns, sent, seq = last
        if k < auth.k:
            return
        new = share_of(auth, self.cfg.name, PROCESS_EPOCH, k, self.cfg.run.period_s)
        if not new > sent:
            return
        with self._resend_lock:
            for pub, payload in zip(self.pub_tau, self._resend_encoder.encode(seq, t_s, k, own * new, t_recv_ns, new)):
                pub.put(payload)
            self._last_sent = (k, t_s, own, t_recv_ns, new, seq)
            self.resent += 1
        log.info(
            "%s: period %d sent again at share %g (%s came after it was computed)", self.cfg.name, k, new, auth.event
        )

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
        if self.timing.pending() >= keys.TIMING_BATCH_TICKS or (force and self.timing.pending()):
            b = self.timing.drain()
            msg = ControllerTiming(seq=self.seq["timing"], t_sim_s=t_s, **b)
            self.pub_timing.put(msg.encode())
            self.seq["timing"] += 1

    def telemetry(self, k: int, t_s: float, out: ControllerOutputs) -> None:
        if self._holding_states:  # the done state goes out after the record (finish)
            self.publish_timing(t_s)
            return
        if out.phase != self._last_phase or self.ticks % keys.STATE_EVERY_TICKS == 0:
            self._last_phase = out.phase
            self.publish_state(k, t_s, out)
        self.publish_timing(t_s)

    def _check_tip(self, msg: TipEstimate) -> None:
        """The tip inbox's check (a Zenoh thread): :class:`TipGate` against the newest period's time."""
        js = self.js_inbox.latest()[0]
        self.tip_gate.check(msg, time.monotonic_ns(), js.t_sim_s if js is not None else float("inf"))

    def tip_counts(self) -> dict[str, int | float]:
        """What became of the tip estimates, for the status: applied, refused by the estimator (outliers,
        older than its buffer) and its largest innovation (sigmas), as in the record's
        :class:`~shared.records.ControllerFacts`, and refused by the gate (:meth:`TipGate.counts`)."""
        f = self.sup.facts() if self.sup.attached else None
        return {
            "tip_updates": f.tip_updates if f else 0,
            "tip_outliers": f.tip_outliers if f else 0,
            "tip_rejected_stale": f.tip_rejected_stale if f else 0,
            "max_innovation_sigmas": f.max_innovation_sigmas if f else 0.0,
            **self.tip_gate.counts(),
        }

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
        """The record of the ticks so far (views of the buffers the loop appends beyond)."""
        run = self.cfg.run
        return self.record.to_record(
            self.timing,
            facts=self.sup.facts(),
            mode=run.clock,
            ticks=self.ticks,
            overruns=self.overruns,
            skipped=self.skipped,
            scheduling=self.rt_report.summary() if self.rt_report else "not requested",
            tip_gate=self.tip_gate.counts(),
            run=run,
        )

    def status(self) -> dict:
        run, guard = self.cfg.run, self.sup.guard
        follower = self.authority
        return {
            "name": self.cfg.name,
            "design": run.design_of(self.cfg.name),
            "role": follower.role,
            "share": self.share,
            "authority_events": follower.events,
            "authority_rejected": self.authority_rejected,
            "resent_on_authority": self.resent,
            "authority_stale": follower.stale,
            "grip_disagreement": self.sup.controller.grip_fault(self.grip()) if self.sup.attached else "",
            "mode": run.clock,
            "status_phase": self.sup.status_phase,
            "waiting_for": self.waiting_for,
            "fault": guard.fault or self.start_fault_text,
            "last_fault": guard.last_fault or self.start_fault_text,
            "safe_state_events": guard.safe_state_events,
            "k": self.k,
            "ticks": self.ticks,
            "run": run.as_dict(),
            "declared": self.ports.declared(),
            "rates_hz": {
                "torque_cmd": keys.row("torque_cmd").rate_hz(run),
                "controller_state": keys.row("controller_state").rate_hz(run),
            },
            "received": {
                "period_state": self.js_inbox.received,
                "tip_estimate": self.tip_inbox.received,
                "grip_status": sum(ib.received for ib in self.grip_inbox),
                "plant_fault": self.plant_inbox.received,
                "authority": self.authority_inbox.received,
            },
            "rejected": self.rejects.counts(),
            "rejected_total": self.rejects.total,
            **self.tip_counts(),
            "overruns": self.overruns,
            "skipped_periods": self.skipped,
            "plant_epoch": self.release.epoch if self.release is not None else None,
            "stale_period_messages": self.release.stale if self.release is not None else 0,
            "plant_watchdog": bool(plant.watchdog_engaged) if (plant := self.plant_inbox.latest()[0]) else None,
            "realtime": self.rt_report.summary() if self.rt_report else "not requested",
            "gc_frozen_objects": self.gc_report.frozen_objects if self.gc_report else 0,
            "timing": self.timing.summary() if self.timing.count else None,
        }

    def undeclare(self) -> None:
        self.ports.undeclare()


# ----- lockstep -----------------------------------------------------------------------------------


class _Stopped(Exception):
    """The stop flag was set while a lockstep wait was blocked."""


_Item = TypeVar("_Item")


def _get(q: queue.SimpleQueue[_Item], stop: threading.Event) -> _Item:
    """Next item of ``q``; raises :class:`_Stopped` once ``stop`` is set."""
    while not stop.is_set():
        try:
            return q.get(timeout=WAIT_POLL_S)
        except queue.Empty:
            continue
    raise _Stopped


class _LockstepInputs:
    """The inputs of period ``k`` in the order of :func:`handover.sim.run`: the period message (both
    arms' readings of ``t_k``) and every tip estimate due by ``t_k``
    (:class:`~services.controller.tips.TipSchedule`), waiting for each. Estimates that arrive early
    are kept until their period."""

    def __init__(self, node: _ControllerNode, stop: threading.Event) -> None:
        self.js_q, self.tip_q, self.stop = node.js_q, node.tip_q, stop
        self.schedule = TipSchedule.from_run(node.cfg.run)
        self.tips: dict[float, TipEstimate] = {}

    def joints(self, k: int) -> JointState:
        """Both arms' readings of ``t_k``: the period messages come in order (the plant publishes
        period ``k + 1``'s only after ``TorqueCommand(k)``); an older one is skipped."""
        while True:
            msg = _get(self.js_q, self.stop)
            if msg.k == k:
                return msg
            if msg.k > k:
                log.error("lockstep: period message %d while at period %d; ignored", msg.k, k)

    def tip(self, k: int, t_s: float) -> DueTips:
        """The tip estimates due at period ``k`` (time ``t_s``): every camera period's is awaited."""
        if self.schedule.is_camera_period(k):
            self.schedule.expect(t_s)
        return self.schedule.take(t_s, self._estimate_of)

    def _estimate_of(self, t_capture_s: float) -> np.ndarray | None:
        while t_capture_s not in self.tips:
            est = _get(self.tip_q, self.stop)
            self.tips[est.t_capture_s] = est
        est = self.tips.pop(t_capture_s)
        return est.p_W_tip_xy if est.found else None


def _lockstep_tick(
    node: _ControllerNode, k: int, js: JointState, tips: DueTips, stop: threading.Event
) -> ControllerOutputs:
    """:meth:`SupervisedController.period` on sim-time ages (as :func:`handover.sim.run`), execute a
    grip request (await its GripStatus reply), publish ``TorqueCommand(k)``: the new torques, or in
    the safe state the held ones (the plant waits for every period's)."""
    t0_ns = time.monotonic_ns()  # inputs complete: compute time excludes the waits
    t_s = js.t_sim_s
    q2, qd2 = node.readings(js)
    lead = node.take_authority(k)
    decision, computed = node.sup.period(t_s, 0.0, tips, q2, qd2, node.grip(), lead=lead)
    out = node.sup.outputs
    if decision.transition is not Transition.NONE:
        node.on_transition(decision)
    wait_ns = 0
    request = node.grip_to_send(out) if computed else None
    if request is not None:
        t_w = time.monotonic_ns()
        arm, close = request
        rid = node.publish_grip(arm, close, t_s)
        while True:
            st = _get(node.grip_q, stop)
            if st.arm is arm and st.request_id == rid:
                node.grip_closed[arm] = st.closed
                break
        wait_ns = time.monotonic_ns() - t_w
    node.publish_torques(k, t_s, out.tau, node.js_inbox.latest()[1])
    compute_us = (time.monotonic_ns() - t0_ns - wait_ns) * 1e-3
    now_ns = time.monotonic_ns()
    node.timing.record(
        k,
        0.0,
        compute_us,
        (now_ns - node.js_inbox.latest()[1]) * 1e-6,
        (now_ns - node.tip_inbox.latest()[1]) * 1e-6 if node.tip_inbox.received else -1.0,
        False,
    )
    node.count_tick(k, t_s, out)
    return out


def _run_lockstep(node: _ControllerNode, stop: threading.Event) -> int:
    """Compute period after period as its inputs come in, until ``stop``; stay up after ``done``."""
    inputs = _LockstepInputs(node, stop)
    node.sup.start()
    k = 0
    try:
        while not stop.is_set():
            js = inputs.joints(k)
            out = _lockstep_tick(node, k, js, inputs.tip(k, js.t_sim_s), stop)
            if node.sup.just_done:
                node.finish(k, js.t_sim_s, out, "lockstep")
                node.publish_timing(js.t_sim_s, force=True)
                while not stop.wait(WAIT_POLL_S):
                    pass
                return 0
            node.telemetry(k, js.t_sim_s, out)
            k += 1
    except _Stopped:
        pass
    return 0


# ----- real time ----------------------------------------------------------------------------------


class _RealtimeLoop:
    """The real-time loop (see the module docstring): wake on a period release, judge the inputs
    with the node's :class:`~services.controller.supervised.SupervisedController`, and, unless in the
    safe state, compute the newest released period. State lives in attributes set up once, so a tick
    allocates only what the controller step and the messages need."""

    def __init__(self, node: _ControllerNode) -> None:
        self.node = node
        self.release_q = node.release_q
        self.poll_s = node.cfg.run.period_s
        self.period_ns = round(node.cfg.run.period_s * 1e9)
        self.plant_running = False  # the plant re-publishes t_0 slowly until our first torques arrive
        self.last_k = -1
        self.guard_tip_seq = -1  # the newest tip estimate judged
        self.wake_ns = 0
        self.joint_age_ns = 0  # at wake-up: since the newest period message arrived (the guard's figure)

    def run(self, stop: threading.Event) -> int:
        node = self.node
        if node.cfg.run.realtime:
            node.gc_report = freeze_gc()
        node.sup.start()
        while not stop.is_set():
            item = self.next_release()
            tip, r_tip = node.tip_inbox.latest()
            if self.period(item, tip) and item is not None:
                self.publish(item, self.wake_ns - r_tip if tip is not None else -1)
        return 0

    def next_release(self) -> tuple | None:
        """The newest released period's ``(js, t_release_ns)`` (None after a poll period without
        one); sets ``wake_ns``. Behind, the older releases are dropped (counted as skipped by the tick)."""
        try:
            item = self.release_q.get(timeout=self.poll_s)
        except queue.Empty:
            item = None
        self.wake_ns = time.monotonic_ns()
        while item is not None and not self.release_q.empty():  # no Empty raised and caught every tick
            item = self.release_q.get_nowait()
        return item

    def period(self, item: tuple | None, tip: TipEstimate | None) -> bool:
        """:meth:`SupervisedController.period` on this wake-up: judged at the released period's time
        (else the newest period message's) on the joint age (since the newest period message arrived,
        this clock), the tip estimate ``tip`` if new since the last judgement and the newest grip
        status; computed if a period was released. Tells the node of a transition; returns whether
        the period was computed."""
        node = self.node
        js_new, r_js = node.js_inbox.latest()
        js = item[0] if item is not None else js_new
        if js is None:  # not after wait_start, which waits for a period message
            return False
        tips = NO_TIPS
        if tip is not None and tip.seq != self.guard_tip_seq:
            self.guard_tip_seq = tip.seq
            tips = (
                DueTips(tip.t_capture_s, tip.t_capture_s, tip.p_W_tip_xy)
                if tip.found
                else DueTips(tip.t_capture_s, None, None)
            )
        self.plant_running = self.plant_running or js.k > 0
        self.joint_age_ns = self.wake_ns - r_js  # arrival of the newest period message (one per 3 ms)
        for i, ib in enumerate(node.grip_inbox):  # the status this wake-up judges is the one the tick uses
            st = ib.latest()[0]
            if st is not None:  # always, once started (wait_start saw every arm's)
                node.grip_closed[i] = st.closed
        q2, qd2 = node.readings(js)
        lead = node.take_authority(js.k if item is not None else None)
        decision, computed = node.sup.period(
            js.t_sim_s,
            self.joint_age_ns * 1e-9,
            tips,
            q2,
            qd2,
            node.grip(),
            self.plant_running,
            node.release.restarted if node.release else "",
            compute=item is not None,
            lead=lead,
        )
        if decision.transition is not Transition.NONE:
            node.on_transition(decision)
        return computed

    def publish(self, item: tuple, tip_age_ns: int) -> None:
        """The computed period's torques at once (and its grip request), then the bookkeeping."""
        node = self.node
        js, r_ns = item  # PeriodRelease releases each period once, in increasing order
        if self.last_k >= 0:
            node.skipped += js.k - self.last_k - 1
        k, t = js.k, js.t_sim_s
        self.last_k = k
        out = node.sup.outputs
        request = node.grip_to_send(out)
        if request is not None:
            node.publish_grip(request[0], request[1], t)
        node.publish_torques(k, t, out.tau, r_ns)
        self.book(k, r_ns, time.monotonic_ns(), tip_age_ns)
        node.count_tick(k, t, out)
        if node.sup.just_done:
            node.finish(k, t, out, "real time")
        node.telemetry(k, t, out)

    def book(self, k: int, r_ns: int, end_ns: int, tip_age_ns: int) -> bool:
        """The tick's timing, all on this process's clock: released (readings arrived) at ``r_ns``,
        woken at ``wake_ns``, torques out at ``end_ns``; an overrun when they went out more than one
        period after the release. Returns whether it overran."""
        node, wake_ns = self.node, self.wake_ns
        overran = end_ns - r_ns > self.period_ns
        node.overruns += overran
        node.timing.record(
            k,
            (wake_ns - r_ns) * 1e-3,
            (end_ns - wake_ns) * 1e-3,
            max(self.joint_age_ns, 0) * 1e-6,
            tip_age_ns * 1e-6 if tip_age_ns >= 0 else -1.0,
            overran,
        )
        return overran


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
                    node.rt_report = enter_realtime(cfg.rt_priority, log)
                code = _run_lockstep(node, stop) if cfg.run.lockstep else _RealtimeLoop(node).run(stop)
            elif node.sup.status_phase == START_FAILED:
                code = EXIT_START_FAULT
        finally:
            if node.sup.attached and node.sup.status_phase != DONE:
                node.write_record()
            presence.undeclare()
            node.undeclare()
    log.info("%s stopped at k=%d after %d ticks", cfg.name, node.k, node.ticks)
    return code
