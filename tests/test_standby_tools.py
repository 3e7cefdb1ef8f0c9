"""The runner and tools side of issue 20 (two controller processes), without the live rig: the flags
and command lines of ``handover up --standby``, the topologies' standby session, the fault rules, the
summary's authority section from synthetic plant events, ``handover swap`` against an in-process fake
plant, the reports' sigma and per-controller timing, the keys and recorder topics of both controllers."""

from __future__ import annotations

import json
import logging
import sys
import threading

import numpy as np
import pytest
import zenoh
from helpers_zenoh import peer_config, tool_config, unique_rig
from numpy.testing import assert_allclose
from test_reports import _handover_arrays, _timing_data, _write_timing

from handover.cli import main
from handover.commands.swap import other_controller, request_swap
from handover.live import topology, up
from handover.live.faults import Fault, check_faults
from handover.live.harness import BaseEnvelope, Harness, StateEvent, authority_events_of, wait_end
from handover.live.supervisor import ChildExited, Supervisor
from handover.live.up_config import UpConfig
from handover.metrics import two_hand_internal_force_N
from handover.summary import FAILOVER_WINDOW_S, authority_summary
from handover.tools.inspect import _publisher
from handover.tools.mcap.reader import iter_recorded
from handover.tools.mcap.writer import write_sim_mcap
from handover.tools.reports import handover_report, leader_states, load_run, sigma_of, timing_report
from shared import keys
from shared.arms import Arm
from shared.authority import swap_schedule
from shared.config import DEFAULTS, RunConfig, run_config_from_args
from shared.errors import ConfigError
from shared.messages import Authority, ControllerState, GroundTruth, SwapRequest
from shared.service_io import Inbox, RejectCounter, declare_publisher
from shared.session import free_port_block

T = DEFAULTS.period_s


def _authority(k: int, event: str, active: str = "controller", request_id: int = -1, **kw) -> Authority:
    fields = {"standby": "standby", "standby_epoch": 7, "swap_k0": -1, "swap_to": "", "omega": 0.0, "reason": ""}
    fields.update(kw)
    return Authority(
        seq=k, t_sim_s=k * T, k=k, active=active, active_epoch=5, event=event, events=k, request_id=request_id, **fields
    )


# --- handover up --standby: flags, command lines, topologies, faults ---------------------------------------


def _up_args(*argv: str):
    import argparse

    p = argparse.ArgumentParser()
    up.add_arguments(p)
    return p.parse_args(list(argv))


@pytest.mark.unit
def test_up_takes_standby_standby_design_and_swap_at():
    run = run_config_from_args(_up_args("--standby", "--standby-design", "redesign", "--swap-at-s", "6"))
    assert (run.standby, run.standby_design, run.swap_at_s) == (True, "redesign", 6.0)
    assert run_config_from_args(_up_args("--standby", "--swap-at-s", "4.5")).swap_at_s == 4.5
    assert run_config_from_args(_up_args()).standby is False
    with pytest.raises(ConfigError, match="swap_at_s"):
        run_config_from_args(_up_args("--swap-at-s", "6"))  # a swap needs the standby


@pytest.mark.unit
def test_the_standby_runs_as_a_second_controller_process_with_its_own_record(tmp_path):
    cmds = up.service_commands(tmp_path / "run.json", 20000, "r0", tmp_path / "c.npz", tmp_path / "e.npz")
    assert sorted(cmds) == ["controller", "plant", "vision"]  # without --standby: as before
    cmds = up.service_commands(
        tmp_path / "run.json",
        20000,
        "r0",
        tmp_path / "c.npz",
        tmp_path / "e.npz",
        {"standby": ["-x"]},
        tmp_path / "s.npz",
    )
    standby = cmds["standby"]
    assert standby[standby.index("controller") + 1 : standby.index("controller") + 3] == ["--as", "standby"]
    assert standby[standby.index("--record") + 1] == str(tmp_path / "s.npz") and standby[-1] == "-x"
    files = up.RunFiles.prepare(tmp_path / "w", DEFAULTS)
    assert files.standby_record != files.record and files.standby_record.parent == files.work


