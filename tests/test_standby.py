"""The controller side of issue 20 (switching controllers live): the share each controller process
holds by the plant's Authority, the standby's shadow and its grip handling, a takeover and a demotion.

In-process: the plant and camera of :class:`handover.sim.InProcessRig` drive two supervised
controllers on the same inputs, one leading (its torques applied, its grip requests executed) and
one in shadow, as ``handover controller`` and ``handover controller --as standby`` run them; the
service's own node publishes on a real (unconnected) Zenoh session to check the bytes it sends."""

from __future__ import annotations

import logging
import sys
import threading
from dataclasses import replace

import numpy as np
import pytest
import zenoh
from helpers_zenoh import unique_rig

from handover.sim import InProcessRig, SimConfig
from services.controller.authority import AuthorityFollower, GripGate
from services.controller.build import build_controller, controller_config
from services.controller.controller import DONE, RETREAT_1, SWITCH, ControllerConfig
from services.controller.guard import InputGuard
from services.controller.supervised import SupervisedController
from shared import keys, rig
from shared.arms import ARMS, Arm
from shared.authority import share_of, swap_schedule
from shared.config import DEFAULTS, RunConfig
from shared.errors import ConfigError
from shared.messages import PROCESS_EPOCH, Authority, JointState, TorqueCommand
from shared.session import free_port_block, make_config

T = DEFAULTS.period_s
OTHER_EPOCH = PROCESS_EPOCH ^ 0x5A5A


def _auth(events: int, active: str, active_epoch: int, standby: str = "", standby_epoch: int = 0, **kw) -> Authority:
    """An Authority of this process's (the test's) plant epoch."""
    fields = dict(k=0, swap_k0=-1, swap_to="", omega=0.0, event="start", reason="", request_id=-1)
    fields.update(kw)
    return Authority(
        seq=events,
        t_sim_s=0.0,
        active=active,
        active_epoch=active_epoch,
        standby=standby,
        standby_epoch=standby_epoch,
        events=events,
        **fields,
    )


def _period0() -> JointState:
    """Period 0's message of the plant run :data:`OTHER_EPOCH` (binds a node's release to it)."""
    return JointState(seq=0, t_sim_s=0.0, epoch=OTHER_EPOCH, k=0, q=np.zeros((2, 6)), qd=np.zeros((2, 6)))


# ----- the follower: share and role ------------------------------------------------------------------


@pytest.mark.unit
def test_default_shares_before_the_plant_has_spoken():
    """Before any Authority (or one that bound nobody, events 0): controller 1, standby 0; a controller
    that joins a running rig (its first period is not 0) does not take the lead by default."""
    ctl, sb = AuthorityFollower("controller", 1, T), AuthorityFollower("standby", 2, T)
    assert (ctl.share(0), ctl.role, ctl.leads) == (1.0, "active", True)
    assert (sb.share(0), sb.role, sb.leads) == (0.0, "standby", False)
    assert ctl.take(_auth(0, "controller", 0)) == "" and ctl.share(5) == 1.0
    late = AuthorityFollower("controller", 3, T)
    late.joined(4000)
    assert (late.share(4000), late.role, late.leads) == (0.0, "standby", False)


