"""The controller service's authority shell: everything a takeover touches in one object, on the
loop thread and the Zenoh thread that delivers the plant's :class:`~shared.messages.Authority`.

:class:`AuthorityShell` takes the newest Authority before a period (:meth:`~AuthorityShell.take`, the
role and share of :class:`~services.controller.authority.AuthorityFollower`), publishes both arms'
``TorqueCommand(k)`` at this process's share (:meth:`~AuthorityShell.publish`), then logs a change of
role and sets the threads' priority for it (:meth:`~AuthorityShell.after_role_change`), re-sends the
newest period when an Authority raises its share after it was computed
(:meth:`~AuthorityShell.on_authority`), and says which grip request may go out
(:class:`~services.controller.authority.GripGate`). The inbox's check refuses an Authority of another
plant epoch than the bound one. The order and its reasons: docs/switching.md.
"""

from __future__ import annotations

import logging
import threading

import numpy as np
import zenoh

from services.controller.authority import AuthorityFollower, GripGate
from services.controller.controller import ControllerOutputs
from services.controller.release import PeriodRelease
from shared import rig
from shared.arms import Arm
from shared.authority import share_of, swap_schedule
from shared.config import RunConfig
from shared.errors import ConfigError, MessageError
from shared.messages import PROCESS_EPOCH, Authority
from shared.packers import TorqueEncoder
from shared.rt import RealtimeReport, threads_to_fifo
from shared.service_io import Inbox, RejectCounter

log = logging.getLogger("handover.controller")

STANDBY_PRIORITY_DROP = 15
"""A controller process that holds no share runs this much below ``rt_priority`` (SCHED_FIFO 65 at the
default 80: below the plant's 70, above vision's 60), and returns to ``rt_priority`` when a share
reaches it: both controllers wake on the same period message, and a shadow's compute must not take a
core from the plant and the leader (docs/switching.md)."""


