"""The evaluation harness of ``handover up``: a Zenoh tool that listens to a running rig,
says when the run has ended, and builds its summary.

:class:`Harness` subscribes to ground truth (kept by control period ``k = round(t / T)``),
controller state and timing, and the plant's status. :func:`wait_end` blocks until the
controller's phase ``done`` (and the ground truth of that period), a fall
(``|theta| > THETA_FALLEN_RAD``, as in :func:`handover.sim.run`, or the base leaving its
:class:`BaseEnvelope`: a base dropped by both hands falls with its pendulum upright), the scenario's time
budget or the wall-clock budget, and tells ``on_phase`` of every phase change with the worst
internal force so far (:class:`InternalForceWatch`). :func:`build_summary` joins the controller's record
(:class:`~shared.records.ControllerRecord`; ControllerState carries neither ``u`` nor the joint
accelerations the summary needs) with the ground truth of each tick's period into a
:class:`~handover.metrics.RunRecord` and calls :func:`~handover.summary.run_summary`, the builder
of ``handover simulate``'s summary (so it has every field of it), plus
the timing figures of the controller's loop: ``deadline_misses`` (:func:`shared.rt.deadline_misses`),
``lateness_us`` and ``compute_us`` ({p50, p99, p999, max}, period 0 left out: it is
released while the plant waits for it), ``tip_age_ms`` ({p50, p99}), the plant's
``plant_step_lateness_us`` and ``plant_step_work_us`` ({p50, p99, max} over its 1 ms
steps) and the plant's view of the loop, on its clock alone (``joint_to_torque_rtt_us``,
``torque_pairs_late`` of ``torque_pairs_timed``: switched in after their period,
``controller_residence_us``, the one-way legs ``uplink_us``/``downlink_us``, the joint
state's age at the controller's wake-up ``joint_age_ms`` (uplink + the controller's lateness) and
``clock_offset_ms`` (controller minus plant) within ``clock_offset_bound_us``, NTP-style,
:mod:`shared.clocksync`). In lockstep there are no deadlines: lateness is recorded as 0 and
``deadline_misses`` is 0; ``compute_us`` there excludes the wait for the grip reply.

Only wire messages and the typed record files of :mod:`shared.records` (the plant's is
:class:`~shared.records.PlantEvalRecord`) are read here: nothing of ``services/`` is imported.
"""

from __future__ import annotations

import functools
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from handover.metrics import THETA_FALLEN_RAD, RunRecord, two_hand_internal_force_N
from handover.summary import DONE_PHASE, authority_summary, relay_summary, run_summary, tip_tracking, with_torque_jumps
from shared import keys
from shared.messages import (
    ABORTED_PHASE,
    Authority,
    ControllerState,
    ControllerTiming,
    GroundTruth,
    PlantFault,
    TipEstimate,
)
from shared.processes import PRIMARY_CONTROLLER
from shared.records import AuthorityEvent, ControllerRecord, PlantEvalRecord
from shared.rig import DEFAULT_PARAMS, RigParams
from shared.rt import deadline_misses, percentiles
from shared.scenario import Scenario
from shared.service_io import Inbox, RejectCounter

log = logging.getLogger("handover.live.harness")

WALL_BUDGET_FACTOR = 20.0
"""A lockstep run is abandoned after this many times the scenario's sim-time budget of wall time."""
GT_LOOKBACK_PERIODS = 50
"""Real time: how many periods back :meth:`Harness.gt_for` looks for a received ground truth."""
SIM_LEAD_MAX_S = 2.0
"""How far :meth:`Harness.sim_time_now` may run ahead of the newest ground truth read: past the
harness's longest backlog seen (1.4 s beside two busy loops), and the most a fault lands early when the
plant's own clock stopped (``pause:plant``)."""


