"""A planned swap between two controllers, in process (``handover simulate --standby --swap-at-s 6``,
through the plant's arbiter as the live plant runs it): the paper's K hands authority to the re-designed
K by the DBF shares in the two-hand phase, bumplessly; both controllers at full output instead (§1's
"reliable control") push the hands against each other. A shadow controller takes the leader's grip changes as its own.

Three in-process runs (seed 0, stopped, ~5-15 s each): no swap and the dbf swap (tests/conftest.py's
``default_run`` and ``swap_run``, shared with other modules), the ``both`` baseline.
"""

from __future__ import annotations

import numpy as np
import pytest
from builders import INTERNAL_FORCE_BOUND_N

from handover import sim
from services.controller.build import build_controller, controller_config
from services.controller.controller import GRIP_2, RELEASE_1, STABILISE_1, SWITCH, TRACK_2, ControllerInputs
from services.plant.plant import plant_from_run
from shared import rig
from shared.authority import SHARE_TOLERANCE
from shared.config import RunConfig

# on one xdist worker with tests/test_handover.py: both read the session's default_run (tests/conftest.py)
pytestmark = pytest.mark.xdist_group("default_run")

SWAP_AT_S = 6.0
"""In the two-hand phase (both hands hold from 4.17 s, arm 1 lets go at 10.71 s)."""
SWAP_START_S = 6.003
"""The live rule: decided at the end of the period whose end reaches 6 s (period 1999, ending at 6.000 s),
begun two periods on (period 2001, 6.003 s)."""
F_INT_MAX_N = INTERNAL_FORCE_BOUND_N
"""The paper's bound on the internal force through a swap (dbf measured: 1.516 N for the run, the
grasp transient before the swap; 0.319 N from the swap's start to 1 s after it is done)."""
TORQUE_JUMP_TOLERANCE = 1.25
"""The largest commanded-torque jump of the swap run may exceed the no-swap run's by this factor. The
jumps of 12-15 N m are encoder noise through the feedback, all over the two-hand phase (no swap: 12.50
N m at 9.38 s, 12.39 at 5.93 s, ...); after the swap the noise is the re-designed K's, whose own run
without a swap jumps 13.78 N m (1.10 times). Measured with the swap begun at 6.003 s: 15.32 N m (1.23
times; begun at 6.000 s, the former in-process rule: 13.44 N m), of which the shares' change is 1.3e-4
N m (``max_blend_step_Nm``)."""
BLEND_STEP_MAX_NM = 0.01
"""The part of one period's torque jump that is the shares' change, dbf: 1.4e-4 N m measured (a hard
swap between the same two warm controllers: 0.066 N m; both at full output: 48 N m)."""


def _run(**settings) -> sim.SimResult:
    return sim.run(sim.SimConfig(RunConfig(**settings)))


@pytest.fixture(scope="module")
def no_swap(default_run) -> dict:
    return default_run.summary  # the session's runs (tests/conftest.py)


@pytest.fixture(scope="module")
def dbf_swap(swap_run) -> sim.SimResult:
    return swap_run  # swap_at_s=6.0, SWAP_AT_S


@pytest.mark.inprocess
def test_the_dbf_swap_completes_bumplessly(dbf_swap, no_swap):
    s, swap = dbf_swap.summary, dbf_swap.summary["swap"]
    assert s["completed"] and not s["fallen"] and s["safe_state_events"] == 0
    assert swap["certificate"] == "" and swap["t_start_s"] == pytest.approx(SWAP_START_S, abs=1e-9)
    assert swap["t_done_s"] is not None and swap["t_done_s"] < s["duration_s"] - 1.0  # done, then 1 s judged
    assert s["max_internal_force_N"] < F_INT_MAX_N and swap["max_internal_force_N"] < F_INT_MAX_N
    assert s["max_torque_jump_Nm"] <= TORQUE_JUMP_TOLERANCE * no_swap["max_torque_jump_Nm"]
    assert swap["max_blend_step_Nm"] < BLEND_STEP_MAX_NM


@pytest.mark.inprocess
def test_the_shares_sum_to_one_through_the_dbf_swap(dbf_swap):
    a = dbf_swap.arrays
    t, shares = a["t_s"], a["shares"]
    assert shares.shape == (t.size, 2)
    assert np.abs(shares.sum(axis=1) - 1.0).max() <= SHARE_TOLERANCE
    done = t >= dbf_swap.summary["swap"]["t_done_s"]
    np.testing.assert_array_equal(shares[t < SWAP_AT_S - 1e-9], [[1.0, 0.0]] * int((t < SWAP_AT_S - 1e-9).sum()))
    np.testing.assert_array_equal(shares[done], [[0.0, 1.0]] * int(done.sum()))
    assert np.diff(shares[:, 1]).min() >= 0.0  # authority moves one way only
    assert 0.4 < shares[np.searchsorted(t, 10.0), 1] < 0.6  # half way ~4 s in (omega 0.02)


@pytest.mark.inprocess
def test_both_at_full_output_fights_where_the_blend_does_not(dbf_swap):
    both = _run(standby=True, standby_design="redesign", swap_at_s=SWAP_AT_S, swap_mode="both").summary
    dbf = dbf_swap.summary
    # measured: 16.08 N against 0.319 N from the swap's start; 50.6 N m against 13.4 N m
    assert both["swap"]["max_internal_force_N"] > max(F_INT_MAX_N, 10.0 * dbf["swap"]["max_internal_force_N"])
    assert both["max_internal_force_N"] > 2.0 * dbf["max_internal_force_N"]
    assert both["max_torque_jump_Nm"] > 2.0 * dbf["max_torque_jump_Nm"]
    assert both["swap"]["max_share_sum_error"] == 1.0  # the sum of two full outputs


@pytest.mark.unit
def test_a_shadow_takes_the_leaders_grip_changes_as_its_own():
    run = RunConfig()
    _, states = plant_from_run(run)
    q = np.array([st.q for st in states])
    c = build_controller(rig.DEFAULT_PARAMS, run.scenario_spec, controller_config(run), q)
    c.step(ControllerInputs(0.0, q, np.zeros_like(q), (True, False)))
    c.follow_grips((True, True))  # arm 2 closed before arm 2's approach: not a change to follow
    assert c.phase == STABILISE_1 and c.grip_fault((True, True)).startswith("grip of arm2 closed")
    c.phase = TRACK_2  # the leader's grasp closes while this one still tracks
    c.follow_grips((True, True))
    assert c.phase == GRIP_2 and c.grip_fault((True, True)) == ""
    c.step(ControllerInputs(0.003, q, np.zeros_like(q), (True, True)))
    assert c.phase == SWITCH and c.grip_fault((True, True)) == ""
    c.follow_grips((False, True))  # the leader released arm 1 while this one still shares
    assert c.phase == RELEASE_1 and c.grip_fault((False, True)) == ""
