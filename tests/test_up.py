"""``handover up``: the three services as processes on loopback Zenoh, driven by the harness.

Lockstep must reproduce ``handover simulate`` (the in-process loop) for the same scenario:
the same messages carry the same float64 values in the same order, so the tolerance is
1e-9 (float64 round trip through msgpack is exact; the margin only guards against
summation-order noise), and the phase times must be equal. Real time asserts completion
and the paper's internal-force bound (4 N); its timing figures are a benchmark's business
(see the README), not asserted here.
"""

from __future__ import annotations

import io
import json
import re
import threading
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh
from builders import INTERNAL_FORCE_BOUND_N, run_up
from helpers_zenoh import free_port_block, show_summary, tool_config, unique_rig

from handover import cli, sim
from handover.live import up
from handover.live.harness import (
    BASE_DROP_LIMIT_M,
    BASE_HORIZONTAL_LIMIT_M,
    BaseEnvelope,
    Harness,
    InternalForceWatch,
    wait_end,
)
from handover.progress import Progress, phase_line
from handover.sim import SimConfig
from handover.tools.mcap.reader import read_model_error, read_run_config
from shared.config import DEFAULTS, RunConfig
from shared.messages import GroundTruth
from shared.processes import CORE_SERVICES
from shared.scenario import scenario as named_scenario

LOCKSTEP_TOL = 1e-9
CPU_CORES_MAX = 2.5
"""No process of a run can use more than the machine's cores (2 here), with a margin for tick rounding."""
COMPARED = (
    "max_abs_theta_rad",
    "max_internal_force_N",
    "rms_internal_force_N",
    "max_internal_force_sharing_N",
    "max_force_jump_N",
    "max_torque_jump_Nm",
    "max_joint_acc_jump_radps2",
    "two_hand_duration_s",
    "switch_start_s",
    "t_rho1_below_0.1_s",
    "duration_s",
)


@pytest.mark.unit
def test_fallen_threshold_is_the_simulations():
    assert up.THETA_FALLEN_RAD == sim.THETA_FALLEN_RAD


def assert_run_figures(got: dict) -> None:
    """cpu_cores of every process and their total, and the camera's frame rate, in a summary."""
    cores = got["cpu_cores"]
    assert set(cores) == {*CORE_SERVICES, "harness", "total"}, cores
    for name, value in cores.items():
        assert 0.0 < value < CPU_CORES_MAX, (name, cores)
    # each figure is rounded to 3 decimals (cpu_cores), the total from the unrounded ones: the sum of the
    # rounded parts is off it by up to half a unit per figure, total included (a busy run: 1.628 against 1.626)
    assert cores["total"] == pytest.approx(
        sum(v for n, v in cores.items() if n != "total"), abs=0.5e-3 * len(cores) + 1e-9
    )
    assert got["camera_fps"] > 0.0


def assert_progress(text: str, got: dict) -> None:
    """Start-up and one line per phase change, the last one ``done``, its worst internal force that
    of the published states: positive and never above the summary's (taken over every tick)."""
    assert "all services alive after" in text
    phases = re.findall(r"t=\s*[\d.]+ s  (\S+)\s+rho1=([\d.]+)  worst \|f_int\|=(\S+)", text)
    assert next(p[0] for p in phases) == "stabilise_1" and phases[-1][0] == "done", text
    assert float(phases[0][1]) == 1.0 and float(phases[-1][1]) == 0.0
    assert 0.0 < float(phases[-1][2]) <= got["max_internal_force_N"] + 0.005, text  # printed to 0.01 N


