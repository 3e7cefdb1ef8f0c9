"""The controller's period release: one wake-up of the real-time loop per control period."""

from __future__ import annotations

import queue
import threading
import time

from shared.errors import MessageError
from shared.messages import JointState
from shared.service_io import Inbox, RejectCounter


class PeriodRelease:
    """``admit`` and ``on_message`` of the ``period_state`` inbox (a Zenoh thread): each period message
    (both arms' readings of ``t_k``, one per control period) newer than the last released one puts
    ``(js, t_release_ns)`` on ``queue``: one wake-up of the loop per period.

    :meth:`admit` runs before the inbox keeps a message as its latest, :meth:`release` after, so the
    inbox's ``latest()`` (what the guard's joint age and the tip gate's time reference read) is only a
    message of the bound epoch whose period did not go back: a replayed older period, or one of
    another plant run, never becomes the latest. Called directly (``release(js)``) it does both.

    The rule, by the message's plant epoch (:attr:`~shared.messages.Message.epoch`, the plant run):

    * the controller binds to the epoch of the first period message it sees (:attr:`epoch`);
    * of that epoch, a period newer than the last released one is released; the same period again
      (the plant re-publishes ``t_0`` while it waits for the first torques) is not released again;
      an older one (a replay, a duplicate re-sent late) is dropped and counted (:attr:`stale`): the
      plant's own run never goes back, so it is not a reason for a safe state;
    * a message of another epoch is a plant restarted under us (:attr:`restarted`, for good, the
      deliberate case: the estimator and hand-over sequence belong to the old run); nothing of it is
      released.
    """

    def __init__(self, queue_: queue.SimpleQueue) -> None:
        self.queue = queue_
        self._lock = threading.Lock()
        self._released = -1
        self.epoch: int | None = None
        """The plant epoch the controller is bound to (None before the first period message)."""
        self.stale = 0
        """Period messages of the bound epoch dropped because their period went back (replays, late duplicates)."""
        self.restarted: str = ""
        """Set (for good) when a period message of a new plant epoch arrives: the plant was restarted under us."""

    def admit(self, msg: JointState) -> bool:
        """Whether ``msg`` may be the inbox's latest: of the bound epoch (binding the first) and of a
        period no older than the last released one (the same period again is admitted: the plant's
        re-published ``t_0`` keeps the joint age fresh while it waits). Counts what it drops."""
        with self._lock:
            if self.epoch is None:
                self.epoch = msg.epoch
            elif msg.epoch != self.epoch:
                if not self.restarted:
                    self.restarted = (
                        f"plant restarted: new epoch {msg.epoch:#018x} (was {self.epoch:#018x}, "
                        f"period {self._released}); restart the controller"
                    )
                return False
            if msg.k < self._released:
                self.stale += 1
                return False
            return True

    def release(self, msg: JointState) -> None:
        """Release an admitted ``msg`` if its period is newer than the last released one."""
        with self._lock:
            if msg.k <= self._released:
                return
            self._released = msg.k
            self.queue.put((msg, time.monotonic_ns()))

    def __call__(self, msg: JointState) -> None:
        """:meth:`admit`, then :meth:`release` if admitted."""
        if self.admit(msg):
            self.release(msg)


def period_inbox(
    release: PeriodRelease | None, rejects: RejectCounter, queue_: queue.SimpleQueue | None = None, n_arms: int = 2
) -> Inbox[JointState]:
    """The controller's ``period_state`` inbox. Real time (``release`` given): the release admits
    (:meth:`PeriodRelease.admit`) before the inbox keeps a message and releases after, so ``latest()``,
    which the guard's joint age and the tip gate's time reference read, is only a message the release
    took. Lockstep (``release`` None): every good message is kept and put on ``queue_``. A reading of
    another rig's arm count than ``n_arms`` is refused (counted, logged)."""

    def check(js: JointState) -> None:
        if js.q.shape[0] != n_arms:
            raise MessageError(f"JointState.q: {js.q.shape[0]} arms' readings, this rig has {n_arms}")

    if release is None:
        return Inbox(JointState, rejects, queue_, check=check)
    return Inbox(JointState, rejects, queue_, on_message=release.release, admit=release.admit, check=check)
