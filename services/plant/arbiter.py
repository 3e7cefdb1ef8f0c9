"""Whom the plant obeys between controller processes: slots, epochs, shares, the blend and the events.

Pure (no I/O, no clock): the plant's loop hands :class:`Arbiter` every torque command that passed the
period window (:class:`~services.plant.command_gate.CommandGate`) with its sender's name and receive
time, asks it at every physics step for the blend to apply and at every end of period for the authority
decisions, and publishes :meth:`Arbiter.authority_fields` as the :class:`~shared.messages.Authority`.

Promises:

* **Slots**: one per name of :data:`~shared.processes.CONTROLLERS`, each bound to one process epoch
  (the start-up pair, :meth:`Arbiter.start`; the standby's first share-0 command).
* **Shares**: a command whose share differs from :func:`shared.authority.share_of` of the authority
  in force at its period is refused; :attr:`Arbiter.refused` counts each refusal by reason
  (:data:`REFUSALS`).
* **The blend** (:meth:`Arbiter.blend`): a period's commands are applied once every controller with a
  share > 0 has every arm's command in, summed; a blend whose shares do not sum to the schedule's total
  is never applied (no split brain). With one controller: every arm's newest command of one newer period.
* **Events** (:data:`~shared.messages.AUTHORITY_EVENTS`, in :attr:`Arbiter.events`): ``start``,
  ``swap`` / ``swap_refused``, ``swap_done``, ``failover``, ``rejoin``, ``restart``; a change of who
  commands carries its kind (:data:`~shared.authority.CHANGE_KINDS`: crash, stall, swap).
* **Gone or late** (:meth:`Arbiter._needed`): a gone process (:meth:`Arbiter.gone`, its liveliness
  token lost) fails over at its first missing period; a late one is ridden through for
  :data:`STALL_RIDE_THROUGH_S`, longer after a failover (:data:`HYSTERESIS_FACTOR`), so stalls never
  flap authority.

The rules with their figures: docs/switching.md and docs/faults.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from shared.arms import Arm
from shared.authority import SHARE_TOLERANCE, SWAP_LEAD_PERIODS, Schedule, share_of, swap_schedule
from shared.errors import ConfigError
from shared.messages import Authority, GripCommand, TorqueCommand
from shared.processes import CONTROLLERS
from shared.records import AuthorityEvent

Received = tuple[TorqueCommand, int]
"""A command with its receive time (ns, the plant's monotonic clock)."""

PRIMARY = CONTROLLERS[0]
"""The controller the start-up pair binds as active."""

REFUSALS = ("epoch", "share", "demoted", "grip_epoch", "sum")
"""The reasons :attr:`Arbiter.refused` counts."""

IN_STEP_PERIODS = 2
"""A standby is in step for a swap when its commands of this many periods before the decision are in
(at the decision its newest may still be on the way: a swap at 6 s was once refused for that)."""

STALL_RIDE_THROUGH_S = 0.030
"""A controller that is only late (its process still holds its liveliness token) fails over once its
commands of this long of periods (10 at 3 ms) are missing while the other's are in, within one run of
its consecutive missing periods: the leader, and during a swap either party; meanwhile the plant holds
the last complete blend (zero-order hold, as it does with one controller). Why 30 ms: this guest's own
hiccups are 3-7 ms (3 ms loop p99.9 3.4 ms with both cores burnt, a paced round trip's max 7.0 ms, a GC
4.6 ms, the GIL switch 5 ms; a 6 ms stall flapped the former 2-period rule 9 times), and the host's
preemption stalls of a vCPU run 2-50 ms (the development hosts' baseline notes), so 30 ms rides through
4x the former and most of the latter; a true stall is failed over at 30 ms and its takeover applied a
period later (33 ms), a third of the plant's torque watchdog (:attr:`~shared.config.RunConfig.watchdog_s`,
100 ms), which leaves the new leader 67 ms to land its first command before the arms are held (measured
beside two busy loops: docs/faults.md). Counted in the plant's periods, not wall time: a stall of the
whole VM stops the plant's clock too and is no lateness.

Why only the periods the other commanded: a gap of both is no lateness of one against the other. Beside
two busy loops the plant's period messages once reached neither controller for 45 ms (both logged their
joint state stale, the plant's steps on time); the standby's came back 9 periods before the leader's,
and a count of every missing period failed the leader over to it then (a failover in a run meant to have
none). A gap of both costs the ride-through nothing, so its bound is the watchdog's: a stall that begins
with a gap of both is failed over 30 ms after the other's commands come again."""

HYSTERESIS_FACTOR = 2
"""During :data:`HYSTERESIS_WINDOW_S` after a failover, the new leader is failed over for lateness only
past this many times :data:`STALL_RIDE_THROUGH_S` (60 ms, 20 periods): the stall that just failed the
other over says the host is loaded, and the one that stalled now rejoins as the standby, so a second
30 ms stall handing authority back would flap. Why 2, not more: a true stall of the new leader then
takes over at 63 ms, still 37 ms short of the 100 ms watchdog; 3 (93 ms) would race it."""

HYSTERESIS_WINDOW_S = 2.0
"""How long after a failover (sim s, 667 periods at 3 ms) :data:`HYSTERESIS_FACTOR` holds for the new
leader. The load that stalls one controller comes in bursts that stall the other (the issue's run
flapped 9 times from 0.95 s); the window's cost is small, a true stall of the new leader in it held
30 ms longer, still under the watchdog. A crash (:meth:`Arbiter.gone`) is never held by it."""

CRASH_MISSED_PERIODS = 1
"""A leader whose process is gone fails over at the end of its first missing period: nothing of it can
come any more. Its liveliness token's DELETE arrives 1.6 ms after a ``kill -9`` on an idle host
(the development hosts' baseline notes), median 8.4 ms, max 12.3 ms beside five other busy processes (load
5.7, 15 kills); the new leader's first command is applied one period after the decision, so
``k_takeover - k_missing`` is 1, or 2-3 when the DELETE came a period or two after the first missing
command's judgement: within the 3 periods asked."""


@dataclass
class Slot:
    """One controller name's state at the plant: its bound epoch (None: unbound), its newest accepted
    command per arm with the receive time (ns, plant clock), when its bound process was last heard
    (any command of its epoch, accepted or not), whether a failover demoted it and whether its process
    is gone (:meth:`Arbiter.gone`)."""

    name: str
    n_arms: int = 2
    epoch: int | None = None
    newest: list[Received | None] = field(default_factory=list)
    t_heard_ns: int = 0
    demoted: bool = False
    gone: bool = False

    def __post_init__(self) -> None:
        self.newest = [None] * self.n_arms

    def has(self, k: int) -> bool:
        """Whether every arm's command of period ``k`` (or newer) is in."""
        return all(c is not None and c[0].k >= k for c in self.newest)

    def rebind(self, epoch: int, t_ns: int) -> None:
        self.epoch, self.newest, self.t_heard_ns = epoch, [None] * self.n_arms, t_ns
        self.demoted = self.gone = False


@dataclass(frozen=True)
class Blend:
    """The torques of period ``k`` to apply: ``tau`` (one (6,) N m per arm, in row order), the sum of the
    obeyed commands of ``k``; ``shares`` per :data:`~shared.processes.CONTROLLERS` (0 for a controller
    not in it); ``timing``: the command (and its receive time) of the largest share that arrived
    last, for the plant's round-trip figures."""

    k: int
    tau: tuple[np.ndarray, ...]
    shares: tuple[float, ...]
    timing: Received


def _authority(**fields: Any) -> Authority:
    """An Authority as the arbiter's state (header zeroed: the service stamps the message it sends)."""
    return Authority(seq=0, t_sim_s=0.0, t_mono_ns=0, epoch=0, **fields)


class Arbiter:
    """The plant's authority rules (see the module docstring).

    ``period_s``: the control period (s), for the swap schedule; ``watchdog_ns``: the silence (ns) after
    which another epoch on a slot that is not active is a *restart*; ``lag``: the command window in
    periods (how far back the authority history must reach); ``certify(from, to)``: why the blend of the
    two controllers is not certified ("" when it is), answered at once (the service computes it at
    start-up); ``n_arms``: the rig's arms (a blend holds every arm's command of one period). Call
    :meth:`start` before anything else.
    """

    def __init__(
        self,
        period_s: float,
        watchdog_ns: int,
        lag: int,
        certify: Callable[[str, str], str],
        schedule: Callable[[int, float, float], Schedule] = swap_schedule,
        n_arms: int = 2,
    ) -> None:
        self.period_s, self.watchdog_ns, self.lag, self._certify = period_s, watchdog_ns, lag, certify
        self.n_arms = n_arms
        self.schedule = schedule
        """A swap's share schedule of ``(k0, omega, period_s)``: the DBF's (the in-process run's baselines:
        :func:`shared.authority.schedule_of`)."""
        self.slots = {name: Slot(name, n_arms) for name in CONTROLLERS}
        self.refused = dict.fromkeys(REFUSALS, 0)
        self.events: list[dict[str, Any]] = []
        """Every event: t_sim_s, k, event, active, active_epoch, standby, standby_epoch, reason (failover:
        k_missing, k_takeover; swap: swap_k0, swap_to, omega, done_k; swap and swap_refused: request_id)."""
        self.history: list[Authority] = []
        """The authority in force from each one's ``k`` on, oldest first (pruned to the command window)."""
        self.changes = 0
        """Counts every change of the authority (events and the standby's binding): publish when it moves."""
        self._fresh_ns = [0] * n_arms
        self._missed = dict.fromkeys(CONTROLLERS, 0)
        """Consecutive ends of period at which each controller's commands of that period were missing."""
        self._outrun = dict.fromkeys(CONTROLLERS, 0)
        """Of :attr:`_missed`, the periods whose commands of the other controller were in: what fails a
        controller over (:data:`STALL_RIDE_THROUGH_S`)."""
        self._judged_k = -1
        """The newest period whose commands the failover rule has judged."""
        self.ride_periods = max(1, round(STALL_RIDE_THROUGH_S / period_s))
        """:data:`STALL_RIDE_THROUGH_S` in periods (10 at 3 ms)."""
        self._window_periods = round(HYSTERESIS_WINDOW_S / period_s)
        self._took_over: tuple[str, int] = ("", -1)
        """The controller the newest failover gave authority to and the period from which it holds."""
        self._dirty = False
        """Whether a command was accepted or the authority changed since the last :meth:`blend`."""

    # ----- state ----------------------------------------------------------------------------------

    @property
    def started(self) -> bool:
        return bool(self.history)

    @property
    def now(self) -> Authority:
        """The newest authority (what the plant announces)."""
        return self.history[-1]

    def authority_fields(self) -> dict[str, Any]:
        """The fields of the next :class:`~shared.messages.Authority` message (all but the header)."""
        a = self.now
        names = ("k", "active", "active_epoch", "standby", "standby_epoch", "swap_k0", "swap_to", "omega")
        return {n: getattr(a, n) for n in (*names, "event", "reason", "events", "request_id")}

    def in_force(self, k: int) -> Authority:
        """The authority in force at period ``k`` (the oldest kept one for a period before all)."""
        for a in reversed(self.history):
            if a.k <= k:
                return a
        return self.history[0]

    def expected_share(self, name: str, epoch: int, k: int) -> float:
        """The share controller ``name`` of ``epoch`` holds at period ``k`` by the authority in force then
        (with one authority in the history, it without the search: this runs for every command and step)."""
        h = self.history
        return share_of(h[-1] if len(h) == 1 else self.in_force(k), name, epoch, k, self.period_s, self.schedule)

    def _change(self, k: int, t_sim_s: float, event: str = "", **fields: Any) -> Authority:
        """Append the authority ``fields`` change to the history, valid from ``k`` (never before the newest),
        as ``event`` (counted and listed) or, with no event, as a change that keeps the last event."""
        prev = self.now
        if event:
            fields = {"event": event, "events": prev.events + 1, "request_id": -1, "reason": "", **fields}
        extra: dict[str, Any] = {n: fields.pop(n) for n in ("kind", "k_missing", "k_takeover", "done_k") if n in fields}
        a = replace(prev, k=max(prev.k, k), **fields)
        a._validate()
        self.history.append(a)
        self.changes += 1
        self._dirty = True
        if event:
            self.events.append(self._event_entry(a, t_sim_s, extra))
        return a

    def _event_entry(self, a: Authority, t_sim_s: float, extra: dict[str, Any]) -> dict[str, Any]:
        names = ("k", "event", "active", "active_epoch", "standby", "standby_epoch", "reason")
        entry = {"t_sim_s": t_sim_s, **{n: getattr(a, n) for n in names}, **extra}
        if a.event == "swap":
            entry.update(swap_k0=a.swap_k0, swap_to=a.swap_to, omega=a.omega)
        if a.event in ("swap", "swap_done"):
            entry["kind"] = "swap"
        if a.event in ("swap", "swap_refused"):
            entry["request_id"] = a.request_id
        return AuthorityEvent(**entry).as_dict()  # the one layout (shared.records.AuthorityEvent)

    def start(self, epoch: int, k: int, t_sim_s: float) -> None:
        """Bind ``controller`` to ``epoch`` (the start-up pair's) as the active, from period ``k``: event
        ``start``. A no-op once started."""
        if self.started:
            return
        self.slots[PRIMARY].epoch = epoch
        a = _authority(
            k=k,
            active=PRIMARY,
            active_epoch=epoch,
            standby="",
            standby_epoch=0,
            swap_k0=-1,
            swap_to="",
            omega=0.0,
            event="start",
            reason=f"the start-up pair of {PRIMARY} {epoch:#018x}",
            events=1,
            request_id=-1,
        )
        self.history.append(a)
        self.changes += 1
        self.events.append(self._event_entry(a, t_sim_s, {}))

    # ----- commands -------------------------------------------------------------------------------

    def admit(self, name: str, cmd: TorqueCommand, plant_k: int, t_ns: int) -> str:
        """Judge the torque command ``cmd`` of controller ``name`` received at ``t_ns`` (ns) while the plant
        is at period ``plant_k``: "" when accepted (it becomes the slot's newest for its arm), else the
        refusal's reason (counted). May bind the standby or be a ``rejoin`` or ``restart``."""
        slot = self.slots[name]
        t_sim_s = plant_k * self.period_s
        if slot.epoch is None:
            if abs(cmd.share) > SHARE_TOLERANCE:
                return self._refuse("share", f"{name}'s first command holds share {cmd.share:g}, not 0 ({cmd.arm})")
            slot.rebind(cmd.epoch, t_ns)
            self._change(plant_k, t_sim_s, standby=name, standby_epoch=cmd.epoch)
        elif cmd.epoch != slot.epoch:
            reason = self._restart(slot, cmd, plant_k, t_ns)
            if reason:
                return self._refuse("epoch", reason)
        slot.t_heard_ns = t_ns
        if slot.demoted:
            if cmd.share > SHARE_TOLERANCE:
                return self._refuse("demoted", f"{name} was demoted by a failover; its share {cmd.share:g} refused")
            slot.demoted = False
            self._change(
                plant_k, t_sim_s, "rejoin", standby=name, standby_epoch=slot.epoch, reason=f"{name} back as standby"
            )
        expected = self.expected_share(name, cmd.epoch, cmd.k)
        if abs(cmd.share - expected) > SHARE_TOLERANCE:
            return self._refuse(
                "share",
                f"{name}'s command of period {cmd.k} holds share {cmd.share!r}, expected {expected!r} ({cmd.arm})",
            )
        held = slot.newest[cmd.arm]
        if held is None or cmd.k >= held[0].k:
            slot.newest[cmd.arm] = (cmd, t_ns)
            self._dirty = True
        if cmd.share > 0.0:
            self._fresh_ns[cmd.arm] = max(self._fresh_ns[cmd.arm], t_ns)
        return ""

    def _restart(self, slot: Slot, cmd: TorqueCommand, plant_k: int, t_ns: int) -> str:
        """Why another epoch on ``slot`` is not a restart ("" when it is: the slot is rebound as standby)."""
        name = slot.name
        if name == self.now.active:
            why = "the active controller"
        elif t_ns - slot.t_heard_ns <= self.watchdog_ns:
            why = f"its process {slot.epoch:#018x} was heard {(t_ns - slot.t_heard_ns) * 1e-6:.1f} ms ago"
        elif abs(cmd.share) > SHARE_TOLERANCE:
            why = f"a restart begins with share 0, got {cmd.share:g}"
        else:
            old = slot.epoch
            slot.rebind(cmd.epoch, t_ns)
            self._change(
                plant_k,
                plant_k * self.period_s,
                "restart",
                standby=name,
                standby_epoch=cmd.epoch,
                reason=f"{name} restarted: {old:#018x} -> {cmd.epoch:#018x}",
            )
            return ""
        return f"TorqueCommand.epoch: {cmd.epoch:#018x} is not {name}'s ({slot.epoch:#018x}; {why}; {cmd.arm})"

    def _refuse(self, reason: str, text: str) -> str:
        self.refused[reason] += 1
        return text

    def grip_verdict(self, name: str, cmd: GripCommand) -> str:
        """Why the grip command ``cmd`` of controller ``name`` is refused ("" when obeyed): only the active's
        epoch is; before :meth:`start` every grip is (lockstep: a grip of period 0 precedes the first pair)."""
        if not self.started or (name == self.now.active and cmd.epoch == self.now.active_epoch):
            return ""
        self.refused["grip_epoch"] += 1
        return (
            f"GripCommand.epoch: {name} {cmd.epoch:#018x} is not the active controller the plant obeys "
            f"({self.now.active} {self.now.active_epoch:#018x}; {cmd.arm} {'close' if cmd.close else 'open'}, "
            f"request {cmd.request_id})"
        )

    def gone(self, name: str) -> bool:
        """Controller ``name``'s process is gone (the service heard its liveliness token's DELETE): its
        slot's bound epoch fails over at its first missing period (:data:`CRASH_MISSED_PERIODS`) instead of
        being ridden through, and is never failed over to. Whether a bound process was marked (an unbound
        slot has none; a restart's new epoch clears the mark)."""
        slot = self.slots[name]
        if slot.epoch is None:
            return False
        slot.gone = True
        return True

    def alive(self, name: str) -> bool:
        """Controller ``name``'s liveliness token is (back) there: a process that was marked :meth:`gone`
        while it lived on (its session lost for a partition longer than the lease, then reconnected) may be
        failed over to again. Whether a mark was cleared (a new epoch's commands rebind the slot anyway)."""
        slot = self.slots[name]
        was, slot.gone = slot.gone, False
        return was

    def fresh_ns(self, arm: Arm) -> int:
        """When the newest accepted command with share > 0 of ``arm`` came (ns; 0: none): the watchdog's input."""
        return self._fresh_ns[arm]

    # ----- the blend ------------------------------------------------------------------------------

    def _counts(self, slot: Slot, k: int) -> bool:
        return slot.epoch is not None and self.expected_share(slot.name, slot.epoch, k) > 0.0

    def _total(self, k: int) -> float:
        """What the shares of period ``k`` sum to by the authority in force: 1 (the ``both`` baseline's 2)."""
        a = self.history[-1] if len(self.history) == 1 else self.in_force(k)
        if a.swap_k0 < 0 or k < a.swap_k0:
            return 1.0
        return sum(self.schedule(a.swap_k0, a.omega, self.period_s).shares(k))

    def blend(self, after_k: int) -> Blend | None:
        """The pair to apply if there is a complete blend of a period newer than ``after_k`` (see the module
        docstring), else None; None at once when nothing was accepted and nothing changed since the last
        call (the caller's ``after_k`` is its held pair's, which only this moves). Books a failover's
        ``k_takeover`` when the blend holds the new leader's share 1."""
        if not self._dirty:
            return None
        self._dirty = False
        ks = [c[0].k for s in self.slots.values() for c in s.newest if c is not None and self._counts(s, c[0].k)]
        k = max(ks, default=-1)
        if k <= after_k:
            return None
        parts: dict[str, list[Received]] = {}
        for s in self.slots.values():
            if self._counts(s, k):
                if any(c is None or c[0].k != k for c in s.newest):
                    return None
                parts[s.name] = s.newest  # type: ignore[assignment]  # every arm's, none None
        shares = tuple(parts[n][0][0].share if n in parts else 0.0 for n in CONTROLLERS)
        if abs(sum(shares) - self._total(k)) > SHARE_TOLERANCE:
            self.refused["sum"] += 1
            return None
        tau = tuple(_sum_tau([p[i][0].tau for p in parts.values()]) for i in range(self.n_arms))
        lead = max(parts.values(), key=lambda p: p[0][0].share)
        self._book_takeover(k, parts)
        return Blend(k=k, tau=tau, shares=shares, timing=max(lead, key=lambda c: c[1]))

    def _book_takeover(self, k: int, parts: dict[str, list[Received]]) -> None:
        last = next((e for e in reversed(self.events) if e["event"] == "failover"), None)
        if last is None or last["k_takeover"] >= 0 or k <= last["k_missing"]:
            return
        lead = parts.get(last["active"])
        if lead is not None and abs(lead[0][0].share - 1.0) <= SHARE_TOLERANCE:
            last["k_takeover"] = k

    # ----- end of period ----------------------------------------------------------------------------

    def end_of_period(self, k: int, t_sim_s: float, due_k: int | None = None) -> None:
        """The decisions at the plant's wake-up that ends period ``k`` (sim time ``t_sim_s``): a
        ``failover`` (the leader's, or during a swap either party's, commands missing while the other's
        are in: the other holds everything from ``k + 1``), judged for every period up to ``due_k`` not
        judged yet (default ``k``; the service passes the newest period whose readings left a whole
        period ago, so a period the plant ran late and short is not judged before its commands could
        come), else a ``swap_done`` when the swap's ``done_k`` is ``k + 1``; then the history is pruned
        to the command window."""
        due_k = k if due_k is None else due_k
        for j in range(max(self._judged_k + 1, due_k - self.lag), due_k + 1):
            self._judged_k = j
            if self._judge(j, k, t_sim_s):
                break
        a = self.now
        done_k = self.schedule(a.swap_k0, a.omega, self.period_s).done_k if a.swap_k0 >= 0 else None
        if done_k is not None and k + 1 >= done_k:
            self._change(
                k + 1,
                t_sim_s,
                "swap_done",
                active=a.swap_to,
                active_epoch=a.standby_epoch,
                standby=a.active,
                standby_epoch=a.active_epoch,
                swap_k0=-1,
                swap_to="",
                omega=0.0,
                reason=f"{a.swap_to} holds all authority",
            )
        while len(self.history) > 1 and self.history[1].k <= k - self.lag:
            del self.history[0]

    def _judge(self, j: int, k: int, t_sim_s: float) -> bool:
        """Whether period ``j``'s commands make a failover (decided at the end of period ``k``)."""
        a = self.now
        if a.swap_k0 >= 0 and j >= a.swap_k0:  # the incoming one is judged from the swap's first period on
            s_from, s_to = self.schedule(a.swap_k0, a.omega, self.period_s).shares(j)
            lead, minor = (a.active, a.swap_to) if s_from >= s_to else (a.swap_to, a.active)
            return self._failover(j, k, t_sim_s, lead, minor) or self._failover(j, k, t_sim_s, minor, lead)
        standby = a.swap_to if a.swap_k0 >= 0 else a.standby
        for name in self._missed:  # only the leader is judged: a count of another's starts afresh
            if name != a.active:
                self._missed[name] = self._outrun[name] = 0
        return bool(standby) and self._failover(j, k, t_sim_s, a.active, standby)

    def _needed(self, lost: Slot, j: int) -> tuple[int, str]:
        """How many consecutive missing periods up to ``j`` fail ``lost`` over, and the failover's kind: a
        gone process :data:`CRASH_MISSED_PERIODS` (``crash``); a late one (``stall``)
        :data:`STALL_RIDE_THROUGH_S` in periods, times :data:`HYSTERESIS_FACTOR` for the one the newest
        failover gave authority to, within :data:`HYSTERESIS_WINDOW_S` of it."""
        if lost.gone:
            return CRASH_MISSED_PERIODS, "crash"
        name, k_from = self._took_over
        if name == lost.name and j < k_from + self._window_periods:
            return HYSTERESIS_FACTOR * self.ride_periods, "stall"
        return self.ride_periods, "stall"

    def _failover(self, j: int, k: int, t_sim_s: float, lost: str, other: str) -> bool:
        """Fail over from ``lost`` to ``other`` when, in ``lost``'s run of consecutive missing periods up to
        ``j``, :meth:`_needed` periods had ``other``'s commands in, ``j``'s among them (and ``other``'s
        process is not gone); the new authority holds from ``k + 1``. A period neither commanded is counted
        as missing (``k_missing``) but does not bring the failover nearer."""
        s_lost, s_other = self.slots[lost], self.slots[other]
        if s_lost.has(j):
            self._missed[lost] = self._outrun[lost] = 0
            return False
        self._missed[lost] += 1
        if not s_other.has(j) or s_other.epoch is None or s_other.gone:
            return False
        self._outrun[lost] += 1
        missed, outrun = self._missed[lost], self._outrun[lost]
        needed, kind = self._needed(s_lost, j)
        if outrun < needed:
            return False
        self._missed[lost] = self._outrun[lost] = 0
        s_lost.demoted = True
        self._took_over = (other, k + 1)
        k_missing = j - missed + 1
        if kind == "crash":
            why = f"crash: {lost}'s process is gone (liveliness token lost) and its commands of periods"
        else:
            both = "" if outrun == missed else f" ({(missed - outrun) * self.period_s * 1e3:.0f} ms of it neither's)"
            why = f"stall: {lost} late {missed * self.period_s * 1e3:.0f} ms{both}, no command of periods"
        self._change(
            k + 1,
            t_sim_s,
            "failover",
            active=other,
            active_epoch=s_other.epoch,
            standby="",
            standby_epoch=0,
            swap_k0=-1,
            swap_to="",
            omega=0.0,
            kind=kind,
            k_missing=k_missing,
            k_takeover=-1,
            reason=f"{why} {k_missing}..{j} missing while {other}'s came; {other} takes over",
        )
        return True

    def request_swap(self, k: int, t_sim_s: float, to: str, omega: float, request_id: int = -1) -> str:
        """A planned swap to ``to`` asked at the wake-up that ends period ``k``: begun from ``k + 2``
        (:data:`SWAP_LEAD_PERIODS`; event ``swap``, "" returned) or refused (event ``swap_refused``, its
        reason returned)."""
        a = self.now
        reason = self._swap_refusal(k, to)
        if not reason:
            try:
                done_k = self.schedule(k + SWAP_LEAD_PERIODS, omega, self.period_s).done_k
            except ConfigError as exc:
                reason = str(exc)
        if reason:
            self._change(k + 1, t_sim_s, "swap_refused", reason=reason, request_id=request_id)
            return reason
        self._change(
            k + 1,
            t_sim_s,
            "swap",
            swap_k0=k + SWAP_LEAD_PERIODS,
            swap_to=to,
            omega=omega,
            request_id=request_id,
            done_k=done_k,
            reason=f"{a.active} -> {to} by DBF, omega {omega:g} 1/s",
        )
        return ""

    def swap_blocker(self, k: int, to: str) -> str:
        """Why a swap to ``to`` cannot begin at the end of period ``k`` for now ("" when it may be asked):
        a swap under way, no bound standby ``to`` (after a failover, until it rejoins), not in step. Not
        the certificate, which is for good."""
        a = self.now
        if a.swap_k0 >= 0:
            return f"a swap to {a.swap_to} is under way (from period {a.swap_k0})"
        if to == a.active:
            return f"{to} is already the active controller"
        if a.standby != to:
            return f"{to} is not a bound standby (standby: {a.standby or 'none'})"
        if not self.slots[to].has(k - IN_STEP_PERIODS):
            return f"{to} is not in step: its commands of period {k - IN_STEP_PERIODS} are not in"
        return ""

    def _swap_refusal(self, k: int, to: str) -> str:
        return self.swap_blocker(k, to) or self._certify(self.now.active, to)


def _sum_tau(taus: list[np.ndarray]) -> np.ndarray:
    """The sum of the controllers' torques (N m, (6,)); one controller's own array unchanged (bit for bit)."""
    out = taus[0]
    for t in taus[1:]:
        out = out + t
    return out