@pytest.mark.unit
def test_loopback_gives_the_standby_its_own_port_and_the_tools_dial_it():
    plain = topology.for_config(UpConfig())
    assert plain.standby is False and plain.service_session_args("controller") == []
    topo = topology.for_config(UpConfig(run=RunConfig(standby=True)))
    assert topo.standby is True
    args = topo.service_session_args("standby")
    own = f"tcp/127.0.0.1:{topo.port_base + topology.STANDBY_PORT_OFFSET}"
    assert args[args.index("--listen") + 1] == own
    connects = [args[i + 1] for i, a in enumerate(args) if a == "--connect"]
    assert connects == [f"tcp/127.0.0.1:{topo.port_base + i}" for i in range(3)]  # plant, vision, controller
    assert topo.service_session_args("plant") == []  # the core services keep the embedded default


@pytest.mark.live
def test_a_process_on_the_standbys_session_flags_is_seen_and_answers_the_tools_session():
    """What ``handover controller --as standby`` opens with the flags of :class:`topology.Loopback`
    reaches the harness's session: its liveliness token and its status."""
    import argparse

    from shared.service_io import AliveWatcher, Presence, query_status
    from shared.session import add_session_arguments, config_from_args

    topo = topology.for_config(UpConfig(run=RunConfig(standby=True)))
    rig = unique_rig()
    p = argparse.ArgumentParser()
    add_session_arguments(p)
    args = p.parse_args(["--port-base", str(topo.port_base), *topo.service_session_args("standby")])
    with zenoh.open(config_from_args(args)) as standby, topo.open_session(None, lambda s: None) as tools:  # type: ignore[arg-type]
        watcher = AliveWatcher(tools, rig)
        presence = Presence(standby, "standby", rig, lambda: {"role": "standby"})
        try:
            assert watcher.wait_alive(["standby"], 30.0), watcher.alive()
            assert query_status(tools, "standby", rig, timeout_s=10.0)["role"] == "standby"
        finally:
            presence.undeclare()
            watcher.undeclare()


@pytest.mark.unit
def test_a_split_rig_runs_the_standby_on_the_controllers_host():
    from handover.hosts import netns

    hosts = {
        name: netns.Host(
            name, f"ho-1n0-{name}", f"h1n0{name[0]}", f"10.9.0.{4 * i + 1}", f"10.9.0.{4 * i + 2}", 20000 + i, 50 * i
        )
        for i, name in enumerate(("plant", "vision", "controller"))
    }
    topo = topology.Netns(UpConfig(run=RunConfig(standby=True)), netns.Topology("1n0", "10.9.0.0/24", hosts), 20000)
    topo.standby = True
    args = topo.service_session_args("standby")
    assert args[args.index("--listen") + 1] == "tcp/10.9.0.10:20003"  # the controller's address, its own port
    connect = json.loads(args[args.index("--cfg") + 1].split(":", 1)[1])
    assert connect == [*topo.hosts.service_connect("controller"), hosts["controller"].listen()]
    assert topo.command_prefix("standby") == topo.command_prefix("controller")
    assert "--listen" in topo.service_session_args("plant")  # the core services as before


@pytest.mark.unit
def test_secure_gives_the_standby_and_the_operator_certificates_of_their_own(tmp_path):
    from shared import security

    certs = security.make_certs(tmp_path / "certs")
    topo = topology.Secure(20000, tmp_path / "certs")
    topo.certs = certs
    args = " ".join(topo.service_session_args("standby"))
    assert str(certs.cert("standby")) in args and str(certs.cert("controller")) not in args
    assert certs.cert("operator").is_file()
    rights = security.put_rights("r0")
    assert rights["operator"] == ("handover/r0/operator/swap_request",)
    assert "handover/r0/standby/*/torque_cmd" in rights["standby"]
    assert "handover/r0/standby/*/torque_cmd" not in rights["controller"]


@pytest.mark.unit
def test_faults_may_name_the_standby_only_with_it():
    kill = Fault.parse("kill:standby@6")
    assert (kill.action, kill.service, kill.at_s) == ("kill", "standby", 6.0)
    assert check_faults((kill, Fault.parse("pause:controller@6+1.5")), standby=True)[1].for_s == 1.5
    with pytest.raises(ConfigError, match="standby runs only with --standby"):
        check_faults((kill,), standby=False)
    assert main(["up", "--fault", "kill:standby@6", "--quiet"]) == 2  # refused before anything starts


