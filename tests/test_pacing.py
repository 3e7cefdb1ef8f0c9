"""How the real-time services pace each other, without processes: the controller's period release
(one wake-up per period, on the first readings of both arms) and the plant's torque pair (both arms'
commands of one period switched in together)."""

from __future__ import annotations

import queue
import threading

import numpy as np

from services.controller.release import PeriodRelease
from services.plant.service import TorquePair
from shared.config import DEFAULTS, PHYSICS_STEP_S
from shared import keys
from shared.messages import JointState, TorqueCommand


def _js(arm: str, step: int) -> JointState:
    return JointState(seq=step, t_sim_s=step * PHYSICS_STEP_S, arm=arm, k=step // DEFAULTS.steps_per_period,
                      q=np.full(6, float(step)), qd=np.zeros(6))


def _drain(q: queue.SimpleQueue) -> list:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def test_release_once_per_period_on_the_first_readings_of_both_arms():
    q: queue.SimpleQueue = queue.SimpleQueue()
    release = PeriodRelease(q)
    arm1, arm2 = keys.ARMS
    release(_js(arm1, 0))
    assert _drain(q) == []  # arm 2's reading of period 0 not in yet
    release(_js(arm2, 0))
    (first,) = _drain(q)
    assert (first[0].k, first[1].k) == (0, 0) and first[0].arm == arm1 and first[1].arm == arm2
    # the two other 1 kHz samples of period 0, both arms: no wake-up
    for step in (1, 2):
        release(_js(arm1, step))
        release(_js(arm2, step))
    assert _drain(q) == []
    # period 1: arm 2 first this time; released with the readings of t_1 (step 3), not later ones
    release(_js(arm2, 3))
    release(_js(arm2, 4))
    release(_js(arm1, 3))
    (second,) = _drain(q)
    assert (second[0].t_sim_s, second[1].t_sim_s) == (3 * PHYSICS_STEP_S, 3 * PHYSICS_STEP_S)
    assert second[2] >= first[2]  # release times, monotonic ns
    # an old period re-sent (the plant re-publishes t_0 while it waits) never releases again
    release(_js(arm1, 0))
    release(_js(arm2, 0))
    assert _drain(q) == []


def test_a_period_index_going_back_is_reported_as_a_plant_restart():
    q: queue.SimpleQueue = queue.SimpleQueue()
    release = PeriodRelease(q)
    arm1, arm2 = keys.ARMS
    for step in range(30):
        release(_js(arm1, step))
        release(_js(arm2, step))
    assert release.restarted == "" and len(_drain(q)) == 10
    release(_js(arm1, 0))  # a new plant re-publishing its t_0 while it waits for torques
    assert "plant restarted" in release.restarted and "from 9 to 0" in release.restarted
    assert "restart the controller" in release.restarted
    release(_js(arm2, 0))
    for step in range(1, 9):
        release(_js(arm1, step))
        release(_js(arm2, step))
    assert _drain(q) == []  # nothing of the new run is released to the old controller
    assert "from 9 to 0" in release.restarted  # the first report stays


def test_interleaved_arms_release_every_period_exactly_once():
    q: queue.SimpleQueue = queue.SimpleQueue()
    release = PeriodRelease(q)
    n_periods = 500
    for step in range(DEFAULTS.steps_per_period * n_periods):
        order = keys.ARMS if step % 2 else keys.ARMS[::-1]
        for arm in order:
            release(_js(arm, step))
    assert [item[0].k for item in _drain(q)] == list(range(n_periods))


def test_release_from_two_threads_never_doubles_and_ends_on_the_last_period():
    """Each arm's subscriber callback runs on its own Zenoh thread. A period whose first reading of
    one arm comes after the other arm's reading of a later period is not released (the loop would
    compute only the newest anyway); none is released twice or out of order."""
    q: queue.SimpleQueue = queue.SimpleQueue()
    release = PeriodRelease(q)
    n_steps = DEFAULTS.steps_per_period * 2000

    def feed(arm: str) -> None:
        for step in range(n_steps):
            release(_js(arm, step))

    threads = [threading.Thread(target=feed, args=(arm,)) for arm in keys.ARMS]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    items = _drain(q)
    released = [item[0].k for item in items]
    assert released == sorted(set(released))
    assert released[-1] == n_steps // DEFAULTS.steps_per_period - 1
    assert all(a.k == b.k for a, b, _ in items)


def _cmd(arm: str, k: int, value: float) -> TorqueCommand:
    return TorqueCommand(seq=k, t_sim_s=k * DEFAULTS.period_s, arm=arm, k=k, tau=np.full(6, value))


def test_torque_pair_switches_only_to_both_arms_of_one_newer_period():
    arm1, arm2 = keys.ARMS
    pair = TorquePair(_cmd(arm1, 0, 1.0), _cmd(arm2, 0, 2.0))
    assert pair.k == -1 and pair.tau[0][0] == 1.0 and pair.tau[1][0] == 2.0
    assert pair.offer(_cmd(arm1, 0, 1.0), _cmd(arm2, 0, 2.0)) is True and pair.k == 0
    # arm 1's command of period 1 is in, arm 2's is not: keep period 0 for both hands
    assert pair.offer(_cmd(arm1, 1, 10.0), _cmd(arm2, 0, 2.0)) is False
    assert (pair.k, pair.tau[0][0], pair.tau[1][0]) == (0, 1.0, 2.0)
    assert pair.offer(_cmd(arm1, 1, 10.0), _cmd(arm2, 1, 20.0)) is True
    assert (pair.k, pair.tau[0][0], pair.tau[1][0]) == (1, 10.0, 20.0)
    # the same pair again (the plant looks every 1 ms step) and an older one: no switch
    assert pair.offer(_cmd(arm1, 1, 10.0), _cmd(arm2, 1, 20.0)) is False
    assert pair.offer(_cmd(arm1, 0, 1.0), _cmd(arm2, 0, 2.0)) is False
    assert pair.k == 1
