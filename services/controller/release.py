"""The controller's period release: one wake-up of the real-time loop per control period."""

from __future__ import annotations

import queue
import threading
import time

from shared import keys
from shared.messages import JointState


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