@pytest.mark.live
def test_a_controller_exit_ends_the_run_only_when_no_other_controller_runs(tmp_path):
    procs = Supervisor(tmp_path)
    try:
        procs.start("standby", [sys.executable, "-c", "import time; time.sleep(60)"])
        gone = procs.start("controller", [sys.executable, "-c", "pass"])
        gone.proc.wait(30)
        spare = up.spare_controller(procs)
        procs.check(spare=spare)  # the standby covers the controller: the run goes on
        with pytest.raises(ChildExited, match="controller exited with code 0"):
            procs.check()  # without a standby every exit ends it
        procs.children["standby"].proc.kill()
        procs.children["standby"].proc.wait(30)
        with pytest.raises(ChildExited):
            procs.check(spare=spare)  # no controller left
    finally:
        procs.stop_all()


# --- the harness: the leader ends the run ------------------------------------------------------------------


def _state(k: int, phase: str) -> ControllerState:
    return ControllerState(
        seq=k,
        t_sim_s=k * T,
        k=k,
        phase=phase,
        rho=np.array([0.0, 1.0]),
        f_W_hand=np.zeros((2, 3)),
        theta_hat=np.zeros(2),
        p_W_base_hat=np.zeros(3),
        fault="",
    )


def _gt(k: int) -> GroundTruth:
    return GroundTruth(
        seq=k,
        t_sim_s=k * T,
        p_W_base=np.array([0.0, 0.0, 0.5]),
        quat_W_base=np.array([1.0, 0.0, 0.0, 0.0]),
        theta=np.zeros(2),
        theta_dot=np.zeros(2),
        p_W_tip=np.array([0.0, 0.0, 1.0]),
        f_W_hand=np.zeros((2, 3)),
        tau_W_hand=np.zeros((2, 3)),
    )


@pytest.mark.live
def test_only_the_leading_controller_ends_the_run_and_the_authority_changes_are_kept():
    with zenoh.open(tool_config(free_port_block(3))) as session:
        envelope = BaseEnvelope.for_scenario(DEFAULTS.scenario_spec)
        harness = Harness(session, unique_rig(), T, envelope, ("controller", "standby"))
        try:
            assert harness.leader() == "controller"  # before the plant's first word
            harness._on_authority(_authority(1, "start"))
            harness._on_authority(_authority(1, "start"))  # a heartbeat: not a change
            harness._on_authority(_authority(9, "failover", active="standby"))
            assert [a.event for a in harness.authority_changes] == ["start", "failover"]
            assert harness.leader() == "standby"
            for k in range(20):
                harness._on_gt(_gt(k))
            harness.events.put(StateEvent("controller", _state(3, "aborted")))  # the demoted one: no end
            harness.events.put(StateEvent("standby", _state(12, "done")))
            fallen, reason = wait_end(harness, lambda: None, threading.Event(), 40.0, lockstep=False)
        finally:
            harness.undeclare()
    assert (fallen, reason) == (False, "done")
    events = authority_events_of(None, harness)  # no plant record: what the harness heard
    assert [(e.event, e.active, e.k) for e in events] == [
        ("start", "controller", 1),
        ("failover", "standby", 9),
    ]


@pytest.mark.live
def test_the_run_ends_done_when_the_ground_truth_of_the_done_period_was_dropped():
    """The ground-truth row drops samples under load: the leader's ``done`` at period 12 ends the run
    once the ground truth of any period from 12 on came, not only 12's own (which here never comes)."""
    with zenoh.open(tool_config(free_port_block(3))) as session:
        harness = Harness(session, unique_rig(), T, BaseEnvelope.for_scenario(DEFAULTS.scenario_spec))
        try:
            for k in (*range(12), 13):  # period 12's was dropped
                harness._on_gt(_gt(k))
            harness.events.put(StateEvent("controller", _state(12, "done")))
            fallen, reason = wait_end(harness, lambda: None, threading.Event(), 0.1, lockstep=False)
        finally:
            harness.undeclare()
    assert (fallen, reason) == (False, "done")


