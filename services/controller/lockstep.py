"""The controller service in lockstep (``--lockstep``): period ``k`` is computed when its period
message ``JointState(k)`` is in (they come in order, one per period) and every tip estimate due by
``t_k`` has arrived (:class:`~services.controller.tips.TipSchedule`); the period is that of
:meth:`~services.controller.supervised.SupervisedController.period` on sim-time ages (joint age 0), as
in :func:`handover.sim.run`; a grip request is sent and its GripStatus reply (same request id) awaited,
then ``TorqueCommand(k)`` of both arms is published (in the safe state the held torques: the lockstep
plant waits for every period's). So the run is the same, number for number."""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from services.controller.controller import ControllerOutputs
from services.controller.guard import Transition
from services.controller.tips import DueTips, TipSchedule
from shared.arms import Arm
from shared.messages import GripStatus, JointState, TipEstimate

if TYPE_CHECKING:
    from services.controller.service import _ControllerNode

log = logging.getLogger("handover.controller")

WAIT_POLL_S = 0.1
"""Blocking waits wake up this often to look at the stop flag."""
GRIP_STAMP_TOL_S = 0.5e-3
"""A grip status stamped this much before a period's time is of an earlier period (half a physics step)."""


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


class LockstepInputs:
    """The inputs of period ``k`` in the order of :func:`handover.sim.run`: the period message (both
    arms' readings of ``t_k``), every tip estimate due by ``t_k``
    (:class:`~services.controller.tips.TipSchedule`) and the reply to a grip request, waiting for
    each. Estimates that arrive early are kept until their period."""

    def __init__(self, node: _ControllerNode, stop: threading.Event) -> None:
        self.node, self.stop = node, stop
        self.js_q, self.tip_q, self.grip_q = node.js_q, node.tip_q, node.grip_q
        self.schedule = TipSchedule.from_run(node.cfg.run)
        self.tips: dict[float, TipEstimate] = {}
        self.grips: list[GripStatus] = []
        """Grip statuses that came, stamped at or after the newest period computed (:meth:`grips_before`)."""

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

    def grips_before(self, t_s: float) -> None:
        """The grip statuses stamped before ``t_s`` (a grip of an earlier period, a heartbeat) into the
        node's grip status, in the order they came: the grip status ``handover.sim.run`` gives period
        ``t_s``, a shadow's view of the leader's grips. The plant puts them on the period state's queue, so
        every one sent before the readings of ``t_s`` is in by now; one stamped ``t_s`` (a grip of this
        period) waits for the next period."""
        while True:
            try:
                self.grips.append(self.grip_q.get_nowait())
            except queue.Empty:
                break
        later = []
        for st in self.grips:
            if st.t_sim_s < t_s - GRIP_STAMP_TOL_S:
                self.node.grip_closed[st.arm] = st.closed
            else:
                later.append(st)
        self.grips = later

    def grip_reply(self, arm: Arm, request_id: int) -> None:
        """Wait for ``arm``'s GripStatus answering request ``request_id``; the node's grip status is it (what
        came before it is older)."""
        self.grips.clear()
        while True:
            st = _get(self.grip_q, self.stop)
            if st.arm is arm and st.request_id == request_id:
                self.node.grip_closed[arm] = st.closed
                return


def lockstep_tick(
    node: _ControllerNode, k: int, js: JointState, tips: DueTips, inputs: LockstepInputs
) -> ControllerOutputs:
    """:meth:`SupervisedController.period` on sim-time ages (as :func:`handover.sim.run`), then the
    node's publication (:meth:`~services.controller.service._ControllerNode.publish_period`: a grip
    request executed, its reply awaited, ``TorqueCommand(k)``: the new torques, or in the safe state
    the held ones) and its booking."""
    t0_ns = time.monotonic_ns()  # inputs complete: compute time excludes the waits
    t_s = js.t_sim_s
    q2, qd2 = node.readings(js)
    lead = node.authority.take(k)
    inputs.grips_before(t_s)
    decision, computed = node.sup.period(t_s, 0.0, tips, q2, qd2, node.grip(), lead=lead)
    out = node.sup.outputs
    if decision.transition is not Transition.NONE:
        node.on_transition(decision)
    r_js = node.js_inbox.latest()[1]
    wait_ns = node.publish_period(k, t_s, out, r_js, computed, inputs.grip_reply)
    now_ns = time.monotonic_ns()
    r_tip = node.tip_inbox.latest()[1]
    timing = (
        0.0,
        (now_ns - t0_ns - wait_ns) * 1e-3,
        (now_ns - r_js) * 1e-6,
        (now_ns - r_tip) * 1e-6 if node.tip_inbox.received else -1.0,
        False,
    )
    node.end_tick(k, t_s, out, timing, "lockstep")
    return out


def run_lockstep(node: _ControllerNode, stop: threading.Event) -> int:
    """Compute period after period as its inputs come in, until ``stop``; stay up after ``done``."""
    inputs = LockstepInputs(node, stop)
    node.sup.start()
    k = 0
    try:
        while not stop.is_set():
            js = inputs.joints(k)
            out = lockstep_tick(node, k, js, inputs.tip(k, js.t_sim_s), inputs)
            if node.sup.just_done:
                node.publish_timing(js.t_sim_s, force=True)
                while not stop.wait(WAIT_POLL_S):
                    pass
                return 0
            node.telemetry(k, js.t_sim_s, out)
            k += 1
    except _Stopped:
        pass
    return 0