BASE_DROP_LIMIT_M = 0.15
"""How far the base may sink below its nominal height (m) before the run counts as fallen. A held
base keeps its height within 0.1 mm (measured in-process, seed 0, both scenarios); a base no hand
holds falls 0.15 m in 0.17 s (g t^2 / 2), so a drop ends the run at once."""
BASE_HORIZONTAL_LIMIT_M = 0.25
"""How far the base's centre may be from the scenario's reference horizontally (m) before the run
counts as fallen. Measured in-process (seed 0, the whole run): a held base stays within
0.031 m (stopped) and 0.032 m (moving) of it; 0.25 m, about eight times that (room for the real-time
loop's extra delay, not measured here), is a base the hands no longer carry along the path, yet
well inside the arms' reach (mounts 0.8 m either side of the nominal centre)."""


@dataclass(frozen=True)
class BaseEnvelope:
    """Where a carried base may be: at most :data:`BASE_DROP_LIMIT_M` below the nominal height and at
    most :data:`BASE_HORIZONTAL_LIMIT_M` horizontally from the scenario's reference
    ``p_W_ref(t) = p_W_nominal + p_W_start + v_W t`` (world, m; ``t`` the run's sim time). Leaving it is a
    fall whatever the pendulum's tilt: a base let go by both hands falls with its pendulum upright
    (a forged release once dropped it 6.7 km by t = 39 s while the tilt check saw nothing)."""

    scenario: Scenario
    p_W_nominal: tuple[float, float, float]
    drop_limit_m: float = BASE_DROP_LIMIT_M
    horizontal_limit_m: float = BASE_HORIZONTAL_LIMIT_M

    @classmethod
    def for_scenario(cls, scenario: Scenario, params: RigParams = DEFAULT_PARAMS) -> BaseEnvelope:
        """The envelope about the rig's nominal base centre ``(0, 0, base_height_m)``."""
        return cls(scenario, (0.0, 0.0, params.base_height_m))

    def breach(self, t_s: float, p_W_base: np.ndarray) -> str:
        """Why the base at ``p_W_base`` (3,) (m, world) at sim time ``t_s`` is outside ("" when inside)."""
        z = float(p_W_base[2])
        if z < self.p_W_nominal[2] - self.drop_limit_m:
            return (
                f"base left its envelope at t={t_s:.3f} s (z={z:.3f} m, more than {self.drop_limit_m:g} m "
                f"below its nominal {self.p_W_nominal[2]:g} m)"
            )
        p_ref, _ = self.scenario.reference(t_s, np.asarray(self.p_W_nominal))
        d = float(np.hypot(p_W_base[0] - p_ref[0], p_W_base[1] - p_ref[1]))
        if d > self.horizontal_limit_m:
            return (
                f"base left its envelope at t={t_s:.3f} s (z={z:.3f} m, {d:.3f} m from its reference "
                f"horizontally, limit {self.horizontal_limit_m:g} m)"
            )
        return ""


@dataclass(frozen=True)
class StateEvent:
    """A ControllerState received from ``controller`` (an item of :attr:`Harness.events`)."""

    controller: str
    state: ControllerState


class SimClock:
    """The plant's sim time now, read from its ground truth as it arrives at this process.

    On a loaded host this process's callbacks fall behind the plant: the ground truth waits in its
    socket (once 1.4 s beside two busy loops, so a pause asked at 6 s landed at 7.45 s), and the newest
    one read is that old. In real time the plant paces sim time by the wall clock, so each ground truth
    of the plant's epoch past t = 0 bounds ``t_sim - t_arrival`` from below, and the least delayed one
    gives the best reading: :meth:`now` is ``now_s`` plus the largest such lead. It is never behind the
    newest ground truth read, nor more than :data:`SIM_LEAD_MAX_S` ahead of it (a plant stopped by a
    fault stops its clock, which arrivals cannot show). A new epoch (a restarted plant) starts afresh;
    lockstep (``realtime`` False): the newest ground truth's time."""

    def __init__(self, realtime: bool = True) -> None:
        self.realtime = realtime
        self.newest_s = 0.0
        self._lead_s = -math.inf
        self._epoch: int | None = None

    def heard(self, t_sim_s: float, epoch: int, now_s: float) -> None:
        """A ground truth of sim time ``t_sim_s`` from plant run ``epoch``, arrived at ``now_s`` (s, this
        process's monotonic clock)."""
        if epoch != self._epoch:
            self._epoch, self._lead_s = epoch, -math.inf
        if t_sim_s > 0.0:  # at t = 0 the plant waits for the controllers' first torques
            self._lead_s = max(self._lead_s, t_sim_s - now_s)
        self.newest_s = t_sim_s

    def now(self, now_s: float) -> float:
        """The plant's sim time at ``now_s`` (see the class docstring)."""
        newest = self.newest_s
        if not self.realtime or self._lead_s == -math.inf:
            return newest
        return min(max(newest, now_s + self._lead_s), newest + SIM_LEAD_MAX_S)


