"""The plant's arbiter between controller processes, pure (no processes, no clock): slots bound to
epochs, every command's share checked against the plant's own schedule, the blend of one period
(complete, summing to 1), planned swaps (refused without a standby or a certificate), failover on a
missing leader command, a demoted controller's rejoin, a restart, and a forger's epoch refused."""

from __future__ import annotations

import numpy as np
import pytest

from services.plant.arbiter import MINOR_MISSED_PERIODS, Arbiter
from shared.arms import ARMS, Arm
from shared.authority import SHARE_TOLERANCE, share_of, swap_schedule
from shared.config import DEFAULTS
from shared.messages import Authority, GripCommand, TorqueCommand

T = DEFAULTS.period_s
MS = 1_000_000
WATCHDOG_NS = 100 * MS
LAG = 34
A, B = 0xA, 0xB
"""The epochs of the two controller processes, ``controller`` and ``standby``."""
OMEGA = 5.0
"""A fast flow (1/s): a swap of ~100 periods, so a test runs it to the end."""


def _cmd(arm: Arm, k: int, value: float, epoch: int, share: float = 1.0) -> TorqueCommand:
    return TorqueCommand(
        seq=k, t_sim_s=k * T, arm=arm, k=k, tau=np.full(6, value * share), share=share, epoch=epoch, t_mono_ns=0
    )


class Rig:
    """An arbiter and a made-up clock (1 period = 3 ms of receive time); :meth:`send` admits both arms'
    commands of one controller, with the share the plant expects unless given."""

    def __init__(self, certificate: str = "") -> None:
        self.asked: list[tuple[str, str]] = []
        self.arb = Arbiter(T, WATCHDOG_NS, LAG, self._certify)
        self.certificate = certificate
        self.k = 0
        self.held = -1

    def _certify(self, a: str, b: str) -> str:
        self.asked.append((a, b))
        return self.certificate

    def t_ns(self, k: int) -> int:
        return 10_000 * MS + k * 3 * MS + 1_500_000

    def share(self, name: str, epoch: int, k: int) -> float:
        return self.arb.expected_share(name, epoch, k)

    def send(self, name: str, epoch: int, k: int, value: float = 1.0, share: float | None = None) -> list[str]:
        s = self.share(name, epoch, k) if share is None else share
        return [self.arb.admit(name, _cmd(arm, k, value, epoch, s), self.k, self.t_ns(k)) for arm in ARMS]

    def apply(self):
        b = self.arb.blend(self.held)
        if b is not None:
            self.held = b.k
        return b

    def period(self, senders: dict[str, int], values: dict[str, float] | None = None):
        """One period ``self.k``: each of ``senders`` (name -> epoch) sends, the blend is taken, the
        period ends (the plant's decisions); returns the blend."""
        for name, epoch in senders.items():
            assert self.send(name, epoch, self.k, (values or {}).get(name, 1.0)) == ["", ""]
        b = self.apply()
        self.arb.end_of_period(self.k, (self.k + 1) * T)
        self.k += 1
        return b


def _started(certificate: str = "", standby: bool = True) -> Rig:
    rig = Rig(certificate)
    rig.arb.start(A, 0, 0.0)
    if standby:
        assert rig.send("standby", B, 0, share=0.0) == ["", ""]
    return rig


def test_start_binds_the_controller_as_active_and_the_standby_by_its_first_share_0_command():
    rig = Rig()
    rig.arb.start(A, 0, 0.0)
    rig.arb.start(0xBAD, 0, 0.0)  # bound once, for good
    a = rig.arb.now
    assert (a.active, a.active_epoch, a.standby, a.event, a.events) == ("controller", A, "", "start", 1)
    assert rig.send("standby", B, 0, share=1.0)[0].startswith("standby's first command holds share 1")
    assert rig.arb.refused["share"] == 2 and rig.arb.slots["standby"].epoch is None
    changes = rig.arb.changes
    assert rig.send("standby", B, 0, share=0.0) == ["", ""]
    a = rig.arb.now
    assert (a.standby, a.standby_epoch, a.event, a.events) == ("standby", B, "start", 1)  # a change, no event
    assert rig.arb.changes == changes + 1
    assert [e["event"] for e in rig.arb.events] == ["start"]
    fields = rig.arb.authority_fields()
    Authority(seq=0, t_sim_s=0.0, **fields)  # the message the plant sends is valid
    assert fields["active"] == "controller" and fields["swap_k0"] == -1


