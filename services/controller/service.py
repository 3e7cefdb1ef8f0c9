"""The controller service: :meth:`Controller.step` every 3 ms on the rig's keys.

Inputs: both arms' :class:`~shared.messages.JointState`, the camera's
:class:`~shared.messages.TipEstimate`, both grippers' :class:`~shared.messages.GripStatus`
(and :class:`~shared.messages.PlantStatus`, reported). Outputs: per arm
:class:`~shared.messages.TorqueCommand` (tagged with the period index ``k``) and, on
events, :class:`~shared.messages.GripCommand`; telemetry :class:`~shared.messages.ControllerState`
(every 3rd tick and on every phase change) and :class:`~shared.messages.ControllerTiming`
(batches of :data:`~shared.keys.TIMING_BATCH_TICKS` ticks). Never ground truth.

* real time (default): the plant's 1 kHz readings set the pace. Period ``k`` is
  *released* when the first readings of period ``k`` (those of ``t_k``) of both arms
  are in, as a fieldbus sync releases a drive controller: the loop thread wakes on
  that release, takes the tip estimate if a new one arrived and the newest grip
  status, steps the controller and publishes the torques at once. The plant paces
  its steps on absolute deadlines, so the ticks cannot drift; each tick's absolute
  deadline is when the next period's readings are due, the plant's send time of
  period ``k``'s readings (``JointState.t_mono_ns``, the same host's monotonic clock on
  this rig) plus 3 ms. A tick that ends after it is an overrun;
  when the loop falls behind it computes only the newest released period and counts
  the skipped ones. Waking on the data instead of on a timer of its own saves the
  phase between the two clocks (up to a period) from every round trip; the
  measurement is in the README. SCHED_FIFO when the kernel grants it (reported in
  the status), gc frozen after start-up. Per tick the
  :class:`~shared.rt.TimingLog` records lateness (wake-up minus release: the
  scheduling delay of the loop thread), compute time (wake-up to last publication),
  the age of the newest joint state (wake-up minus the plant's send time, same host)
  and tip estimate, and overruns. **Stale inputs**: joint states older than
  ``joint_stale_ms`` (50 ms) or, once one has been seen, a tip estimate older than
  ``tip_stale_ms`` (200 ms) put the controller in its safe state: torques are no
  longer published (the plant's watchdog then holds the arms) and
  ``ControllerState.fault`` and the status say why; when fresh inputs return, the
  controller resumes (``safe_state_events`` counts the episodes). A plant restarted
  under a running controller (a period index that goes back) is a safe state for good,
  with a fault that says to restart the controller: its estimator and hand-over
  sequence belong to the old run.
* lockstep (``--lockstep``): period ``k`` is computed when ``JointState(k)`` of both
  arms is in and every tip estimate due by ``t_k`` (captured at a camera period
  ``t_j``, ``k - j`` a multiple of ``cam_every``, with ``t_j + tip_latency_s <= t_k``)
  has arrived; a grip request is sent and its GripStatus reply (same request id)
  awaited, then ``TorqueCommand(k)`` of both arms is published. This is the order of
  :func:`handover.sim.run`, so the run is the same, number for number.

**Start-up**: the first torques (and with them the plant's physics, which waits for them)
are sent only when every input the first tick needs is in (:func:`missing_start_inputs`):
joint states of both arms of one period, both grip statuses, the plant's torque
subscribers and, in real time, a tip estimate with ``found`` (vision declares itself
alive only after its first frame, but the controller does not rely on that). An input
still missing after ``start_timeout_s`` is a start-up fault: logged, published as
``ControllerState.fault`` (phase ``failed``) and in the status, and the controller exits
with :data:`EXIT_START_FAULT`. In real time a tip estimate has thus been seen at the
first tick, and the tip staleness limit covers the whole run.

At phase ``done`` the controller writes its per-tick record (``record_path``, npz:
outputs, grip status after the tick, phase times, timing log) *before* publishing the
``done`` state, so a harness that sees ``done`` can read a complete file.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import zenoh

from services.controller.controller import DONE, ControllerConfig, ControllerInputs, ControllerOutputs
from services.controller.setup import build_controller
from shared import keys, rig
from shared.errors import ConfigError
from shared.messages import (
    ControllerState,
    ControllerTiming,
    GripCommand,
    GripStatus,
    JointState,
    PlantStatus,
    TipEstimate,
    TorqueCommand,
)
from shared.rt import TimingLog, enter_realtime, freeze_gc
from shared.scenario import scenario as named_scenario
from shared.service import Inbox, Presence, RejectCounter, declare_publisher

log = logging.getLogger("handover.controller")

CAMERA_PERIOD_S = 1.0 / keys.row("camera_frame").rate_hz
STATE_EVERY_TICKS = 3
"""ControllerState every 3rd tick (111 Hz, wiring table)."""
WAIT_POLL_S = 0.1
"""Blocking waits wake up this often to look at the stop flag."""
RECORD_CAPACITY_S = 120.0
"""Per-tick record capacity (s of run); the scenarios' budget is 40 s."""
EXIT_START_FAULT = 1
"""Exit code when an input of the first tick did not arrive within ``start_timeout_s``."""
START_PHASE_FAILED = "failed"
"""Controller phase (status, ControllerState) after a start-up fault."""