@pytest.mark.unit
def test_a_status_that_never_came_is_unavailable_with_its_reason_not_none_silently():
    statuses = {
        "plant": {"error": "status of plant: error reply Timeout (tried for 6 s)"},
        "vision": {"frames": 700, "frames_running": 600, "rejected_total": 0},
        "controller": {"rejected_total": 2},
    }
    f = up.status_fields(statuses)
    assert f["plant_slipped_steps"] is None and f["camera_fps"] is None and f["rejected"]["controller"] == 2
    assert set(f["unavailable"]) == {"plant_watchdog_events", "plant_slipped_steps", "camera_fps", "rejected.plant"}
    assert all("error reply Timeout" in why for why in f["unavailable"].values())
    # vision did not answer: the camera's rate from the tip estimates the controller received, saying so
    f = up.status_fields(
        {
            "vision": {"error": "status of vision: error reply Timeout (tried for 6 s)"},
            "plant": {"watchdog_events": 0, "slipped_steps": 3, "t_sim_s": 10.0, "rejected_total": 0},
            "controller": {"received": {"tip_estimate": 250}, "k": 3000, "run": {"period_s": 0.003}},
        }
    )
    assert f["camera_fps"] == 25.0 and f["camera_fps_source"] == "controller"
    assert "error reply Timeout" in f["unavailable"]["camera_fps.vision"] and "camera_fps" not in f["unavailable"]
    ok = up.status_fields(
        {
            "plant": {"watchdog_events": 0, "slipped_steps": 3, "t_sim_s": 10.0, "rejected_total": 0},
            "vision": {"frames": 700, "frames_running": 600, "rejected_total": 0},
        }
    )
    # the frames of a scene after t_0 over the sim time: not the 100 of t_0 rendered while the plant waited
    assert ok["unavailable"] == {} and ok["camera_fps"] == 60.0 and ok["camera_fps_source"] == "vision"


@pytest.mark.unit
def test_the_host_verdict_says_plainly_what_the_host_could_not_keep_up_with():
    """The slow host of issue 16 against the thresholds (57 of 60 fps, 0.1 % of steps and of deadlines)."""
    slow = {
        "camera_fps": 17.2,
        "plant_slipped_steps": 943,
        "deadline_misses": 30,
        "controller_ticks": 6000,
        "skipped_periods": 0,
    }
    assert up.host_verdict(slow, DEFAULTS) == "camera 17 fps of 60, plant slipped 943 steps, 30 deadline misses"
    kept_up = {"camera_fps": 57.0, "plant_slipped_steps": 18, "deadline_misses": 6, "controller_ticks": 6000}
    assert up.host_verdict(kept_up, DEFAULTS) == "ok"  # 18 of 18,000 steps, 6 of 6,000 ticks: at the limits
    assert up.host_verdict({"controller_ticks": 10}, DEFAULTS) == (
        "camera fps unavailable, plant slipped steps unavailable, deadline misses unavailable"
    )
    assert up.host_verdict(slow, RunConfig(lockstep=True)) == "lockstep: not judged"


@pytest.mark.unit
def test_phase_line_says_time_phase_rho_and_worst_force():
    assert phase_line(4.113, "switch", 0.5, 1.234) == "t=  4.113 s  switch        rho1=0.500  worst |f_int|=1.23 N"
    assert phase_line(0.0, "stabilise_1", 1.0, None).endswith("worst |f_int|=-")


@pytest.mark.unit
def test_quiet_progress_writes_nothing():
    loud, quiet = io.StringIO(), io.StringIO()
    Progress("x", stream=loud).phase(1.0, "track_2", 1.0, None)
    Progress("x", enabled=False, stream=quiet).phase(1.0, "track_2", 1.0, None)
    assert loud.getvalue() == "x: " + phase_line(1.0, "track_2", 1.0, None) + "\n"
    assert quiet.getvalue() == ""


