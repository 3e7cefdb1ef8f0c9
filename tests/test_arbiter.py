"""The plant's arbiter between controller processes, pure (no processes, no clock): slots bound to
epochs, every command's share checked against the plant's own schedule, the blend of one period
(complete, summing to 1), planned swaps (refused without a standby or a certificate), failover on a
missing leader command, a demoted controller's rejoin, a restart, and a forger's epoch refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.plant.arbiter import Arbiter
from shared.arms import ARMS, Arm
from shared.authority import SHARE_TOLERANCE, share_of
from shared.config import DEFAULTS
from shared.messages import Authority, GripCommand, TorqueCommand

pytestmark = pytest.mark.unit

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


def _dbf_shares(i: int) -> tuple[float, float]:
    """``(sigma_from, sigma_to)`` of the 2x2 flow ``H0 = diag(1, 0)``, ``N = diag(0, 1)``, ``Omega_12 =
    OMEGA`` after ``i`` periods of 3 ms, in closed form (not the stepped flow under test): ``H = v v^T``
    with ``v = (cos phi, sin phi)`` gives ``phi' = OMEGA + sin(2 phi) / 2``, ``phi(0) = 0``, so
    ``tan phi = (r tan(r t / 2 + atan(1 / r)) - 1) / a`` (``a = 2 OMEGA``, ``r = sqrt(a^2 - 1)``) and
    ``sigma_to = sin^2 phi``, until ``phi = pi / 2``."""
    a = 2.0 * OMEGA
    r = math.sqrt(a * a - 1.0)
    x = r * (i * 0.003) / 2.0 + math.atan(1.0 / r)
    if x >= math.pi / 2.0:
        return 0.0, 1.0
    tan_phi = (r * math.tan(x) - 1.0) / a
    to = tan_phi**2 / (1.0 + tan_phi**2)
    return 1.0 - to, to


def test_a_swap_follows_the_schedule_with_complete_blends_summing_to_1_until_swap_done():
    """The shares against the flow's closed form (to 1e-5: the Lie midpoint step's error is 2e-6 at 3 ms),
    the swap done at the 97th period (the first whose outgoing share is below 1e-3), then (0, 1)."""
    assert T == 0.003 and OMEGA == 5.0
    assert _dbf_shares(96)[0] > 1.1e-3 and _dbf_shares(97)[0] < 0.9e-3
    assert _dbf_shares(50) == pytest.approx((0.4879, 0.5121), abs=1e-4)  # mid-swap: both hold about half
    rig = _started()
    _swap(rig)
    a = rig.arb.now
    k0 = rig.k + 1
    done_k = k0 + 97
    assert (a.event, a.swap_k0, a.swap_to, a.omega, a.request_id) == ("swap", k0, "standby", OMEGA, 4)
    assert rig.arb.events[-1]["done_k"] == done_k and rig.asked == [("controller", "standby")]
    mid = 0
    while rig.k < done_k + 3:
        k = rig.k
        b = rig.period({"controller": A, "standby": B}, {"controller": 1.0, "standby": 3.0})
        assert b is not None and b.k == k
        want = (1.0, 0.0) if k <= k0 else (0.0, 1.0) if k >= done_k else _dbf_shares(k - k0)
        assert b.shares == pytest.approx(want, abs=1e-5) and abs(sum(b.shares) - 1.0) <= SHARE_TOLERANCE
        if k >= done_k or k <= k0:
            assert b.shares == want  # exactly: one controller alone
        np.testing.assert_allclose(b.tau[0], np.full(6, b.shares[0] * 1.0 + b.shares[1] * 3.0), rtol=1e-12)
        np.testing.assert_allclose(b.tau[0], np.full(6, want[0] * 1.0 + want[1] * 3.0), atol=1e-4)
        mid += 0.1 < b.shares[1] < 0.9
    assert mid > 40  # a blend, not a switch: ~half the swap's 97 periods with both above 10 %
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


def test_a_gone_leader_fails_over_at_its_first_missing_period_and_the_standby_takes_over_in_1():
    """The crash path: the controller's liveliness token is lost (its process exited); its first missing
    period fails it over (kind crash), though a stall would be ridden through for 10 periods (30 ms)."""
    rig = _started()
    for _ in range(3):
        rig.period({"controller": A, "standby": B})
    k_missing = rig.k
    assert rig.arb.gone("controller")  # the service heard its token's DELETE
    assert rig.period({"standby": B}) is None  # its command of k is missing: at the end of k, the failover
    a = rig.arb.now
    assert (a.event, a.k, a.active, a.active_epoch, a.standby) == ("failover", k_missing + 1, "standby", B, "")
    assert a.reason.startswith("crash: controller's process is gone")
    ev = rig.arb.events[-1]
    assert (ev["kind"], ev["k_missing"], ev["k_takeover"]) == ("crash", k_missing, -1)
    # the new leader computes k + 1 with share 1 (it learnt before the readings of t_{k+1})
    assert rig.share("standby", B, k_missing + 1) == 1.0 and rig.share("standby", B, k_missing) == 0.0
    b = rig.period({"standby": B}, {"standby": 7.0})
    assert b is not None and b.k == k_missing + 1 and b.shares == (0.0, 1.0) and b.tau[0][0] == 7.0
    assert ev["k_takeover"] - ev["k_missing"] == 1  # within the 3 periods asked of a crash


def test_failover_during_a_swap_gives_all_authority_to_the_party_that_is_in():
    rig = _mid_swap(10)
    k = rig.k
    assert rig.arb.expected_share("standby", B, k) < 0.5  # the incoming one is the smaller party yet
    held = rig.held
    for _ in range(9):  # it stalls mid-swap 9 periods (27 ms): ridden through, the last complete blend held
        assert rig.period({"controller": A}) is None
        assert rig.arb.now.event == "swap" and rig.held == held
    rig.period({"controller": A})  # the 10th missing period (30 ms): the same ride-through as a leader's
    a = rig.arb.now
    assert (a.event, a.active, a.swap_k0, a.standby) == ("failover", "controller", -1, "")
    assert rig.arb.events[-1]["kind"] == "stall" and a.reason.startswith("stall: standby late 30 ms")
    b = rig.period({"controller": A})
    assert b is not None and b.shares == (1.0, 0.0)
    assert rig.arb.events[-1]["k_takeover"] == k + 10


def test_a_demoted_controller_is_refused_with_share_1_then_rejoins_with_share_0():
    rig = _started()
    rig.period({"controller": A, "standby": B})
    for _ in range(11):  # the controller stopped (SIGSTOP): 10 periods missing (30 ms), failover
        rig.period({"standby": B})
    assert rig.arb.now.event == "failover"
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
    rig.arb.gone("controller")
    rig.period({"standby": B})  # failover at the end of k (gone, missing since k - 1): from k + 1 the standby leads
    auth = rig.arb.in_force(k)
    assert share_of(auth, "controller", A, k, T) == 1.0 and rig.share("controller", A, k + 1) == 0.0
    assert rig.share("standby", B, k) == 0.0 and rig.share("standby", B, k + 1) == 1.0


# --- gone or late: the ride-through, the crash path, hysteresis ------------------------------------------


def _failovers(rig: Rig) -> list[dict]:
    return [e for e in rig.arb.events if e["event"] == "failover"]


def _stall(rig: Rig, senders: dict[str, int], periods: int) -> int:
    """``periods`` periods in which only ``senders`` send (the other is stalled); the failovers they made."""
    before = len(_failovers(rig))
    for _ in range(periods):
        rig.period(senders)
    return len(_failovers(rig)) - before


def test_a_late_leader_is_ridden_through_for_30_ms_then_fails_over_once_as_a_stall():
    """A stall of 27 ms (9 periods of 3 ms) is ridden through: no failover, the plant holds the last
    complete blend and applies the leader's pairs again when they come. One of 33 ms (11 periods) fails
    over exactly once, at the 10th missing period (30 ms), kind stall."""
    rig = _started()
    both = {"controller": A, "standby": B}
    rig.period(both)
    held = rig.held
    for _ in range(9):
        assert rig.period({"standby": B}) is None  # nothing newer to apply: the held pair stays
    assert rig.held == held and rig.arb.now.event == "start" and not _failovers(rig)
    b = rig.period(both)  # back after 27 ms
    assert b is not None and b.shares == (1.0, 0.0) and rig.arb.now.active == "controller"
    k_missing = rig.k
    assert _stall(rig, {"standby": B}, 9) == 0  # 27 ms of the second stall: still ridden through
    assert _stall(rig, {"standby": B}, 1) == 1  # the 10th missing period: 30 ms
    assert _stall(rig, {"standby": B}, 1) == 0  # the 11th: the standby leads, nothing more changes
    (fo,) = _failovers(rig)
    assert (fo["kind"], fo["k_missing"], fo["k"], fo["active"]) == ("stall", k_missing, k_missing + 10, "standby")
    assert fo["reason"].startswith("stall: controller late 30 ms")
    assert fo["k_takeover"] - fo["k_missing"] == 10  # the standby's first share-1 pair, of period k_missing + 10


def test_a_crash_is_failed_over_within_3_periods_even_in_the_middle_of_a_ride_through():
    """A leader late 5 periods (15 ms, ridden through) whose liveliness token is then lost fails over at
    the next period's end, kind crash, not 5 periods later; and a gone standby is never failed over to."""
    rig = _started()
    rig.period({"controller": A, "standby": B})
    k_missing = rig.k
    assert _stall(rig, {"standby": B}, 5) == 0
    rig.arb.gone("controller")
    assert _stall(rig, {"standby": B}, 1) == 1
    (fo,) = _failovers(rig)
    assert (fo["kind"], fo["k_missing"], fo["k"]) == ("crash", k_missing, k_missing + 6)
    rig.period({"standby": B})
    assert fo["k_takeover"] == k_missing + 6  # 1 period after the decision
    # the other way: the standby's commands are in but its process is gone: a stalled leader stays
    rig = _started()
    rig.period({"controller": A, "standby": B})
    rig.arb.gone("standby")
    assert _stall(rig, {"standby": B}, 14) == 0  # (its last heartbeats, still arriving after the DELETE)
    assert rig.arb.now.active == "controller" and rig.arb.now.event == "start"