@dataclass(frozen=True)
class ControllerServiceConfig:
    """Typed configuration of the controller service.

    ``tip_latency_s`` (lockstep only): the camera's modelled capture-to-controller delay,
    the same as :class:`handover.sim.SimConfig`'s. ``joint_stale_ms``/``tip_stale_ms``:
    real-time input age limits. ``start_timeout_s``: every input of the first tick must be in
    within this long of start-up, else a start-up fault (exit :data:`EXIT_START_FAULT`).
    ``record_path``: where to write the per-tick record at ``done`` (None: not written).
    """

    rig: str = keys.DEFAULT_RIG
    scenario: str = "stopped"
    switching: str = "dbf"
    design: str = "paper"
    seed: int = 0
    lockstep: bool = False
    realtime: bool = True
    rt_priority: int = 80
    tip_latency_s: float = 0.020
    joint_stale_ms: float = 50.0
    tip_stale_ms: float = 200.0
    record_path: str | None = None
    start_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        named_scenario(self.scenario)
        ControllerConfig(switching=self.switching, design=self.design)  # validates both
        if self.tip_latency_s < 0.0:
            raise ConfigError(f"tip_latency_s must be >= 0, got {self.tip_latency_s}")
        if not (self.joint_stale_ms > 0.0 and self.tip_stale_ms > 0.0):
            raise ConfigError("joint_stale_ms and tip_stale_ms must be > 0")
        if not self.start_timeout_s > 0.0:
            raise ConfigError(f"start_timeout_s must be > 0, got {self.start_timeout_s}")

    def controller_config(self) -> ControllerConfig:
        return ControllerConfig(switching=self.switching, design=self.design)


_RECORDED_OUTPUTS = tuple(f.name for f in fields(ControllerOutputs) if f.name not in ("grip_request", "phase"))
"""Array fields of ControllerOutputs kept per tick (all of them: the harness rebuilds the outputs)."""