# --- the summary of who commanded when ---------------------------------------------------------------------


def _events() -> list[dict]:
    base = {"standby": "standby", "standby_epoch": 7, "active_epoch": 5, "reason": ""}
    return [
        {**base, "t_sim_s": 0.0, "k": 0, "event": "start", "active": "controller"},
        {**base, "t_sim_s": 0.9, "k": 300, "event": "swap_refused", "active": "controller", "reason": "not certified"},
        {**base, "t_sim_s": 1.2, "k": 400, "event": "swap", "active": "controller"},
        {
            **base,
            "t_sim_s": 2.4,
            "k": 800,
            "event": "swap_done",
            "active": "standby",
            "active_epoch": 7,
            "standby": "controller",
            "standby_epoch": 5,
        },
        {
            **base,
            "t_sim_s": 3.0,
            "k": 1000,
            "event": "failover",
            "active": "controller",
            "standby": "",
            "standby_epoch": 0,
            "k_missing": 1000,
            "k_takeover": 1002,
        },
    ]


@pytest.mark.unit
def test_the_summary_says_who_commanded_when_and_the_figures_through_each_event():
    arrays = _handover_arrays(n=1500)  # 4.5 s; both hold from 1.5 s to 3 s
    s = authority_summary(_events(), arrays, T)
    assert s["authority"] == [
        {"t": 0.0, "controller": "controller", "epoch": 5, "share": 1.0, "event": "start"},
        {"t": round(402 * T, 6), "controller": "standby", "epoch": 7, "share": 0.0, "event": "swap"},
        {"t": 2.4, "controller": "standby", "epoch": 7, "share": 1.0, "event": "swap_done"},
        {"t": round(1001 * T, 6), "controller": "controller", "epoch": 5, "share": 1.0, "event": "failover"},
    ]
    assert s["swaps_refused"] == [{"t": 0.9, "to": "standby", "reason": "not certified"}]
    (swap,) = s["swaps"]
    assert (swap["from"], swap["to"], swap["completed"], swap["t_done"]) == ("controller", "standby", True, 2.4)
    t = arrays["t_s"]
    inside = (t >= 402 * T - 1e-9) & (t <= 2.4 + 1e-9)
    f = two_hand_internal_force_N(arrays["f_meas_N"][inside], arrays["rho"][inside], arrays["holding"][inside])
    assert swap["max_internal_force_N"] == pytest.approx(float(f.max()), rel=1e-12) and f.size > 0
    assert swap["max_abs_theta_rad"] == pytest.approx(float(np.abs(arrays["theta_rad"][inside]).max()), rel=1e-12)
    (fo,) = s["failovers"]
    assert (fo["t"], fo["from"], fo["to"], fo["takeover_periods"]) == (3.0, "standby", "controller", 2)
    window = (t >= 3.0 - 1e-9) & (t <= 3.0 + FAILOVER_WINDOW_S + 1e-9)
    assert fo["max_abs_theta_rad"] == pytest.approx(float(np.abs(arrays["theta_rad"][window]).max()), rel=1e-12)
    assert s["authority_events"] == {"start": 1, "swap_refused": 1, "swap": 1, "swap_done": 1, "failover": 1}


@pytest.mark.unit
def test_a_swap_cut_by_a_failover_is_not_completed_and_a_takeover_never_seen_is_none():
    ev = _events()
    del ev[3]  # no swap_done: the failover cancels the swap
    ev[-1] = {**ev[-1], "k_takeover": -1}
    s = authority_summary(ev, None, T)
    assert s["swaps"][0]["completed"] is False and s["swaps"][0]["max_internal_force_N"] is None
    assert s["failovers"][0]["takeover_periods"] is None and s["failovers"][0]["from"] == "controller"


