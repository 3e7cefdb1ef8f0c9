"""The plant service's real-time period in-process (one Zenoh session, no peers): one wake-up steps
the period's three 1 ms steps, each under the grips and the command pair received by its own
deadline (what a plant waking every 1 ms applied), the watchdog judged at each step's deadline;
the status is the loop's snapshot, which a query only reads."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np
import pytest
import zenoh
from builders import torque_command
from helpers_zenoh import free_port_block, tool_config, unique_rig

from services.plant.command_gate import Arrivals, TorquePair
from services.plant.service import STEP_NS, PlantServiceConfig, _PlantNode
from shared import keys
from shared.arms import Arm
from shared.config import DEFAULTS
from shared.messages import PROCESS_EPOCH, Authority, GripCommand, SwapRequest, TorqueCommand
from shared.service_io import Presence
from shared.session import make_config

MS = 1_000_000
D = 10_000 * MS
"""The period's deadline (its end) on a made-up monotonic clock, ns."""


@pytest.fixture()
def node():
    with zenoh.open(make_config("plant", port_base=free_port_block(3))) as session:
        n = _PlantNode(session, PlantServiceConfig(rig=unique_rig()))
        applied: list = []
        step = n.plant.step_arms

        def recording_step(taus, dt):
            applied.append((float(taus[0][0]), float(taus[1][0])))
            return step(taus, dt)

        n.plant.step_arms = recording_step
        n.applied = applied
        yield n
        n.undeclare()


def _start(node, received_ns: int) -> TorquePair:
    """The start-up pair (period 0, 1 N m and 2 N m), received at ``received_ns``."""
    c1, c2 = torque_command(Arm.ARM1, 0, 1.0), torque_command(Arm.ARM2, 0, 2.0)
    return node.start_pair((c1, received_ns), (c2, received_ns))


@pytest.mark.unit
def test_arrivals_come_out_in_order_up_to_the_cut():
    a = Arrivals()
    for t in (5, 7, 7, 9):
        a.add(t, f"m{t}")
    assert a.until(4) == [] and len(a) == 4
    assert [m for _, m in a.until(7)] == ["m5", "m7", "m7"]
    assert a.until(8) == [] and [t for t, _ in a.until(100)] == [9] and len(a) == 0