def test_no_failover_to_a_standby_that_is_itself_silent():
    """The leader stalls while the standby is silent too for the first 36 ms (12 periods): no failover
    while neither is in (the plant holds the last blend), and those periods do not count towards the
    ride-through; the standby's 10th period in (30 ms of the standby commanding and the leader not) makes
    one, whose first missing period is still the first of the whole gap."""
    rig = _started()
    rig.period({"controller": A, "standby": B})
    k_missing = rig.k
    assert _stall(rig, {}, 12) == 0  # 12 periods (36 ms) of neither: past the 30 ms ride-through
    assert rig.arb.now.event == "start" and rig.arb.now.active == "controller"
    assert _stall(rig, {"standby": B}, 9) == 0  # 27 ms of the standby alone: ridden through
    assert rig.arb.now.active == "controller"
    assert _stall(rig, {"standby": B}, 1) == 1  # the 10th: 30 ms
    (fo,) = _failovers(rig)
    assert (fo["kind"], fo["active"], fo["k_missing"], fo["k"]) == ("stall", "standby", k_missing, k_missing + 22)
    assert fo["reason"].startswith("stall: controller late 66 ms (36 ms of it neither's)")


def test_a_gap_of_both_then_the_leader_back_9_periods_after_the_standby_is_no_failover():
    """What a busy host did (docs/faults.md): the plant's period messages reached neither controller for
    45 ms (15 periods), the standby's commands came back 9 periods (27 ms) before the leader's. The leader
    was late only 27 ms against the standby: ridden through, no failover; it leads on."""
    rig = _started()
    both = {"controller": A, "standby": B}
    rig.period(both)
    assert _stall(rig, {}, 15) == 0
    assert _stall(rig, {"standby": B}, 9) == 0
    b = rig.period(both)
    assert b is not None and b.shares == (1.0, 0.0)
    assert rig.arb.now.active == "controller" and not _failovers(rig)
    assert _stall(rig, {"standby": B}, 10) == 1  # a stall of its own after it is counted afresh: 30 ms