@pytest.mark.unit
def test_the_summary_counts_each_kind_of_change_as_recorded_or_as_its_reason_says():
    """A recorded crash failover (its ``kind``), a swap begun and done (one change), and as the harness
    heard them (no ``kind``: from the reason's head) a stall failover and one of an unknown reason."""
    ev = _events()
    del ev[-1]  # the old failover without a kind
    ev += [
        {**_events()[-1], "k": 1100, "t_sim_s": 3.3, "kind": "crash", "reason": "crash: gone"},
        {**_events()[-1], "k": 1200, "t_sim_s": 3.6, "active": "standby", "reason": "stall: late 30 ms"},
        {**_events()[-1], "k": 1300, "t_sim_s": 3.9, "reason": "no command of periods 1..2"},
    ]
    s = authority_summary(ev, None, T)
    assert s["authority_changes"] == {"crash": 1, "stall": 1, "swap": 1, "unknown": 1}
    assert s["failovers_by_kind"] == {"crash": 1, "stall": 1, "unknown": 1}
    assert [f["kind"] for f in s["failovers"]] == ["crash", "stall", "unknown"]
    assert s["authority_events"]["failover"] == 3 and s["authority_events"]["swap_done"] == 1


# --- handover swap -----------------------------------------------------------------------------------------


@pytest.mark.unit
def test_swap_refuses_bad_arguments_before_it_opens_a_session(capsys):
    assert main(["swap", "--omega", "0"]) == 2
    assert "--omega must be in [0.0001, 10]" in capsys.readouterr().err
    assert main(["swap", "--timeout", "0"]) == 2
    with pytest.raises(SystemExit):
        main(["swap", "--to", "nobody"])
    assert other_controller("controller") == "standby" and other_controller("standby") == "controller"


class _FakePlant:
    """Authority heartbeats every 20 ms; a SwapRequest answered with ``swap`` or ``swap_refused``."""

    def __init__(self, session: zenoh.Session, rig: str, refuse: str = "") -> None:
        self.refuse, self.requests, self.stop = refuse, [], threading.Event()
        self.pub = declare_publisher(session, keys.key("authority", rig), keys.row("authority"))
        self.auth = _authority(10, "start")
        self.sub = session.declare_subscriber(
            keys.key("swap_request", rig),
            Inbox(SwapRequest, RejectCounter(logging.getLogger("t")), on_message=self._on),
        )
        self.thread = threading.Thread(target=self._beat, daemon=True)
        self.thread.start()

    def _on(self, req: SwapRequest) -> None:
        self.requests.append(req)
        if self.refuse:
            self.auth = _authority(20, "swap_refused", request_id=req.request_id, reason=self.refuse)
        else:
            self.auth = _authority(20, "swap", request_id=req.request_id, swap_k0=22, swap_to=req.to, omega=req.omega)

    def _beat(self) -> None:
        while not self.stop.wait(0.02):
            self.pub.put(self.auth.encode())

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.sub.undeclare()
        self.pub.undeclare()


@pytest.mark.live
@pytest.mark.parametrize("refuse", ["", "blend of paper and slow not certified: no common P"])
def test_swap_puts_one_request_and_reports_the_plants_answer(refuse):
    port = free_port_block(3)
    rig = unique_rig()
    plant_conf = peer_config([f"tcp/127.0.0.1:{port}"], [])  # on the plant's port, where the operator dials
    with zenoh.open(plant_conf) as plant_session, zenoh.open(tool_config(port)) as operator:
        plant = _FakePlant(plant_session, rig, refuse)
        try:
            answer = request_swap(operator, rig, None, 0.05, 10.0)
        finally:
            plant.close()
    assert [(r.to, r.omega, r.request_id) for r in plant.requests] == [("standby", 0.05, answer.request_id)]
    assert answer.ok is (not refuse) and answer.reason == refuse and answer.to == "standby"
    d = answer.as_dict()
    assert d["authority"]["event"] == ("swap_refused" if refuse else "swap") and json.dumps(d)


# --- reports: sigma beside rho, each controller's timing; keys and recordings --------------------------------