class _Record:
    """Per-tick controller outputs (every array field of ControllerOutputs), ``k``, ``t_s``, the grip
    status after the tick (``holding``) and the phase: what :class:`handover.metrics.RunRecord`
    needs besides ground truth. Preallocated on the first append."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.n = 0
        self.k = np.zeros(capacity, dtype=np.int64)
        self.t_s = np.zeros(capacity)
        self.holding = np.zeros((capacity, 2), dtype=bool)
        self.outputs: dict[str, np.ndarray] = {}
        self.phase: list[str] = []

    def append(self, k: int, t_s: float, out: ControllerOutputs, holding: tuple[bool, bool]) -> None:
        i = self.n
        if i >= self.capacity:
            return
        if not self.outputs:
            self.outputs = {name: np.zeros((self.capacity, *np.shape(getattr(out, name))))
                            for name in _RECORDED_OUTPUTS}
        self.k[i] = k
        self.t_s[i] = t_s
        for name, a in self.outputs.items():
            a[i] = getattr(out, name)
        self.holding[i] = holding
        self.phase.append(out.phase)
        self.n = i + 1

    def save(self, path: Path, meta: dict, timing: TimingLog) -> None:
        n = self.n
        arrays = {"k": self.k[:n], "t_s": self.t_s[:n], "holding": self.holding[:n], "phase": np.array(self.phase)}
        arrays.update({f"out_{name}": a[:n] for name, a in self.outputs.items()})
        for name in ("tick", "lateness_us", "compute_us", "joint_age_ms", "tip_age_ms", "overrun"):
            arrays[f"timing_{name}"] = timing.values(name)
        arrays["meta_json"] = np.array(json.dumps(meta))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)


class PeriodRelease:
    """``on_message`` of both joint-state inboxes (Zenoh threads): when the first readings of a
    new period ``k`` of both arms are in, ``(js_arm1, js_arm2, t_release_ns)`` goes to ``queue``
    (one wake-up of the loop per period; the other 1 kHz samples only update ``latest``). A period
    whose first reading of one arm arrives after the other arm's reading of a later period (a stall
    of a whole period) is not released: the loop would compute only the newest period anyway."""

    def __init__(self, queue_: queue.SimpleQueue) -> None:
        self.queue = queue_
        self._lock = threading.Lock()
        self._first: list[JointState | None] = [None, None]
        self._released = -1
        self.restarted: str = ""
        """Set (for good) when an arm's period index goes back: the plant was restarted under us."""

    def __call__(self, msg: JointState) -> None:
        i = 0 if msg.arm == keys.ARMS[0] else 1
        with self._lock:
            first = self._first[i]
            if first is not None and msg.k < first.k and not self.restarted:
                self.restarted = (f"plant restarted: {msg.arm}'s period index went back from {first.k} to "
                                  f"{msg.k}; restart the controller")
            if first is not None and msg.k <= first.k:
                return
            self._first[i] = msg
            other = self._first[1 - i]
            if other is not None and other.k == msg.k and msg.k > self._released:
                self._released = msg.k
                self.queue.put((self._first[0], self._first[1], time.monotonic_ns()))


def missing_start_inputs(js: list[JointState | None], gs: list[GripStatus | None], tip: TipEstimate | None,
                         tau_matched: bool, need_tip: bool) -> list[str]:
    """What the first tick still lacks ([] when it can run), each naming its source.

    ``js``/``gs``: the newest joint state / grip status per arm (None before the first);
    ``tip``: the newest tip estimate; ``tau_matched``: the torque publishers have subscribers
    (the plant); ``need_tip``: a tip estimate with ``found`` is required (real time).
    """
    missing = [f"joint state of {arm} (plant)" for arm, m in zip(keys.ARMS, js) if m is None]
    if not missing and js[0].k != js[1].k:
        missing.append(f"joint states of both arms of one period (plant: k={js[0].k}, {js[1].k})")
    missing += [f"grip status of {arm} (plant)" for arm, m in zip(keys.ARMS, gs) if m is None]
    if not tau_matched:
        missing.append("a subscriber of the torque commands (plant)")
    if need_tip and tip is None:
        missing.append("tip estimate (vision)")
    elif need_tip and not tip.found:
        missing.append(f"tip estimate with the tip found (vision: the newest, of t={tip.t_capture_s:.3f} s, "
                       "did not find it)")
    return missing


