"""The faults of issue 10 injected into a running rig (``handover up --fault``, real time, three
processes on loopback Zenoh): what the rig does and how the run ends, with the internal-force bound.

One run per scenario, cut short once the behaviour is shown (the scenario's time budget a few
seconds after the fault). The fault lands at sim time 5.0 s, in the two-hand phase (both hands hold
from 4.1 s, the switch runs to 10.6 s), where a fault costs most.

Unit tests of the pieces (the spec parser, the supervisor's restart, the tip gate, the estimator's
innovation gate, the guard's for-good faults) come first: they need no processes.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest
from builders import INTERNAL_FORCE_BOUND_N, run_up

from handover.live import up
from handover.live.faults import Fault, FaultInjector
from handover.live.supervisor import ChildExited, Supervisor
from services.controller.build import build_controller, controller_config
from services.controller.guard import InputGuard
from services.controller.tips import SEQ_WINDOW, TipGate
from shared.config import RunConfig
from shared.errors import ConfigError, MessageError
from shared.messages import TipEstimate

T_FAULT_S = 5.0
SHOWN = (
    "end",
    "completed",
    "fallen",
    "max_internal_force_N",
    "max_abs_theta_rad",
    "safe_state_events",
    "last_fault",
    "plant_watchdog_events",
    "faults",
)
"""The summary's fields a failing run shows."""


# ----- unit tests ---------------------------------------------------------------------------------


@pytest.mark.unit
def test_fault_specs_parse_and_bad_ones_say_what_to_fix():
    assert Fault.parse("pause:vision@6+0.15") == Fault("pause", "vision", 6.0, 0.15)
    assert Fault.parse("kill:controller@5").spec == "kill:controller@5"
    assert Fault.parse("restart:plant@5.5") == Fault("restart", "plant", 5.5)
    for bad, says in (
        ("pause:vision@6", "needs its length"),
        ("kill:controller@5+1", "only a pause"),
        ("stop:vision@1+1", "unknown action"),
        ("kill:camera@1", "unknown service"),
        ("vision@1", "expected ACTION:SERVICE@T"),
    ):
        with pytest.raises(ConfigError, match=says):
            Fault.parse(bad)


@pytest.mark.live
def test_restart_is_a_new_process_and_never_seen_as_an_exit(tmp_path):
    """A child restarted from a thread that then ends lives on (the death signal follows the
    thread that started a child; the supervisor's spawner thread lives until stop_all)."""
    with Supervisor(tmp_path) as procs:
        first = procs.start("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"])
        holder = {}
        import threading

        t = threading.Thread(target=lambda: holder.setdefault("child", procs.restart("sleeper")))
        t.start()
        t.join()
        second = holder["child"]
        assert first.proc.poll() is not None and second.proc.pid != first.proc.pid
        time.sleep(0.3)  # long enough for a death signal of the ended thread to have arrived
        assert second.running()
        procs.check()  # the restarted child is running: no ChildExited
        second.proc.kill()
        second.proc.wait()
        with pytest.raises(ChildExited, match="sleeper killed by SIGKILL"):
            procs.check()


@pytest.mark.unit
def test_the_sim_clock_reads_the_plant_past_the_harness_backlog():
    """Ground truth of sim 1.0 s arrived at 100.0 s (this process's clock), and then, as a loaded host's
    callbacks fall behind, 2.0 s arrived at 102.5 s (1.5 s late): at 102.5 s the plant is at 3.5 s, not
    2.0 s; never more than 2 s ahead of the newest read (a stopped plant), never behind it; a restarted
    plant (another epoch) starts afresh; t = 0 (the plant waiting for first torques) sets no lead;
    lockstep reads the newest ground truth only."""
    from handover.live.harness import SimClock

    clock = SimClock()
    clock.heard(0.0, 7, 90.0)
    assert clock.now(95.0) == 0.0  # nothing past t = 0 yet
    clock.heard(1.0, 7, 100.0)
    assert clock.now(100.5) == pytest.approx(1.5)
    clock.heard(2.0, 7, 102.5)
    assert clock.now(102.5) == pytest.approx(3.5)
    assert clock.now(110.0) == pytest.approx(4.0)  # 2 s ahead of the newest read at most
    clock.heard(5.0, 7, 104.0)  # a read ahead of the lead so far: never behind it
    assert clock.now(104.0) == pytest.approx(5.0)
    clock.heard(0.3, 8, 200.0)  # a new plant run
    assert clock.now(200.2) == pytest.approx(0.5)
    lockstep = SimClock(realtime=False)
    lockstep.heard(1.0, 7, 100.0)
    assert lockstep.now(150.0) == 1.0