@pytest.mark.unit
def test_internal_force_watch_waits_for_the_ground_truth_of_a_period():
    """f_int = f_1 - rho_1 (f_1 + f_2) of the period's own ground truth, both hands pushing only."""
    gt = {}
    harness = SimpleNamespace(has_gt=lambda k: k in gt, gt_for=lambda k: gt.get(k))
    watch = InternalForceWatch(harness)
    both = np.array([[3.0, 0.0, 9.0], [-1.0, 0.0, 9.0]])  # f_int_x = 3 - 0.5 * 2 = 2
    one = np.array([[5.0, 0.0, 9.0], [0.0, 0.0, 0.0]])  # one hand: not counted
    watch.add(SimpleNamespace(k=0, rho=np.array([1.0, 0.0])))
    watch.add(SimpleNamespace(k=1, rho=np.array([0.5, 0.5])))
    gt[0] = SimpleNamespace(f_W_hand=one)
    assert watch.worst_N() is None  # period 1 has no ground truth yet: kept, not paired with period 0's
    gt[1] = SimpleNamespace(f_W_hand=both)
    assert watch.worst_N() == pytest.approx(2.0, abs=1e-12)


@pytest.mark.unit
def test_base_envelope_is_a_drop_below_nominal_or_a_distance_from_the_reference():
    stopped = BaseEnvelope.for_scenario(named_scenario("stopped"))
    z0 = stopped.p_W_nominal[2]
    assert z0 == 0.5 and (BASE_DROP_LIMIT_M, BASE_HORIZONTAL_LIMIT_M) == (0.15, 0.25)
    assert stopped.breach(3.0, np.array([0.03, -0.03, z0 - 0.149])) == ""
    assert stopped.breach(39.0, np.array([0.0, 0.0, -6700.0])) == (
        "base left its envelope at t=39.000 s (z=-6700.000 m, more than 0.15 m below its nominal 0.5 m)"
    )
    assert stopped.breach(2.0, np.array([0.0, 0.0, z0 - 0.151])).startswith(
        "base left its envelope at t=2.000 s (z=0.349 m"
    )
    assert stopped.breach(2.0, np.array([0.2, 0.0, z0 + 0.3])) == ""  # lifted is not fallen
    assert stopped.breach(2.0, np.array([0.2, 0.16, z0])) == (
        "base left its envelope at t=2.000 s (z=0.500 m, 0.256 m from its reference horizontally, limit 0.25 m)"
    )
    # moving: the reference starts 0.2 m to -y and moves at 3 cm/s along +y
    moving = BaseEnvelope.for_scenario(named_scenario("moving"))
    assert moving.breach(0.0, np.array([0.0, -0.2, z0])) == ""
    assert moving.breach(10.0, np.array([0.0, 0.1, z0])) == ""  # on the reference at t = 10 s
    assert moving.breach(10.0, np.array([0.0, -0.2, z0])) != ""  # left behind at the start: 0.3 m off


@pytest.mark.live
def test_the_harness_ends_the_run_fallen_when_the_base_leaves_its_envelope():
    def gt(t_s: float, z_m: float) -> GroundTruth:  # pendulum upright: only the base says it fell
        return GroundTruth(
            seq=0,
            t_sim_s=t_s,
            p_W_base=np.array([0.0, 0.0, z_m]),
            quat_W_base=np.array([1.0, 0.0, 0.0, 0.0]),
            theta=np.zeros(2),
            theta_dot=np.zeros(2),
            p_W_tip=np.array([0.0, 0.0, z_m + 0.5]),
            f_W_hand=np.zeros((2, 3)),
            tau_W_hand=np.zeros((2, 3)),
        )

    with zenoh.open(tool_config(free_port_block(3))) as session:
        harness = Harness(session, unique_rig(), DEFAULTS.period_s, BaseEnvelope.for_scenario(DEFAULTS.scenario_spec))
        try:
            harness._on_gt(gt(1.0, 0.5))
            harness._on_gt(gt(1.2, 0.3))
            harness._on_gt(gt(1.3, 0.2))  # reported once
            fallen, reason = wait_end(harness, lambda: None, threading.Event(), 40.0, lockstep=False)
        finally:
            harness.undeclare()
    assert fallen is True
    assert reason == "base left its envelope at t=1.200 s (z=0.300 m, more than 0.15 m below its nominal 0.5 m)"
    assert harness.left_envelope == reason and harness.events.empty()


