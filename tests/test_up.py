"""``handover up``: the three services as processes on loopback Zenoh, driven by the harness.

Lockstep must reproduce ``handover simulate`` (the in-process loop) for the same scenario:
the same messages carry the same float64 values in the same order, so the tolerance is
1e-9 (float64 round trip through msgpack is exact; the margin only guards against
summation-order noise), and the phase times must be equal. Real time asserts completion
and the paper's internal-force bound (4 N); its timing figures are a benchmark's business
(see the README), not asserted here.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

from handover import sim  # noqa: E402
from handover import up  # noqa: E402
from handover.sim import SimConfig  # noqa: E402
from shared.config import RunConfig  # noqa: E402

sys.path.insert(0, str(ROOT / "tests"))
from helpers_zenoh import free_port_block, unique_rig  # noqa: E402

INTERNAL_FORCE_BOUND_N = 4.0
LOCKSTEP_TOL = 1e-9
COMPARED = ("max_abs_theta_rad", "max_internal_force_N", "rms_internal_force_N", "max_force_jump_N",
            "max_torque_jump_Nm", "max_joint_acc_jump_radps2", "two_hand_duration_s", "switch_start_s",
            "t_rho1_below_0.1_s", "duration_s")


def test_fallen_threshold_is_the_simulations():
    assert up.THETA_FALLEN_RAD == sim.THETA_FALLEN_RAD


@pytest.mark.parametrize("name", ["stopped", "moving"])
def test_lockstep_reproduces_simulate(name, tmp_path):
    expected = sim.run(SimConfig(RunConfig(scenario=name))).summary
    got = up.run_up(up.UpConfig(RunConfig(scenario=name, lockstep=True), port_base=free_port_block(3), rig=unique_rig(),
                                out_dir=tmp_path / "run"))
    assert got["end"] == "done", got
    assert got["completed"] is True and expected["completed"] is True
    assert got["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
    assert got["phase_times"] == expected["phase_times"]
    assert got["ticks"] == expected["ticks"]
    assert got["tip_updates"] == expected["tip_updates"]
    assert got["safe_state_events"] == expected["safe_state_events"] == 0
    assert got["last_fault"] == expected["last_fault"] == ""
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


REALTIME_THETA_BOUND_RAD = 0.1


@pytest.fixture(scope="module", params=["stopped", "moving"])
def realtime_run(request, tmp_path_factory):
    got = up.run_up(up.UpConfig(RunConfig(scenario=request.param), port_base=free_port_block(3),
                                rig=unique_rig(), out_dir=tmp_path_factory.mktemp(f"rt-{request.param}")))
    print({k: got.get(k) for k in ("end", "completed", "max_internal_force_N", "max_abs_theta_rad",
                                   "deadline_misses", "lateness_us", "compute_us", "tip_age_ms",
                                   "joint_to_torque_rtt_us", "safe_state_events", "plant_watchdog_events",
                                   "missing_ground_truth")})
    return got


def test_realtime_handover_completes(realtime_run):
    got = realtime_run
    assert got["controller_ticks"] > 0
    assert got["lateness_us"]["max"] >= got["lateness_us"]["p50"] >= 0.0
    assert got["completed"] is True, got
    assert got["max_abs_theta_rad"] < REALTIME_THETA_BOUND_RAD
    # the plant's own timing reaches the summary: 1 ms steps, each with its work measured
    assert got["plant_step_work_us"]["max"] >= got["plant_step_work_us"]["p50"] > 0.0
    assert isinstance(got["plant_slipped_steps"], int) and got["plant_slipped_steps"] >= 0


def test_realtime_internal_force_within_the_papers_bound(realtime_run):
    assert realtime_run["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