def test_a_forgers_other_epoch_is_refused_on_the_active_slot_and_on_a_live_standby():
    rig = _started()
    assert rig.send("controller", A, 0) == ["", ""]
    for name in ("controller", "standby"):
        for reason in rig.send(name, 0xF0, 0, share=0.0):
            assert reason.startswith(f"TorqueCommand.epoch: 0x00000000000000f0 is not {name}'s")
    assert rig.arb.refused["epoch"] == 4
    # a grip only from the active's epoch, on the active's key
    grip = GripCommand(seq=0, t_sim_s=0.0, arm=Arm.ARM1, close=False, request_id=1, epoch=0xF0)
    assert rig.arb.grip_verdict("controller", grip).startswith("GripCommand.epoch: controller 0x00000000000000f0")
    own = GripCommand(seq=0, t_sim_s=0.0, arm=Arm.ARM1, close=False, request_id=1, epoch=A)
    assert rig.arb.grip_verdict("controller", own) == ""
    assert (
        rig.arb.grip_verdict(
            "standby", GripCommand(seq=0, t_sim_s=0.0, arm=Arm.ARM1, close=True, request_id=2, epoch=B)
        )
        != ""
    )
    assert rig.arb.refused["grip_epoch"] == 2


def test_every_commands_share_is_checked_against_the_plants_own():
    rig = _started()
    assert rig.send("controller", A, 0, share=1.0 - 2 * SHARE_TOLERANCE)[0].startswith(
        "controller's command of period 0 holds share"
    )
    assert rig.send("standby", B, 0, share=0.5)[1].endswith("expected 0.0 (arm2)")
    assert rig.send("controller", A, 0, share=1.0 - SHARE_TOLERANCE / 2) == ["", ""]  # rounding only
    assert rig.arb.refused["share"] == 4


def test_the_blend_waits_for_both_arms_of_one_period_and_is_the_single_controllers_pair():
    rig = _started(standby=False)
    arb = rig.arb
    for arm in ARMS:
        arb.admit("controller", _cmd(arm, 0, 1.0 + arm, A), 0, 0)
    b = arb.blend(-1)
    assert b is not None and b.k == 0 and (b.tau[0][0], b.tau[1][0]) == (1.0, 2.0) and b.shares == (1.0, 0.0)
    assert arb.blend(0) is None  # the same pair again: nothing newer
    arb.admit("controller", _cmd(Arm.ARM1, 1, 10.0, A), 1, 1)
    assert arb.blend(0) is None  # arm 2's command of period 1 is not in: keep period 0 for both hands
    c2 = _cmd(Arm.ARM2, 1, 20.0, A)
    arb.admit("controller", c2, 1, 2)
    b = arb.blend(0)
    assert b is not None and b.k == 1 and b.tau[1] is c2.tau  # one controller's torques, the very array
    assert b.timing == (c2, 2)  # the command that completed the pair, for the loop's timing
    arb.admit("controller", _cmd(Arm.ARM1, 0, 5.0, A), 1, 3)  # an older one after: never held
    assert arb.blend(1) is None and arb.slots["controller"].newest[0][0].k == 1


def _swap(rig: Rig, to: str = "standby") -> None:
    assert rig.period({"controller": A, "standby": B}) is not None
    assert rig.arb.request_swap(rig.k - 1, rig.k * T, to, OMEGA, request_id=4) == ""