class _ControllerNode:
    def __init__(self, session: zenoh.Session, cfg: ControllerServiceConfig) -> None:
        self.cfg = cfg
        self.rejects = RejectCounter(log)
        self.js_q: queue.SimpleQueue = queue.SimpleQueue()
        self.tip_q: queue.SimpleQueue = queue.SimpleQueue()
        self.grip_q: queue.SimpleQueue = queue.SimpleQueue()
        lock = cfg.lockstep
        self.release_q: queue.SimpleQueue = queue.SimpleQueue()
        self.release = None if lock else PeriodRelease(self.release_q)
        release = self.release
        self.js_inbox = [Inbox(JointState, self.rejects, self.js_q if lock else None, on_message=release)
                         for _ in keys.ARMS]
        self.tip_inbox = Inbox(TipEstimate, self.rejects, self.tip_q if lock else None)
        self.grip_inbox = [Inbox(GripStatus, self.rejects, self.grip_q) for _ in keys.ARMS]
        self.plant_inbox = Inbox(PlantStatus, self.rejects)
        r = cfg.rig
        self.subs = [ib.subscribe(session, keys.key("joint_state", r, arm)) for ib, arm in zip(self.js_inbox, keys.ARMS)]
        self.subs += [ib.subscribe(session, keys.key("grip_status", r, arm)) for ib, arm in zip(self.grip_inbox, keys.ARMS)]
        self.subs.append(self.tip_inbox.subscribe(session, keys.key("tip_estimate", r)))
        self.subs.append(self.plant_inbox.subscribe(session, keys.key("plant_status", r)))
        # congestion control BLOCK on every control key (see the plant service: DROP lost messages for seconds)
        self.pub_tau = [declare_publisher(session, keys.key("torque_cmd", r, arm), block=True) for arm in keys.ARMS]
        self.pub_grip = [declare_publisher(session, keys.key("grip_cmd", r, arm), block=True) for arm in keys.ARMS]
        self.pub_state = declare_publisher(session, keys.key("controller_state", r), block=True)
        self.pub_timing = declare_publisher(session, keys.key("controller_timing", r), express=False, block=True)
        self.phase = "starting"
        self.waiting_for: list[str] = []
        """Start-up: what the first tick still lacks (:func:`missing_start_inputs`)."""
        self.fault = ""
        self.last_fault = ""
        self.safe_state_events = 0
        self.k = 0
        self.ticks = 0
        self.request_id = 0
        self.grip_closed = [False, False]
        self.rt_report = None
        self.gc_report = None
        self.timing = TimingLog(capacity=int(RECORD_CAPACITY_S / keys.CONTROL_PERIOD_S))
        self.record = _Record(int(RECORD_CAPACITY_S / keys.CONTROL_PERIOD_S))
        self.record_written = False
        self.overruns = 0
        """Real time: ticks that ended after their deadline (the next period's readings due)."""
        self.skipped = 0
        """Real time: released periods not computed because the loop was behind."""
        self.controller = None
        self.seq = {"tau": 0, "state": 0, "timing": 0, "grip": 0}
        self._last_phase = ""

    # ----- start-up ---------------------------------------------------------------------------------

    def build(self, home_q: np.ndarray) -> None:
        """Load the controller's arm models (start-up only)."""
        self.controller = build_controller(rig.DEFAULT_RIG, named_scenario(self.cfg.scenario),
                                           self.cfg.controller_config(), home_q)

    def wait_start(self, stop: threading.Event) -> tuple[JointState, JointState] | None:
        """Block until every input of the first tick is in (:func:`missing_start_inputs`; a found tip
        estimate in real time only: in lockstep the plant publishes the first scene only when period 0
        starts, and the loop waits for every estimate due). Returns both arms' readings of one period;
        None when ``stop`` is set, or after ``start_timeout_s`` (then :meth:`start_fault` has run)."""
        deadline = time.monotonic() + self.cfg.start_timeout_s
        while not stop.is_set():
            js = [ib.latest()[0] for ib in self.js_inbox]
            gs = [ib.latest()[0] for ib in self.grip_inbox]
            pubs_ok = all(p.matching_status.matching for p in self.pub_tau)
            self.waiting_for = missing_start_inputs(js, gs, self.tip_inbox.latest()[0], pubs_ok,
                                                    need_tip=not self.cfg.lockstep)
            if not self.waiting_for:
                self.grip_closed = [g.closed for g in gs]
                return js[0], js[1]
            if time.monotonic() > deadline:
                self.start_fault(self.waiting_for)
                return None
            stop.wait(0.005)
        return None

    def start_fault(self, missing: list[str]) -> None:
        """Report inputs that never came: log, status, and a ControllerState carrying the fault."""
        self.fault = self.last_fault = (f"start-up fault: after {self.cfg.start_timeout_s:g} s still missing "
                                        f"{'; '.join(missing)}")
        self.phase = START_PHASE_FAILED
        log.error("%s; no torques were sent (the plant has not started)", self.fault)
        self.pub_state.put(ControllerState(seq=self.seq["state"], t_sim_s=0.0, k=0, phase=self.phase,
                                           rho=np.zeros(2), f_W_hand=np.zeros((2, 3)), theta_hat=np.zeros(2),
                                           p_W_base_hat=np.zeros(3), fault=self.fault).encode())
        self.seq["state"] += 1

    # ----- publication ------------------------------------------------------------------------------

    def publish_torques(self, k: int, t_s: float, tau: np.ndarray) -> None:
        s = self.seq["tau"]
        for i, arm in enumerate(keys.ARMS):
            self.pub_tau[i].put(TorqueCommand(seq=s, t_sim_s=t_s, arm=arm, k=k, tau=tau[i]).encode())
        self.seq["tau"] = s + 1

    def publish_grip(self, arm_index: int, close: bool, t_s: float) -> int:
        self.request_id += 1
        cmd = GripCommand(seq=self.seq["grip"], t_sim_s=t_s, arm=keys.ARMS[arm_index], close=close,
                          request_id=self.request_id)
        self.seq["grip"] += 1
        self.pub_grip[arm_index].put(cmd.encode())
        return self.request_id

    def publish_state(self, k: int, t_s: float, out) -> None:
        msg = ControllerState(seq=self.seq["state"], t_sim_s=t_s, k=k, phase=out.phase, rho=out.rho,
                              f_W_hand=out.f_W_hand, theta_hat=out.theta_hat, p_W_base_hat=out.p_W_base_hat,
                              fault=self.fault)
        self.pub_state.put(msg.encode())
        self.seq["state"] += 1

    def publish_timing(self, t_s: float, force: bool = False) -> None:
        if self.timing.pending() >= keys.TIMING_BATCH_TICKS or (force and self.timing.pending()):
            b = self.timing.drain()
            msg = ControllerTiming(seq=self.seq["timing"], t_sim_s=t_s, **b)
            self.pub_timing.put(msg.encode())
            self.seq["timing"] += 1

    def telemetry(self, k: int, t_s: float, out) -> None:
        if out.phase != self._last_phase or self.ticks % STATE_EVERY_TICKS == 0:
            self._last_phase = out.phase
            self.publish_state(k, t_s, out)
        self.publish_timing(t_s)

    def write_record(self) -> None:
        if self.cfg.record_path is None or self.record_written:
            return
        c = self.controller
        meta = {
            "phase_times": c.phase_times, "tip_updates": c.estimator.tip_updates, "fault": self.fault,
            "last_fault": self.last_fault, "safe_state_events": self.safe_state_events,
            "mode": "lockstep" if self.cfg.lockstep else "realtime", "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped": self.skipped,
            "realtime": self.rt_report.summary() if self.rt_report else "not requested",
            "scenario": self.cfg.scenario, "switching": self.cfg.switching, "design": self.cfg.design,
            "seed": self.cfg.seed,
        }
        self.record.save(Path(self.cfg.record_path), meta, self.timing)
        self.record_written = True
        log.info("record of %d ticks written to %s", self.record.n, self.cfg.record_path)

    def status(self) -> dict:
        c = self.controller
        return {
            "mode": "lockstep" if self.cfg.lockstep else "realtime",
            "phase": self.phase,
            "waiting_for": self.waiting_for,
            "fault": self.fault,
            "last_fault": self.last_fault,
            "safe_state_events": self.safe_state_events,
            "k": self.k,
            "ticks": self.ticks,
            "scenario": self.cfg.scenario,
            "switching": self.cfg.switching,
            "design": self.cfg.design,
            "seed": self.cfg.seed,
            "rates_hz": {"torque_cmd": 1.0 / keys.CONTROL_PERIOD_S,
                         "controller_state": 1.0 / (STATE_EVERY_TICKS * keys.CONTROL_PERIOD_S)},
            "received": {"joint_state": sum(ib.received for ib in self.js_inbox),
                         "tip_estimate": self.tip_inbox.received,
                         "grip_status": sum(ib.received for ib in self.grip_inbox),
                         "plant_status": self.plant_inbox.received},
            "rejected": self.rejects.counts(),
            "rejected_total": self.rejects.total,
            "tip_updates": c.estimator.tip_updates if c is not None else 0,
            "overruns": self.overruns,
            "skipped_periods": self.skipped,
            "plant_watchdog": bool(self.plant_inbox.latest()[0].watchdog_engaged) if self.plant_inbox.latest()[0] else None,
            "realtime": self.rt_report.summary() if self.rt_report else "not requested",
            "gc_frozen_objects": self.gc_report.frozen_objects if self.gc_report else 0,
            "timing": self.timing.summary() if self.timing.count else None,
        }

    def undeclare(self) -> None:
        for s in self.subs:
            s.undeclare()
        for p in (*self.pub_tau, *self.pub_grip, self.pub_state, self.pub_timing):
            p.undeclare()