@pytest.mark.inprocess
def test_simulate_prints_progress_and_loop_speed_unless_quiet(capsys):
    args = ["simulate", "--json", "--set", "max_duration_s=0.3"]
    assert cli.main(args) == 1  # 0.3 s of sim time: not completed
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary["wall_s"] > 0.0 and summary["realtime_factor"] > 0.0
    assert summary["realtime_factor"] == pytest.approx(summary["duration_s"] / summary["wall_s"], rel=1e-2)
    assert "handover simulate: " + phase_line(0.0, "stabilise_1", 1.0, None) in err
    assert cli.main([*args, "--quiet"]) == 1
    assert capsys.readouterr().err == ""


@pytest.mark.live
@pytest.mark.parametrize(("name", "model_error"), [("stopped", "none"), ("moving", "none"), ("stopped", "rough")])
def test_lockstep_reproduces_simulate(name, model_error, tmp_path):
    """Also with model error (issue 19): the plant and the camera's scene on the true rig, the
    controller and the tracker's calibration on the nominal one, in both runners alike."""
    expected = sim.run(SimConfig(RunConfig(scenario=name, model_error=model_error))).summary
    progress = io.StringIO()
    got = run_up(tmp_path / "run", RunConfig(scenario=name, lockstep=True, model_error=model_error), progress=progress)
    assert got["end"] == "done", got
    assert got["completed"] is True and expected["completed"] is True
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
    assert got["phase_times"] == expected["phase_times"]
    assert got["ticks"] == expected["ticks"]
    assert got["tip_updates"] == expected["tip_updates"]
    assert got["tip_rejected_stale"] == expected["tip_rejected_stale"] == 0
    assert got["safe_state_events"] == expected["safe_state_events"] == 0
    assert got["last_fault"] == expected["last_fault"] == ""
    # one summary builder (handover.summary.run_summary): every in-process field is in the distributed summary
    assert set(expected) <= set(got), f"missing from handover up's summary: {sorted(set(expected) - set(got))}"
    assert got["max_innovation_sigmas"] == expected["max_innovation_sigmas"] > 0.0
    for field in COMPARED:
        np.testing.assert_allclose(got[field], expected[field], rtol=0, atol=LOCKSTEP_TOL, err_msg=field)
    assert got["missing_ground_truth"] == 0
    assert got["joint_acc_from_plant"] is True
    assert got["rejected"] == {"plant": 0, "vision": 0, "controller": 0}
    assert got["plant_watchdog_events"] == 0
    assert got["deadline_misses"] == 0
    assert got["compute_us"]["p50"] > 0.0
    assert (tmp_path / "run" / "summary.json").is_file()
    assert (tmp_path / "run" / "run.npz").is_file()
    assert read_run_config(tmp_path / "run" / "run.mcap") == RunConfig(
        scenario=name, lockstep=True, model_error=model_error
    )
    assert got["model_error"] == expected["model_error"]
    assert read_model_error(tmp_path / "run" / "run.mcap") == got["model_error"]
    assert (got["model_error"]["error_scale"] > 0.0) == (model_error != "none")
    assert_run_figures(got)
    assert_progress(progress.getvalue(), got)


SWAP_TOL = 1e-6
"""The lockstep swap run against simulate's: the same rule decides the swap (the plant's arbiter, in both),
so the force and the swap's start agree to rounding."""