@pytest.mark.unit
def test_a_swap_moves_the_shares_by_the_schedule_and_the_roles_follow():
    """During a swap the outgoing leader holds sigma_from and still leads; the incoming standby
    holds sigma_to ('incoming'); the shares sum to 1; after swap_done the roles are exchanged."""
    ctl, sb = AuthorityFollower("controller", 1, T), AuthorityFollower("standby", 2, T)
    start = _auth(1, "controller", 1, "standby", 2)
    swap = _auth(2, "controller", 1, "standby", 2, k=1000, swap_k0=1002, swap_to="standby", omega=0.5, event="swap")
    for f in (ctl, sb):
        f.take(start)
    assert (ctl.role, sb.role) == ("active", "standby")
    assert sb.take(swap) == "incoming" and ctl.take(swap) == ""
    sched = swap_schedule(1002, 0.5, T)
    for k in (1001, 1002, 1500, sched.done_k - 1, sched.done_k, sched.done_k + 10):
        s_from, s_to = sched.shares(k)
        assert ctl.share(k) == s_from and sb.share(k) == s_to
        assert abs(ctl.share(k) + sb.share(k) - 1.0) <= 1e-12
    assert 0.0 < sb.share(1500) < 1.0 and ctl.leads and not sb.leads
    done = _auth(3, "standby", 2, "controller", 1, k=sched.done_k, event="swap_done")
    assert ctl.take(done) == "standby" and sb.take(done) == "active"
    assert (ctl.share(sched.done_k + 1), sb.share(sched.done_k + 1)) == (0.0, 1.0)


@pytest.mark.unit
def test_demotion_is_kept_against_older_authority_until_the_plant_lists_it_as_standby():
    """A failover names the standby active: the former leader is 'demoted', share 0; an older word
    that named it the leader (events counter below the newest: a late duplicate after SIGCONT) is not
    taken; the rejoin makes it the standby; a restarted process (another epoch) is never the leader."""
    ctl = AuthorityFollower("controller", 1, T)
    ctl.take(_auth(1, "controller", 1, "standby", 2))
    failover = _auth(2, "standby", 2, "", 0, k=3000, event="failover")
    assert ctl.take(failover) == "demoted"
    assert (ctl.share(3001), ctl.leads) == (0.0, False)
    assert ctl.take(_auth(1, "controller", 1, "standby", 2)) == "" and ctl.stale == 1
    assert (ctl.role, ctl.share(3002)) == ("demoted", 0.0)
    assert ctl.take(_auth(3, "standby", 2, "controller", 1, event="rejoin")) == "standby"
    restarted = AuthorityFollower("controller", 9, T)
    assert restarted.take(_auth(3, "controller", 1, "standby", 2)) == "demoted" and restarted.share(10) == 0.0
    # share_of itself: another epoch of the leader's name holds nothing
    assert share_of(_auth(3, "controller", 1), "controller", 9, 10, T) == 0.0


@pytest.mark.unit
def test_the_grip_gate_sends_only_the_leaders_requests_and_a_shadows_on_takeover():
    gate = GripGate()
    grasp = (Arm.ARM2, True)
    assert gate.to_send(grasp, grasp, leads=True) == grasp
    assert gate.to_send(grasp, grasp, leads=False) is None  # in shadow: taken as made, kept
    assert gate.to_send(None, grasp, leads=False) is None
    assert gate.to_send(None, grasp, leads=True) == grasp  # authority reached it while awaited: sent once
    assert gate.to_send(None, grasp, leads=True) is None
    assert gate.to_send(grasp, grasp, leads=False) is None
    assert gate.to_send(None, None, leads=False) is None  # answered by the leader's grasp: dropped
    assert gate.to_send(None, None, leads=True) is None


# ----- the shadow on the in-process rig --------------------------------------------------------------


def _supervised(run: RunConfig, base: ControllerConfig, home_q: np.ndarray, name: str) -> SupervisedController:
    ctl = build_controller(rig.DEFAULT_PARAMS, run.scenario_spec, controller_config(run, base, name), home_q)
    sup = SupervisedController(InputGuard.from_run(run), ctl)
    sup.start()
    return sup


