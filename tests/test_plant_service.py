"""The plant service's real-time period in-process (one Zenoh session, no peers): one wake-up steps
the period's three 1 ms steps, each under the grips and the command pair received by its own
deadline (what a plant waking every 1 ms applied), the watchdog judged at each step's deadline;
the status is the loop's snapshot, which a query only reads."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from helpers_zenoh import free_port_block, unique_rig

from services.plant.command_gate import Arrivals, TorquePair
from services.plant.service import STEP_NS, PlantServiceConfig, _PlantNode
from shared.arms import Arm
from shared.config import DEFAULTS
from shared.messages import GripCommand, TorqueCommand
from shared.session import make_config

MS = 1_000_000
D = 10_000 * MS
"""The period's deadline (its end) on a made-up monotonic clock, ns."""


def _cmd(arm: Arm, k: int, value: float) -> TorqueCommand:
    return TorqueCommand(seq=k, t_sim_s=DEFAULTS.period_s * k, arm=arm, k=k, tau=np.full(6, value))


@pytest.fixture()
def node():
    with zenoh.open(make_config("plant", port_base=free_port_block(3))) as session:
        n = _PlantNode(session, PlantServiceConfig(rig=unique_rig()))
        applied: list = []
        step = n.plant.step

        def recording_step(t1, t2, dt):
            applied.append((float(t1[0]), float(t2[0])))
            return step(t1, t2, dt)

        n.plant.step = recording_step
        n.applied = applied
        yield n
        n.undeclare()


def _start(node, received_ns: int) -> TorquePair:
    """The start-up pair (period 0, 1 N m and 2 N m), received at ``received_ns``."""
    c1, c2 = _cmd(Arm.ARM1, 0, 1.0), _cmd(Arm.ARM2, 0, 2.0)
    return node.start_pair((c1, received_ns), (c2, received_ns))


def test_arrivals_come_out_in_order_up_to_the_cut():
    a = Arrivals()
    for t in (5, 7, 7, 9):
        a.add(t, f"m{t}")
    assert a.until(4) == [] and len(a) == 4
    assert [m for _, m in a.until(7)] == ["m5", "m7", "m7"]
    assert a.until(8) == [] and [t for t, _ in a.until(100)] == [9] and len(a) == 0


def test_a_pair_received_between_two_step_deadlines_applies_from_the_second_step(node):
    pair = _start(node, D - 5 * MS)
    arrivals = node.cmd_arrivals["controller"]
    arrivals[0].add(D - 3 * STEP_NS // 2, _cmd(Arm.ARM1, 1, 3.0))  # after step 0's deadline (D - 2 ms)
    arrivals[1].add(D - 6 * STEP_NS // 5, _cmd(Arm.ARM2, 1, 4.0))  # before step 1's (D - 1 ms)
    arrivals[0].add(D + 50_000, _cmd(Arm.ARM1, 2, 9.0))  # after the wake-up: the next period's
    node.run_period(pair, D, D + 20_000)
    assert node.applied == [(1.0, 2.0), (3.0, 4.0), (3.0, 4.0)]
    assert node.n == 3 and node.k == 1 and pair.k == 1 and node.pairs_applied == 2  # the start-up pair, then k = 1
    assert len(node.cmd_arrivals["controller"][0]) == 1  # the command received after the wake-up waits for its period
    assert node.seq["js"] == 3 and node.counts["period_state"] == 1 and node.counts["ground_truth"] == 1
    assert not node.watchdog.engaged


def test_a_pair_completed_only_after_the_last_deadline_but_before_the_wake_up_applies_to_the_last_step(node):
    pair = _start(node, D - 5 * MS)
    node.cmd_arrivals["controller"][0].add(D - 2 * STEP_NS + 1, _cmd(Arm.ARM1, 1, 3.0))
    node.cmd_arrivals["controller"][1].add(D + 10_000, _cmd(Arm.ARM2, 1, 4.0))  # a late wake-up (20 us) saw it
    node.run_period(pair, D, D + 20_000)
    assert node.applied == [(1.0, 2.0), (1.0, 2.0), (3.0, 4.0)]


def test_grips_are_executed_before_the_first_step_whose_deadline_saw_them(node):
    pair = _start(node, D - 5 * MS)
    order: list = []
    execute = node.execute_grip
    node.execute_grip = lambda name, cmd: (order.append(("grip", len(node.applied))), execute(name, cmd))
    grip = GripCommand(seq=0, t_sim_s=0.0, arm=Arm.ARM2, close=True, request_id=7)
    node.grip_arrivals.add(D - STEP_NS - 1, ("controller", grip))
    node.run_period(pair, D, D + 20_000)
    assert order == [("grip", 1)]  # after step 0 (deadline D - 2 ms), before step 1 (D - 1 ms)
    assert node.last_request_id[1] == 7 and node.grip_requests == 1


def test_the_watchdog_engages_at_the_step_whose_deadline_finds_the_commands_stale(node):
    limit_ns = round(node.watchdog.limit_s * 1e9)
    pair = _start(node, D - 2 * STEP_NS - limit_ns + STEP_NS // 2)  # fresh at D - 2 ms, stale at D - 1 ms
    node.run_period(pair, D, D + 20_000)
    assert node.watchdog.engaged and node.watchdog.events == 1 and node.watchdog.k_engaged == 0
    assert node.applied[0] == (1.0, 2.0)
    assert all(a != (1.0, 2.0) for a in node.applied[1:])  # the hold's torques ...
    assert node.applied[1] == node.applied[2]  # ... computed once, held over the period's remaining steps
    assert node.status()["watchdog_engaged"] is True  # the snapshot was taken at the transition


def test_the_status_is_the_loops_snapshot_and_a_query_computes_nothing(node):
    st = node.status()
    assert st is node.status()
    for field in (
        "status_phase",
        "k",
        "t_sim_s",
        "published",
        "received",
        "torque_pairs_applied",
        "loop_timing",
        "slipped_steps",
        "overruns",
        "watchdog_engaged",
        "rejected",
        "declared",
        "run",
    ):
        assert field in st, field

    def no_summary(*_):
        raise AssertionError("the status query computed the loop summary")

    node.loop.summary = no_summary
    node.counts["joint_state"] += 5
    assert node.status()["published"]["joint_state"] == st["published"]["joint_state"]
    node.refresh_status()
    assert node.status()["published"]["joint_state"] == st["published"]["joint_state"] + 5