@pytest.mark.live
def test_lockstep_with_a_standby_reproduces_simulates_swap():
    """``handover up --lockstep --standby --standby-design redesign --swap-at-s 6`` (the plant advancing on
    both controllers' commands, the swap decided by the arbiter's rule at a period's end) equals
    ``handover simulate`` with the same flags: the internal force (the run's and the swap's), the tilt,
    the swap's start (6.003 s: decided at the end of the period whose end reaches 6 s, begun two periods
    on) and end, and the hand-over's phase times. Not the rms force: ``handover up``'s ticks are the record
    of the controller that leads at the end (its own ``rho``), simulate's the share-weighted blend of both
    (measured: 0.16480 N against 0.16513 N)."""
    run = RunConfig(standby=True, standby_design="redesign", swap_at_s=6.0)
    expected = sim.run(SimConfig(run)).summary
    got = up.run_up(
        up.UpConfig(replace(run, lockstep=True), port_base=free_port_block(4), rig=unique_rig()),
        progress=Progress("handover up", stream=io.StringIO()),
    )
    show_summary(got, "end", "swaps", "failovers", "plant_refusals")
    assert got["end"] == "done", got
    assert got["completed"] is True and expected["completed"] is True
    assert expected["swap"]["t_start_s"] == pytest.approx(6.003, abs=1e-9)
    (swap,) = got["swaps"]
    assert swap["completed"] is True and (swap["from"], swap["to"]) == ("controller", "standby")
    assert swap["t_start"] == pytest.approx(expected["swap"]["t_start_s"], abs=SWAP_TOL)
    assert swap["t_done"] == pytest.approx(expected["swap"]["t_done_s"], abs=SWAP_TOL)
    assert swap["max_internal_force_N"] == pytest.approx(expected["swap"]["max_internal_force_N"], abs=SWAP_TOL)
    for field in ("max_internal_force_N", "max_abs_theta_rad"):
        np.testing.assert_allclose(got[field], expected[field], rtol=0, atol=SWAP_TOL, err_msg=field)
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
    assert got["phase_times"] == expected["phase_times"]
    assert got["failovers"] == [] and got["swaps_refused"] == []
    assert got["plant_refusals"]["share"] == 0 and got["plant_refusals"]["sum"] == 0


REALTIME_THETA_BOUND_RAD = 0.1


@pytest.fixture(scope="module", params=["stopped", "moving"])
def realtime_run(request, tmp_path_factory):
    progress = io.StringIO()
    out_dir = tmp_path_factory.mktemp(f"rt-{request.param}")
    shown = (
        "end",
        "completed",
        "max_internal_force_N",
        "max_abs_theta_rad",
        "deadline_misses",
        "lateness_us",
        "compute_us",
        "tip_age_ms",
        "joint_to_torque_rtt_us",
        "safe_state_events",
        "plant_watchdog_events",
        "missing_ground_truth",
        "cpu_cores",
        "camera_fps",
    )
    got = run_up(out_dir, RunConfig(scenario=request.param), progress=progress, shown=shown)
    return got, progress.getvalue()


@pytest.mark.live
def test_realtime_handover_completes(realtime_run):
    got, _ = realtime_run
    assert got["controller_ticks"] > 0
    assert got["lateness_us"]["max"] >= got["lateness_us"]["p50"] >= 0.0
    assert got["completed"] is True, got
    assert got["max_abs_theta_rad"] < REALTIME_THETA_BOUND_RAD
    # the plant's own timing reaches the summary: 1 ms steps, each with its work measured
    assert got["plant_step_work_us"]["max"] >= got["plant_step_work_us"]["p50"] > 0.0
    assert isinstance(got["plant_slipped_steps"], int) and got["plant_slipped_steps"] >= 0
    # every status field is there; the host verdict says ok or what fell short
    assert got["unavailable"] == {}, got["unavailable"]
    assert got["host"] == up.host_verdict(got, DEFAULTS) and isinstance(got["host"], str) and got["host"]


@pytest.mark.live
def test_realtime_run_figures_and_progress(realtime_run):
    got, progress = realtime_run
    assert_run_figures(got)
    assert_progress(progress, got)


@pytest.mark.live
def test_realtime_internal_force_within_the_papers_bound(realtime_run):
    got, _ = realtime_run
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
