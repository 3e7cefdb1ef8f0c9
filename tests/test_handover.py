"""The whole hand-over in one process (issue: two-arm rig), stopped and moving, and the baselines.

Each full run takes 5-15 s on this machine; every scenario runs once per session (the stopped and moving
runs are tests/conftest.py's ``default_run`` and ``moving_run``, the baselines module fixtures).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from builders import INTERNAL_FORCE_BOUND_N

from handover.metrics import internal_force
from handover.sim import SimConfig, SimResult, run
from handover.tools.mcap.writer import write_run
from shared import paper
from shared.config import DEFAULTS, RunConfig

# on one xdist worker with tests/test_swap_sim.py: both read the session's default_run (tests/conftest.py)
pytestmark = [pytest.mark.inprocess, pytest.mark.xdist_group("default_run")]

THETA_BOUND_RAD = 0.1
"""The pendulum never leaves +-0.1 rad (5.7 deg); the initial disturbance is 0.02 rad."""


def _written(tmp_path_factory, result: SimResult, scenario_name: str, switching: str) -> tuple[dict, dict]:
    """The run's summary and its arrays as ``handover simulate --out`` writes them (run.npz)."""
    out = tmp_path_factory.mktemp(f"{scenario_name}-{switching}")
    config = RunConfig(scenario=scenario_name, switching=switching)
    write_run(out, result.arrays, result.summary, config)
    return result.summary, dict(np.load(out / "run.npz"))


def _run(tmp_path_factory, scenario_name: str, switching: str) -> tuple[dict, dict]:
    return _written(
        tmp_path_factory,
        run(SimConfig(RunConfig(scenario=scenario_name, switching=switching))),
        scenario_name,
        switching,
    )


@pytest.fixture(scope="module")
def dbf_stopped(tmp_path_factory, default_run):
    return _written(tmp_path_factory, default_run, "stopped", "dbf")  # the session's run (tests/conftest.py)


@pytest.fixture(scope="module")
def dbf_moving(tmp_path_factory, moving_run):
    return _written(tmp_path_factory, moving_run, "moving", "dbf")


@pytest.fixture(scope="module")
def hard_stopped(tmp_path_factory):
    return _run(tmp_path_factory, "stopped", "hard")


@pytest.fixture(scope="module")
def reliable_stopped(tmp_path_factory):
    return _run(tmp_path_factory, "stopped", "reliable")


@pytest.mark.parametrize("which", ["dbf_stopped", "dbf_moving"])
def test_dbf_hand_over_completes_with_the_papers_internal_force(which, request):
    summary, a = request.getfixturevalue(which)
    assert summary["completed"], summary
    assert summary["max_abs_theta_rad"] < THETA_BOUND_RAD
    # §4.3: "The internal force that occurred during hand over operation is less than 4 [N]"
    assert summary["max_internal_force_N"] < INTERNAL_FORCE_BOUND_N
    # the phases ran in the paper's order: (i) one arm, (ii) both, (iii) the other arm
    order = [
        "stabilise_1",
        "approach_2",
        "track_2",
        "grip_2",
        "switch",
        "release_1",
        "retreat_1",
        "stabilise_2",
        "done",
    ]
    times = [summary["phase_times"][p] for p in order]
    assert times == sorted(times)
    # arm 1 let go only once the switch was complete, and arm 2 held alone at the end
    release = np.searchsorted(a["t_s"], summary["phase_times"]["release_1"])
    assert a["rho"][release - 1, 0] < 0.011
    assert a["holding"][-1].tolist() == [False, True]


def test_dbf_sharing_is_continuous_and_sums_to_one(dbf_stopped):
    summary, a = dbf_stopped
    rho = a["rho"]
    np.testing.assert_allclose(rho.sum(axis=1), 1.0, atol=1e-9)
    assert rho.min() >= 0.0 and rho.max() <= 1.0
    both = a["holding"].all(axis=1)
    # during the two-hand phase rho moves by less than 0.5 % of the force per 3 ms tick
    assert np.abs(np.diff(rho[both, 0])).max() < 0.005
    # the switch took "about 5 sec" from its start (§4.2) and completed in the run
    assert 3.0 < summary["t_rho1_below_0.1_s"] < 7.0


def test_moving_base_travels_at_3_cm_per_s(dbf_moving):
    _summary, a = dbf_moving
    t, y = a["t_s"], a["p_base_m"][:, 1]
    slope = np.polyfit(t[t > 2.0], y[t > 2.0], 1)[0]
    assert slope == pytest.approx(paper.BASE_SPEED_MOVING_MPS, rel=0.05)
    assert y[-1] - y[0] > 0.35


def test_internal_force_formula_is_antisymmetric(dbf_stopped):
    _, a = dbf_stopped
    f, rho = a["f_meas_N"], a["rho"]
    f_int = internal_force(f, rho)
    other = -(f[:, 1, :2] - rho[:, 1:2] * (f[:, 0, :2] + f[:, 1, :2]))
    np.testing.assert_allclose(f_int, other, atol=1e-9)


def test_hard_switch_jumps_where_dbf_is_smooth(dbf_stopped, hard_stopped):
    dbf, _ = dbf_stopped
    hard, _ = hard_stopped
    assert hard["completed"]
    # the whole load (weight and stabilising force) moves from one hand to the other in one tick
    assert hard["max_force_jump_N"] > 3.0 * dbf["max_force_jump_N"]
    assert hard["max_force_jump_N"] > 0.8 * 9.81 * (0.5 + 0.66)


def test_reliable_design_applies_twice_the_input_and_squeezes_the_base(dbf_stopped, reliable_stopped):
    dbf, _ = dbf_stopped
    rel, a = reliable_stopped
    assert rel["completed"]
    both = a["holding"].all(axis=1)
    # §1: each independent controller applies its full output: about twice the required input
    commanded = np.linalg.norm(a["f_W_hand"][both, :, :2].sum(axis=1), axis=1)
    required = np.linalg.norm(a["u_N"][both], axis=1)
    active = required > 0.05
    assert np.median(commanded[active] / required[active]) == pytest.approx(2.0, rel=0.1)
    assert rel["max_commanded_excess_N"] > 0.2 and dbf["max_commanded_excess_N"] < 1e-9
    # ... and the two controllers' disagreement becomes internal force (§1, §4.3)
    assert rel["rms_internal_force_N"] > 5.0 * dbf["rms_internal_force_N"]
    assert rel["max_internal_force_N"] > dbf["max_internal_force_N"]


def test_runs_are_deterministic_for_a_seed():
    short = replace(DEFAULTS, max_duration_s=0.6)
    a = run(SimConfig(replace(short, seed=5))).summary
    b = run(SimConfig(replace(short, seed=5))).summary
    c = run(SimConfig(replace(short, seed=6))).summary
    assert a == b
    assert a["max_abs_theta_rad"] != c["max_abs_theta_rad"]