def test_a_swap_follows_the_schedule_with_complete_blends_summing_to_1_until_swap_done():
    rig = _started()
    _swap(rig)
    a = rig.arb.now
    k0, done_k = rig.k + 1, swap_schedule(rig.k + 1, OMEGA, T).done_k
    assert (a.event, a.swap_k0, a.swap_to, a.omega, a.request_id) == ("swap", k0, "standby", OMEGA, 4)
    assert rig.arb.events[-1]["done_k"] == done_k and rig.asked == [("controller", "standby")]
    sched = swap_schedule(k0, OMEGA, T)
    while rig.k < done_k + 3:
        k = rig.k
        b = rig.period({"controller": A, "standby": B}, {"controller": 1.0, "standby": 3.0})
        assert b is not None and b.k == k
        want = sched.shares(k)
        assert b.shares == pytest.approx(want, abs=1e-15) and abs(sum(b.shares) - 1.0) <= SHARE_TOLERANCE
        np.testing.assert_allclose(b.tau[0], np.full(6, want[0] * 1.0 + want[1] * 3.0), rtol=1e-12)
    assert sched.shares(k0 + 1)[1] > 0.0  # the standby took a part from k0 + 1
    a = rig.arb.now
    assert (a.active, a.active_epoch, a.standby, a.standby_epoch, a.swap_k0) == ("standby", B, "controller", A, -1)
    assert [e["event"] for e in rig.arb.events] == ["start", "swap", "swap_done"]
    assert rig.arb.events[-1]["k"] == done_k
    assert rig.share("controller", A, rig.k) == 0.0 and rig.share("standby", B, rig.k) == 1.0
    assert sum(rig.arb.refused.values()) == 0
    # and back the same way
    assert rig.arb.request_swap(rig.k - 1, rig.k * T, "controller", OMEGA) == ""
    assert rig.arb.now.active == "standby" and rig.arb.now.swap_to == "controller"


def _mid_swap(periods: int) -> Rig:
    """Both controllers in step, a swap begun and ``periods`` periods of it run."""
    rig = _started()
    _swap(rig)
    for _ in range(periods):
        rig.period({"controller": A, "standby": B})
    return rig


def test_a_blend_that_lacks_one_partys_commands_is_not_applied():
    rig = _mid_swap(5)
    k = rig.k
    assert rig.send("controller", A, k) == ["", ""]
    assert rig.arb.blend(rig.held) is None  # the standby's part of k is not in: no blend
    assert rig.send("standby", B, k) == ["", ""]
    b = rig.apply()
    assert b is not None and b.k == k and 0.0 < b.shares[1] < 1.0


def test_a_swap_is_refused_without_a_standby_in_step_under_way_or_certified():
    rig = _started(standby=False)
    rig.period({"controller": A})
    assert rig.arb.request_swap(rig.k - 1, 0.0, "standby", OMEGA, 1) == "standby is not a bound standby (standby: none)"
    assert rig.arb.now.event == "swap_refused" and rig.arb.now.request_id == 1 and rig.arb.now.swap_k0 == -1
    assert rig.arb.request_swap(rig.k - 1, 0.0, "controller", OMEGA) == "controller is already the active controller"
    rig = _started(certificate="blend of paper and slow not certified: no common Lyapunov matrix")
    for _ in range(4):  # the standby's heartbeats of the last IN_STEP_PERIODS + 2 periods are missing
        rig.period({"controller": A})
    assert rig.arb.request_swap(rig.k - 1, 0.0, "standby", OMEGA).startswith("standby is not in step")
    for _ in range(3):
        rig.period({"controller": A, "standby": B})
    assert rig.arb.request_swap(rig.k - 1, 0.0, "standby", OMEGA).startswith("blend of paper and slow not certified")
    assert rig.arb.now.swap_k0 == -1 and rig.arb.events[-1]["event"] == "swap_refused"
    rig.certificate = ""
    assert rig.arb.request_swap(rig.k - 1, 0.0, "standby", OMEGA) == ""
    assert rig.arb.request_swap(rig.k - 1, 0.0, "standby", OMEGA).startswith("a swap to standby is under way")
    assert [e["event"] for e in rig.arb.events].count("swap_refused") == 3


def test_failover_when_the_leaders_command_is_missing_and_takeover_within_2_periods():
    rig = _started()
    for _ in range(3):
        rig.period({"controller": A, "standby": B})
    k_missing = rig.k
    assert rig.period({"standby": B}) is None  # the controller died: its command of k is missing
    assert rig.arb.now.event == "start"  # one missing period is a late tick, not yet a failover
    assert rig.period({"standby": B}) is None  # and of k + 1: it is gone
    a = rig.arb.now
    assert (a.event, a.k, a.active, a.active_epoch, a.standby) == ("failover", k_missing + 2, "standby", B, "")
    ev = rig.arb.events[-1]
    assert ev["k_missing"] == k_missing and ev["k_takeover"] == -1
    # the new leader computes k + 2 with share 1 (it learnt before the readings of t_{k+2})
    assert rig.share("standby", B, k_missing + 2) == 1.0 and rig.share("standby", B, k_missing + 1) == 0.0
    b = rig.period({"standby": B}, {"standby": 7.0})
    assert b is not None and b.k == k_missing + 2 and b.shares == (0.0, 1.0) and b.tau[0][0] == 7.0
    assert ev["k_takeover"] == k_missing + 2


