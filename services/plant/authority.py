"""The plant service's authority shell: whom it obeys, told to the controllers.

The pure rules are the :class:`~services.plant.arbiter.Arbiter`'s and the period end's
(:meth:`~services.plant.period.PlantPeriod.end`); this shell feeds them what only a service knows: the
controllers' liveliness tokens (a crash), the operator's swap requests (queued by the Zenoh thread),
the wall clock of each period's publication (which periods are due for judging, :meth:`AuthorityShell.due_period`)
and the pair's certificate (computed once at start-up); and it publishes the Authority on every change and
as a heartbeat, before the readings of the next period, so the controllers compute it under the new one.
A mixin of the plant node (``services.plant.service._PlantNode``), whose state it shares.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from shared.authority import certify_pair, swap_schedule
from shared.messages import Authority, SwapRequest
from shared.processes import CONTROLLERS

log = logging.getLogger("handover.plant")

DUE_SLACK_NS = 500_000
"""The failover rule judges a period's commands once its readings left a period less this long ago
(:meth:`_PlantNode.due_period`): wake-ups are on absolute deadlines, so after a wake-up a few us late
the next comes a few us short of a period, and judging only at a full period deferred every second
judgement by a period (a kill's takeover measured 3 periods); a period run more than 0.5 ms late (and
so short) is still judged a wake-up later."""


class AuthorityShell:
    """The authority's half of the plant node (see the module docstring)."""

    cfg: Any
    period: Any
    arbiter: Any
    plant: Any
    seq: dict[str, int]
    pub_authority: Any
    controllers: tuple[str, ...]
    session: Any
    liveliness: Any
    certificate: str | None
    refresh_status: Callable[..., None]

    def _on_alive(self, name: str) -> Callable[[zenoh.Sample], None]:
        """Zenoh thread: controller ``name``'s liveliness token withdrawn (its process exited, its session
        closed or lost: DELETE) or there (PUT; history on, so a token declared before the plant came is
        heard too): queued for :meth:`decide_authority`, which tells the arbiter it is gone or alive."""

        def on_sample(sample: zenoh.Sample) -> None:
            self.liveliness.put((name, sample.kind != zenoh.SampleKind.DELETE))

        return on_sample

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
        self.swap_requests: queue.SimpleQueue = queue.SimpleQueue()
        """SwapRequest messages (Zenoh thread), executed at the loop's next end-of-period wake-up."""
        self._authority_published = -1
        """The arbiter's change count when the Authority was last published (-1: never)."""
        self._t_authority_beat = 0.0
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

    def decide_authority(self, k: int, now_ns: int | None = None) -> None:
        """At the wake-up that ends period ``k`` (at ``now_ns``, real time): the arbiter's failover and
        swap-done decisions, then the swap requests that came (the operator's, answered with their id, and
        ``run.swap_at_s`` once its sim time is reached and the certificate known); the Authority published
        at once when anything changed. The failover rule judges the periods whose readings left at least a
        period before ``now_ns`` (:meth:`due_period`): a period run late and short is judged a wake-up later."""
        t_sim_s = float(self.plant.data.time)
        while not self.liveliness.empty():
            name, there = self.liveliness.get_nowait()
            if not there and self.arbiter.gone(name):
                log.warning("t=%.3f s: %s's liveliness token is gone (process exited): no ride-through", t_sim_s, name)
            elif there and self.arbiter.alive(name):
                log.warning("t=%.3f s: %s's liveliness token is back: it may be failed over to again", t_sim_s, name)
        requests: list[SwapRequest] = []
        while not self.swap_requests.empty():
            requests.append(self.swap_requests.get_nowait())
        due_k = None if now_ns is None else self.due_period(now_ns)
        for request_id, refusal in self.period.end(k, due_k, requests):
            self._log_swap(request_id, refusal)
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
