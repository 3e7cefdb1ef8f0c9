"""Which tip estimates the controller takes: the vision run it is bound to, in order, in time, and
(in-process and lockstep) which are due at a period.

Pure (no I/O; the caller passes its clock): :class:`TipGate` is the ``check`` of the controller's
``tip_estimate`` inbox, so a refused estimate is counted and logged like a payload that did not
decode, and is never kept. Whether an accepted estimate's *value* is plausible is the estimator's
innovation gate (:meth:`~services.controller.estimator.TipDelayEstimator.tip_update`).
:class:`TipSchedule` is the modelled camera latency of :func:`handover.sim.run` and of the lockstep
controller: which captures' estimates are due at ``t_k``, and which of them the period uses.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from shared.config import RunConfig
from shared.errors import MessageError
from shared.messages import TipEstimate

DUE_TOL_S = 1e-9
"""Slack (s) of the due rule ``t_j + tip_latency_s <= t_k``: sim times are sums of periods."""


class DueTips(NamedTuple):
    """What the tip estimates due at one period give it: ``t_delivered_s``, the capture time (s, sim)
    of the newest estimate delivered at this period, found or not (None: none delivered), and
    ``t_capture_s``/``p_W_tip_xy`` (m, world, (2,)) of the newest *found* one (None, None: none)."""

    t_delivered_s: float | None
    t_capture_s: float | None
    p_W_tip_xy: np.ndarray | None


NO_TIPS = DueTips(None, None, None)


class TipSchedule:
    """The camera's modelled latency: an estimate captured at a camera period ``t_j`` (every
    ``camera_every_periods`` periods, from period 0) is due at the first period ``t_k`` with
    ``t_j + tip_latency_s <= t_k`` (:data:`DUE_TOL_S`); of those due at ``t_k`` the newest found one is
    the one the period uses. The caller says which captures will yield an estimate (:meth:`expect`)
    and hands each one's estimate over when it is due (:meth:`take`)."""

    def __init__(self, camera_every_periods: int, tip_latency_s: float) -> None:
        if camera_every_periods < 1 or not tip_latency_s >= 0.0:
            raise ValueError(
                f"camera_every_periods must be >= 1 and tip_latency_s >= 0, got {camera_every_periods}, {tip_latency_s}"
            )
        self.camera_every_periods = camera_every_periods
        self.tip_latency_s = tip_latency_s
        self._captures: deque[float] = deque()  # capture times (s) whose estimate is not yet due

    @classmethod
    def from_run(cls, run: RunConfig) -> TipSchedule:
        return cls(run.camera_every_periods, run.tip_latency_s)

    def is_camera_period(self, k: int) -> bool:
        """Whether period ``k`` captures a frame."""
        return k % self.camera_every_periods == 0

    def expect(self, t_capture_s: float) -> None:
        """A frame captured at ``t_capture_s`` (s, sim, increasing) will yield an estimate."""
        self._captures.append(t_capture_s)

    def take(self, t_s: float, estimate_of: Callable[[float], np.ndarray | None]) -> DueTips:
        """The estimates due at ``t_s`` (s, sim), oldest first: ``estimate_of(t_capture_s)`` gives
        each one's ``p_W_tip_xy`` (None: the tip was not found) and may block until it has it."""
        delivered = t_found = xy_found = None
        captures = self._captures
        while captures and captures[0] + self.tip_latency_s <= t_s + DUE_TOL_S:
            delivered = captures.popleft()
            xy = estimate_of(delivered)
            if xy is not None:
                t_found, xy_found = delivered, xy
        return DueTips(delivered, t_found, xy_found)


SEQ_WINDOW = 120
"""Largest step of ``seq`` accepted within one vision run (2 s of estimates at 60 Hz): a forged
``seq = 2**62`` would otherwise lock the real, smaller sequence numbers out for good."""
AHEAD_S = 0.05
"""How far a capture time may lie ahead of the controller's newest period (sim s): the scene a frame
is rendered from can be up to a period newer than the newest period message."""


class TipGate:
    """The acceptance rule of tip estimates, with its counts (see :meth:`check`).

    ``restart_silence_s``: how long the bound vision run must have been silent before an estimate
    of another run (epoch) is taken as vision restarted, rather than refused as an intruder.
    """

    def __init__(self, restart_silence_s: float) -> None:
        if not restart_silence_s > 0.0:
            raise ValueError(f"restart_silence_s must be > 0, got {restart_silence_s}")
        self.restart_silence_ns = int(restart_silence_s * 1e9)
        self._lock = threading.Lock()
        self.epoch: int | None = None
        """The vision run the controller takes estimates from (None before the first)."""
        self.seq = -1
        self.t_capture_s = float("-inf")
        self._last_ns = 0
        self.rejected_epoch = 0
        """Estimates of another vision run while the bound one was live (a second vision, a forger)."""
        self.rejected_order = 0
        """Estimates of the bound run that went back in ``seq`` or capture time (replays, duplicates),
        or jumped ahead by more than :data:`SEQ_WINDOW`."""
        self.rejected_time = 0
        """Estimates captured in the controller's future."""
        self.vision_restarts = 0

    def check(self, msg: TipEstimate, now_ns: int, t_sim_s: float) -> None:
        """Accept ``msg`` (received at ``now_ns`` on the controller's clock, when its newest period
        was at sim time ``t_sim_s``) or raise MessageError saying why, counting it.

        * the first estimate binds its run (``epoch``); one of another run is vision restarted
          when the bound run has been silent for ``restart_silence_s`` (re-bound, counted in
          ``vision_restarts``), otherwise refused;
        * of the bound run, ``seq`` must grow by 1 to :data:`SEQ_WINDOW` and the capture time must
          not go back;
        * the capture time may be at most :data:`AHEAD_S` ahead of ``t_sim_s``.
        """
        with self._lock:
            if self.epoch is not None and msg.epoch != self.epoch:
                silent_ns = now_ns - self._last_ns
                if silent_ns < self.restart_silence_ns:
                    self.rejected_epoch += 1
                    raise MessageError(
                        f"tip estimate of vision run {msg.epoch:#018x} while run {self.epoch:#018x} "
                        f"is live (heard {silent_ns * 1e-6:.0f} ms ago)"
                    )
                self.vision_restarts += 1
                self.epoch = None
            if msg.t_capture_s > t_sim_s + AHEAD_S:
                self.rejected_time += 1
                raise MessageError(
                    f"tip estimate captured at t={msg.t_capture_s:.3f} s, ahead of the controller's t={t_sim_s:.3f} s"
                )
            if self.epoch is not None:
                if not self.seq < msg.seq <= self.seq + SEQ_WINDOW:
                    self.rejected_order += 1
                    raise MessageError(
                        f"tip estimate seq {msg.seq} out of order (newest {self.seq}, window {SEQ_WINDOW})"
                    )
                if msg.t_capture_s < self.t_capture_s:
                    self.rejected_order += 1
                    raise MessageError(
                        f"tip estimate captured at t={msg.t_capture_s:.3f} s, before the "
                        f"newest one's t={self.t_capture_s:.3f} s"
                    )
            self.epoch, self.seq, self.t_capture_s, self._last_ns = msg.epoch, msg.seq, msg.t_capture_s, now_ns

    def counts(self) -> dict[str, int]:
        return {
            "rejected_tip_epoch": self.rejected_epoch,
            "rejected_tip_order": self.rejected_order,
            "rejected_tip_time": self.rejected_time,
            "vision_restarts": self.vision_restarts,
        }