@pytest.mark.unit
def test_sigma_follows_the_recorded_authority_and_rho_the_leader():
    t = np.arange(0, 2000) * T
    auths = [
        {"k": 0, "active": "controller", "swap_k0": -1, "swap_to": "", "omega": 0.0},
        {"k": 500, "active": "controller", "swap_k0": 502, "swap_to": "standby", "omega": 0.5},
    ]
    done = swap_schedule(502, 0.5, T).done_k
    auths.append({"k": done, "active": "standby", "swap_k0": -1, "swap_to": "", "omega": 0.0})
    sigma = sigma_of(t, [{}], auths, T)
    assert_allclose(sigma.sum(axis=1), 1.0, atol=1e-9)
    assert_allclose(sigma[:502], [[1.0, 0.0]] * 502)
    k = 700
    assert_allclose(sigma[k], swap_schedule(502, 0.5, T).shares(k), rtol=1e-12)
    assert_allclose(sigma[done:], [[0.0, 1.0]] * (t.size - done))
    assert sigma_of(t, [{"sigma": [0.25, 0.75]}] * t.size, auths, T)[3].tolist() == [0.25, 0.75]  # the record wins
    assert sigma_of(t, [{}], [], T) is None
    states = {
        "controller": [{"t_sim_s": 0.0, "rho": [1.0, 0.0], "phase": "a"}],
        "standby": [{"t_sim_s": 0.0, "rho": [0.0, 1.0], "phase": "b"}],
    }
    rho, phase = leader_states(t, states, auths, T)
    assert phase[done - 1] == "a" and phase[done] == "b" and rho[done].tolist() == [0.0, 1.0]


@pytest.mark.unit
def test_handover_report_draws_sigma_from_a_recording_with_both_controllers(tmp_path):
    arr = _handover_arrays(n=600)
    arr["sigma"] = np.stack([np.linspace(1.0, 0.0, 600), np.linspace(0.0, 1.0, 600)], axis=1)
    path = tmp_path / "run.mcap"
    auth = [_authority(0, "start"), _authority(300, "swap_done", active="standby")]
    write_sim_mcap(path, arr, {"completed": True}, RunConfig(), authority=auth)
    run = load_run(path)
    assert_allclose(run["sigma"], arr["sigma"])
    s = handover_report(path, tmp_path / "rep")
    assert s["runs"][0]["sigma_end"] == [0.0, 1.0]
    assert (tmp_path / "rep" / "handover.png").stat().st_size > 1000
    assert "| controller shares sigma at the end | [0.0, 1.0] |" in (tmp_path / "rep" / "handover.md").read_text()
    assert [r.obj["event"] for r in iter_recorded(path) if r.topic == keys.topic("authority")] == ["start", "swap_done"]
    assert load_run(path)["sigma"] is not None and "sigma_end" in s["runs"][0]
    plain = tmp_path / "plain.mcap"  # a run without the standby: no sigma, five panels as before
    write_sim_mcap(plain, _handover_arrays(n=300), {"completed": True}, RunConfig())
    assert load_run(plain)["sigma"] is None


@pytest.mark.unit
def test_timing_report_reports_each_controller_of_a_recording(tmp_path):
    d, e = _timing_data(n=3000), _timing_data(n=3000, seed=2)
    e = {n: v[:1500] for n, v in e.items()}
    path = tmp_path / "t.mcap"
    _write_timing(path, d)  # a recording of one controller, as before
    both = tmp_path / "both.mcap"  # a run with the standby: each controller's timing on its own topic
    write_sim_mcap(both, _handover_arrays(n=30), {}, DEFAULTS, timing=d, standby_timing=e)
    s = timing_report(both, tmp_path / "rep")
    assert s["controller"] == "controller" and s["ticks"] == d["tick"].size
    assert {c: x["ticks"] for c, x in s["controllers"].items()} == {"controller": 2998, "standby": 1500}
    assert "| standby | 1500 |" in (tmp_path / "rep" / "timing.md").read_text()
    assert timing_report(path, tmp_path / "rep1")["controllers"].keys() == {"controller"}


@pytest.mark.unit
def test_keys_and_recordings_name_each_controller():
    standby_torque = keys.key("torque_cmd", "r0", arm=Arm.from_key("arm1"), controller="standby")
    assert _publisher(standby_torque, keys.row_of(standby_torque, "r0")) == "standby"
    assert _publisher(keys.key("ground_truth", "r0"), keys.row("ground_truth")) == "plant"
    assert keys.topic_for_key(keys.key("controller_state", "r0", controller="standby"), "r0") == "/standby/state"
    assert keys.topic("authority") == "/plant/authority"
    assert "harness" in keys.row("authority").subscribers
