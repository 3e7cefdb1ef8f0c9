"""Which torque commands the plant obeys: the period window, the controller epoch, the held pair.

Pure (no I/O, no clock): the plant service's Zenoh threads ask :class:`CommandGate` about
every decoded :class:`~shared.messages.TorqueCommand` with the plant's own period index, and
its loop offers the newest accepted commands to :class:`TorquePair`.
"""

from __future__ import annotations

import math
import threading
from collections import deque

from shared.errors import MessageError
from shared.messages import GripCommand, TorqueCommand


def lag_periods(watchdog_s: float, period_s: float) -> int:
    """How many periods a command may lag the plant's period: the watchdog limit in periods
    (rounded up), 34 at 100 ms / 3 ms. A command older than that is one the watchdog calls stale."""
    return math.ceil(watchdog_s / period_s - 1e-9)


class CommandGate:
    """The plant's acceptance rule for torque commands (the window and the epoch), with its counts.

    **Window**: a command of period ``k`` is accepted while the plant is at period ``plant_k``
    only if ``plant_k - lag <= k <= plant_k``. Why these bounds: the controller stamps its
    torques with the period of the readings it computed them from, and the plant publishes the
    readings of ``t_k`` only after its own index became ``k``, so a genuine command is never
    ahead of the plant (in real time the pair of ``k`` arrives ~1.5 ms after the readings of
    ``t_k`` left, while the plant is in period ``k``); it may lag when the controller or the host
    stalls, and such late commands are executed as before, up to ``lag`` periods (the watchdog
    limit, :func:`lag_periods`): older than that, the watchdog holds the arms anyway. A command
    from the future (a forged ``k = 2**62``, once held, locked the real controller out) or from
    the far past is refused and counted (``rejected_window``), never held.

    **Epoch**: once :meth:`bind` is given the epoch of the first torque pair the plant accepts
    (the controller's run), a command of any other epoch is refused and counted
    (``rejected_epoch``): a second controller, a restarted one or a forger is not obeyed.
    Before the binding every epoch is admitted (within the window).

    **Grips** (:meth:`grip_verdict`): a grip command is obeyed only from the bound controller
    epoch too; any other is refused and counted (``rejected_grip_epoch``). Why: a forged
    ``GripCommand(close=False)`` once opened the hand holding the base and the base fell freely. The
    plant asks at execution, in its own loop: in real time grips are executed only after the start-up
    pair bound the gate, so every grip is judged against the binding; in lockstep a grip of period 0
    can come before the first torque pair (the controller awaits the grip's answer before it sends
    its torques), so before the binding a grip is admitted, as a torque command is.

    :meth:`check` is called from two Zenoh threads (one per arm), hence the lock on the counts.
    """

    def __init__(self, lag: int) -> None:
        if lag < 0:
            raise ValueError(f"lag must be >= 0 periods, got {lag}")
        self.lag = lag
        self.epoch: int | None = None
        """The controller epoch the plant obeys (None until the first pair is accepted)."""
        self.rejected_window = 0
        self.rejected_epoch = 0
        self.rejected_grip_epoch = 0
        self._lock = threading.Lock()

    def obeys(self, epoch: int) -> bool:
        """The epoch rule of torques and grips alike: ``epoch`` is the bound controller's, or none is bound yet."""
        return self.epoch is None or epoch == self.epoch

    def verdict(self, cmd: TorqueCommand, plant_k: int) -> str:
        """Why ``cmd`` is refused at the plant's period ``plant_k`` ("" when accepted); counts a refusal."""
        if not plant_k - self.lag <= cmd.k <= plant_k:
            with self._lock:
                self.rejected_window += 1
            return (
                f"TorqueCommand.k: period {cmd.k} outside the plant's window [{plant_k - self.lag}, {plant_k}] "
                f"({cmd.arm})"
            )
        if not self.obeys(cmd.epoch):
            with self._lock:
                self.rejected_epoch += 1
            return (
                f"TorqueCommand.epoch: {cmd.epoch:#018x} is not the controller the plant obeys "
                f"({self.epoch:#018x}; {cmd.arm})"
            )
        return ""

    def grip_verdict(self, cmd: GripCommand) -> str:
        """Why the grip command ``cmd`` is refused ("" when obeyed): not of the bound epoch; counts a refusal."""
        if not self.obeys(cmd.epoch):
            with self._lock:
                self.rejected_grip_epoch += 1
            return (
                f"GripCommand.epoch: {cmd.epoch:#018x} is not the controller the plant obeys "
                f"({self.epoch:#018x}; {cmd.arm} {'close' if cmd.close else 'open'}, request {cmd.request_id})"
            )
        return ""

    def check(self, cmd: TorqueCommand, plant_k: int) -> None:
        """:meth:`verdict` as an inbox check: raises MessageError when ``cmd`` is refused."""
        reason = self.verdict(cmd, plant_k)
        if reason:
            raise MessageError(reason)

    def bind(self, epoch: int) -> None:
        """Obey only commands of ``epoch`` from now on (the first accepted pair's); a no-op once bound."""
        if self.epoch is None:
            self.epoch = epoch


class TorquePair:
    """The torques the real-time plant holds: both arms' commands of one control period.

    ``offer(cmd_arm1, cmd_arm2)`` switches to the two newest commands only when they are of
    the same period and epoch and that period is newer than the held one (True when it switched),
    so the hands never act on commands of different controller ticks, e.g. when arm 1's
    command of period ``k`` has arrived and arm 2's is still on the way. Only commands the
    :class:`CommandGate` accepted are offered, so a forged period index is never held.
    """

    def __init__(self, cmd_arm1: TorqueCommand, cmd_arm2: TorqueCommand) -> None:
        self.tau = (cmd_arm1.tau, cmd_arm2.tau)
        self.k = -1
        """The held pair's period (-1: the start-up pair, whatever its periods)."""

    def offer(self, cmd_arm1: TorqueCommand, cmd_arm2: TorqueCommand) -> bool:
        if cmd_arm1.k != cmd_arm2.k or cmd_arm1.k <= self.k or cmd_arm1.epoch != cmd_arm2.epoch:
            return False
        self.tau = (cmd_arm1.tau, cmd_arm2.tau)
        self.k = cmd_arm1.k
        return True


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