# ----- lockstep -----------------------------------------------------------------------------------


def _get(q: queue.SimpleQueue, stop: threading.Event):
    """Next item of ``q``, or None once ``stop`` is set."""
    while not stop.is_set():
        try:
            return q.get(timeout=WAIT_POLL_S)
        except queue.Empty:
            continue
    return None


def _run_lockstep(node: _ControllerNode, stop: threading.Event) -> int:
    cfg = node.cfg
    T = keys.CONTROL_PERIOD_S
    cam_every = max(1, round(CAMERA_PERIOD_S / T))
    joint: dict[int, list] = {}
    tips: dict[float, TipEstimate] = {}
    captures: deque = deque()  # sim times of camera periods whose estimate is still to be used
    c = node.controller
    q2 = np.zeros((2, rig.N_ARM_JOINTS))
    qd2 = np.zeros((2, rig.N_ARM_JOINTS))
    node.phase = "running"
    k = 0
    while not stop.is_set():
        while not (k in joint and joint[k][0] is not None and joint[k][1] is not None):
            msg = _get(node.js_q, stop)
            if msg is None:
                return 0
            if msg.k >= k:  # the first reading of period k is that of t_k; the 1 kHz rest is skipped
                slot = joint.setdefault(msg.k, [None, None])
                i = keys.ARMS.index(msg.arm)
                if slot[i] is None:
                    slot[i] = msg
        js = joint.pop(k)
        t = js[0].t_sim_s
        if k % cam_every == 0:
            captures.append(t)
        tip_t = tip_xy = None
        while captures and captures[0] + cfg.tip_latency_s <= t + 1e-9:
            t_c = captures.popleft()
            while t_c not in tips:
                est = _get(node.tip_q, stop)
                if est is None:
                    return 0
                tips[est.t_capture_s] = est
            est = tips.pop(t_c)
            if est.found:
                tip_t, tip_xy = t_c, est.p_W_tip_xy
        t0_ns = time.monotonic_ns()  # inputs complete: compute time excludes the waits
        for i in range(2):
            q2[i] = js[i].q
            qd2[i] = js[i].qd
        out = c.step(ControllerInputs(t, q2, qd2, (node.grip_closed[0], node.grip_closed[1]), tip_t, tip_xy))
        wait_ns = 0
        if out.grip_request is not None:
            t_w = time.monotonic_ns()
            arm_index, close = out.grip_request
            rid = node.publish_grip(arm_index, close, t)
            while True:
                st = _get(node.grip_q, stop)
                if st is None:
                    return 0
                if st.arm == keys.ARMS[arm_index] and st.request_id == rid:
                    node.grip_closed[arm_index] = st.closed
                    break
            wait_ns = time.monotonic_ns() - t_w
        node.publish_torques(k, t, out.tau)
        compute_us = (time.monotonic_ns() - t0_ns - wait_ns) * 1e-3
        node.record.append(k, t, out, (node.grip_closed[0], node.grip_closed[1]))
        node.timing.record(k, 0.0, compute_us, (time.monotonic_ns() - node.js_inbox[1].latest()[1]) * 1e-6,
                           (time.monotonic_ns() - node.tip_inbox.latest()[1]) * 1e-6 if node.tip_inbox.received else -1.0,
                           False)
        node.k = k
        node.ticks += 1
        if out.phase == DONE:
            node.phase = DONE
            node.write_record()
            node.publish_state(k, t, out)
            node.publish_timing(t, force=True)
            log.info("lockstep: hand-over done at t=%.3f s (k=%d)", t, k)
            while not stop.wait(WAIT_POLL_S):
                pass
            return 0
        node.telemetry(k, t, out)
        k += 1
    return 0