class AuthorityShell:
    """Controller ``name``'s authority on the rig (see the module docstring): ``pub_tau`` its two torque
    publishers (one per arm of the run, in row order), ``release`` the period release that binds
    the plant epoch (None in lockstep: no binding), ``rejects`` the inboxes' reject counter."""

    def __init__(
        self,
        name: str,
        run: RunConfig,
        rt_priority: int,
        pub_tau: list[zenoh.Publisher],
        release: PeriodRelease | None,
        rejects: RejectCounter,
    ) -> None:
        self.name, self.run, self.rt_priority = name, run, rt_priority
        self.pub_tau, self.release = pub_tau, release
        self.follower = AuthorityFollower(name, PROCESS_EPOCH, run.period_s)
        self.rejected = 0
        """Authority messages refused: not of the plant epoch bound to."""
        self.inbox = Inbox(Authority, rejects, check=self._check, on_message=self.on_authority)
        self.grip_gate = GripGate()
        self.rt_report: RealtimeReport | None = None
        """Real time: what the kernel granted (set by the service after start-up)."""
        self._holds_share: bool | None = None
        """Real time: whether the threads are at the priority of a process that holds a share (None: not set)."""
        self._role_change = ""
        """A change of role taken before a period, logged after its publication (:meth:`after_role_change`)."""
        self._encoder = TorqueEncoder(run.rig_arms)
        self._tau_shared = np.zeros((run.arms, rig.N_ARM_JOINTS))  # share * tau, the published torques
        self.seq = 0
        """The next TorqueCommand's ``seq``."""
        self._last_sent: tuple | None = None
        """With a standby: the newest period published (k, t_s, own output (n, 6), t_recv_ns, share, seq)."""
        self._resend_lock = threading.Lock()
        self._resend_encoder = TorqueEncoder(run.rig_arms)
        self.resent = 0
        """Periods re-sent at a share that an Authority raised after they were computed."""
        if run.standby:  # the flow's shares (~10 ms) before the loop, not in its first swap period
            swap_schedule(0, run.swap_omega, run.period_s)
        self.share = self.follower.share(0)
        """The share of the newest published period's TorqueCommand."""

    def _bound_epoch(self) -> int | None:
        return self.release.epoch if self.release is not None else None

    def take(self, k: int | None = None) -> bool:
        """Take the plant's newest Authority (one of another plant epoch than the bound one is not taken)
        before judging and computing a period; ``k``: the period about to be computed (None: none is),
        which tells the follower where this process joined when none was published yet. Returns whether
        this process leads."""
        follower = self.follower
        if k is not None and self.seq == 0:
            follower.joined(k)
        auth = self.inbox.latest()[0]
        bound = self._bound_epoch()
        role = follower.take(auth if auth is None or bound is None or auth.epoch == bound else None)
        if role:
            self._role_change = role  # logged, and the priority set, once the period's torques are out
        return follower.leads

    def grip_to_send(self, out: ControllerOutputs, awaited: tuple[Arm, bool] | None) -> tuple[Arm, bool] | None:
        """The grip request to publish this computed period (:class:`~services.controller.authority.GripGate`:
        only a leader's; one made in shadow once this process leads while its sequence ``awaited`` it)."""
        return self.grip_gate.to_send(out.grip_request, awaited, self.follower.leads)

    def publish(self, k: int, t_s: float, tau: np.ndarray, t_recv_ns: int) -> None:
        """Both arms' TorqueCommand(k) with this process's share of period ``k`` (``share * tau``);
        ``t_recv_ns``: when period ``k``'s readings arrived (this clock). Then a change of role taken
        for this period is logged, and an Authority that came while it was computed is taken up."""
        self.share = share = self.follower.share(k)
        own = tau
        if share != 1.0:
            np.multiply(tau, share, out=self._tau_shared)
            tau = self._tau_shared
        s = self.seq
        for pub, payload in zip(self.pub_tau, self._encoder.encode(s, t_s, k, tau, t_recv_ns, share)):
            pub.put(payload)
        self.seq = s + 1
        if self.run.standby:
            self._last_sent = (k, t_s, np.array(own), t_recv_ns, share, s)
        if self._role_change or self._holds_share is None:
            self.after_role_change()
            newest = self.inbox.latest()[0]
            if newest is not None and newest is not self.follower.auth:
                self.on_authority(newest)  # it came while this period was computed

    def after_role_change(self) -> None:
        """After a period's publication: log a change of role (a demotion as a warning) and set the threads'
        priority for it (:meth:`prioritise`). Not before the period is computed: at a takeover the log line
        and the priority change of every thread delayed the new leader's first command."""
        role, self._role_change = self._role_change, ""
        follower = self.follower
        if role == "demoted" and follower.auth is not None:
            a = follower.auth
            log.warning(
                "%s demoted: the plant names %s (epoch %#018x) the leader from period %d (%s%s); share 0 from now, "
                "standing by",
                self.name,
                a.active,
                a.active_epoch,
                a.k,
                a.event,
                f": {a.reason}" if a.reason else "",
            )
        elif role:
            log.info("%s is now %s (authority event %d)", self.name, role, follower.events)
        self.prioritise(follower.role in ("active", "incoming"))  # a no-op unless it changes

    def prioritise(self, holds_share: bool) -> None:
        """Real time: every thread at ``rt_priority`` while this process holds a share, else
        :data:`STANDBY_PRIORITY_DROP` below it; only on a change, and only when SCHED_FIFO was granted."""
        report = self.rt_report
        if report is None or not report.fifo_granted or holds_share is self._holds_share:
            return
        self._holds_share = holds_share
        prio = self.rt_priority if holds_share else self.rt_priority - STANDBY_PRIORITY_DROP
        changed, refused = threads_to_fifo(prio)
        log.info(
            "%s: SCHED_FIFO %d for %d threads (%d refused): %s",
            self.name,
            prio,
            changed,
            refused,
            "it holds a share" if holds_share else "it stands by",
        )

    def _check(self, msg: Authority) -> None:
        """The inbox's check (a Zenoh thread): once bound to a plant epoch (the first period message's),
        an Authority of another is refused and counted."""
        bound = self._bound_epoch()
        if bound is not None and msg.epoch != bound:
            self.rejected += 1
            raise MessageError(f"authority of plant epoch {msg.epoch:#018x}; bound to plant epoch {bound:#018x}")
        if msg.swap_k0 >= 0:  # a swap of another omega: its shares built here, not in the loop's period
            try:
                swap_schedule(msg.swap_k0, msg.omega, self.run.period_s)
            except ConfigError as exc:
                raise MessageError(f"Authority.omega: {exc}") from None

    def on_authority(self, auth: Authority) -> None:
        """An Authority arrived (a Zenoh thread; also the loop after a publication): when it raises this
        process's share of the newest period already published (a failover names it the leader from that
        period, which it computed at share 0 a moment before the word came), that period is sent again at
        the new share, so the takeover is not a period later. A share that falls is not re-sent: the plant
        refuses the old one itself."""
        last = self._last_sent
        if last is None or auth.events < self.follower.events:
            return
        k, t_s, own, t_recv_ns, sent, seq = last
        if k < auth.k:
            return
        new = share_of(auth, self.name, PROCESS_EPOCH, k, self.run.period_s)
        if not new > sent:
            return
        with self._resend_lock:
            for pub, payload in zip(self.pub_tau, self._resend_encoder.encode(seq, t_s, k, own * new, t_recv_ns, new)):
                pub.put(payload)
            self._last_sent = (k, t_s, own, t_recv_ns, new, seq)
            self.resent += 1
        log.info("%s: period %d sent again at share %g (%s came after it was computed)", self.name, k, new, auth.event)

    def status(self) -> dict:
        """The status's authority fields."""
        return {
            "role": self.follower.role,
            "share": self.share,
            "authority_events": self.follower.events,
            "authority_rejected": self.rejected,
            "resent_on_authority": self.resent,
            "authority_stale": self.follower.stale,
        }