class Harness:
    """Subscribers of the harness: ground truth by period, each controller's state and timing batches,
    the plant's fault and authority messages.

    ``events`` receives every ControllerState (a :class:`StateEvent`, naming its controller),
    ``("fallen", t_sim_s)`` once the tilt exceeds
    :data:`~handover.metrics.THETA_FALLEN_RAD`, ``("left_envelope", reason)`` once the base leaves
    ``envelope`` (:meth:`BaseEnvelope.breach`) and ``("plant_fault", reason)`` when the plant's
    watchdog engages. ``authority_changes`` keeps each new :class:`~shared.messages.Authority` (who
    leads: :meth:`leader`). Declare it before the services start; :meth:`undeclare` when done.
    """

    def __init__(
        self,
        session: zenoh.Session,
        rig: str,
        period_s: float,
        envelope: BaseEnvelope,
        controllers: tuple[str, ...] = (keys.PRIMARY_CONTROLLER,),
        realtime: bool = True,
        track_tips: bool = False,
    ) -> None:
        self.period_s = period_s
        self.sim_clock = SimClock(realtime)
        """The plant's sim time now (:meth:`sim_time_now`), from the ground truth as it arrives."""
        self.envelope = envelope
        self.controllers = controllers
        """The controller processes of the run (``controller``, and ``standby`` with ``--standby``)."""
        self.left_envelope = ""
        """The first :meth:`BaseEnvelope.breach` seen in the ground truth ("" while inside)."""
        self.rejects = RejectCounter(log)
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.gt: dict[int, GroundTruth] = {}
        self.gt_newest_k = -1
        """The newest period whose ground truth arrived (-1: none yet)."""
        self.max_theta = 0.0
        self.t_sim_s = 0.0
        """Sim time of the newest ground truth."""
        self.timing_batches: dict[str, int] = dict.fromkeys(controllers, 0)
        """ControllerTiming batches received, per controller."""
        self.plant_faults: list[str] = []
        self.controller_faults: list[str] = []
        self.authority_changes: list[Authority] = []
        """Every :class:`~shared.messages.Authority` that announced a new event (its ``events`` counter
        moved), in order of arrival; the heartbeats in between are not kept."""
        self._lock = threading.Lock()
        self.gt_inbox = Inbox(GroundTruth, self.rejects, on_message=self._on_gt)
        self.state_inboxes = {
            c: Inbox(ControllerState, self.rejects, on_message=functools.partial(self._on_state, c))
            for c in controllers
        }
        self.timing_inboxes = {
            c: Inbox(ControllerTiming, self.rejects, on_message=functools.partial(self._on_timing, c))
            for c in controllers
        }
        self.plant_inbox = Inbox(PlantFault, self.rejects, on_message=self._on_plant)
        self.authority_inbox = Inbox(Authority, self.rejects, on_message=self._on_authority)
        self.tips: list[TipEstimate] = []
        """With ``track_tips`` (the relay's summary, its tracker along the path), every tip estimate the vision
        service published, in order of arrival; no subscriber otherwise."""
        self.tip_inbox = Inbox(TipEstimate, self.rejects, on_message=self.tips.append)
        self.subs = [
            self.gt_inbox.subscribe(session, keys.key("ground_truth", rig)),
            *(
                i.subscribe(session, keys.key("controller_state", rig, controller=c))
                for c, i in self.state_inboxes.items()
            ),
            *(
                i.subscribe(session, keys.key("controller_timing", rig, controller=c))
                for c, i in self.timing_inboxes.items()
            ),
            self.plant_inbox.subscribe(session, keys.key("plant_fault", rig)),
            self.authority_inbox.subscribe(session, keys.key("authority", rig)),
        ]
        if track_tips:
            self.subs.append(self.tip_inbox.subscribe(session, keys.key("tip_estimate", rig)))

    @property
    def state_inbox(self) -> Inbox[ControllerState]:
        """The ControllerState inbox of the primary controller."""
        return self.state_inboxes[self.controllers[0]]

    def _on_state(self, controller: str, msg: ControllerState) -> None:
        self.events.put(StateEvent(controller, msg))

    def _on_authority(self, msg: Authority) -> None:
        with self._lock:
            if not self.authority_changes or msg.events != self.authority_changes[-1].events:
                self.authority_changes.append(msg)

    def leader(self) -> str:
        """The controller that leads now: the newest Authority's ``active`` (the primary controller
        before any arrived, and always in a run without a standby)."""
        with self._lock:
            if len(self.controllers) < 2 or not self.authority_changes:
                return self.controllers[0]
            return self.authority_changes[-1].active

    def sim_time_now(self) -> float:
        """The plant's sim time now, as faults and partitions are timed (:class:`SimClock`)."""
        return self.sim_clock.now(time.monotonic())

    def _on_gt(self, msg: GroundTruth) -> None:
        k = round(msg.t_sim_s / self.period_s)
        self.sim_clock.heard(msg.t_sim_s, msg.epoch, time.monotonic())
        self.t_sim_s = msg.t_sim_s
        with self._lock:
            self.gt[k] = msg
            self.gt_newest_k = max(self.gt_newest_k, k)
        theta = float(np.abs(msg.theta).max())
        if theta > self.max_theta:
            self.max_theta = theta
            if theta > THETA_FALLEN_RAD:
                self.events.put(("fallen", msg.t_sim_s))
        if not self.left_envelope:
            self.left_envelope = self.envelope.breach(msg.t_sim_s, msg.p_W_base)
            if self.left_envelope:
                self.events.put(("left_envelope", self.left_envelope))

    def _on_timing(self, controller: str, msg: ControllerTiming) -> None:
        self.timing_batches[controller] += 1

    def _on_plant(self, msg: PlantFault) -> None:
        if msg.watchdog_engaged:
            self.plant_faults.append(msg.reason)
            self.events.put(("plant_fault", msg.reason))

    def has_gt(self, k: int) -> bool:
        with self._lock:
            return k in self.gt

    def gt_reached(self, k: int) -> bool:
        """Whether ground truth of period ``k`` or of a later one arrived: the plant has passed ``k``
        (its row drops samples under load, so the one of ``k`` itself may never come)."""
        with self._lock:
            return self.gt_newest_k >= k

    def gt_for(self, k: int) -> GroundTruth | None:
        """Ground truth of period ``k`` (real time: the nearest earlier period that was received)."""
        with self._lock:
            for j in range(k, max(-1, k - GT_LOOKBACK_PERIODS), -1):
                if j in self.gt:
                    return self.gt[j]
        return None

    def tip_errors_m(self) -> np.ndarray:
        """Per tip estimate heard of a frame captured while the plant stepped, the horizontal distance (m)
        of its tip from the true tip of its capture's period (the ground truth of ``t_k``, the nearest
        earlier one received; its time within half a period of the capture: at the base's 3 cm/s,
        0.05 mm); nan where the tip was not found. Frames of the scene of ``t_0``, rendered while the
        plant waits, and frames with no ground truth near are left out."""
        out = []
        for tip in list(self.tips):
            gt = self.gt_for(round(tip.t_capture_s / self.period_s)) if tip.t_capture_s > 0.0 else None
            if gt is not None:
                out.append(float(np.linalg.norm(np.asarray(tip.p_W_tip_xy) - gt.p_W_tip[:2])) if tip.found else np.nan)
        return np.array(out)

    def published_fault(self, service: str) -> str:
        """The fault ``service`` published before it exited ("" if none): a controller's
        ControllerState carries it (e.g. a start-up fault); the other services only log theirs."""
        inbox = self.state_inboxes.get(service)
        state = inbox.latest()[0] if inbox is not None else None
        return state.fault if state is not None else ""

    def undeclare(self) -> None:
        """Undeclare the subscribers (again: a no-op); what they received stays."""
        for s in self.subs:
            s.undeclare()
        self.subs = []


