"""What a controller process makes of the plant's :class:`~shared.messages.Authority`: its share and
its role every period, and which grip requests it may send (pure: no I/O, no clock).

Every computed period ``k`` a controller publishes both arms' ``TorqueCommand(k)`` with
``share = sigma`` (:func:`shared.authority.share_of` on the newest Authority, its own name and
process epoch) and ``tau = sigma * its own output``; before any Authority arrived
:data:`DEFAULT_LEADER` holds 1 (unless it joins a running rig: :meth:`AuthorityFollower.joined`) and
any other 0. Only the leader sends grip commands.

:class:`AuthorityFollower` keeps the newest Authority it takes (the shell's inbox checks the plant
epoch first) and derives the role (:data:`ROLES`): ``active`` (named the leader), ``incoming`` (a
swap to it under way), ``standby`` (in shadow, share 0), ``demoted`` (it led and another is named
now; share 0 until the plant lists it as the standby again). An Authority whose ``events`` counter
is below the newest taken is not taken (:attr:`AuthorityFollower.stale`); one with ``events == 0``
says nothing. :class:`GripGate` decides which grip request goes out: a leader's at once, a shadow's
kept and sent once if authority reaches it while its sequence still awaits that request. The rules
and their reasons: docs/switching.md, "Roles, as a controller reads the Authority".
"""

from __future__ import annotations

from shared.arms import Arm
from shared.authority import share_of
from shared.messages import Authority
from shared.processes import PRIMARY_CONTROLLER

DEFAULT_LEADER = PRIMARY_CONTROLLER
"""Who leads before the plant's first Authority: the controller process that starts with authority."""

ROLES = ("active", "incoming", "standby", "demoted")
"""The roles of a controller process (:attr:`AuthorityFollower.role`)."""


class AuthorityFollower:
    """The share and role of controller ``name`` (process epoch ``epoch``) by the newest Authority
    taken (see the module docstring). ``period_s``: the control period (s), for a swap's schedule."""

    def __init__(self, name: str, epoch: int, period_s: float) -> None:
        self.name, self.epoch, self.period_s = name, epoch, period_s
        self.auth: Authority | None = None
        """The newest Authority taken (None: the default holds)."""
        self.stale = 0
        """Authority messages not taken because their ``events`` counter went back."""
        self.led = name == DEFAULT_LEADER
        """Whether this process has held the lead (by default or by an Authority)."""
        self.role = "active" if self.led else "standby"

    def joined(self, k: int) -> None:
        """The first period this process computes is ``k``: one that joins a running rig (``k > 0``:
        the plant starts its physics only on the first pair of :data:`DEFAULT_LEADER`, so a process that
        started with the rig begins at 0) does not hold the default lead before the plant's word."""
        if k > 0 and self.auth is None and self.role == "active":
            self.role, self.led = "standby", False

    @property
    def events(self) -> int:
        """The ``events`` counter of the newest Authority taken (0 before any)."""
        return self.auth.events if self.auth is not None else 0

    def take(self, auth: Authority | None) -> str:
        """Take ``auth`` (the inbox's newest; None or the same message: nothing new) unless older
        than the newest taken; returns the role it gives when that changed, else ""."""
        if auth is None or auth is self.auth or auth.events == 0:
            return ""
        if auth.events < self.events:
            self.stale += 1
            return ""
        self.auth = auth
        role = self._role(auth)
        self.led = self.led or role == "active"
        if role == self.role:
            return ""
        self.role = role
        return role

    def _role(self, auth: Authority) -> str:
        if auth.active == self.name and auth.active_epoch == self.epoch:
            return "active"
        if auth.swap_k0 >= 0 and auth.swap_to == self.name and auth.standby_epoch == self.epoch:
            return "incoming"
        if auth.standby == self.name and auth.standby_epoch == self.epoch:
            return "standby"
        return "demoted" if self.led else "standby"

    @property
    def leads(self) -> bool:
        """Whether this process leads now: it alone sends grip commands, and the plant's grip changes
        it did not expect are its faults (a shadow follows them)."""
        return self.role == "active"

    def share(self, k: int) -> float:
        """This process's share at period ``k``: :func:`~shared.authority.share_of` on the newest
        Authority; before any, 1 for :data:`DEFAULT_LEADER` and 0 for anyone else."""
        if self.auth is None:
            return 1.0 if self.role == "active" else 0.0
        return share_of(self.auth, self.name, self.epoch, k, self.period_s)


class GripGate:
    """Which grip request goes out this computed period (see the module docstring): :meth:`to_send`."""

    def __init__(self) -> None:
        self.unsent: tuple[Arm, bool] | None = None
        """The sequence's request made in shadow that its sequence still awaits (None: none)."""

    def to_send(
        self, request: tuple[Arm, bool] | None, awaited: tuple[Arm, bool] | None, leads: bool
    ) -> tuple[Arm, bool] | None:
        """The request to publish now: ``request`` (the step's new one, or None) when this process
        ``leads``; else the one made in shadow, once it leads while its sequence still ``awaits`` it
        (``Controller.awaited_grip``: the request the sequence waits to see answered, or None)."""
        if request is not None:
            if leads:
                self.unsent = None
                return request
            self.unsent = request
            return None
        if self.unsent is not None and self.unsent != awaited:
            self.unsent = None  # the sequence moved on (answered by the leader's grip, or timed out)
        if leads and self.unsent is not None:
            sent, self.unsent = self.unsent, None
            return sent
        return None