# ----- real time ----------------------------------------------------------------------------------


def _run_realtime(node: _ControllerNode, stop: threading.Event) -> int:
    cfg = node.cfg
    c = node.controller
    period_ns = int(round(keys.CONTROL_PERIOD_S * 1e9))
    q2 = np.zeros((2, rig.N_ARM_JOINTS))
    qd2 = np.zeros((2, rig.N_ARM_JOINTS))
    joint_stale_ns = int(cfg.joint_stale_ms * 1e6)
    tip_stale_ns = int(cfg.tip_stale_ms * 1e6)
    poll_s = keys.CONTROL_PERIOD_S
    if cfg.realtime:
        node.gc_report = freeze_gc()
    node.phase = "running"
    last_k = -1
    last_tip_seq = -1
    plant_running = False  # the plant re-publishes t_0 slowly until our first torques arrive
    k = 0
    t = 0.0
    out = None
    release_q = node.release_q
    while not stop.is_set():
        try:
            item = release_q.get(timeout=poll_s)
        except queue.Empty:
            item = None
        wake_ns = time.monotonic_ns()
        while item is not None:  # behind: compute only the newest released period
            try:
                item = release_q.get_nowait()
            except queue.Empty:
                break
        (js_a, r_a), (_, r_b) = node.js_inbox[0].latest(), node.js_inbox[1].latest()
        joint_age_ns = wake_ns - min(r_a, r_b)  # the newest 1 kHz reading of the staler arm
        tip, r_tip = node.tip_inbox.latest()
        tip_age_ns = wake_ns - r_tip if tip is not None else -1
        plant_running = plant_running or js_a.k > 0
        if node.release.restarted:  # the estimator and the sequence belong to the old run: for good
            fault = node.release.restarted
        elif plant_running and joint_age_ns > joint_stale_ns:
            fault = f"joint state stale: {joint_age_ns * 1e-6:.1f} ms old (limit {cfg.joint_stale_ms:g} ms)"
        elif tip is not None and tip_age_ns > tip_stale_ns:
            fault = f"tip estimate stale: {tip_age_ns * 1e-6:.1f} ms old (limit {cfg.tip_stale_ms:g} ms)"
        else:
            fault = ""
        if fault and not node.fault:
            node.fault = fault
            node.last_fault = fault
            node.safe_state_events += 1
            node.phase = "safe_state"
            log.error("safe state: %s; torques no longer published (the plant's watchdog holds)", fault)
            if out is not None:
                node.publish_state(k, t, out)
        elif fault and node.release.restarted and node.fault != fault:  # e.g. stale while the plant restarted
            node.fault = node.last_fault = fault
            log.error("safe state: %s", fault)
            if out is not None:
                node.publish_state(k, t, out)
        elif not fault and node.fault:
            log.warning("inputs fresh again, leaving the safe state (was: %s)", node.fault)
            node.fault = ""
            node.phase = DONE if out is not None and out.phase == DONE else "running"
        if item is None or node.fault:
            continue
        js1, js2, r_ns = item  # PeriodRelease releases each period once, in increasing order
        if last_k >= 0:
            node.skipped += js1.k - last_k - 1
        k, t = js1.k, js1.t_sim_s
        last_k = k
        tip_t = tip_xy = None
        if tip is not None and tip.seq != last_tip_seq:
            last_tip_seq = tip.seq
            if tip.found:
                tip_t, tip_xy = tip.t_capture_s, tip.p_W_tip_xy
        for i, ib in enumerate(node.grip_inbox):
            node.grip_closed[i] = ib.latest()[0].closed
        q2[0] = js1.q
        q2[1] = js2.q
        qd2[0] = js1.qd
        qd2[1] = js2.qd
        out = c.step(ControllerInputs(t, q2, qd2, (node.grip_closed[0], node.grip_closed[1]), tip_t, tip_xy))
        if out.grip_request is not None:
            node.publish_grip(out.grip_request[0], out.grip_request[1], t)
        node.publish_torques(k, t, out.tau)
        end_ns = time.monotonic_ns()
        overran = end_ns > js1.t_mono_ns + period_ns
        node.overruns += overran
        node.k = k
        node.ticks += 1
        # joint age from the plant's send time of the released readings (same host's monotonic clock)
        node.timing.record(k, (wake_ns - r_ns) * 1e-3, (end_ns - wake_ns) * 1e-3,
                           (wake_ns - js1.t_mono_ns) * 1e-6, tip_age_ns * 1e-6 if tip_age_ns >= 0 else -1.0,
                           overran)
        node.record.append(k, t, out, (node.grip_closed[0], node.grip_closed[1]))
        if out.phase == DONE and node.phase != DONE:
            node.phase = DONE
            node.write_record()
            node.publish_state(k, t, out)
            log.info("real time: hand-over done at t=%.3f s (k=%d)", t, k)
        node.telemetry(k, t, out)
    return 0