class InternalForceWatch:
    """The worst internal force so far of a live run, for progress lines (the summary's figure comes
    from :func:`build_summary`), over the periods whose ControllerState was published (every
    :data:`~shared.keys.STATE_EVERY_TICKS` ticks and at each phase change), so never above the summary's.

    :meth:`add` keeps each ControllerState's period and ``rho`` (called by :func:`wait_end` on the
    thread that drains ``Harness.events``, not on a Zenoh thread); :meth:`worst_N` joins the
    periods not yet evaluated with their ground truth (:meth:`Harness.gt_for`) and takes
    :func:`~handover.metrics.two_hand_internal_force_N` over them, vectorised. The ground truth
    does not say which hands hold: a hand holds here when it exerts a force on the base (an open
    hand's weld force is exactly zero, so this agrees with the plant's grip status).
    """

    def __init__(self, harness: Harness) -> None:
        self._harness = harness
        self._pending: list[tuple[int, np.ndarray]] = []
        self.worst: float | None = None
        """Worst ``|f_int|`` (N) so far; None before the two-hand phase."""

    def add(self, state: ControllerState) -> None:
        self._pending.append((state.k, state.rho))

    def worst_N(self) -> float | None:
        """Worst ``|f_int|`` (N) over the periods added so far whose ground truth has arrived (None
        before the two-hand phase). A period without it stays for the next call until it is
        :data:`GT_LOOKBACK_PERIODS` behind the newest; then the nearest earlier one stands in."""
        newest = self._pending[-1][0] if self._pending else 0
        rows, keep = [], []
        for k, rho in self._pending:
            if not self._harness.has_gt(k) and newest - k < GT_LOOKBACK_PERIODS:
                keep.append((k, rho))
            elif (gt := self._harness.gt_for(k)) is not None:
                rows.append((gt.f_W_hand, rho))
        self._pending = keep
        if rows:
            f = np.array([r[0] for r in rows])
            holding = np.linalg.norm(f, axis=2) > 0.0
            f_int = two_hand_internal_force_N(f, np.array([r[1] for r in rows]), holding)
            if f_int.size:
                self.worst = max(float(f_int.max()), self.worst or 0.0)
        return self.worst


