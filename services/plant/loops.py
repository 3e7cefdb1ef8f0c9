"""The plant service's two loops, the shells around :class:`~services.plant.period.PlantPeriod`: lockstep
(:func:`run_lockstep`: a period advances once every listened controller's commands of it are in) and real
time (:func:`run_realtime`: one wake-up at the end of each period). Each waits for its start (the
subscribers of period 0, or the first pairs), then runs period after period until ``stop``; the node
(``services.plant.service._PlantNode``) publishes and keeps the status."""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import TYPE_CHECKING

import zenoh

from services.plant.arbiter import PRIMARY
from shared import keys
from shared.config import PHYSICS_STEP_S
from shared.errors import ConfigError
from shared.messages import GripCommand
from shared.rt import DeadlineClock
from shared.service_io import has_subscribers

if TYPE_CHECKING:
    from services.plant.service import PlantServiceConfig, _PlantNode

log = logging.getLogger("handover.plant")


def row_period_s(name: str) -> float:
    """The nominal period (s) of wiring row ``name``, one with a rate."""
    period_s = keys.row(name).period_s()
    if period_s is None:
        raise ConfigError(f"wiring row {name!r} has no rate, so no period")
    return period_s


GRIP_HEARTBEAT_S = row_period_s("grip_status")
"""The grip status is re-published this often; lockstep's wait for commands wakes as often for it."""
WAIT_REPUBLISH_S = 0.05
"""While waiting to start (real time), the readings of t_0 are re-published at this interval."""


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


def _collect_commands(node: _PlantNode, stop: threading.Event, early: list) -> bool:
    """Lockstep: execute the grip commands and admit the torque commands, in the order they came, until
    every controller the plant listens to has every arm's command of period ``k`` in; ``early``: a
    standby's commands that came before the controller's first (admitted once it bound the arbiter).
    False when stopped."""
    period, k = node.period, node.k
    while not period.has_all(node.controllers, k):
        try:
            name, msg = node.q.get(timeout=GRIP_HEARTBEAT_S)
        except queue.Empty:
            if stop.is_set():
                return False
            node.heartbeats(time.monotonic())
            continue
        if type(msg) is GripCommand:
            node.execute_grip(name, msg)
            continue
        if msg.k > k:
            log.error("lockstep: TorqueCommand of %s for period %d while at period %d; ignored", name, msg.k, k)
            continue
        if not node.arbiter.started:
            if name != PRIMARY:
                early.append((name, msg))
                continue
            node.arbiter.start(msg.epoch, k, float(node.plant.data.time))  # the controller's first command
        for n, m in [*early, (name, msg)]:
            node.admit_torque(n, m, time.monotonic_ns())
        early.clear()
    return True


def _publish_period_start(node: _PlantNode) -> None:
    """Lockstep: the readings of ``t_k`` out (``period_state``, the controllers' key) and, in a camera
    period, the scene of ``t_k``."""
    node.publish_joint_states()
    if node.k % node.cam_every == 0:
        node.publish_scene()


def _lockstep_period(node: _PlantNode, stop: threading.Event, early: list) -> bool:
    """Lockstep, period ``k`` (its readings out already) in the order of ``handover.sim.run``: the grips
    and the commands of ``k`` in (:func:`_collect_commands`), their blend taken
    (:meth:`~services.plant.period.PlantPeriod.torques`), the blend over the period's physics steps (with
    the readings in between out while ``joint_state`` has a subscriber, else in one call), the period
    end's authority decisions, then the readings of ``t_{k+1}`` out at once and only after them the
    ground truth of ``t_k``: computed while the controllers compute (again when a grip of ``k`` changed
    the welds), put after the control path, as in real time. False when stopped while waiting. Timed on
    this clock: the loop's round trip (:class:`~services.plant.looptiming.LoopTiming`, as in real time)
    and the plant's own work from the commands in to the next readings out (``step_timing``, lateness 0)."""
    k = node.k
    gt, grips = node.ground_truth_payload(), node.grip_requests  # the state of t_k, while the controllers compute
    if not _collect_commands(node, stop, early):
        return False
    t_in = time.monotonic_ns()
    node.period.new_period()
    tau, blend, _ = node.period.torques(t_in)
    if blend is not None:
        node.loop.applied(blend.k, k, *blend.timing)
    if node.grip_requests != grips:
        gt = node.ground_truth_payload()  # after the grips of k, before its physics
    if node.js_matched:  # a recorder on joint_state: every step's readings, as they come
        for sub in range(node.steps):
            node.physics_step(tau)
            if sub < node.steps - 1:
                node.publish_joint_states()
    else:  # the period's steps in one call, as handover simulate steps them (the same readings)
        node.period.step(tau, whole_period=True)
        node.seq["js"] += node.steps - 1  # the sequence numbers count every reading
    node.decide_authority(node.k - 1)  # the Authority before the readings of t_{k+1}
    _publish_period_start(node)
    node.step_timing.record(k, 0.0, (time.monotonic_ns() - t_in) * 1e-3)
    node.put_ground_truth(gt)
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


def run_lockstep(node: _PlantNode, stop: threading.Event) -> int:
    code = _await_lockstep_start(node, stop)
    if code is not None:
        return code
    node.set_status_phase("running")
    log.info("lockstep: subscribers matched, period 0 starts")
    early: list = []
    _publish_period_start(node)
    while not stop.is_set():
        if not _lockstep_period(node, stop, early):
            return 0
        node.heartbeats(time.monotonic())
    return 0


def _await_realtime_start(node: _PlantNode, stop: threading.Event) -> int | None:
    """Real time: wait for the harness (if asked) and the first torque commands of every arm (of both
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
            log.error("real time: no torque commands of every arm of %s within %.1f s", waiting, cfg.start_timeout_s)
            return 1
        node.publish_joint_states()
        node.publish_scene()
        node.heartbeats(time.monotonic())
        stop.wait(WAIT_REPUBLISH_S)
    return 0


def _first_pair_in(node: _PlantNode, name: str) -> bool:
    """Whether every arm's command of controller ``name``, of one epoch, has come."""
    epochs = [None if c is None else c.epoch for c, _ in (inbox.latest() for inbox in node.torque_inbox[name])]
    return None not in epochs and len(set(epochs)) == 1


def run_realtime(node: _PlantNode, stop: threading.Event) -> int:
    code = _await_realtime_start(node, stop)
    if code is not None:
        return code
    node.set_status_phase("running")
    log.info("real time: torque commands of every arm in, physics starts")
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
