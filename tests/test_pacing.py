"""How the real-time services pace each other, without processes: the controller's period release
(one wake-up per period, on the period message: both arms' readings of t_k; bound to the plant's
epoch), the plant's command gate (period window), its arbiter's epoch rule and its torque pair (both arms'
commands of one period switched in together)."""

from __future__ import annotations

import logging
import queue

import numpy as np
import pytest
from builders import torque_command

from services.controller.release import PeriodRelease, period_inbox
from services.controller.tips import TipGate
from services.plant.arbiter import Arbiter
from services.plant.command_gate import CommandGate, TorquePair, lag_periods
from shared import keys
from shared.arms import ARMS, Arm
from shared.config import DEFAULTS, PHYSICS_STEP_S
from shared.errors import MessageError
from shared.messages import PROCESS_EPOCH, GripCommand, JointState, TipEstimate, TorqueCommand
from shared.service_io import RejectCounter

pytestmark = pytest.mark.unit


def _period(k: int, epoch: int = PROCESS_EPOCH) -> JointState:
    """The period message of period ``k`` (the reading of its first step, both arms) of plant run ``epoch``."""
    step = k * DEFAULTS.steps_per_period
    return JointState(
        seq=step, t_sim_s=step * PHYSICS_STEP_S, k=k, q=np.full((2, 6), float(step)), qd=np.zeros((2, 6)), epoch=epoch
    )


def _drain(q: queue.SimpleQueue) -> list:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def test_each_newer_period_message_releases_its_period_once():
    q: queue.SimpleQueue = queue.SimpleQueue()
    release = PeriodRelease(q)
    m0 = _period(0)
    release(m0)
    (first,) = _drain(q)
    assert first[0] is m0  # the message itself, not a copy
    # the plant re-publishes t_0 while it waits for the first torques: no second wake-up
    release(_period(0))
    release(_period(0))
    assert _drain(q) == []
    release(_period(1))
    (second,) = _drain(q)
    assert second[0].k == 1 and second[0].t_sim_s == DEFAULTS.steps_per_period * PHYSICS_STEP_S
    assert second[1] >= first[1]  # release times, monotonic ns
    release(_period(1))
    assert _drain(q) == [] and release.restarted == ""
    # a period lost on the way (or a stall): the next one is released, the loop counts the gap
    release(_period(3))
    assert [item[0].k for item in _drain(q)] == [3]


PLANT_EPOCH = 0x1111_2222_3333_4444
NEW_PLANT_EPOCH = 0x5555_6666_7777_8888


def test_a_period_going_back_in_the_plants_epoch_is_dropped_and_counted_not_a_restart():
    q: queue.SimpleQueue = queue.SimpleQueue()
    release = PeriodRelease(q)
    for k in range(10):
        release(_period(k, PLANT_EPOCH))
    assert release.epoch == PLANT_EPOCH and len(_drain(q)) == 10
    # one genuine period message re-sent late (0.4 s: period 9 - 133), and a replay of period 0
    release(_period(3, PLANT_EPOCH))
    release(_period(0, PLANT_EPOCH))
    assert _drain(q) == [] and release.stale == 2 and release.restarted == ""
    release(_period(9, PLANT_EPOCH))  # the newest again: not released, not counted (the t_0 re-publish case)
    assert release.stale == 2
    release(_period(10, PLANT_EPOCH))  # the plant goes on: released as before
    assert [item[0].k for item in _drain(q)] == [10] and release.restarted == ""


def test_a_new_plant_epoch_is_reported_as_a_plant_restart():
    q: queue.SimpleQueue = queue.SimpleQueue()
    release = PeriodRelease(q)
    for k in range(10):
        release(_period(k, PLANT_EPOCH))
    assert release.restarted == "" and len(_drain(q)) == 10
    release(_period(0, NEW_PLANT_EPOCH))  # a new plant re-publishing its t_0 while it waits for torques
    assert release.restarted == (
        "plant restarted: new epoch 0x5555666677778888 (was 0x1111222233334444, period 9); restart the controller"
    )
    for k in range(1, 20):
        release(_period(k, NEW_PLANT_EPOCH))
    assert _drain(q) == []  # nothing of the new run is released to the old controller, not even newer periods
    assert "was 0x1111222233334444" in release.restarted and release.stale == 0  # the first report stays


def _arbiter(epoch: int = PROCESS_EPOCH) -> Arbiter:
    """The plant's arbiter with one controller, bound to ``epoch`` (the start-up pair's)."""
    arb = Arbiter(DEFAULTS.period_s, 100_000_000, 34, lambda a, b: "")
    arb.start(epoch, 0, 0.0)
    return arb