def wait_end(
    harness: Harness,
    check: Callable[[], None],
    stop: threading.Event,
    max_sim_s: float,
    lockstep: bool,
    on_phase: Callable[[ControllerState, float | None], None] | None = None,
) -> tuple[bool, str]:
    """Block until done / fallen (tilt or base envelope) / the controller aborted / timeout; returns
    (fallen, reason).

    ``check`` is called whenever no event came for 0.2 s and raises if the run cannot go on (a
    dead service); ``stop`` set raises KeyboardInterrupt. The wall-clock budget is
    ``max(60, WALL_BUDGET_FACTOR * max_sim_s)`` s in lockstep, ``1.5 max_sim_s + 30`` s in real time.
    Only the controller that leads (:meth:`Harness.leader`, when its state arrives) ends the run by
    its phase ``done`` or ``aborted`` and gives the progress lines: ``on_phase(state, worst_f_int_N)``
    is called with its first ControllerState and with each one whose phase differs from the previous
    one's (:class:`InternalForceWatch` gives the force). Another controller's fault is kept, not an end.
    """
    watch = InternalForceWatch(harness) if on_phase is not None else None
    ends = _StateEnds(harness, max_sim_s, watch, on_phase)
    wall_limit = time.monotonic() + (max(60.0, WALL_BUDGET_FACTOR * max_sim_s) if lockstep else max_sim_s * 1.5 + 30.0)
    while True:
        if stop.is_set():
            raise KeyboardInterrupt
        if ends.done_k is not None and harness.gt_reached(ends.done_k):
            return False, "done"
        if time.monotonic() > wall_limit:
            return False, "wall-clock budget exceeded"
        try:
            ev = harness.events.get(timeout=0.2)
        except queue.Empty:
            check()
            continue
        if isinstance(ev, StateEvent):
            reason = ends.take(ev)
            if reason:
                return False, reason
        elif ev[0] == "fallen":
            return True, f"pendulum fell at t={ev[1]:.3f} s"
        elif ev[0] == "left_envelope":
            return True, ev[1]
        elif ev[0] == "plant_fault":
            log.warning("plant watchdog engaged: %s", ev[1])