def test_a_complete_blend_whose_shares_do_not_sum_to_1_is_never_applied_and_counted():
    """Mid-swap, each party's share 0.9e-9 above the plant's own: each is within the 1e-9 a command may
    be off (admitted), but the blend sums to 1 + 1.8e-9, more than 1e-9 from 1: not applied (no split
    brain), counted as ``sum``; the next period's correct pair is applied."""
    rig = _mid_swap(20)
    k = rig.k
    s_from, s_to = rig.share("controller", A, k), rig.share("standby", B, k)
    assert 0.0 < s_to < s_from < 1.0 and abs(s_from + s_to - 1.0) <= 1e-12
    assert rig.send("controller", A, k, share=s_from + 0.9e-9) == ["", ""]
    assert rig.send("standby", B, k, share=s_to + 0.9e-9) == ["", ""]
    held = rig.held
    assert rig.apply() is None and rig.held == held  # complete, but 1.8e-9 over: refused
    assert rig.arb.refused["sum"] == 1 and sum(rig.arb.refused.values()) == 1
    rig.arb.end_of_period(k, (k + 1) * T)
    rig.k += 1
    b = rig.period({"controller": A, "standby": B})
    assert b is not None and b.k == k + 1 and abs(sum(b.shares) - 1.0) <= 1e-9
    assert rig.arb.refused["sum"] == 1