def _run_pair(
    shadow_cfg: ControllerConfig,
    takeover_k: int | None = None,
    lose_last_request: bool = True,
    run: RunConfig = DEFAULTS,
    takeover_at_grasp: bool = False,
) -> dict:
    """Leader ``controller`` and shadow ``standby`` (``shadow_cfg``) on one in-process rig. From period
    ``takeover_k`` on the leader is gone (with ``lose_last_request``, its grip request of the period
    before is lost too) and the shadow leads; with ``takeover_at_grasp`` that period is the one after
    the leader's grasp request, whichever period it falls in (the request lost). Returns the shadow's
    phases and faults per period, whether its tau was the leader's (while both ran), the max tilt, the
    grip requests sent and ``takeover_k``."""
    rig_ = InProcessRig(SimConfig(run=run))
    plant = rig_.plant
    leader = rig_.sup
    shadow = _supervised(run, shadow_cfg, leader.controller.home_q, "standby")
    gates = {"controller": GripGate(), "standby": GripGate()}
    got: dict = {"phase": [], "fault": [], "same_tau": [], "sent": [], "max_theta": 0.0}
    for k in range(int(run.scenario_spec.max_duration_s / T)):
        t, gone = rig_.t_s, takeover_k is not None and k >= takeover_k - lose_last_request
        tips, grip = rig_.tips(k, t), plant.grip_status()
        requests = []
        for name, sup in (("controller", leader), ("standby", shadow)):
            if name == "controller" and takeover_k is not None and k >= takeover_k:
                continue
            lead = (name == "controller") != (takeover_k is not None and k >= takeover_k)
            _, computed = sup.period(t, 0.0, tips, plant.last_q, plant.last_qd, grip, lead=lead)
            assert computed
            req = gates[name].to_send(sup.outputs.grip_request, sup.controller.awaited_grip(), lead)
            if takeover_at_grasp and takeover_k is None and name == "controller" and req == (Arm.ARM2, True):
                takeover_k, gone = k + 1, True  # the leader dies with its grasp request unsent
            if req is not None and not (name == "controller" and gone):
                requests.append((k, name, req))
        if takeover_k is None or k < takeover_k:
            got["same_tau"].append(bool(np.array_equal(leader.outputs.tau, shadow.outputs.tau)))
        for _, _, (arm, close) in requests:
            plant.grip(arm, close)
        got["sent"] += requests
        got["phase"].append(shadow.outputs.phase)
        got["fault"].append(shadow.guard.fault)
        got["max_theta"] = max(got["max_theta"], float(np.abs(plant.ground_truth().theta_rad).max()))
        out = shadow.outputs if takeover_k is not None and k >= takeover_k else leader.outputs
        if out.phase == DONE:
            break
        rig_.send(t, [rig_.command(0, k, t, out.tau, 1.0)])  # applied as the plant's one controller's
        rig_.advance(k, t)
    rig_.vision.close()
    got["takeover_k"] = takeover_k
    return got


@pytest.fixture(scope="module")
def same_design_pair() -> dict:
    """:func:`_run_pair` of a shadow of the leader's own design, no takeover (read by two tests)."""
    return _run_pair(ControllerConfig())


@pytest.mark.inprocess
def test_a_shadow_of_the_same_design_computes_the_leaders_torques_bit_for_bit(same_design_pair):
    """Same design, same inputs: the shadow's sequence makes its own requests at the leader's
    periods (taken as made, answered by the leader's grips), so its outputs are the leader's exactly,
    it never faults, and it sends no grip command."""
    got = same_design_pair
    assert got["phase"][-1] == DONE and all(got["same_tau"]) and len(got["same_tau"]) > 4000
    assert not any(got["fault"])
    assert [name for _, name, _ in got["sent"]] == ["controller", "controller"]


@pytest.mark.inprocess
def test_a_lagging_shadow_follows_the_leaders_grasp_and_release_without_a_fault():
    """A shadow whose sequence lags (its approach starts 0.3 s later, it releases at a smaller rho)
    takes the leader's grasp and release as its own (enters the two-hand phase and the retreat in
    the period it sees them) and is never in a grip fault, though its own requests differ."""
    lag = replace(ControllerConfig(), t_approach_start_s=1.3, release_rho=0.004)
    got = _run_pair(lag)
    phases = got["phase"]
    assert phases[-1] == DONE and not any(got["fault"])
    sent = got["sent"]
    assert [(n, r) for _, n, r in sent] == [("controller", (Arm.ARM2, True)), ("controller", (Arm.ARM1, False))]
    k_grasp, k_release = sent[0][0], sent[1][0]
    assert phases[k_grasp + 1] == SWITCH  # the leader's grasp answered at the next period: followed at once
    assert phases[k_release + 1] == RETREAT_1