class _StateEnds:
    """What the controllers' states say of the run's end (:func:`wait_end`): ``done_k``, the period at
    which the leader reached ``done`` (None before), and :meth:`take`'s reason to end now."""

    def __init__(
        self,
        harness: Harness,
        max_sim_s: float,
        watch: InternalForceWatch | None,
        on_phase: Callable[[ControllerState, float | None], None] | None,
    ) -> None:
        self.harness, self.max_sim_s, self.watch, self.on_phase = harness, max_sim_s, watch, on_phase
        self.phase: str | None = None
        self.done_k: int | None = None

    def take(self, ev: StateEvent) -> str:
        """Account one state; the reason the run ends with it ("" when it goes on)."""
        st, primary = ev.state, ev.controller == keys.PRIMARY_CONTROLLER
        if st.fault:
            self.harness.controller_faults.append(st.fault if primary else f"{ev.controller}: {st.fault}")
        if ev.controller == self.harness.leader():
            if self.watch is not None and self.on_phase is not None:
                self.watch.add(st)
                if st.phase != self.phase:
                    self.phase = st.phase
                    self.on_phase(st, self.watch.worst_N())
            if st.phase == ABORTED_PHASE:
                return f"{PRIMARY_CONTROLLER if primary else ev.controller} aborted the run: {st.fault}"
            if st.phase == DONE_PHASE and self.done_k is None:
                self.done_k = st.k
        return "scenario time budget exceeded" if st.t_sim_s > self.max_sim_s else ""


def _stats(values: np.ndarray, names: tuple[str, ...]) -> dict[str, float | None]:
    p = percentiles(values)
    d = {"p50": p.p50, "p99": p.p99, "p999": p.p999, "max": p.max}
    return {n: (None if not np.isfinite(d[n]) else round(float(d[n]), 3)) for n in names}


