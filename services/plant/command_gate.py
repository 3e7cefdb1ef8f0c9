"""Which torque commands reach the plant's loop: the period window, the held pair, the arrivals.

Pure (no I/O, no clock): the plant service's Zenoh threads ask :class:`CommandGate` about
every decoded :class:`~shared.messages.TorqueCommand` with the plant's own period index, its
loop replays the accepted ones (:class:`Arrivals`) to the :class:`~services.plant.arbiter.Arbiter`
and holds the blend it gives (:class:`TorquePair`).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from typing import TYPE_CHECKING

from shared.errors import MessageError
from shared.messages import TorqueCommand
from shared.processes import CONTROLLERS

if TYPE_CHECKING:
    from services.plant.arbiter import Blend


def lag_periods(watchdog_s: float, period_s: float) -> int:
    """How many periods a command may lag the plant's period: the watchdog limit in periods
    (rounded up), 34 at 100 ms / 3 ms. A command older than that is one the watchdog calls stale."""
    return math.ceil(watchdog_s / period_s - 1e-9)


class CommandGate:
    """The plant's period window for torque commands, with its count.

    A command of period ``k`` is accepted while the plant is at period ``plant_k`` only if
    ``plant_k - lag <= k <= plant_k``. Why these bounds: the controller stamps its
    torques with the period of the readings it computed them from, and the plant publishes the
    readings of ``t_k`` only after its own index became ``k``, so a genuine command is never
    ahead of the plant (in real time the pair of ``k`` arrives ~1.5 ms after the readings of
    ``t_k`` left, while the plant is in period ``k``); it may lag when the controller or the host
    stalls, and such late commands are executed as before, up to ``lag`` periods (the watchdog
    limit, :func:`lag_periods`): older than that, the watchdog holds the arms anyway. A command
    from the future (a forged ``k = 2**62``, once held, locked the real controller out) or from
    the far past is refused and counted (``rejected_window``), never held.

    Whose commands are obeyed (the controller epochs, their shares, the grips) is the
    :class:`~services.plant.arbiter.Arbiter`'s rule, judged in the plant's loop; this window is
    judged on arrival, on the Zenoh threads (one per subscriber), hence the lock on the count.
    """

    def __init__(self, lag: int) -> None:
        if lag < 0:
            raise ValueError(f"lag must be >= 0 periods, got {lag}")
        self.lag = lag
        self.rejected_window = 0
        self._lock = threading.Lock()

    def verdict(self, cmd: TorqueCommand, plant_k: int) -> str:
        """Why ``cmd`` is refused at the plant's period ``plant_k`` ("" when accepted); counts a refusal."""
        if not plant_k - self.lag <= cmd.k <= plant_k:
            with self._lock:
                self.rejected_window += 1
            return (
                f"TorqueCommand.k: period {cmd.k} outside the plant's window [{plant_k - self.lag}, {plant_k}] "
                f"({cmd.arm})"
            )
        return ""

    def check(self, cmd: TorqueCommand, plant_k: int) -> None:
        """:meth:`verdict` as an inbox check: raises MessageError when ``cmd`` is refused."""
        reason = self.verdict(cmd, plant_k)
        if reason:
            raise MessageError(reason)


class TorquePair:
    """The torques the real-time plant holds: the newest blend of one control period.

    Starts with the start-up pair's torques (``k = -1``: any period's blend is newer) and takes each
    :class:`~services.plant.arbiter.Blend` the arbiter gives (:meth:`take`), which is complete for
    every arm of one period newer than the held one, so the hands never act on commands of
    different controller ticks, e.g. when arm 1's command of period ``k`` has arrived and arm 2's
    is still on the way. ``tau``: one (6,) N m per arm, in row order.
    """

    def __init__(self, *cmds: TorqueCommand) -> None:
        self.tau: tuple = tuple(c.tau for c in cmds)
        self.k = -1
        """The held pair's period (-1: the start-up pair, whatever its periods)."""
        self.shares: tuple[float, ...] = (1.0,) + (0.0,) * (len(CONTROLLERS) - 1)
        """The held pair's shares per controller (:data:`~shared.processes.CONTROLLERS`)."""

    @classmethod
    def of_blend(cls, blend: Blend) -> TorquePair:
        """The pair held from a first blend (no start-up pair: lockstep and the in-process run)."""
        pair = cls.__new__(cls)
        pair.take(blend)
        return pair

    def take(self, blend: Blend) -> None:
        self.tau, self.k, self.shares = blend.tau, blend.k, blend.shares


class Arrivals:
    """Commands in order of arrival with their receive times (ns, the plant's monotonic clock), for a
    loop that wakes once per control period and replays what each of its physics steps would have seen.

    ``add(t_ns, msg)`` is called on a Zenoh thread (one per subscriber: arrivals of one key come in
    order), ``until(cut_ns)`` by the loop: it removes and returns, oldest first, every arrival received
    at or before ``cut_ns``. A deque's append and popleft are atomic, so no lock is needed.
    """

    def __init__(self) -> None:
        self._q: deque = deque()

    def add(self, t_ns: int, msg: object) -> None:
        self._q.append((t_ns, msg))

    def until(self, cut_ns: int) -> list:
        q, out = self._q, []
        while q and q[0][0] <= cut_ns:
            out.append(q.popleft())
        return out

    def __len__(self) -> int:
        return len(self._q)
