"""The plant service: :class:`~services.plant.plant.Plant` behind the rig's Zenoh keys.

Hardware-shaped (see :mod:`shared.keys` for every key and rate): it publishes both
arms' encoder readings (:class:`~shared.messages.JointState`), the grippers' state
(:class:`~shared.messages.GripStatus`, request id echoed), the scene for the camera
(:class:`~shared.messages.SceneState`), its health (:class:`~shared.messages.PlantFault` on ``plant/fault``)
and, on the evaluation-only key, :class:`~shared.messages.GroundTruth`. It listens
for :class:`~shared.messages.TorqueCommand` of each controller process (zero-order hold of the
newest blend of both arms, :class:`~services.plant.command_gate.TorquePair`) and
:class:`~shared.messages.GripCommand`.

**Whom it obeys**: a torque command is first put to the period window
(:class:`~services.plant.command_gate.CommandGate`, on arrival, against the plant's own period
index ``k``: only a period in ``[k - lag, k]``, ``lag`` the watchdog limit in periods, 34;
``rejected_window``), then, in the loop, to the :class:`~services.plant.arbiter.Arbiter`: each
controller name (``controller``, and ``standby`` with ``run.standby``, each on its own keys) has a
slot bound to one process epoch (``controller``: the start-up pair's, event ``start``; ``standby``:
its first share-0 command), and every command's ``share`` must be the one the plant's own copy of
the authority gives for its period (:func:`shared.authority.share_of`). Refused, counted by reason
(``rejected_epoch``, ``rejected_share``, ``rejected_demoted``; all also in ``rejected``) and never
held: another epoch on a slot (a forger, a second process), a wrong share, a share > 0 from a
controller a failover demoted. A refused command does not count as an arrival for the watchdog.
The torques applied are the **blend** of one period: the sum of the commands of period ``k`` of
every controller whose share at ``k`` is > 0, once all of them are in for both arms, and only
when their shares sum to 1 (no split brain); with one controller, its pair as before. A grip
command is executed only from the active controller's epoch (judged when it is executed;
``rejected_grip_epoch``), so a forged release is not obeyed.

**Authority** (``plant/authority``, :class:`~shared.messages.Authority`, on every change and at
:data:`AUTHORITY_HEARTBEAT_S`, also with one controller): who leads, the standby, a swap under way.
At each end-of-period wake-up (real time) the plant decides, and publishes the result *before*
that wake-up's ``period_state``, so the controllers compute the next period under it: a
**failover** when the leader's (during a swap: either party's) command of the period ended is
missing while the other controller's is in (the other holds everything from the next period; the
lost one is demoted until its share-0 commands show it rejoins as standby); the end of a swap
(``swap_done``); a **planned swap** by the paper's Double Bracket Flow, asked by a
:class:`~shared.messages.SwapRequest` (``operator/swap_request``, queued by the Zenoh thread,
executed here) or by ``run.swap_at_s`` (the plant's sim time), begun two periods on only with a
bound standby in step and the pair's stability certificate (:func:`shared.authority.certify_pair`,
computed in a thread at start-up, so a request never waits for the solver), else refused with the
reason. The watchdog stays the last line (the ages of each arm's newest command with share > 0).
The status's ``authority`` and ``authority_events`` (and the evaluation record's ``shares`` and
``authority_events``) say who commanded when.

The physics runs in 1 ms steps (:data:`~shared.config.PHYSICS_STEP_S`) and every step's
encoder readings of both arms are one message on ``plant/joint_state`` (1 kHz of sim time,
tagged with its control period ``k``; the first sample of period ``k`` is at its start
``t_k``); the message of a period's first step goes, as the same encoded bytes, on
``plant/period_state`` too, the only joint-state key the controller reads. In real time the
plant wakes once per control period and ``joint_state`` carries the period's three readings
together, right after the ``period_state`` put of its end (the readings of ``t_k + 1 ms`` and
``t_k + 2 ms`` leave 2 and 1 ms after their sim time), and only while it has a subscriber (the
sequence numbers count every reading). Why, measured:
two per-arm puts cost the plant ~96 us per 1 ms step with a live remote subscriber (~50 us
each, ~0.6 us without a subscriber), and the controller spent most of its 62-74 % of a core
decoding 2,000 messages a second of which its loop used a third. The torques are held over a step
(zero-order hold) and change only as a *pair*: both arms' commands of one period ``k``
are switched in together once both have arrived, so the two hands never act on
commands from different controller ticks. Per period ``k`` (``T`` = 3 ms) the order of
operations is the one of :func:`handover.sim.run`:

1. the encoder readings of ``t_k`` are published (``joint_state`` and ``period_state``;
   in a camera period, the scene);
2. grip commands that arrived are executed and answered;
3. the ground truth of ``t_k`` is published (after the control path);
4. the physics advances ``T`` in three steps, publishing the readings of ``t_k + 1 ms``
   and ``t_k + 2 ms`` on the way (real time: with the readings of ``t_{k+1}``).

* real time (default): a :class:`~shared.rt.DeadlineClock` paces the control periods to the
  wall clock, one wake-up at the end of each (at ``t_{k+1}``): the plant steps the period's
  three 1 ms steps in one go, each under what a plant waking every 1 ms would have applied at
  that step's own deadline: the grips and the newest complete command pair received by
  ``t_k + 1 ms``, ``t_k + 2 ms`` and (the last step) the wake-up, by their receive times
  (:class:`~services.plant.command_gate.Arrivals`). So the pair of period ``k`` still takes effect
  from the first step after it arrives (~1.5 ms after the readings of ``t_k`` left, see
  ``joint_to_torque_rtt_us`` of ``handover up``): in real time the readings reach the
  torques with a transport and compute delay, as on hardware. Why one wake-up per period:
  on this VM every wake-up costs ~70-80 us and the code after it runs 2-4x slower (cold);
  measured (``handover up``, /proc, same session): the plant's main thread used 0.48-0.50 core
  waking every 1 ms step, 0.32 waking once per period. Then the period's readings
  are published, the scene when due (at the first period end after each 8 ms, the state of
  that end: 125 Hz on average) and the ground truth of ``t_{k+1}``. **The loop's deadline is
  the plant's**: the pair of period ``k`` is in time when it is switched in during period
  ``k`` (before the step that starts ``k + 1``), judged and timed on this clock alone
  (:class:`~services.plant.looptiming.LoopTiming`: round trip, the controller's residence from
  the receive and send times its commands carry, the clock offset NTP-style and the one-way
  legs; ``loop_timing`` in the status), so the figures mean the same with the controller on
  another host. A period whose deadline
  passed less than a step (1 ms) ago runs late, at once; a wake-up further behind (the VM's
  host stalls, up to ~40 ms) is not caught up: the physics steps one period per wake-up and
  sim time slips behind the wall clock by whole periods (``slipped_steps`` in the status, a
  multiple of 3; ``overruns`` counts late wake-ups, per period).
  Catching up (up to 50 steps in a burst) was tried and both runs measured failed: a
  burst runs tens of ms of physics under one held torque pair, open loop, while a slip
  only pauses the world.
  The clock starts when the
  first torque commands of both arms are in (until then the readings of ``t_0`` are
  re-published every :data:`WAIT_REPUBLISH_S`), so the pendulum does not fall while
  the controller starts. **Watchdog**: when an arm's newest torque command (at a step's
  deadline, as above) is older than ``watchdog_s`` (100 ms, ~33 missed periods; host stalls of up to ~50 ms
  occur on the 2-core VM, see docs/baselines), both arms hold their current joint
  positions (:class:`~services.plant.plant.Watchdog`, the pure rule and hold law: joint-space
  PD about the position at engagement plus the static torques of the plant's own
  model; this plant is also the drive electronics). The shell feeds it each arm's newest
  command age on its monotonic clock every step, applies its torques while engaged (computed once
  per period at its first held step, as the in-process loop does, and held over the period), and
  logs and publishes ``PlantFault`` (``watchdog_engaged``) on each transition; when fresh
  commands of both arms return, the hold ends.
  **Divergence**: when MuJoCo finds a step unstable it resets the world
  (:class:`~shared.errors.SimulationDiverged`); the plant publishes the fault on
  ``plant/fault`` and exits with :data:`EXIT_DIVERGED` instead of reporting a reset world.
* lockstep (``--lockstep``): period ``k`` advances only when ``TorqueCommand(k)`` of both
  arms has arrived; grip commands decided at period ``k`` arrive (and are answered)
  before those torques, so they are executed before the plant steps period ``k``.
  The pair of period ``k`` is applied over all three steps of period ``k``, as in the
  in-process loop. The scene is published every camera period (``k % cam_every == 0``,
  the 60 Hz camera of the wiring table over the 3 ms period, as in the in-process loop). The
  first period starts once the controller's and vision's subscribers are matched
  (and the harness's ground-truth subscriber with ``await_harness``), so nothing
  of period 0 is lost. No watchdog: without commands the physics does not advance.

**Status**: a status query is answered from a snapshot the loop takes every
:data:`STATUS_SNAPSHOT_S` and at every status-phase change and watchdog transition (its
``loop_timing`` percentiles every :data:`LOOP_SUMMARY_S` over the newest
:data:`LOOP_SUMMARY_PERIODS` periods), so a query never waits for the plant to compute and
never holds the plant's GIL for more than the reply's JSON.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from services.plant.arbiter import PRIMARY, Arbiter
from services.plant.command_gate import Arrivals, CommandGate, TorquePair, lag_periods
from services.plant.looptiming import LoopTiming
from services.plant.plant import Watchdog, WatchdogEvent, plant_from_run
from shared import keys, rig
from shared.arms import ARMS, Arm
from shared.authority import certify_pair, swap_schedule
from shared.config import DEFAULTS, PHYSICS_STEP_S, RunConfig
from shared.errors import ConfigError, MessageError, SimulationDiverged
from shared.messages import (
    Authority,
    GripCommand,
    GripStatus,
    GroundTruth,
    JointState,
    PlantFault,
    SceneState,
    SwapRequest,
    TorqueCommand,
)
from shared.processes import CONTROLLERS
from shared.rt import DeadlineClock, RealtimeReport, TimingLog, enter_realtime, freeze_gc
from shared.service_io import Inbox, Ports, Presence, RejectCounter, has_subscribers

log = logging.getLogger("handover.plant")


def _row_period_s(name: str) -> float:
    """The nominal period (s) of wiring row ``name``, one with a rate."""
    period_s = keys.row(name).period_s()
    if period_s is None:
        raise ConfigError(f"wiring row {name!r} has no rate, so no period")
    return period_s


SCENE_PERIOD_S = _row_period_s("scene_state")
"""Real-time scene publication period (s), 8 ms (wiring table)."""

GRIP_HEARTBEAT_S = _row_period_s("grip_status")
FAULT_HEARTBEAT_S = _row_period_s("plant_fault")
AUTHORITY_HEARTBEAT_S = _row_period_s("authority")
"""The Authority is re-published this often (0.1 s), and on every change."""

EXIT_DIVERGED = 3
"""Exit code of the plant when MuJoCo found the physics unstable (:class:`~shared.errors.SimulationDiverged`)."""

WAIT_REPUBLISH_S = 0.05
"""While waiting to start (real time), the readings of t_0 are re-published at this interval."""

STEP_NS = round(PHYSICS_STEP_S * 1e9)
"""The physics step (ns): the real-time loop's steps' deadlines are this far apart."""

SWAP_AT_WAIT_S = 1.0
"""``run.swap_at_s``: a swap that cannot begin yet (a standby not in step, none bound after a failover
until it rejoins, a swap under way) is asked again every period for this long (sim s), then asked once
more and refused with the reason; a refusal by the certificate is at once (measured: a swap at 6.0 s
refused because a stalled leader had failed over 0.4 s before)."""
DUE_SLACK_NS = 500_000
"""The failover rule judges a period's commands once its readings left a period less this long ago
(:meth:`_PlantNode.due_period`): wake-ups are on absolute deadlines, so after a wake-up a few us late
the next comes a few us short of a period, and judging only at a full period deferred every second
judgement by a period (a kill's takeover measured 3 periods); a period run more than 0.5 ms late (and
so short) is still judged a wake-up later."""
STATUS_SNAPSHOT_S = 0.1
"""The status a query receives is the loop's snapshot, refreshed at this interval (and at every status-phase
change, watchdog transition and fault): a query never waits for the plant to compute."""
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


class _PlantNode:
    """State shared by the loop and the status callback (the loop writes, the callback reads)."""

    def __init__(self, session: zenoh.Session, cfg: PlantServiceConfig) -> None:
        self.session = session
        self.cfg = cfg
        run = cfg.run
        self.plant, self.states = plant_from_run(run)  # as the in-process loop builds it
        self.watchdog = Watchdog(self.plant, run.watchdog_s)
        """Real time: the hold when torque commands stop (pure; this shell feeds it the commands' ages)."""
        self.fault = ""
        """Set when the physics diverged: reported as an engaged hold with this reason."""
        self.cam_every = run.camera_every_periods
        self.steps = run.steps_per_period
        """Physics steps per control period (3 at the defaults)."""
        self.n = 0
        """Physics steps taken; the current sample's period is ``k = n // steps``."""
        self.k = 0
        self.status_phase = "waiting"
        self.rt_report: RealtimeReport | None = None
        self.clock: DeadlineClock | None = None
        """Real time: the 1 ms step clock; its overruns and skipped deadlines are the status's figures."""
        self.grip_requests = 0
        self.last_request_id = [-1, -1]
        self.last_grip = [(True, ""), (True, "")]
        self.counts = {"joint_state": 0, "period_state": 0, "scene_state": 0, "ground_truth": 0}
        """Messages published, per key."""
        self.pairs_applied = 0
        """Torque command pairs (both arms, one period) switched in."""
        self.seq = {"js": 0, "grip": 0, "scene": 0, "gt": 0, "fault": 0, "authority": 0}
        self._t_grip_beat = 0.0
        self._t_fault_beat = 0.0
        self._t_next_scene = 0.0
        self._arm_dofs = np.array([rig.arm_dof_adr(self.plant.model, arm) for arm in ARMS])
        self.controllers = CONTROLLERS if run.standby else (PRIMARY,)
        """The controllers the plant listens to: ``controller``, and ``standby`` with ``run.standby``."""
        self.cmd_arrivals = {name: [Arrivals(), Arrivals()] for name in self.controllers}
        """Real time: each controller's and arm's torque commands in the window with their receive times, until
        the loop replays them to the arbiter."""
        self.grip_arrivals = Arrivals()
        """Real time: ``(controller, GripCommand)`` with their receive times."""
        self._init_authority()
        self._samples: list = []
        """Real time: the readings (t, k, q (2, 6), qd (2, 6)) of the period being stepped, published at its end."""
        self._hold_tau: tuple[np.ndarray, np.ndarray] | None = None
        """Real time: the watchdog's hold torques of the period being stepped (None: not computed)."""
        self._js_matched = False
        """Whether ``joint_state`` has a subscriber (its messages are encoded only then)."""
        self._declare_ports()
        self._allocate_eval_record(int(run.scenario_spec.max_duration_s * 1.5 / run.period_s) + 1)
        self._status_fixed = {
            "mode": run.clock,
            "run": run.as_dict(),
            "declared": self.ports.declared(),
            "rates_hz": self._rates_hz(),
            "command_window_lag": self.gate.lag,
            "controllers": list(self.controllers),
        }
        self._loop_summary = self.loop.summary(LOOP_SUMMARY_PERIODS)
        self._t_snapshot = self._t_loop_summary = 0.0
        self.refresh_status()

    def _declare_ports(self) -> None:
        """The inboxes, publishers and subscribers of the wiring table's plant rows."""
        self.rejects = RejectCounter(log)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        lockstep_q = self.q if self.cfg.run.lockstep else None
        run = self.cfg.run
        self.gate = CommandGate(lag_periods(run.watchdog_s, run.period_s))
        """Which torque commands are obeyed (window about ``self.k``, controller epoch), checked on arrival."""
        realtime = lockstep_q is None
        self.torque_inbox = {
            name: [
                Inbox(
                    TorqueCommand,
                    self.rejects,
                    lockstep_q,
                    check=self._check_torque,
                    on_message=self._on_torque(name, i) if realtime else None,
                )
                for i in range(2)
            ]
            for name in self.controllers
        }
        self.grip_inbox = {
            name: Inbox(GripCommand, self.rejects, lockstep_q, on_message=self._on_grip(name) if realtime else None)
            for name in self.controllers
        }
        self.swap_inbox = Inbox(SwapRequest, self.rejects, self.swap_requests)
        self.ports = ports = Ports(self.session, "plant", self.cfg.rig)
        # congestion control BLOCK on every control key: measured here, DROP publishers to a normal (not
        # low-latency) link stopped delivering for seconds under load (tip estimates 13 s old, lost ground truth)
        self.pub_js = ports.publisher("joint_state", block=True)
        self._js_listener = self.pub_js.declare_matching_listener(self._on_js_matching)
        self._js_matched = has_subscribers(self.pub_js)
        self.pub_period = ports.publisher("period_state", block=True)
        self.pub_grip = [ports.publisher("grip_status", arm, block=True) for arm in ARMS]
        self.pub_scene = ports.publisher("scene_state", express=False, block=True)
        self.pub_gt = ports.publisher("ground_truth", block=True)
        self.pub_fault = ports.publisher("plant_fault", block=True)
        self.pub_authority = ports.publisher("authority", block=True)
        for name in self.controllers:
            for inbox, arm in zip(self.torque_inbox[name], ARMS):
                ports.subscribe("torque_cmd", inbox, arm, controller=name)
            ports.subscribe("grip_cmd", self.grip_inbox[name], all_arms=True, controller=name)
        ports.subscribe("swap_request", self.swap_inbox)

    def _on_torque(self, name: str, i: int) -> Callable[[TorqueCommand], None]:
        """Real time, Zenoh thread: controller ``name``'s command of arm ``i`` (in the window) into its arrival
        log, with its receive time."""
        log_ = self.cmd_arrivals[name][i]
        return lambda cmd: log_.add(self.torque_inbox[name][i].latest()[1], cmd)

    def _on_grip(self, name: str) -> Callable[[GripCommand], None]:
        return lambda cmd: self.grip_arrivals.add(self.grip_inbox[name].latest()[1], (name, cmd))

    def _init_authority(self) -> None:
        """The failover rule's clock of published periods, then the arbiter (:meth:`_init_arbiter`)."""
        self._sent: deque[tuple[int, int]] = deque()
        """Real time: (period, the wake-up that published its readings, ns) not yet due (:meth:`due_period`)."""
        self._due_k = -1
        self._period_ns = round(self.cfg.run.period_s * 1e9)
        self._init_arbiter()

    def _init_arbiter(self) -> None:
        """The arbiter (whom the plant obeys), the swap requests' queue (drained by the loop) and, with a
        standby, the pair's certificate, computed at start-up so a swap request never waits for it. Not in a
        thread: importing scipy, control and cvxpy on a thread beside the main one aborted the interpreter
        once (``Fatal Python error: Aborted`` in a test process running two plant nodes)."""
        run = self.cfg.run
        self.arbiter = Arbiter(
            run.period_s, round(run.watchdog_s * 1e9), lag_periods(run.watchdog_s, run.period_s), self._certificate
        )
        self.swap_requests: queue.SimpleQueue = queue.SimpleQueue()
        """SwapRequest messages (Zenoh thread), executed at the loop's next end-of-period wake-up."""
        self._swap_at_pending = run.swap_at_s >= 0.0
        self._authority_published = -1
        """The arbiter's change count when the Authority was last published (-1: never)."""
        self._t_authority_beat = 0.0
        self.certificate: str | None = None
        """Why the blend of the two controllers' designs is not certified ("" when it is; None: not known)."""
        if run.standby:  # at start-up, before any loop: ~1.5 s (cvxpy's import, then the LMI), once
            self._compute_certificate()
            swap_schedule(0, run.swap_omega, run.period_s)  # the flow's shares, ~10 ms, not in the loop

    def _compute_certificate(self) -> None:
        run = self.cfg.run
        designs = [run.design_of(name) for name in CONTROLLERS]
        try:
            self.certificate = certify_pair(designs[0], designs[1], run.period_s)
        except Exception as exc:  # noqa: BLE001 - the solver's errors vary; a swap is refused with the reason
            self.certificate = f"certificate of {designs[0]} and {designs[1]} failed: {type(exc).__name__}: {exc}"
        log.info("certificate of the pair %s + %s: %s", *designs, self.certificate or "certified")

    def _certificate(self, active: str, to: str) -> str:
        """The arbiter's certificate question: the pair's (symmetric) answer, or why there is none yet."""
        if self.certificate is None:
            return f"the certificate of {active} and {to} is not computed yet"
        return self.certificate

    def _on_js_matching(self, status: zenoh.MatchingStatus) -> None:
        self._js_matched = status.matching

    def _check_torque(self, cmd: TorqueCommand) -> None:
        """Inbox check (Zenoh threads): the gate's rule at the plant's current period."""
        self.gate.check(cmd, self.k)

    def _allocate_eval_record(self, n_eval: int) -> None:
        """The evaluation arrays, by period k, for ``n_eval`` periods (1.5 x the scenario's budget)."""
        self.eval_qacc = np.zeros((n_eval, 2, rig.N_ARM_JOINTS))
        """True joint accelerations (rad/s^2) at the ground-truth instant of each period, by k."""
        self.loop = LoopTiming(n_eval, offset_window=round(1.0 / self.cfg.run.period_s))
        """Real time, by k, on this clock: JointState(k) published to TorqueCommand(k) of both arms
        received (the loop's round trip), the controller's residence, the clock offset from those
        round trips and the one-way legs, and whether each pair came in time for its period."""
        self.eval_shares = np.full((n_eval, len(CONTROLLERS)), np.nan)
        """The shares (per :data:`~shared.processes.CONTROLLERS`) of the pair of period k, by k, when it was
        applied (NaN: never)."""
        self.eval_tau = np.full((n_eval, 2, rig.N_ARM_JOINTS), np.nan)
        """The torques (N m) of the pair of period k, by k, when it was applied (NaN: never)."""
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
        self._hold_tau = None
        for j in range(steps):
            cut = wake_ns if j == steps - 1 else min(wake_ns, deadline_ns - (steps - 1 - j) * STEP_NS)
            for _, (name, cmd) in self.grip_arrivals.until(cut):
                self.execute_grip(name, cmd)
            self.physics_step(*self.realtime_torques(pair, cut))
            self._samples.append((self.states[0].t_s, self.k, self.plant.last_q, self.plant.last_qd))
        self.decide_authority(self.k - 1, wake_ns)  # the controllers learn of a change before the readings of t_{k+1}
        self._sent.append((self.k, wake_ns))  # this wake-up publishes the readings of period k (see due_period)
        self.publish_period()
        if self.plant.data.time >= self._t_next_scene - 1e-9:
            self.publish_scene()
            self._t_next_scene += SCENE_PERIOD_S
        # evaluation after the control path: the ground truth's forward pass must not delay the readings
        self.publish_ground_truth()

    def physics_step(self, tau_arm1: np.ndarray, tau_arm2: np.ndarray) -> None:
        """One physics step (:data:`~shared.config.PHYSICS_STEP_S`) under torques (6,), (6,) N m held
        over it, both modes' only one: the readings after it in ``states``, the step count ``n`` and
        the period ``k = n // steps`` advanced (at a period's last step ``k`` becomes the next one's)."""
        self.states = self.plant.step(tau_arm1, tau_arm2, PHYSICS_STEP_S)
        self.n += 1
        self.k = self.n // self.steps

    def publish_period(self) -> None:
        """Real time: the reading of ``t_k`` (the period's last step) on ``period_state`` first, then,
        when ``joint_state`` has a subscriber, the period's readings in order on it (the last one as
        the same bytes); the sequence numbers count every reading, published or not."""
        samples, seq0 = self._samples, self.seq["js"]
        t, k, q, qd = samples[-1]
        payload = JointState(seq=seq0 + len(samples) - 1, t_sim_s=t, k=k, q=q, qd=qd).encode()
        self.loop.sent(self.k, time.monotonic_ns())
        self.pub_period.put(payload)
        self.counts["period_state"] += 1
        if self._js_matched:
            for i, (t, k, q, qd) in enumerate(samples[:-1]):
                self.pub_js.put(JointState(seq=seq0 + i, t_sim_s=t, k=k, q=q, qd=qd).encode())
            self.pub_js.put(payload)
            self.counts["joint_state"] += len(samples)
        self.seq["js"] += len(samples)
        samples.clear()

    def publish_joint_states(self) -> None:
        """Waiting and lockstep: this step's readings of both arms, encoded once: on ``joint_state``,
        and at a period's first step the same bytes on ``period_state`` (the controller's key)."""
        payload = JointState(
            seq=self.seq["js"], t_sim_s=self.states[0].t_s, k=self.k, q=self.plant.last_q, qd=self.plant.last_qd
        ).encode()
        if self.n % self.steps == 0:
            self.loop.sent(self.k, time.monotonic_ns())
            self.pub_period.put(payload)
            self.counts["period_state"] += 1
        self.pub_js.put(payload)
        self.seq["js"] += 1
        self.counts["joint_state"] += 1

    def publish_scene(self) -> None:
        d = self.plant.data
        msg = SceneState(seq=self.seq["scene"], t_sim_s=float(d.time), qpos=d.qpos, qvel=d.qvel)
        self.pub_scene.put(msg.encode())
        self.seq["scene"] += 1
        self.counts["scene_state"] += 1

    def publish_grip_status(self, arm: Arm) -> None:
        closed = self.plant.grip_status()[arm]
        accepted, reason = self.last_grip[arm]
        msg = GripStatus(
            seq=self.seq["grip"],
            t_sim_s=float(self.plant.data.time),
            arm=arm,
            closed=closed,
            accepted=accepted,
            reason=reason,
            request_id=self.last_request_id[arm],
        )
        self.pub_grip[arm].put(msg.encode())
        self.seq["grip"] += 1

    def publish_ground_truth(self) -> None:
        gt = self.plant.ground_truth()
        msg = GroundTruth(
            seq=self.seq["gt"],
            t_sim_s=gt.t_s,
            p_W_base=gt.p_W_base,
            quat_W_base=gt.quat_W_base,
            theta=gt.theta_rad,
            theta_dot=gt.theta_dot_radps,
            p_W_tip=gt.p_W_tip,
            f_W_hand=gt.f_W_hand_on_base_N,
            tau_W_hand=gt.tau_W_hand_on_base_Nm,
        )
        self.pub_gt.put(msg.encode())
        if self.k < self.eval_qacc.shape[0]:
            self.eval_qacc[self.k] = self.plant.data.qacc[self._arm_dofs]  # after ground_truth's mj_forward
        self.seq["gt"] += 1
        self.counts["ground_truth"] += 1

    def publish_fault(self) -> None:
        """The :class:`~shared.messages.PlantFault` of :attr:`hold_state` on ``plant_fault`` (``plant/fault``)."""
        engaged, reason = self.hold_state
        msg = PlantFault(
            seq=self.seq["fault"],
            t_sim_s=float(self.plant.data.time),
            watchdog_engaged=engaged,
            lockstep=self.cfg.run.lockstep,
            reason=reason,
        )
        self.pub_fault.put(msg.encode())
        self.seq["fault"] += 1

    def heartbeats(self, now_s: float) -> None:
        """The grip and ``plant_fault`` heartbeats and the status snapshot, each when its interval passed."""
        if now_s - self._t_snapshot >= STATUS_SNAPSHOT_S:
            if now_s - self._t_loop_summary >= LOOP_SUMMARY_S:
                self._t_loop_summary = now_s
                self._loop_summary = self.loop.summary(LOOP_SUMMARY_PERIODS)
            self.refresh_status(now_s)
        if now_s - self._t_grip_beat >= GRIP_HEARTBEAT_S:
            self._t_grip_beat = now_s
            for arm in ARMS:
                self.publish_grip_status(arm)
        if now_s - self._t_fault_beat >= FAULT_HEARTBEAT_S:
            self._t_fault_beat = now_s
            self.publish_fault()
        if self.arbiter.started and now_s - self._t_authority_beat >= AUTHORITY_HEARTBEAT_S:
            self.publish_authority(now_s)

    # ----- authority ------------------------------------------------------------------------------

    def decide_authority(self, k: int, now_ns: int | None = None) -> None:
        """At the wake-up that ends period ``k`` (at ``now_ns``, real time): the arbiter's failover and
        swap-done decisions, then the swap requests that came (the operator's, answered with their id, and
        ``run.swap_at_s`` once its sim time is reached and the certificate known); the Authority published
        at once when anything changed. The failover rule judges the periods whose readings left at least a
        period before ``now_ns`` (:meth:`due_period`): a period run late and short is judged a wake-up later."""
        t_sim_s = float(self.plant.data.time)
        self.arbiter.end_of_period(k, t_sim_s, None if now_ns is None else self.due_period(now_ns))
        while not self.swap_requests.empty():
            req: SwapRequest = self.swap_requests.get_nowait()
            self._log_swap(req.request_id, self.arbiter.request_swap(k, t_sim_s, req.to, req.omega, req.request_id))
        run = self.cfg.run
        if self._swap_at_pending and t_sim_s >= run.swap_at_s - 1e-9 and self.certificate is not None:
            to = next(n for n in CONTROLLERS if n != self.arbiter.now.active)
            if not self.arbiter.swap_blocker(k, to) or t_sim_s >= run.swap_at_s + SWAP_AT_WAIT_S:
                self._swap_at_pending = False
                self._log_swap(-1, self.arbiter.request_swap(k, t_sim_s, to, run.swap_omega))
        if self.arbiter.changes != self._authority_published:
            a = self.arbiter.now
            log.info("authority at k=%d: %s (active %s, standby %s) %s", a.k, a.event, a.active, a.standby, a.reason)
            self.publish_authority(time.monotonic())
            self.refresh_status()

    def due_period(self, now_ns: int) -> int:
        """The newest period whose readings were published at least one period less :data:`DUE_SLACK_NS`
        before ``now_ns`` (-1: none;
        a period's publication is stamped with the wake-up that published it): its commands have had their
        whole period to come."""
        sent, due_ns = self._sent, self._period_ns - DUE_SLACK_NS
        while sent and sent[0][1] + due_ns <= now_ns:
            self._due_k = sent.popleft()[0]
        return self._due_k

    def _log_swap(self, request_id: int, refusal: str) -> None:
        if refusal:
            log.warning("swap (request %d) refused: %s", request_id, refusal)

    def publish_authority(self, now_s: float) -> None:
        """The arbiter's newest :class:`~shared.messages.Authority` on ``authority`` (``plant/authority``)."""
        msg = Authority(
            seq=self.seq["authority"], t_sim_s=float(self.plant.data.time), **self.arbiter.authority_fields()
        )
        self.pub_authority.put(msg.encode())
        self.seq["authority"] += 1
        self._authority_published = self.arbiter.changes
        self._t_authority_beat = now_s

    # ----- commands -------------------------------------------------------------------------------

    def execute_grip(self, name: str, cmd: GripCommand) -> None:
        """Execute one grip command of controller ``name`` and answer with the arm's GripStatus (request id
        echoed), if the arbiter obeys its sender (:meth:`Arbiter.grip_verdict`: the active's epoch only); a
        refused one is counted and logged (``rejected_grip_epoch``, ``rejected``), never executed nor
        answered: the forger gets no reply."""
        reason = self.arbiter.grip_verdict(name, cmd)
        if reason:
            self.rejects.reject(keys.key("grip_cmd", self.cfg.rig, cmd.arm, controller=name), MessageError(reason))
            return
        arm = cmd.arm
        result = self.plant.grip(arm, cmd.close)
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
        now) binds the arbiter and is the held pair; older arrivals are dropped."""
        now_ns = time.monotonic_ns()
        for arrivals in self.cmd_arrivals.values():
            for a in arrivals:
                a.until(now_ns)
        (c1, r1), (c2, r2) = (inbox.latest() for inbox in self.torque_inbox[PRIMARY])
        pair = self.start_pair((c1, r1), (c2, r2))
        for name in self.controllers[1:]:  # the standby's heartbeat of t_0 binds it from the start
            for inbox in self.torque_inbox[name]:
                cmd, r = inbox.latest()
                if cmd is not None:
                    self.admit_torque(name, cmd, r)
        return pair

    def start_pair(self, arm1: tuple, arm2: tuple) -> TorquePair:
        """The start-up pair ``(TorqueCommand, receive time ns)`` of both arms: event ``start`` (the controller
        bound to its epoch), both admitted, and the pair the plant holds until the first blend."""
        self.arbiter.start(arm1[0].epoch, self.k, float(self.plant.data.time))
        for cmd, r in (arm1, arm2):
            self.admit_torque(PRIMARY, cmd, r)
        return TorquePair(arm1[0], arm2[0])

    def admit_torque(self, name: str, cmd: TorqueCommand, r_ns: int) -> bool:
        """The arbiter's verdict on controller ``name``'s command received at ``r_ns``; a refusal is counted
        and logged on the command's key (``rejected``) as well as by reason (:attr:`Arbiter.refused`)."""
        reason = self.arbiter.admit(name, cmd, self.k, r_ns)
        if reason:
            self.rejects.reject(keys.key("torque_cmd", self.cfg.rig, cmd.arm, controller=name), MessageError(reason))
        return not reason

    def realtime_torques(self, pair: TorquePair, cut_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Real time, per step: the commands received by ``cut_ns`` (the step's deadline, or the wake-up)
        judged by the arbiter in the order they came, the watchdog fed the ages at ``cut_ns`` of each arm's
        newest command with share > 0, the newest complete blend taken; the torques to hold
        (while the watchdog holds: its torques, computed at the first held step of the period and held
        over the period's remaining steps, as the in-process loop holds them over a period)."""
        came = [(r, name, cmd) for name, arms in self.cmd_arrivals.items() for a in arms for r, cmd in a.until(cut_ns)]
        for r, name, cmd in sorted(came, key=lambda c: c[0]):
            self.admit_torque(name, cmd, r)
        ages = [(cut_ns - self.arbiter.fresh_ns(arm)) * 1e-9 for arm in ARMS]
        event = self.watchdog.update(ages[0], ages[1], self.k)
        if event is not None:
            self.report_watchdog(event)
        blend = self.arbiter.blend(pair.k)
        if blend is not None:
            pair.take(blend)
            self.pairs_applied += 1
            if 0 <= blend.k < self.eval_shares.shape[0]:
                self.eval_shares[blend.k] = blend.shares
                self.eval_tau[blend.k] = blend.tau
            # the pair's period against the plant's: the steps of period self.k use it from now on
            self.loop.applied(blend.k, self.k, *blend.timing)
        if not self.watchdog.engaged:
            return pair.tau
        if self._hold_tau is None:  # computed once per period and held over its remaining steps
            self._hold_tau = self.watchdog.torques()
        return self._hold_tau

    def report_watchdog(self, event: WatchdogEvent) -> None:
        """Log a watchdog transition and publish the PlantFault that says so."""
        if event.engaged:
            log.warning("watchdog engaged at t=%.3f s: %s; arms hold position", event.t_s, event.reason)
        else:
            log.warning(
                "watchdog released at t=%.3f s: torque commands of both arms are back (was: %s)",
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
        self._status = self._snapshot()

    def _snapshot(self) -> dict:
        return {
            **self._status_fixed,
            "status_phase": self.status_phase,
            "k": self.k,
            "t_sim_s": float(self.plant.data.time),
            "status_interval_s": STATUS_SNAPSHOT_S,
            "t_deadline_mono_s": self.clock.deadline_ns * 1e-9
            if self.clock is not None and self.clock.k >= 0
            else None,
            "published": dict(self.counts),
            "received": {
                "torque_cmd": sum(i.received for arms in self.torque_inbox.values() for i in arms),
                "grip_cmd": sum(i.received for i in self.grip_inbox.values()),
                "swap_request": self.swap_inbox.received,
            },
            "torque_pairs_applied": self.pairs_applied,
            "rejected_window": self.gate.rejected_window,
            **{f"rejected_{reason}": n for reason, n in self.arbiter.refused.items()},
            "refusals": {"window": self.gate.rejected_window, **self.arbiter.refused},
            "controller_epoch": self.arbiter.slots[PRIMARY].epoch,
            **self._authority_status(),
            "rejected": self.rejects.counts(),
            "rejected_total": self.rejects.total,
            "grip_closed": list(self.plant.grip_status()),
            **self._watchdog_status(),
            "overruns": self.overruns,
            "slipped_steps": self.slipped_steps,
            "loop_timing": self._loop_summary,
            "realtime": self.rt_report.summary() if self.rt_report is not None else "not requested",
        }

    def _authority_status(self) -> dict:
        """``authority``: who leads now (the fields of the newest Authority, the certificate's reason, "" when
        certified, None while not known) and ``authority_events``: every event so far."""
        auth = {**self.arbiter.authority_fields(), "certificate": self.certificate} if self.arbiter.started else None
        return {"authority": auth, "authority_events": [dict(e) for e in self.arbiter.events]}

    def _rates_hz(self) -> dict:
        """The publication rates (Hz): the wiring table's, the lockstep scene's per camera period."""
        run = self.cfg.run
        return {
            "joint_state": keys.row("joint_state").rate_hz(run),
            "period_state": keys.row("period_state").rate_hz(run),
            "scene_state": (
                1.0 / (self.cam_every * run.period_s) if run.lockstep else keys.row("scene_state").rate_hz(run)
            ),
            "ground_truth": keys.row("ground_truth").rate_hz(run),
        }

    def _watchdog_status(self) -> dict:
        wd = self.watchdog
        engaged, reason = self.hold_state
        return {
            "watchdog_s": wd.limit_s,
            "watchdog_engaged": engaged,
            "watchdog_events": wd.events,
            "watchdog_k_engaged": wd.k_engaged,
            "hold_drift_rad": wd.hold_drift_rad.tolist(),
            "fault": reason,
        }

    def write_eval_record(self) -> None:
        if self.cfg.eval_record_path is None:
            return
        n = min(self.k + 1, self.eval_qacc.shape[0])
        self.loop.eval_record(
            self.eval_qacc[:n],
            shares=self.eval_shares[:n],
            tau_applied=self.eval_tau[:n],
            authority_events=tuple(dict(e) for e in self.arbiter.events),
            step_tick=self.step_timing.values("tick"),
            step_lateness_us=self.step_timing.values("lateness_us"),
            step_work_us=self.step_timing.values("compute_us"),
        ).save(self.cfg.eval_record_path)
        log.info("evaluation record of %d periods written to %s", n, self.cfg.eval_record_path)

    def undeclare(self) -> None:
        self._js_listener.undeclare()
        self.ports.undeclare()


def _matched(publishers: list[zenoh.Publisher]) -> bool:
    return all(has_subscribers(p) for p in publishers)


def _wait_matching(
    node: _PlantNode, pubs: list[zenoh.Publisher], stop: threading.Event, deadline: float | None
) -> bool:
    while not stop.is_set():
        if _matched(pubs):
            return True
        if deadline is not None and time.monotonic() > deadline:
            return False
        node.heartbeats(time.monotonic())
        stop.wait(0.01)
    return False


def _start_deadline(cfg: PlantServiceConfig) -> float | None:
    return None if cfg.start_timeout_s is None else time.monotonic() + cfg.start_timeout_s


def _collect_pair(node: _PlantNode, stop: threading.Event, tau: list) -> bool:
    """Lockstep: execute grip commands until TorqueCommand(k) of both arms is in ``tau`` (then the
    pair is switched in: counted in ``pairs_applied``); False when stopped."""
    tau[0] = tau[1] = None
    while tau[0] is None or tau[1] is None:
        try:
            msg = node.q.get(timeout=GRIP_HEARTBEAT_S)
        except queue.Empty:
            if stop.is_set():
                return False
            node.heartbeats(time.monotonic())
            continue
        if type(msg) is GripCommand:
            node.execute_grip(PRIMARY, msg)
            continue
        node.arbiter.start(msg.epoch, node.k, float(node.plant.data.time))  # the first command's controller
        if not node.admit_torque(PRIMARY, msg, time.monotonic_ns()):
            continue
        if msg.k == node.k:
            tau[msg.arm] = msg.tau
        elif msg.k > node.k:
            log.error("lockstep: TorqueCommand for period %d while at period %d; ignored", msg.k, node.k)
    node.pairs_applied += 1
    if node.k < node.eval_shares.shape[0]:
        node.eval_shares[node.k] = (1.0, 0.0)
        node.eval_tau[node.k] = tau
    return True


def _lockstep_period(node: _PlantNode, stop: threading.Event, tau: list) -> bool:
    """Lockstep, period ``k`` in the order of the module docstring: the readings of ``t_k`` out (and
    the scene in a camera period), the grips and the pair of ``k`` in (:func:`_collect_pair`), the
    ground truth of ``t_k``, then the pair over the period's physics steps with the readings in
    between out (the last one is the next period's first). False when stopped while waiting."""
    node.publish_joint_states()
    if node.k % node.cam_every == 0:
        node.publish_scene()
    if not _collect_pair(node, stop, tau):
        return False
    node.publish_ground_truth()
    for sub in range(node.steps):
        node.physics_step(tau[0], tau[1])
        if sub < node.steps - 1:
            node.publish_joint_states()
    node.decide_authority(node.k - 1)
    return True


def _await_lockstep_start(node: _PlantNode, stop: threading.Event) -> int | None:
    """Lockstep: wait for the subscribers of period 0 (the controller's, vision's and, if asked, the
    harness's); None when the run may start, else the exit code."""
    cfg = node.cfg
    pubs = [node.pub_period, node.pub_scene] + ([node.pub_gt] if cfg.await_harness else [])
    if _wait_matching(node, pubs, stop, _start_deadline(cfg)):
        return None
    if stop.is_set():
        return 0
    log.error("lockstep: subscribers of the period state / scene not matched within %.1f s", cfg.start_timeout_s)
    return 1


def _run_lockstep(node: _PlantNode, stop: threading.Event) -> int:
    code = _await_lockstep_start(node, stop)
    if code is not None:
        return code
    node.set_status_phase("running")
    log.info("lockstep: subscribers matched, period 0 starts")
    tau: list = [None, None]
    while not stop.is_set():
        if not _lockstep_period(node, stop, tau):
            return 0
        node.heartbeats(time.monotonic())
    return 0


def _await_realtime_start(node: _PlantNode, stop: threading.Event) -> int | None:
    """Real time: wait for the harness (if asked) and the first torque commands of both arms (of both
    controllers with a standby: the standby's shadow then starts at t_0 with the leader, warm from the
    first period; joining later, it once began 6 s into the run and missed the swap at 6 s),
    re-publishing the readings of t_0; None when the run may start, else the exit code."""
    cfg = node.cfg
    deadline = _start_deadline(cfg)
    if cfg.await_harness and not _wait_matching(node, [node.pub_gt], stop, deadline):
        return 0 if stop.is_set() else 1
    while not stop.is_set():
        if all(_first_pair_in(node, name) for name in node.controllers):
            return None  # the start-up pair's controller is the one the plant obeys (start_commands)
        if deadline is not None and time.monotonic() > deadline:
            waiting = [name for name in node.controllers if not _first_pair_in(node, name)]
            log.error("real time: no torque commands of both arms of %s within %.1f s", waiting, cfg.start_timeout_s)
            return 1
        node.publish_joint_states()
        node.publish_scene()
        node.heartbeats(time.monotonic())
        stop.wait(WAIT_REPUBLISH_S)
    return 0


def _first_pair_in(node: _PlantNode, name: str) -> bool:
    """Whether both arms' commands of controller ``name``, of one epoch, have come."""
    c1, c2 = (inbox.latest()[0] for inbox in node.torque_inbox[name])
    return c1 is not None and c2 is not None and c1.epoch == c2.epoch


def _run_realtime(node: _PlantNode, stop: threading.Event) -> int:
    code = _await_realtime_start(node, stop)
    if code is not None:
        return code
    node.set_status_phase("running")
    log.info("real time: torque commands of both arms in, physics starts")
    # one wake-up per control period, at its end; a wake-up up to 1 ms late runs late; further behind,
    # no catch-up burst: whole periods are skipped and sim time slips (counted)
    clock = node.clock = DeadlineClock(node.cfg.run.period_s, late_ok_s=PHYSICS_STEP_S)
    pair = node.start_commands()
    node.publish_authority(time.monotonic())  # event start
    clock.start()
    while not stop.is_set():
        lateness_ns = clock.wait()
        wake_ns = time.monotonic_ns()
        node.run_period(pair, clock.deadline_ns, wake_ns)
        node.heartbeats(time.monotonic())
        node.step_timing.record(clock.k, lateness_ns * 1e-3, (time.monotonic_ns() - wake_ns) * 1e-3)
    return 0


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
                code = _run_lockstep(node, stop) if cfg.run.lockstep else _run_realtime(node, stop)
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
