"""The controller's period release: one wake-up of the real-time loop per control period."""

from __future__ import annotations

import queue
import threading
import time

from shared.messages import JointState


class PeriodRelease:
    """``on_message`` of the ``period_state`` inbox (a Zenoh thread): each period message (both arms'
    readings of ``t_k``, one per control period) newer than the last released one puts
    ``(js, t_release_ns)`` on ``queue``: one wake-up of the loop per period. A re-sent or older period
    (the plant re-publishes ``t_0`` while it waits for the first torques) is not released again; a
    period index that goes back is the plant restarted under us (:attr:`restarted`): one subscriber of
    one publisher over a reliable link, so the messages arrive in the plant's order."""

    def __init__(self, queue_: queue.SimpleQueue) -> None:
        self.queue = queue_
        self._lock = threading.Lock()
        self._released = -1
        self.restarted: str = ""
        """Set (for good) when the period index goes back: the plant was restarted under us."""

    def __call__(self, msg: JointState) -> None:
        with self._lock:
            released = self._released
            if msg.k <= released:
                if msg.k < released and not self.restarted:
                    self.restarted = (f"plant restarted: the period index went back from {released} to "
                                      f"{msg.k}; restart the controller")
                return
            self._released = msg.k
            self.queue.put((msg, time.monotonic_ns()))