def test_failover_during_a_swap_gives_all_authority_to_the_party_that_is_in():
    rig = _mid_swap(10)
    k = rig.k
    assert rig.arb.expected_share("standby", B, k) < 0.5  # the incoming one is the smaller party yet
    for _ in range(MINOR_MISSED_PERIODS - 1):  # it stalls mid-swap: the leader's blend is held meanwhile
        rig.period({"controller": A})
        assert rig.arb.now.event == "swap"
    rig.period({"controller": A})
    a = rig.arb.now
    assert (a.event, a.active, a.swap_k0, a.standby) == ("failover", "controller", -1, "")
    b = rig.period({"controller": A})
    assert b is not None and b.shares == (1.0, 0.0)
    assert rig.arb.events[-1]["k_takeover"] == k + MINOR_MISSED_PERIODS


def test_a_demoted_controller_is_refused_with_share_1_then_rejoins_with_share_0():
    rig = _started()
    rig.period({"controller": A, "standby": B})
    rig.period({"standby": B})  # the controller stopped (SIGSTOP): two periods missing, failover
    rig.period({"standby": B})
    rig.period({"standby": B})
    k = rig.k
    # continued, it still thinks it leads: its share-1 commands are refused and never applied
    assert all(r.startswith("controller was demoted by a failover") for r in rig.send("controller", A, k, 9.0, 1.0))
    assert rig.arb.refused["demoted"] == 2
    assert rig.send("standby", B, k, 1.0) == ["", ""]
    b = rig.apply()
    assert b is not None and b.shares == (0.0, 1.0) and b.tau[0][0] == 1.0
    # the Authority reaches it: share 0, its heartbeat: it is the standby again
    assert rig.send("controller", A, k, 9.0, 0.0) == ["", ""]
    a = rig.arb.now
    assert (a.event, a.active, a.standby, a.standby_epoch) == ("rejoin", "standby", "controller", A)
    assert rig.arb.blend(rig.held) is None  # a standby's heartbeat is never applied
    assert [e["event"] for e in rig.arb.events] == ["start", "failover", "rejoin"]


def test_restart_only_of_a_slot_that_is_not_active_and_silent_for_the_watchdog_limit():
    rig = _started()
    rig.period({"controller": A, "standby": B})
    k = rig.k
    new = 0xC
    # the standby's process restarted, but its old one was heard 3 ms ago: refused
    assert rig.send("standby", new, k, share=0.0)[0].endswith("was heard 3.0 ms ago; arm1)")
    later = k + 40  # 120 ms later, nothing from the old standby since
    reasons = [rig.arb.admit("standby", _cmd(arm, later, 0.0, new, 1.0), later, rig.t_ns(later)) for arm in ARMS]
    assert reasons[0].endswith("a restart begins with share 0, got 1; arm1)")
    assert rig.arb.admit("standby", _cmd(Arm.ARM1, later, 0.0, new, 0.0), later, rig.t_ns(later)) == ""
    a = rig.arb.now
    assert (a.event, a.standby, a.standby_epoch) == ("restart", "standby", new)
    assert rig.arb.slots["standby"].epoch == new
    # the active slot never restarts: a new controller process is refused however long the old was silent
    reason = rig.arb.admit("controller", _cmd(Arm.ARM1, later, 0.0, 0xD, 0.0), later, rig.t_ns(later + 100))
    assert "the active controller" in reason
    assert rig.arb.refused["epoch"] == 5


def test_share_of_the_history_judges_late_commands_by_the_authority_of_their_period():
    rig = _started()
    rig.period({"controller": A, "standby": B})
    rig.period({"standby": B})
    k = rig.k
    rig.period({"standby": B})  # failover at the end of k (missing since k - 1): from k + 1 the standby leads
    auth = rig.arb.in_force(k)
    assert share_of(auth, "controller", A, k, T) == 1.0 and rig.share("controller", A, k + 1) == 0.0
    assert rig.share("standby", B, k) == 0.0 and rig.share("standby", B, k + 1) == 1.0