@pytest.mark.inprocess
@pytest.mark.parametrize("when", ["mid-grasp", "6.0 s"])
def test_a_takeover_continues_the_shadows_own_sequence_and_completes(when):
    """The leader is gone from a period (its grip request of the period before lost with it): the
    shadow leads from then (share 1), sends what its sequence awaits (mid-grasp: the grasp it made in
    shadow, in the very period it takes over) and its own release later, and the hand-over completes
    upright. Mid-grasp is the period after the leader's grasp request, found in the run itself."""
    mid_grasp = when == "mid-grasp"
    got = _run_pair(ControllerConfig(), takeover_k=None if mid_grasp else round(6.0 / T), takeover_at_grasp=mid_grasp)
    k0 = got["takeover_k"]
    assert got["phase"][-1] == DONE and not any(got["fault"]) and got["max_theta"] < 0.05
    after = [(k, n, r) for k, n, r in got["sent"] if k >= k0]
    assert after[-1][1:] == ("standby", (Arm.ARM1, False))
    assert all(n == "standby" for _, n, _ in after)
    if mid_grasp:  # the leader's grasp request was lost; the shadow's went out at once
        assert [n for _, n, _ in got["sent"]] == ["standby", "standby"]
        assert after[0] == (k0, "standby", (Arm.ARM2, True))


@pytest.mark.inprocess
def test_a_lagging_shadow_that_takes_over_just_after_the_leaders_grasp_follows_it_first(same_design_pair):
    """Authority reaches a lagging shadow in the period its grip status first shows the leader's
    grasp: that period is still judged and stepped as the shadow's (it follows the grasp), so the new
    leader is not in a grip fault, and it completes the hand-over with its own release."""
    lag = replace(ControllerConfig(), t_approach_start_s=1.3, release_rho=0.004)
    k_grasp = same_design_pair["sent"][0][0]
    got = _run_pair(lag, takeover_k=k_grasp + 1, lose_last_request=False)
    assert not any(got["fault"]) and got["phase"][k_grasp + 1] == SWITCH
    assert got["phase"][-1] == DONE and got["max_theta"] < 0.05
    assert [(n, r) for k, n, r in got["sent"] if k > k_grasp] == [("standby", (Arm.ARM1, False))]


# ----- the service node: the bytes it publishes, the epoch it accepts ----------------------------------


@pytest.fixture
def standby_node():
    from services.controller.service import ControllerServiceConfig, _ControllerNode

    run = RunConfig(standby=True, standby_design="redesign")
    cfg = ControllerServiceConfig(run=run, rig=unique_rig("sb"), name="standby")
    with zenoh.open(make_config("standby", port_base=free_port_block(4))) as session:
        node = _ControllerNode(session, cfg)
        yield session, node
        node.undeclare()