def _offer(arb: Arbiter, pair: TorquePair, *cmds: TorqueCommand) -> bool:
    """The plant's loop: the accepted commands to the arbiter, its blend (if any) taken; True when it switched."""
    for c in cmds:
        arb.admit("controller", c, max(c.k, 0), 0)
    blend = arb.blend(pair.k)
    if blend is not None:
        pair.take(blend)
    return blend is not None


def test_torque_pair_switches_only_to_both_arms_of_one_newer_period():
    arm1, arm2 = ARMS
    arb = _arbiter()
    pair = TorquePair(torque_command(arm1, 0, 1.0), torque_command(arm2, 0, 2.0))
    assert pair.k == -1 and pair.tau[0][0] == 1.0 and pair.tau[1][0] == 2.0
    assert _offer(arb, pair, torque_command(arm1, 0, 1.0), torque_command(arm2, 0, 2.0)) is True and pair.k == 0
    # arm 1's command of period 1 is in, arm 2's is not: keep period 0 for both hands
    assert _offer(arb, pair, torque_command(arm1, 1, 10.0)) is False
    assert (pair.k, pair.tau[0][0], pair.tau[1][0]) == (0, 1.0, 2.0)
    assert _offer(arb, pair, torque_command(arm2, 1, 20.0)) is True
    assert (pair.k, pair.tau[0][0], pair.tau[1][0]) == (1, 10.0, 20.0)
    # the same pair again (the plant looks every 1 ms step) and an older one: no switch
    assert _offer(arb, pair, torque_command(arm1, 1, 10.0), torque_command(arm2, 1, 20.0)) is False
    assert _offer(arb, pair, torque_command(arm1, 0, 1.0), torque_command(arm2, 0, 2.0)) is False
    assert pair.k == 1


def test_torque_pair_does_not_mix_the_commands_of_two_epochs():
    arm1, arm2 = ARMS
    arb = _arbiter(epoch=1)
    pair = TorquePair(torque_command(arm1, 0, 1.0), torque_command(arm2, 0, 2.0))
    assert (
        _offer(arb, pair, torque_command(arm1, 1, 1.0, epoch=1), torque_command(arm2, 1, 2.0, epoch=2)) is False
        and pair.k == -1
    )
    assert arb.refused["epoch"] == 1


def test_the_command_window_is_the_plants_period_back_to_the_watchdog_limit():
    assert lag_periods(DEFAULTS.watchdog_s, DEFAULTS.period_s) == 34  # 100 ms / 3 ms, rounded up
    assert lag_periods(0.09, DEFAULTS.period_s) == 30  # exact: not 31 by rounding noise
    gate = CommandGate(lag=34)
    arm1 = ARMS[0]
    plant_k = 1000
    for k in (plant_k, plant_k - 1, plant_k - 34):  # on time, late by a stall, late up to the watchdog limit
        assert gate.verdict(torque_command(arm1, k, 0.0), plant_k) == ""
    assert gate.rejected_window == 0
    assert "outside the plant's window [966, 1000]" in gate.verdict(torque_command(arm1, plant_k + 1, 0.0), plant_k)
    assert gate.verdict(torque_command(arm1, plant_k - 35, 0.0), plant_k) != ""
    assert gate.rejected_window == 2


def test_a_forged_command_pair_is_refused_counted_and_never_held():
    """The hostile tester's pair: 1e6 N m for period 2**62 (once held, it locked out the real
    controller), and one far in the past; the real controller's next pair still switches in."""
    arm1, arm2 = ARMS
    gate = CommandGate(lag=lag_periods(DEFAULTS.watchdog_s, DEFAULTS.period_s))
    arb = _arbiter()
    pair = TorquePair(torque_command(arm1, 0, 1.0), torque_command(arm2, 0, 2.0))
    plant_k = 500
    held = []
    for forged_k in (2**62, 3):
        for arm in (arm1, arm2):
            with pytest.raises(MessageError, match="outside the plant's window"):
                gate.check(torque_command(arm, forged_k, 1e6, epoch=0xBAD), plant_k)
    assert gate.rejected_window == 4 and arb.refused["epoch"] == 0
    # only accepted commands are offered: the real controller's pair of the current period switches in
    real = (torque_command(arm1, plant_k, 3.0), torque_command(arm2, plant_k, 4.0))
    for c in real:
        gate.check(c, plant_k)
        held.append(c)
    assert _offer(arb, pair, *held) is True and pair.k == plant_k and pair.tau[0][0] == 3.0
    assert (
        _offer(arb, pair, torque_command(arm1, plant_k + 1, 5.0), torque_command(arm2, plant_k + 1, 6.0)) is True
    )  # and keeps control