def loop_summary(f: PlantEvalRecord, ticks: np.ndarray, lateness_us: np.ndarray) -> dict:
    """The plant's view of the loop (its evaluation record ``f``, all on its clock; period 0 left
    out): pairs late for their period, the controller's residence, the one-way legs and the clock
    offset; and ``joint_age_ms``, the readings' age at the controller's wake-up, estimated per tick
    as the plant's uplink of that period plus the controller's lateness (release = arrival, its
    clock). ``ticks``/``lateness_us``: the controller's timing record (its computed periods)."""
    applied = f.applied_at[1:]
    timed = applied >= 0
    uplink = f.uplink_us
    inside = (ticks > 0) & (ticks < uplink.size)
    age_ms = (uplink[ticks[inside]] + lateness_us[inside]) * 1e-3
    offset = float(f.clock_offset_ms)
    return {
        "torque_pairs_late": int((applied[timed] > np.nonzero(timed)[0] + 1).sum()),
        "torque_pairs_timed": int(timed.sum()),
        # readings out, but their own pair never switched in (a newer one came first), up to the last timed one
        "torque_pairs_overtaken": int((~timed[: np.nonzero(timed)[0][-1] + 1]).sum()) if timed.any() else 0,
        "controller_residence_us": _stats(_finite(f.residence_us), ("p50", "p99", "max")),
        "uplink_us": _stats(_finite(uplink), ("p50", "p99", "max")),
        "downlink_us": _stats(_finite(f.downlink_us), ("p50", "p99", "max")),
        "joint_age_ms": _stats(_finite(age_ms), ("p50", "p99", "max")),
        "clock_offset_ms": round(offset, 6) if np.isfinite(offset) else None,
        "clock_offset_bound_us": round(float(f.clock_offset_bound_us), 3) if np.isfinite(offset) else None,
    }


def _finite(a: np.ndarray) -> np.ndarray:
    return a[np.isfinite(a)]


def join_ground_truth(rec: ControllerRecord, ev: PlantEvalRecord | None, harness: Harness) -> tuple[RunRecord, int]:
    """The controller's ticks joined with the ground truth of their periods (and the plant's joint
    accelerations and MuJoCo state, when its evaluation record ``ev`` is there and kept them) into a
    RunRecord; returns it and the number of ticks left out for want of ground truth."""
    run = RunRecord(max(rec.n, 1), rec.run.arms)
    missing_gt = 0
    for i in range(rec.n):
        k = int(rec.k[i])
        gt = harness.gt_for(k)
        if gt is None:
            missing_gt += 1
            continue
        qa = qpos = None
        if ev is not None and k < ev.qacc_meas.shape[0]:
            qa = ev.qacc_meas[k]
            qpos = ev.qpos[k] if ev.qpos.shape[1] else None
        run.append(float(rec.t_s[i]), rec.row(i), gt.theta, gt.p_W_base, gt.f_W_hand, rec.holding[i], qa, qpos)
    return run, missing_gt


def run_timing(rec: ControllerRecord, ev: PlantEvalRecord | None) -> dict:
    """The controller loop's timing (its record, period 0 left out; ``deadline_misses`` over every
    tick, :func:`shared.rt.deadline_misses`, as the timing report counts them) and the plant's (its
    evaluation record; empty figures without one): see the module docstring for the fields."""
    tm = rec.timing
    misses = deadline_misses(tm.lateness_us, tm.compute_us, tm.overrun, rec.run.period_s, rec.run.lockstep)
    running = tm.running
    tip_age = tm.tip_age_ms[running]
    no_steps = np.zeros(0)
    return {
        "mode": rec.mode,
        "controller_ticks": int(tm.tick.size),
        "deadline_misses": int(misses.sum()),
        "skipped_periods": rec.skipped,
        "lateness_us": _stats(tm.lateness_us[running], ("p50", "p99", "p999", "max")),
        "compute_us": _stats(tm.compute_us[running], ("p50", "p99", "p999", "max")),
        "tip_age_ms": _stats(tip_age[tip_age >= 0.0], ("p50", "p99")),
        "joint_to_torque_rtt_us": _stats(
            _finite(ev.rtt_us) if ev is not None else no_steps, ("p50", "p99", "p999", "max")
        ),
        **(loop_summary(ev, tm.tick, tm.lateness_us) if ev is not None else {}),
        "plant_step_lateness_us": _stats(ev.step_lateness_us if ev is not None else no_steps, ("p50", "p99", "max")),
        "plant_step_work_us": _stats(ev.step_work_us if ev is not None else no_steps, ("p50", "p99", "max")),
        "scheduling": rec.scheduling,
    }