@pytest.mark.live
def test_the_standby_publishes_its_share_times_its_output_on_its_own_keys(standby_node):
    session, node = standby_node
    rig_name = node.cfg.rig
    got: list[TorqueCommand] = []
    subs = [
        session.declare_subscriber(
            keys.key("torque_cmd", rig_name, arm=arm, controller="standby"),
            lambda s: got.append(TorqueCommand.decode(s.payload.to_bytes())),
        )
        for arm in ARMS
    ]
    tau = np.random.default_rng(3).normal(size=(2, 6)) * 20.0
    node.authority.take(0)
    node.authority.publish(0, 0.0, tau, 5)  # before any Authority: the standby's heartbeat
    swap = _auth(2, "controller", OTHER_EPOCH, "standby", PROCESS_EPOCH, k=900, swap_k0=902, swap_to="standby")
    swap = replace(swap, omega=0.5, event="swap", epoch=OTHER_EPOCH)
    node.release.admit(_period0())
    session.put(keys.key("authority", rig_name), swap.encode())
    _wait(lambda: node.authority.inbox.received == 1)
    assert node.authority.take() is False and node.authority.follower.role == "incoming"
    node.authority.publish(1500, 4.5, tau, 6)
    _wait(lambda: len(got) == 4)
    for sub in subs:
        sub.undeclare()
    s_to = swap_schedule(902, 0.5, T).shares(1500)[1]
    assert 0.0 < s_to < 1.0
    for msg in got:
        i = ARMS.index(msg.arm)
        want = 0.0 if msg.k == 0 else s_to
        assert msg.share == want
        np.testing.assert_array_equal(msg.tau, want * tau[i])
    status = node.status()
    assert (status["name"], status["design"], status["role"]) == ("standby", "redesign", "incoming")
    assert (status["share"], status["authority_events"], status["authority_rejected"]) == (s_to, 2, 0)


@pytest.mark.live
def test_an_authority_of_another_plant_run_is_refused_and_counted(standby_node):
    session, node = standby_node
    node.release.admit(_period0())
    forged = replace(_auth(1, "standby", PROCESS_EPOCH), epoch=OTHER_EPOCH ^ 1)
    session.put(keys.key("authority", node.cfg.rig), forged.encode())
    _wait(lambda: node.authority.rejected == 1)
    assert node.authority.inbox.received == 0
    assert node.authority.take() is False and node.authority.follower.share(10) == 0.0


@pytest.mark.live
def test_a_demoted_controller_logs_once_and_publishes_share_zero(caplog):
    from services.controller.service import ControllerServiceConfig, _ControllerNode

    cfg = ControllerServiceConfig(rig=unique_rig("dm"))
    with zenoh.open(make_config("controller", port_base=free_port_block(4))) as session:
        node = _ControllerNode(session, cfg)
        node.release.admit(_period0())
        assert node.authority.take(0) is True and node.authority.follower.share(0) == 1.0
        failover = replace(_auth(2, "standby", 77, "", 0, k=2000, event="failover"), epoch=OTHER_EPOCH)
        caplog.set_level(logging.WARNING, logger="handover.controller")
        for seq in range(3):  # the event and two heartbeats
            session.put(keys.key("authority", cfg.rig), replace(failover, seq=seq).encode())
            _wait(lambda seq=seq: node.authority.inbox.received == seq + 1)
            assert node.authority.take() is False
        node.authority.publish(2001, 6.003, np.ones((2, 6)), 1)
        assert node.authority.share == 0.0 and node.status()["role"] == "demoted"
        assert sum("demoted" in r.getMessage() for r in caplog.records) == 1
        node.undeclare()


@pytest.mark.unit
def test_the_name_is_checked():
    from services.controller.service import ControllerServiceConfig

    with pytest.raises(ConfigError, match="controller name must be one of controller, standby"):
        ControllerServiceConfig(name="third")
    # a standby in lockstep too (the plant then advances on both controllers' commands)
    assert ControllerServiceConfig(run=RunConfig(lockstep=True, standby=True), name="standby").name == "standby"


def _wait(cond, timeout_s: float = 10.0) -> None:
    """Poll ``cond`` until true (the local Zenoh delivery is asynchronous); fails after ``timeout_s``."""
    ev = threading.Event()
    for _ in range(int(timeout_s / 0.01)):
        if cond():
            return
        ev.wait(0.01)
    raise AssertionError("condition not reached")


# ----- live: the real rig with a standby beside the controller --------------------------------------