@pytest.mark.live
def test_injector_runs_each_fault_once_at_its_sim_time_and_resumes_what_it_paused(tmp_path):
    t_sim = [0.0]
    with Supervisor(tmp_path) as procs:
        child = procs.start("vision", [sys.executable, "-c", "import time; time.sleep(60)"])
        with FaultInjector((Fault("pause", "vision", 1.0, 30.0),), procs, lambda: t_sim[0]) as inj:
            time.sleep(0.05)
            assert inj.done == []
            t_sim[0] = 1.2
            deadline = time.monotonic() + 5.0
            while not inj.done and time.monotonic() < deadline:
                time.sleep(0.01)
            assert [d["fault"] for d in inj.done] == ["pause:vision@1+30"] and inj.done[0]["t_sim_s"] == 1.2
            assert open(f"/proc/{child.proc.pid}/stat").read().split()[2] == "T"  # stopped
        # leaving the injector resumed the paused child (30 s before its timer)
        assert open(f"/proc/{child.proc.pid}/stat").read().split()[2] in ("S", "R")


def _tip(seq: int, t: float, epoch: int = 7) -> TipEstimate:
    return TipEstimate(
        seq=seq,
        t_sim_s=t,
        epoch=epoch,
        p_W_tip_xy=np.zeros(2),
        t_capture_s=t,
        pixel=np.zeros(2),
        found=True,
        quality=1.0,
    )


@pytest.mark.unit
def test_tip_gate_binds_a_vision_run_and_refuses_intruders_replays_and_the_future():
    gate = TipGate(restart_silence_s=0.8)
    ms = 1_000_000
    gate.check(_tip(0, 0.0), 0, 0.0)
    gate.check(_tip(1, 0.017), 17 * ms, 0.02)
    for msg, now, says in (
        (_tip(5, 0.02, epoch=9), 20 * ms, "while run"),  # a second vision / a forger
        (_tip(1, 0.017), 21 * ms, "out of order"),  # a replay
        (_tip(1 + SEQ_WINDOW + 1, 0.03), 22 * ms, "out of order"),  # seq = 2**62 style
        (_tip(2, 0.5), 23 * ms, "ahead of the controller"),
    ):
        with pytest.raises(MessageError, match=says):
            gate.check(msg, now, 0.03)
    assert gate.counts() == {
        "rejected_tip_epoch": 1,
        "rejected_tip_order": 2,
        "rejected_tip_time": 1,
        "vision_restarts": 0,
    }
    gate.check(_tip(2, 0.034), 34 * ms, 0.036)  # the real vision carries on
    # vision silent for 0.8 s, then a new run: taken as a restart, re-bound
    gate.check(_tip(0, 1.0, epoch=9), 900 * ms, 1.0)
    assert gate.epoch == 9 and gate.counts()["vision_restarts"] == 1
    with pytest.raises(MessageError, match="while run"):
        gate.check(_tip(3, 1.01, epoch=7), 910 * ms, 1.01)


@pytest.mark.unit
def test_tip_gate_refuses_a_capture_time_that_went_back_and_takes_an_equal_one():
    """Of the bound run, a next ``seq`` whose capture time is before the newest one's is a replay
    (refused, counted in ``rejected_tip_order``, and the newest kept); one captured at the same time is
    not (vision's clock can give two frames one capture time)."""
    gate = TipGate(restart_silence_s=0.8)
    ms = 1_000_000
    gate.check(_tip(0, 0.100), 0, 0.1)
    with pytest.raises(MessageError, match="before the newest one's t=0.100"):
        gate.check(_tip(1, 0.083), ms, 0.1)
    assert gate.counts()["rejected_tip_order"] == 1 and (gate.seq, gate.t_capture_s) == (0, 0.100)
    gate.check(_tip(1, 0.100), 2 * ms, 0.1)  # the same capture time, the next seq: taken
    gate.check(_tip(2, 0.117), 3 * ms, 0.12)
    assert gate.counts()["rejected_tip_order"] == 1 and (gate.seq, gate.t_capture_s) == (2, 0.117)


@pytest.mark.unit
def test_estimator_gate_refuses_a_tip_far_from_its_prediction_once_converged():
    from shared.rig import DEFAULT_PARAMS
    from shared.scenario import scenario

    run = RunConfig()
    ctrl = build_controller(DEFAULT_PARAMS, scenario(run.scenario), controller_config(run), np.zeros((2, 6)))
    est = ctrl.estimator
    T = run.period_s
    est.reset(0.0, np.zeros(2), np.zeros(2))
    r = np.zeros(2)
    k_cam = round(run.camera_period_s / T)
    for k in range(1, 200):
        est.step(k * T, r, r)
        est.set_input(np.zeros(2))
        if k % k_cam == 0:
            assert est.tip_update(k * T, np.array([0.0005, -0.0005]))  # within the noise
    applied = est.tip_updates
    assert applied >= est.config.tip_gate_after
    assert not est.tip_update(199 * T, np.array([0.05, 0.0]))  # 5 cm off: a forged or mistracked tip
    assert est.tip_outliers == 1 and est.tip_updates == applied
    assert est.max_innovation_sigmas < est.config.tip_gate_sigmas