def _leaders(rig: Rig) -> list[tuple[int, str]]:
    """``(k, active)`` at every change of who leads."""
    return [(e["k"], e["active"]) for e in rig.arb.events if e["event"] in ("start", "failover", "swap_done")]


def test_alternating_stalls_of_both_never_flap_authority_within_the_2_s_hysteresis_window():
    """The controller stalls 36 ms (12 periods, past the 30 ms ride-through): one failover to the
    standby. Then, within 2 s (667 periods), the two stall in turn for 36, 45 and 54 ms (12, 15 and 18
    periods): the new leader's stalls are ridden through up to 2 x 30 = 60 ms, so authority never goes
    back (no controller -> standby -> controller) and no stall makes more than one change. After the
    window, an ordinary 36 ms stall fails the standby over again."""
    rig = _started()
    both = {"controller": A, "standby": B}
    rig.period(both)
    assert _stall(rig, {"standby": B}, 12) == 1
    k_failover = _failovers(rig)[0]["k"]
    rig.period(both)  # the controller is back: share 0, it rejoins as the standby
    assert rig.arb.now.event == "rejoin" and rig.arb.now.standby == "controller"
    for periods in (12, 15, 18, 12, 18):
        assert _stall(rig, {"controller": A}, periods) <= 1  # the new leader (standby) stalls
        rig.period(both)
        assert _stall(rig, {"standby": B}, periods) <= 1  # the old one (now the standby) stalls
        rig.period(both)
    assert rig.k < k_failover + 667  # all of it inside the window
    assert len(_failovers(rig)) == 1 and rig.arb.now.active == "standby"
    assert [name for _, name in _leaders(rig)] == ["controller", "standby"]  # never back
    while rig.k < k_failover + 667:
        rig.period(both)
    assert _stall(rig, {"controller": A}, 12) == 1  # outside the window: 30 ms again
    assert _failovers(rig)[-1]["active"] == "controller" and _failovers(rig)[-1]["kind"] == "stall"