@pytest.mark.live
def test_live_a_standby_runs_in_shadow_beside_the_controller(tmp_path):
    """The real services (plant, vision, controller) and ``handover controller --as standby`` on the
    same inputs, before the plant arbitrates (it runs the controller alone): the standby, heard on
    its own keys and status, sends share-0 zero torques every period it computes (its heartbeat),
    never a grip command, and its shadow sequence runs the hand-over through to ``done`` with the
    leader's grasp and release, without a fault; the controller's run is today's (share 1)."""
    from helpers_zenoh import ProcessGroup, session_args, tool_config

    from shared.messages import ControllerState
    from shared.records import ControllerRecord
    from shared.service_io import AliveWatcher, query_status

    base, rig_name = free_port_block(4), unique_rig("sb")
    env = {"MUJOCO_GL": "egl"}
    torques: dict[str, list[TorqueCommand]] = {"controller": [], "standby": []}
    grips: dict[str, int] = {"controller": 0, "standby": 0}
    states: list[ControllerState] = []

    def on_torque(name):
        return lambda s: torques[name].append(TorqueCommand.decode(s.payload.to_bytes()))

    def on_grip(name):
        def count(_s) -> None:
            grips[name] += 1

        return count

    def cmd(service: str, *extra: str) -> list[str]:
        return [sys.executable, "-m", "handover.cli", service, *session_args(base, rig_name), *extra]

    with ProcessGroup(tmp_path) as procs, zenoh.open(tool_config(base)) as session:
        subs = [
            session.declare_subscriber(keys.key_all_arms("torque_cmd", rig_name, controller=n), on_torque(n))
            for n in torques
        ]
        subs += [
            session.declare_subscriber(keys.key_all_arms("grip_cmd", rig_name, controller=n), on_grip(n)) for n in grips
        ]
        subs.append(
            session.declare_subscriber(
                keys.key("controller_state", rig_name),
                lambda s: states.append(ControllerState.decode(s.payload.to_bytes())),
            )
        )
        watcher = AliveWatcher(session, rig_name)
        procs.start("standby", cmd("controller", "--as", "standby", "--record", str(tmp_path / "standby.npz")), env)
        procs.start("plant", cmd("plant"), env)
        procs.start("vision", cmd("vision"), env)
        procs.start("controller", cmd("controller"), env)
        assert watcher.wait_alive(("plant", "vision", "controller", "standby"), 90.0), watcher.alive()
        _wait(lambda: any(m.phase == DONE for m in states) or not procs.procs["controller"].running(), 120.0)
        _wait(lambda: (tmp_path / "standby.npz").exists(), 30.0)
        status = query_status(session, "standby", rig_name, timeout_s=5.0)
        for sub in subs:
            sub.undeclare()
        watcher.undeclare()
        for name in ("standby", "controller", "vision", "plant"):
            assert procs.stop(name) == 0, name
    assert any(m.phase == DONE for m in states)
    assert (status["name"], status["role"], status["share"], status["fault"]) == ("standby", "standby", 0.0, "")
    assert status["status_phase"] == DONE and status["design"] == "paper"
    sb, ctl = torques["standby"], torques["controller"]
    assert all(m.share == 0.0 and not m.tau.any() for m in sb)
    assert len(ctl) > 4000 and all(m.share == 1.0 for m in ctl)
    assert grips == {"controller": 2, "standby": 0}
    rec = ControllerRecord.load(tmp_path / "standby.npz")
    assert rec.n > 4000 and not rec.share.any() and rec.facts.fault == ""
    heard = {(m.k, m.arm) for m in sb}
    assert all((int(k), arm) in heard for k in rec.k for arm in ARMS)  # a heartbeat of every period it computed
    phases = list(dict.fromkeys(rec.phase.tolist()))
    assert phases[-4:] == ["release_1", "retreat_1", "stabilise_2", "done"] and "switch" in phases