def test_the_plant_obeys_only_the_controller_epoch_of_the_first_pair():
    arm1 = ARMS[0]
    arb = _arbiter(epoch=7)
    arb.start(8, 0, 0.0)  # bound once, for good
    assert arb.slots["controller"].epoch == 7
    assert arb.admit("controller", torque_command(arm1, 1, 0.0, epoch=7), 1, 0) == ""
    assert arb.admit("controller", torque_command(arm1, 1, 0.0, epoch=8), 1, 0).startswith(
        "TorqueCommand.epoch: 0x0000000000000008 is not controller's"
    )
    assert arb.refused["epoch"] == 1


def _grip(close: bool, epoch: int, arm: Arm = Arm.ARM1) -> GripCommand:
    return GripCommand(seq=0, t_sim_s=0.0, arm=arm, close=close, request_id=1, epoch=epoch)


def test_the_plant_obeys_grips_only_of_the_bound_controller_epoch():
    arb = Arbiter(DEFAULTS.period_s, 100_000_000, 34, lambda a, b: "")
    assert arb.grip_verdict("controller", _grip(True, epoch=9)) == ""  # lockstep, period 0, before the first pair
    arb.start(7, 0, 0.0)
    assert arb.grip_verdict("controller", _grip(False, epoch=7)) == ""  # the controller's release
    assert arb.grip_verdict("controller", _grip(False, epoch=8)) == (  # the hostile tester's release
        "GripCommand.epoch: controller 0x0000000000000008 is not the active controller the plant obeys "
        "(controller 0x0000000000000007; arm1 open, request 1)"
    )
    assert arb.grip_verdict("controller", _grip(True, epoch=9, arm=ARMS[1])).startswith(
        "GripCommand.epoch: controller 0x0000000000000009"
    )
    assert (arb.refused["grip_epoch"], arb.refused["epoch"]) == (2, 0)


class _Sample:
    """What an inbox reads of a zenoh.Sample: ``key_expr`` and ``payload.to_bytes()``."""

    def __init__(self, msg: JointState) -> None:
        self.key_expr = keys.key("period_state", "r0")
        self.payload = self
        self._data = msg.encode()

    def to_bytes(self) -> bytes:
        return self._data


def test_a_replayed_older_period_changes_neither_the_joint_age_nor_the_tip_gates_reference():
    """The controller's real-time ``period_state`` inbox (:func:`period_inbox`): a replay of an older
    period of the bound plant run, and a message of another run, are dropped before the inbox keeps
    them, so its ``latest()`` (the newest period message and its arrival: the guard's joint age is
    ``wake - arrival``; the tip gate's time reference is its ``t_sim_s``) stays the genuine newest."""
    q: queue.SimpleQueue = queue.SimpleQueue()
    release = PeriodRelease(q)
    rejects = RejectCounter(logging.getLogger("test"))
    inbox = period_inbox(release, rejects)
    for k in range(100):
        inbox(_Sample(_period(k, PLANT_EPOCH)))
    newest, arrived_ns = inbox.latest()
    assert newest.k == 99 and len(_drain(q)) == 100
    inbox(_Sample(_period(3, PLANT_EPOCH)))  # a replay, sniffed 96 periods ago
    inbox(_Sample(_period(0, NEW_PLANT_EPOCH)))  # another plant run: a restart, reported, not kept
    assert inbox.latest() == (newest, arrived_ns)  # the joint age runs on from the genuine newest
    assert _drain(q) == [] and release.stale == 1 and release.restarted.startswith("plant restarted")
    assert inbox.received == 100 and rejects.total == 0  # dropped by the release's rule, not rejects
    # the tip gate, referenced to the latest period's time, takes vision's estimate of the newest scene;
    # referenced to the replay's (0.29 s older) it would refuse it as ahead of the controller
    tip = TipEstimate(
        seq=0,
        t_sim_s=0.0,
        p_W_tip_xy=np.zeros(2),
        t_capture_s=newest.t_sim_s,
        pixel=np.zeros(2),
        found=True,
        quality=1.0,
    )
    TipGate(restart_silence_s=1.0).check(tip, 0, inbox.latest()[0].t_sim_s)
    with pytest.raises(MessageError, match="ahead of the controller"):
        TipGate(restart_silence_s=1.0).check(tip, 0, _period(3).t_sim_s)
    inbox(_Sample(_period(99, PLANT_EPOCH)))  # the plant's own re-publish of its newest period: kept, not released
    assert inbox.latest()[0].k == 99 and inbox.latest()[1] >= arrived_ns and _drain(q) == []
    inbox(_Sample(_period(100, PLANT_EPOCH)))
    assert inbox.latest()[0].k == 100 and [item[0].k for item in _drain(q)] == [100]