def test_hysteresis_holds_the_new_leaders_stall_only_to_60_ms_and_never_a_crash():
    """Within the window the new leader is failed over for a stall of 63 ms (21 periods) at its 20th
    missing period (60 ms: twice the ride-through), and for a crash at once."""
    rig = _started()
    both = {"controller": A, "standby": B}
    rig.period(both)
    assert _stall(rig, {"standby": B}, 10) == 1
    rig.period(both)  # the controller rejoins
    k_missing = rig.k
    assert _stall(rig, {"controller": A}, 19) == 0  # 57 ms: held
    assert _stall(rig, {"controller": A}, 1) == 1  # 60 ms
    fo = _failovers(rig)[-1]
    assert (fo["kind"], fo["k_missing"], fo["active"]) == ("stall", k_missing, "controller")
    assert fo["reason"].startswith("stall: standby late 60 ms")
    rig.period(both)  # the standby rejoins; the controller leads by a failover now
    rig.arb.gone("controller")
    k_missing = rig.k
    assert _stall(rig, {"standby": B}, 1) == 1  # gone: at its first missing period, window or not
    fo = _failovers(rig)[-1]
    assert (fo["kind"], fo["k_missing"], fo["active"]) == ("crash", k_missing, "standby")


def test_a_standby_marked_gone_is_failed_over_to_again_once_its_token_is_back_or_it_restarted():
    """A standby whose token was lost (a partition past the lease) is never failed over to; its token back
    (same process), a stall of the leader of 10 periods (30 ms) fails over to it. A standby marked gone that
    restarts (another epoch after 120 ms of silence, share 0) is rebound unmarked: failed over to likewise."""
    rig = _started()
    both = {"controller": A, "standby": B}
    rig.period(both)
    assert rig.arb.gone("standby")
    assert _stall(rig, {"standby": B}, 14) == 0  # its commands come, but its token is gone: not failed over to
    rig.period(both)
    assert rig.arb.alive("standby") and not rig.arb.alive("standby")  # cleared once
    assert _stall(rig, {"standby": B}, 10) == 1 and rig.arb.now.active == "standby"
    # the restart: gone, then 40 periods (120 ms) of silence, then a new epoch with share 0
    rig = _started()
    rig.period(both)
    assert rig.arb.gone("standby")
    for _ in range(40):
        rig.period({"controller": A})
    assert rig.arb.now.active == "controller" and not _failovers(rig)
    c = 0xC
    rig.period({"controller": A, "standby": c})
    assert rig.arb.now.event == "restart" and rig.arb.slots["standby"].epoch == c
    assert _stall(rig, {"standby": c}, 10) == 1
    (fo,) = _failovers(rig)
    assert (fo["kind"], fo["active"], fo["active_epoch"]) == ("stall", "standby", c)


def test_an_outgoing_controllers_misses_at_the_swaps_end_are_not_counted_against_it_later():
    """The controller (outgoing) misses the swap's last 8 periods, then stands by; later it takes over by
    a failover and stalls at once: it is held the full 2 x 30 ms (20 periods) of the hysteresis, not 20 - 8."""
    rig = _mid_swap(90)  # the swap of 97 periods is done at the end of its 96th
    both = {"controller": A, "standby": B}
    missed = 0
    while rig.arb.now.event != "swap_done":
        rig.period({"standby": B})
        missed += 1
    assert missed == 8 and not _failovers(rig) and rig.arb.now.active == "standby"
    for _ in range(5):
        rig.period(both)
    assert _stall(rig, {"controller": A}, 10) == 1  # the standby stalls 30 ms: the controller takes over
    # and stalls from its first period as the leader; the standby's share-0 commands rejoin meanwhile
    assert _stall(rig, {"standby": B}, 19) == 0  # 57 ms: held (a stale count of 8 would fail it at 36 ms)
    assert rig.arb.now.event == "rejoin"
    assert _stall(rig, {"standby": B}, 1) == 1  # 60 ms