def main(conf: zenoh.Config, cfg: ControllerServiceConfig, stop: threading.Event | None = None) -> int:
    """Run the controller service until ``stop`` is set; returns the exit code."""
    stop = stop or threading.Event()
    with zenoh.open(conf) as session:
        node = _ControllerNode(session, cfg)
        presence = Presence(session, "controller", cfg.rig, node.status, log)
        code = 0
        try:
            log.info("controller up (%s, scenario %s, switching %s, rig %s); waiting up to %g s for the first "
                     "inputs", "lockstep" if cfg.lockstep else "real time", cfg.scenario, cfg.switching, cfg.rig,
                     cfg.start_timeout_s)
            first = node.wait_start(stop)
            if first is not None:
                node.build(np.array([first[0].q, first[1].q]))
                if cfg.realtime:
                    node.rt_report = enter_realtime(cfg.rt_priority, log)
                code = _run_lockstep(node, stop) if cfg.lockstep else _run_realtime(node, stop)
            elif node.phase == START_PHASE_FAILED:
                code = EXIT_START_FAULT
        finally:
            if node.controller is not None and node.phase != DONE:
                node.write_record()
            presence.undeclare()
            node.undeclare()
    log.info("controller stopped at k=%d after %d ticks", node.k, node.ticks)
    return code
