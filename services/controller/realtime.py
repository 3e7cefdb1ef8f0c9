"""The controller service in real time (the default): the plant's period messages set the pace.
Period ``k`` is released (:class:`~services.controller.release.PeriodRelease`) when its period message
arrives; the loop wakes on that release, judges its inputs and, unless in the safe state, computes the
newest released period and publishes its torques at once. A tick's deadline is on this process's
clock: its torques out within one period of the release (docs/timing.md)."""

from __future__ import annotations

import queue
import threading
import time
from typing import TYPE_CHECKING

from services.controller.guard import Transition
from services.controller.tips import NO_TIPS, DueTips
from shared.messages import TipEstimate
from shared.rt import freeze_gc

if TYPE_CHECKING:
    from services.controller.service import _ControllerNode


class RealtimeLoop:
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
        lead = node.authority.take(js.k if item is not None else None)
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
        """The computed period's publication (:meth:`~services.controller.service._ControllerNode.publish_period`),
        then the bookkeeping and the telemetry."""
        node = self.node
        js, r_ns = item  # PeriodRelease releases each period once, in increasing order
        if self.last_k >= 0:
            node.tick_log.skipped += js.k - self.last_k - 1
        k, t = js.k, js.t_sim_s
        self.last_k = k
        out = node.sup.outputs
        node.publish_period(k, t, out, r_ns)
        node.end_tick(k, t, out, self.timing(r_ns, time.monotonic_ns(), tip_age_ns), "real time")
        node.telemetry(k, t, out)

    def timing(self, r_ns: int, end_ns: int, tip_age_ns: int) -> tuple[float, float, float, float, bool]:
        """The tick's timing, all on this process's clock: released (readings arrived) at ``r_ns``,
        woken at ``wake_ns``, torques out at ``end_ns``: (lateness_us, compute_us, joint_age_ms,
        tip_age_ms (-1: none), overran), an overrun when they went out more than one period after the
        release."""
        wake_ns = self.wake_ns
        return (
            (wake_ns - r_ns) * 1e-3,
            (end_ns - wake_ns) * 1e-3,
            max(self.joint_age_ns, 0) * 1e-6,
            tip_age_ns * 1e-6 if tip_age_ns >= 0 else -1.0,
            end_ns - r_ns > self.period_ns,
        )