@pytest.mark.live
def test_a_pair_received_between_two_step_deadlines_applies_from_the_second_step(node):
    pair = _start(node, D - 5 * MS)
    arrivals = node.cmd_arrivals["controller"]
    arrivals[0].add(D - 3 * STEP_NS // 2, torque_command(Arm.ARM1, 1, 3.0))  # after step 0's deadline (D - 2 ms)
    arrivals[1].add(D - 6 * STEP_NS // 5, torque_command(Arm.ARM2, 1, 4.0))  # before step 1's (D - 1 ms)
    arrivals[0].add(D + 50_000, torque_command(Arm.ARM1, 2, 9.0))  # after the wake-up: the next period's
    node.run_period(pair, D, D + 20_000)
    assert node.applied == [(1.0, 2.0), (3.0, 4.0), (3.0, 4.0)]
    assert node.n == 3 and node.k == 1 and pair.k == 1 and node.pairs_applied == 2  # the start-up pair, then k = 1
    assert len(node.cmd_arrivals["controller"][0]) == 1  # the command received after the wake-up waits for its period
    assert node.seq["js"] == 3 and node.counts["period_state"] == 1 and node.counts["ground_truth"] == 1
    assert not node.watchdog.engaged


@pytest.mark.live
def test_a_pair_completed_only_after_the_last_deadline_but_before_the_wake_up_applies_to_the_last_step(node):
    pair = _start(node, D - 5 * MS)
    node.cmd_arrivals["controller"][0].add(D - 2 * STEP_NS + 1, torque_command(Arm.ARM1, 1, 3.0))
    node.cmd_arrivals["controller"][1].add(
        D + 10_000, torque_command(Arm.ARM2, 1, 4.0)
    )  # a late wake-up (20 us) saw it
    node.run_period(pair, D, D + 20_000)
    assert node.applied == [(1.0, 2.0), (1.0, 2.0), (3.0, 4.0)]


@pytest.mark.live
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


@pytest.mark.live
def test_the_watchdog_engages_at_the_step_whose_deadline_finds_the_commands_stale(node):
    limit_ns = round(node.watchdog.limit_s * 1e9)
    pair = _start(node, D - 2 * STEP_NS - limit_ns + STEP_NS // 2)  # fresh at D - 2 ms, stale at D - 1 ms
    node.run_period(pair, D, D + 20_000)
    assert node.watchdog.engaged and node.watchdog.events == 1 and node.watchdog.k_engaged == 0
    assert node.applied[0] == (1.0, 2.0)
    assert all(a != (1.0, 2.0) for a in node.applied[1:])  # the hold's torques ...
    assert node.applied[1] == node.applied[2]  # ... computed once, held over the period's remaining steps
    assert node.status()["watchdog_engaged"] is True  # the snapshot was taken at the transition


@pytest.mark.live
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


B = 0xB5
"""The standby process's epoch (the controller's is this process's PROCESS_EPOCH)."""


@pytest.fixture()
def standby_node():
    """A plant node with a standby (real time), its applied torques (arm 1, joint 1) recorded and the order
    of its Authority and period_state puts."""
    run = replace(DEFAULTS, standby=True)
    with zenoh.open(make_config("plant", port_base=free_port_block(3))) as session:
        n = _PlantNode(session, PlantServiceConfig(run=run, rig=unique_rig()))
        applied: list = []
        step = n.plant.step_arms
        n.plant.step_arms = lambda taus, dt: (applied.append(float(taus[0][0])), step(taus, dt))[1]
        n.applied = applied
        n.order = []
        for name in ("publish_authority", "publish_period"):
            orig = getattr(n, name)
            setattr(n, name, lambda *a, _o=orig, _n=name: (n.order.append(_n), _o(*a))[1])
        yield n
        n.undeclare()


def _send(node, name: str, epoch: int, k: int, value: float, t_ns: int) -> None:
    """Both arms' commands of period ``k`` of controller ``name``, with the share the plant expects."""
    share = node.arbiter.expected_share(name, epoch, k)
    for arm in (Arm.ARM1, Arm.ARM2):
        cmd = TorqueCommand(
            seq=k, t_sim_s=k * DEFAULTS.period_s, arm=arm, k=k, tau=np.full(6, share * value), share=share, epoch=epoch
        )
        node.cmd_arrivals[name][arm].add(t_ns, cmd)


def _period(node, senders: dict[str, tuple[int, float]]) -> None:
    """One real-time period of ``node``: each sender's commands of it received 0.5 ms after its start."""
    k = node.k
    deadline = D + k * 3 * MS
    for name, (epoch, value) in senders.items():
        _send(node, name, epoch, k, value, deadline - 5 * MS // 2)
    node.run_period(node.pair, deadline, deadline + 20_000)


@pytest.mark.live
def test_with_a_standby_the_plant_applies_the_blend_and_fails_over_before_the_next_period_state(standby_node):
    node = standby_node
    node.certificate = ""  # as if the start-up thread had certified the pair
    c = (PROCESS_EPOCH, 0.1)
    s = (B, 0.3)
    node.pair = node.start_pair(
        (torque_command(Arm.ARM1, 0, 0.1), D - 5 * MS), (torque_command(Arm.ARM2, 0, 0.1), D - 5 * MS)
    )
    _period(node, {"controller": c, "standby": s})
    assert node.arbiter.now.standby_epoch == B and node.status()["authority"]["standby"] == "standby"
    node.swap_requests.put(SwapRequest(seq=0, t_sim_s=0.0, to="standby", omega=10.0, request_id=5))
    _period(node, {"controller": c, "standby": s})
    auth = node.arbiter.now
    assert (auth.event, auth.swap_to, auth.swap_k0, auth.request_id) == ("swap", "standby", 3, 5)
    shares = []
    while node.arbiter.expected_share("standby", B, node.k) < 0.7:
        k = node.k
        _period(node, {"controller": c, "standby": s})
        want = [node.arbiter.expected_share(n, e, k) for n, e in (("controller", PROCESS_EPOCH), ("standby", B))]
        shares.append(want)
        assert node.applied[-1] == pytest.approx(want[0] * 0.1 + want[1] * 0.3, rel=1e-12)  # the sum of both
        assert node.eval_shares[k] == pytest.approx(want, abs=1e-15) and abs(sum(want) - 1.0) <= 1e-9
    assert any(0.25 < s_ < 0.35 for _, s_ in shares)  # through a 0.7 / 0.3 blend, among others
    k_missing = node.k
    for _ in range(9):  # the controller (the smaller party now) stalls mid-swap: 9 periods (27) ridden through
        _period(node, {"standby": s})
        assert node.arbiter.now.event == "swap"
    node.order.clear()
    _period(node, {"standby": s})  # the 10th missing period (30 ms): failed over
    assert node.order == ["publish_authority", "publish_period"]  # the Authority before the readings of t_{k+1}
    auth = node.arbiter.now
    assert (auth.event, auth.active, auth.swap_k0, auth.k) == (
        "failover",
        "standby",
        -1,
        k_missing + 10,
    )
    _period(node, {"standby": s})
    assert node.applied[-1] == pytest.approx(0.3, rel=1e-12)  # the standby's full output
    node.refresh_status()  # (the loop's snapshot, taken every 0.1 s)
    ev = node.status()["authority_events"][-1]
    assert ev["event"] == "failover" and ev["k_missing"] == k_missing
    assert ev["k_takeover"] == k_missing + 10 and ev["kind"] == "stall"
    assert not node.watchdog.engaged and node.status()["rejected_share"] == 0


def _until(what: str, done) -> None:
    """Poll ``done()`` until it holds (a bound on a loaded host, not a timing assertion)."""
    t_end = time.monotonic() + 20.0
    while not done():
        assert time.monotonic() < t_end, f"waiting for {what}"
        time.sleep(0.01)


@pytest.mark.live
def test_the_standby_keys_the_swap_requests_and_the_authority_are_wired():
    """Over Zenoh (loopback, two sessions): the standby's torque commands on its own keys reach the plant's
    standby arrivals, a SwapRequest its queue, and the plant's Authority a subscriber."""
    base, rig = free_port_block(3), unique_rig()
    with zenoh.open(make_config("plant", port_base=base)) as s_plant, zenoh.open(tool_config(base)) as tool:
        node = _PlantNode(s_plant, PlantServiceConfig(run=replace(DEFAULTS, standby=True), rig=rig))
        try:
            heard: list = []
            sub = tool.declare_subscriber(
                keys.key("authority", rig), lambda smp: heard.append(Authority.decode(smp.payload.to_bytes()))
            )
            cmd = TorqueCommand(seq=0, t_sim_s=0.0, arm=Arm.ARM2, k=0, tau=np.zeros(6), share=0.0, epoch=B)
            swap = SwapRequest(seq=0, t_sim_s=0.0, to="standby", omega=0.02, request_id=3)
            key_cmd = keys.key("torque_cmd", rig, Arm.ARM2, controller="standby")

            def put_both() -> bool:
                tool.put(key_cmd, cmd.encode())
                tool.put(keys.key("swap_request", rig), swap.encode())
                return len(node.cmd_arrivals["standby"][1]) > 0 and not node.swap_requests.empty()

            _until("the standby's command and the swap request at the plant", put_both)
            assert len(node.cmd_arrivals["controller"][1]) == 0  # the standby's keys are its own
            assert node.swap_requests.get_nowait().request_id == 3
            node.start_pair((torque_command(Arm.ARM1, 0, 0.1), 1), (torque_command(Arm.ARM2, 0, 0.1), 1))

            def publish() -> bool:
                node.publish_authority(time.monotonic())
                return bool(heard)

            _until("the Authority at a subscriber", publish)
            a = heard[0]
            assert (a.active, a.active_epoch, a.event, a.events, a.swap_k0) == (
                "controller",
                PROCESS_EPOCH,
                "start",
                1,
                -1,
            )
            sub.undeclare()
        finally:
            node.undeclare()


@pytest.mark.live
def test_a_controllers_presence_token_lost_and_back_marks_its_slot_gone_then_alive():
    """Over Zenoh (loopback, two sessions): the token a controller's :class:`Presence` declares (the
    standby's, as ``handover controller --as standby`` does) is the one the plant watches. Its DELETE when
    the process's session closes marks the bound standby gone at the next end of period (a crash, failed
    over without ride-through); a token declared again (PUT) clears the mark."""
    base, rig = free_port_block(4), unique_rig()
    with zenoh.open(make_config("plant", port_base=base)) as s_plant:
        node = _PlantNode(s_plant, PlantServiceConfig(run=replace(DEFAULTS, standby=True), rig=rig))
        try:
            node.certificate = ""
            node.pair = node.start_pair(
                (torque_command(Arm.ARM1, 0, 0.1), D - 5 * MS), (torque_command(Arm.ARM2, 0, 0.1), D - 5 * MS)
            )
            _period(node, {"controller": (PROCESS_EPOCH, 0.1), "standby": (B, 0.3)})
            slot = node.arbiter.slots["standby"]
            assert slot.epoch == B and not slot.gone
            with zenoh.open(make_config("standby", port_base=base)) as s_standby:
                presence = Presence(s_standby, "standby", rig, lambda: {})
                _until("the standby's token at the plant", lambda: not node.liveliness.empty())
                assert node.liveliness.get_nowait() == ("standby", True)
                presence.undeclare()
                _until("the token's DELETE at the plant", lambda: not node.liveliness.empty())
                _period(node, {"controller": (PROCESS_EPOCH, 0.1), "standby": (B, 0.3)})
                assert slot.gone and node.liveliness.empty()
                presence = Presence(s_standby, "standby", rig, lambda: {})
                _until("the token again at the plant", lambda: not node.liveliness.empty())
                _period(node, {"controller": (PROCESS_EPOCH, 0.1), "standby": (B, 0.3)})
                assert not slot.gone
                presence.undeclare()
        finally:
            node.undeclare()


@pytest.mark.live
def test_a_start_up_pair_that_waited_150_ms_for_physics_to_start_does_not_engage_the_watchdog():
    """Over Zenoh (loopback): the controller's first pair comes, the plant starts physics 150 ms later
    (it waited for the standby's first pair; a loaded host): the pair is fresh from the start of physics,
    so the first step's watchdog (100 ms) does not engage; 120 ms later with nothing newer it does."""
    base, rig = free_port_block(3), unique_rig()
    with zenoh.open(make_config("plant", port_base=base)) as s_plant, zenoh.open(tool_config(base)) as tool:
        node = _PlantNode(s_plant, PlantServiceConfig(rig=rig))
        try:
            cmds = [TorqueCommand(seq=0, t_sim_s=0.0, arm=arm, k=0, tau=np.zeros(6)) for arm in (Arm.ARM1, Arm.ARM2)]

            def put_pair() -> bool:
                for c in cmds:
                    tool.put(keys.key("torque_cmd", rig, c.arm), c.encode())
                return all(inbox.latest()[0] is not None for inbox in node.torque_inbox["controller"])

            _until("the start-up pair at the plant", put_pair)
            time.sleep(0.15)
            pair = node.start_commands()
            t0 = time.monotonic_ns()
            node.realtime_torques(pair, t0)
            assert not node.watchdog.engaged and node.watchdog.events == 0
            node.realtime_torques(pair, t0 + 120 * MS)
            assert node.watchdog.engaged and node.watchdog.events == 1
        finally:
            node.undeclare()


@pytest.mark.live
def test_lockstep_with_a_standby_waits_for_both_controllers_and_binds_the_controller_first():
    """Lockstep with ``run.standby`` (one session, no peers): period 0 advances only once both
    controllers' commands of both arms are in; the standby's share-0 commands that came before the
    controller's first are admitted once the controller bound the arbiter (not refused, not lost); the
    blend is the controller's alone, its shares (1, 0) in the eval row."""
    from services.plant.loops import _collect_commands

    run = replace(DEFAULTS, lockstep=True, standby=True)
    with zenoh.open(make_config("plant", port_base=free_port_block(3))) as session:
        node = _PlantNode(session, PlantServiceConfig(run=run, rig=unique_rig()))
        stop = threading.Event()
        try:
            early: list = []
            node.q.put(("standby", torque_command(Arm.ARM1, 0, 0.0, epoch=B, share=0.0)))
            for arm in (Arm.ARM1, Arm.ARM2):
                node.q.put(("controller", torque_command(arm, 0, 0.5)))
            done = threading.Event()
            worker = threading.Thread(target=lambda: (_collect_commands(node, stop, early), done.set()), daemon=True)
            worker.start()
            assert not done.wait(0.3)  # the standby's arm 2 is missing: period 0 waits
            node.q.put(("standby", torque_command(Arm.ARM2, 0, 0.0, epoch=B, share=0.0)))
            assert done.wait(10.0)
            worker.join(1.0)
            assert node.arbiter.now.active == "controller" and node.arbiter.now.standby == "standby"
            assert node.arbiter.slots["standby"].epoch == B and sum(node.arbiter.refused.values()) == 0
            node.period.new_period()
            tau, blend, _ = node.period.torques(time.monotonic_ns())
            assert blend is not None and blend.k == 0 and blend.shares == (1.0, 0.0)
            assert float(tau[0][0]) == 0.5 and float(tau[1][5]) == 0.5
            np.testing.assert_array_equal(node.eval_shares[0], [1.0, 0.0])
        finally:
            stop.set()
            node.undeclare()