@pytest.mark.unit
def test_guard_faults_for_good_are_a_restart_a_grip_or_a_failed_recovery():
    g = InputGuard(0.05, 0.8)
    g.check(0.0, 0.0, True)
    g.check(0.06, 0.0, True)  # stale joints: safe, but may be left
    assert g.fault and g.for_good == ""
    g.check(0.0, 0.0, True, restarted="plant restarted: new epoch 0x1")
    assert g.for_good == "plant restarted: new epoch 0x1"
    g2 = InputGuard(0.05, 0.8)
    g2.check(0.0, 0.0, True, grip_fault="grip of arm1 opened without a release request")
    assert g2.for_good.startswith("grip of arm1")


# ----- the rig under faults -----------------------------------------------------------------------


def _run(tmp_path, fault: str, max_duration_s: float) -> dict:
    got = run_up(tmp_path, RunConfig(max_duration_s=max_duration_s), (fault,), shown=SHOWN)
    assert [d["fault"] for d in got["faults"] if d["done"]] == [fault], got["faults"]
    return got


@pytest.mark.live
def test_vision_paused_150_ms_is_ridden_through(tmp_path):
    got = _run(tmp_path, f"pause:vision@{T_FAULT_S:g}+0.15", 6.5)
    assert got["end"] == "scenario time budget exceeded"
    assert got["safe_state_events"] == 0 and got["last_fault"] == ""
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N and not got["fallen"]


@pytest.mark.live
def test_vision_paused_1500_ms_goes_safe_and_aborts_without_a_push(tmp_path):
    """Blind for 1.5 s, the held pendulum falls: either before vision is back (the run ends fallen
    under the watchdog's hold) or, when vision's first estimates show the tilt, the controller
    aborts. Which comes first is a race of ~0.1 s; in neither does the controller push."""
    got = _run(tmp_path, f"pause:vision@{T_FAULT_S:g}+1.5", 9.0)
    aborted = got["end"].startswith("controller aborted the run: cannot recover: theta")
    assert aborted or (got["fallen"] and got["end"].startswith("pendulum fell")), got["end"]
    # the ride-through ended on the covariance bound, and the safe state was never left
    assert "tip estimate stale: predicted theta std" in got["last_fault"], got["last_fault"]
    assert got["safe_state_events"] == 1 and got["plant_watchdog_events"] >= 1
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N


@pytest.mark.live
def test_controller_killed_ends_the_run_saying_so_with_the_arms_held(tmp_path):
    got = _run(tmp_path, f"kill:controller@{T_FAULT_S:g}", 8.0)
    assert got["end"].startswith("controller killed by SIGKILL"), got["end"]
    assert got["plant_watchdog_events"] >= 1
    assert got["completed"] is False


@pytest.mark.live
def test_plant_restarted_is_a_new_epoch_and_the_controller_aborts(tmp_path):
    got = _run(tmp_path, f"restart:plant@{T_FAULT_S:g}", 8.0)
    assert got["end"].startswith("controller aborted the run: plant restarted: new epoch"), got["end"]
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N


@pytest.mark.live
def test_a_service_dying_before_the_faults_start_ends_the_run_with_its_reason(tmp_path, monkeypatch):
    """The injector starts once every service is alive; a controller that exits during start-up ends
    the run with its exit, and the summary lists no fault done (it once raised UnboundLocalError instead)."""
    real = up.service_commands

    def commands(*args, **kwargs):
        cmds = real(*args, **kwargs)
        cmds["controller"] = [sys.executable, "-c", "import sys; sys.exit(4)"]
        return cmds

    monkeypatch.setattr(up, "service_commands", commands)
    got = run_up(tmp_path, RunConfig(max_duration_s=2.0), ("kill:controller@1",))
    assert got["end"].startswith("controller exited with code 4"), got["end"]
    assert got["faults"] == [] and got["completed"] is False


@pytest.mark.live
def test_a_child_that_ignores_sigterm_leaves_its_stacks_then_is_killed(tmp_path, monkeypatch):
    """A hung shutdown is diagnosable: after the grace the supervisor sends SIGQUIT (the services dump
    every thread's stack on it, handover/commands/_service.py), then SIGKILL."""
    import handover.process

    monkeypatch.setattr(handover.process, "STOP_TIMEOUT_S", 0.5)
    script = (
        "import faulthandler, signal, sys, time\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "faulthandler.register(signal.SIGQUIT, all_threads=True)\n"
        "print('ready', flush=True)\n"
        "def stuck_in_shutdown():\n    time.sleep(60)\n"
        "stuck_in_shutdown()\n"
    )
    with Supervisor(tmp_path) as procs:
        child = procs.start("stubborn", [sys.executable, "-c", script])
        deadline = time.monotonic() + 10.0
        while "ready" not in child.log_path.read_text() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert child.stop() == -9
    assert "stuck_in_shutdown" in child.log_path.read_text()