def build_summary(
    record_path: Path, eval_path: Path | None, harness: Harness, fallen: bool, controller: str = keys.PRIMARY_CONTROLLER
) -> tuple[dict, dict]:
    """Join the record of ``controller`` (the one that led at the end) with the ground truth into the
    simulate summary (:func:`handover.summary.run_summary`) plus the timing (:func:`run_timing`);
    returns (summary, the RunRecord's arrays). See the module doc for the fields."""
    rec = ControllerRecord.load(record_path)
    ev = PlantEvalRecord.load(eval_path) if eval_path is not None and eval_path.exists() else None
    run, missing_gt = join_ground_truth(rec, ev, harness)
    arrays = run.arrays()
    last_phase = str(rec.phase[-1]) if rec.n else ""
    n_arms = rec.run.arms
    grip_end = tuple(bool(g) for g in rec.holding[-1]) if rec.n else (True,) + (False,) * (n_arms - 1)
    if rec.run.scenario == "relay":
        a = arrays
        summary = relay_summary(
            rec.run,
            a["t_s"],
            a["rho"],
            a["f_meas_N"],
            a["theta_rad"],
            a["p_base_m"],
            grip_end,
            rec.facts,
            fallen,
            last_phase,
        )
        summary["tip_tracking"] = tip_tracking(harness.tip_errors_m())
    else:
        summary = run_summary(arrays, rec.run, rec.facts, fallen, last_phase, grip_end)
    summary.update(run_timing(rec, ev))
    summary.update(
        {
            "fault": rec.facts.fault,
            "missing_ground_truth": missing_gt,
            "joint_acc_from_plant": ev is not None,
            "timing_batches_received": harness.timing_batches.get(controller, 0),
        }
    )
    return summary, arrays


def authority_events_of(ev: PlantEvalRecord | None, harness: Harness) -> list[AuthorityEvent]:
    """The plant's authority events: its evaluation record's ``authority_events``, else the events the
    harness heard announced (:attr:`Harness.authority_changes`; their time is their period's, their
    ``kind``, ``k_missing`` and ``k_takeover`` unknown)."""
    if ev is not None:
        return list(ev.authority_events)
    return [
        AuthorityEvent(
            t_sim_s=round(a.k * harness.period_s, 6),
            k=a.k,
            event=a.event,
            active=a.active,
            active_epoch=a.active_epoch,
            standby=a.standby,
            standby_epoch=a.standby_epoch,
            reason=a.reason,
            swap_to=a.swap_to if a.event == "swap" else None,
            swap_k0=a.swap_k0 if a.event == "swap" else None,
        )
        for a in harness.authority_changes
    ]


def standby_summary(
    eval_path: Path | None, harness: Harness, arrays: dict | None, plant_status: dict, controller: str
) -> dict:
    """The summary's fields of a run with the standby (``--standby``): :func:`handover.summary.authority_summary`
    of the plant's authority events (:func:`authority_events_of`) through the run's ``arrays``,
    ``plant_refusals`` (the plant status's refusal counters, by reason; None when it gave none) and
    ``summary_from`` (``controller``, whose record the per-tick figures are from). With the plant's
    applied shares in its record, ``arrays`` gains ``sigma`` (n, 2): the shares of controller and
    standby applied at each tick's period; with its applied torques, the torque steps through each swap
    and failover and outside them (:func:`handover.summary.with_torque_jumps`)."""
    ev = PlantEvalRecord.load(eval_path) if eval_path is not None and eval_path.exists() else None
    shares = getattr(ev, "shares", None)
    if arrays is not None and shares is not None and len(shares):
        k = np.clip(np.rint(arrays["t_s"] / harness.period_s).astype(int), 0, len(shares) - 1)
        arrays["sigma"] = np.asarray(shares, dtype=np.float64)[k]
    facts = authority_summary(authority_events_of(ev, harness), arrays, harness.period_s)
    return {
        **with_torque_jumps(facts, getattr(ev, "tau_applied", None), harness.period_s),
        "plant_refusals": plant_status.get("refusals", plant_status.get("refused")),
        "summary_from": controller,
    }
