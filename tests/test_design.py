"""Controller design of §4.2: the printed K is a discrete-time design at 3 ms, re-derived with python-control."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared import paper
from shared.design import (
    LinearController,
    best_sample_period,
    closed_loop,
    comparison_table,
    discretise,
    frequency_response_difference,
    interpretation_scan,
    lqr_gain,
    observer_controller,
    paper_controller,
    redesign_controller,
    spectral_radius,
)
from shared.errors import DesignError
from shared.pendulum import LinearPlant, printed_plant

pytestmark = pytest.mark.unit

T = paper.CONTROL_PERIOD_S


def test_printed_k_is_discrete_time_at_3ms():
    rows = interpretation_scan((0.001, 0.002, 0.003, 0.004, 0.005, 0.01))
    assert best_sample_period(rows) == pytest.approx(0.003)
    by_T = {r.T_s: r for r in rows}
    assert by_T[0.003].dk_rel_error < 0.02
    assert by_T[0.003].eig_error < 0.005
    # neighbours and the continuous reading are far off
    assert by_T[0.002].dk_rel_error > 0.4 and by_T[0.005].dk_rel_error > 0.3
    assert by_T[None].dk_rel_error > 0.9
    # printed AK read as continuous matrices has right-half-plane eigenvalues
    assert np.all(np.linalg.eigvals(paper.AK_PRINTED).real > 0.7)
    assert np.all(np.abs(np.linalg.eigvals(paper.AK_PRINTED)) < 1.0)


def test_printed_k_stabilises_printed_plant_at_3ms():
    radius = spectral_radius(closed_loop(printed_plant(), paper_controller(T)))
    assert 0.98 < radius < 0.995


def test_printed_k_read_as_continuous_does_not_stabilise():
    plant = printed_plant()
    b = plant.B[:, [0]]
    A_cl = np.block(
        [
            [plant.A + b @ paper.DK_PRINTED @ plant.C, b @ paper.CK_PRINTED],
            [paper.BK_PRINTED @ plant.C, paper.AK_PRINTED],
        ]
    )
    assert np.max(np.linalg.eigvals(A_cl).real) > 0.0


def test_redesign_matches_printed_controller():
    k = redesign_controller(T)
    assert_allclose(k.DK, paper.DK_PRINTED, rtol=0.02)
    eig = np.sort(np.linalg.eigvals(k.AK).real)
    assert_allclose(eig, np.sort(np.linalg.eigvals(paper.AK_PRINTED).real), atol=0.005)
    fr = frequency_response_difference(k, paper_controller(T))
    assert fr.shape == (1, 2)
    assert np.max(fr) < 0.10
    assert spectral_radius(closed_loop(printed_plant(), k)) < 0.99


def test_observer_error_poles_at_0_8():
    plant = printed_plant()
    sysd = discretise(LinearPlant(plant.A, plant.B[:, [0]], plant.C), T)
    # the reduced observer alone (K = 0): AK is the observer error matrix F
    AK, _, CK, _ = observer_controller(plant, np.zeros((1, 4)), T, 0.8)
    assert_allclose(np.linalg.eigvals(AK), [0.8, 0.8], atol=1e-6)
    assert_allclose(CK, 0.0)
    assert sysd.A.shape == (4, 4)


def test_observer_controller_equals_full_state_lqr_transfer_when_observer_is_exact():
    """Separation: closed-loop eigenvalues are the LQR poles plus the observer poles."""
    plant = printed_plant()
    K = lqr_gain(plant, T)
    k = redesign_controller(T)
    sysd = discretise(LinearPlant(plant.A, plant.B[:, [0]], plant.C), T)
    lqr_poles = np.linalg.eigvals(sysd.A - sysd.B @ K)
    expected = np.concatenate([lqr_poles, [0.8, 0.8]])
    got = np.linalg.eigvals(closed_loop(plant, k))
    assert_allclose(np.sort_complex(got), np.sort_complex(expected), atol=1e-5)


def test_discrete_lqr_cost_equals_riccati_value():
    plant = printed_plant()
    sysd = discretise(LinearPlant(plant.A, plant.B[:, [0]], plant.C), T)
    Q = np.diag(paper.LQR_STATE_WEIGHTS)
    K, S, _ = ct.dlqr(sysd.A, sysd.B, Q, paper.LQR_INPUT_WEIGHT)
    assert_allclose(K, lqr_gain(plant, T), rtol=1e-10)
    x = np.array([0.05, 0.02, 0.0, 0.0])
    cost = 0.0
    Acl = sysd.A - sysd.B @ K
    for _ in range(20000):
        u = -K @ x
        cost += x @ Q @ x + paper.LQR_INPUT_WEIGHT * float(u @ u)
        x = Acl @ x
    assert cost == pytest.approx(float(np.array([0.05, 0.02, 0, 0]) @ S @ np.array([0.05, 0.02, 0, 0])), rel=1e-6)


def test_closed_loop_rho_split_is_invariant_for_equal_columns():
    plant = printed_plant()
    k = paper_controller(T)
    A1 = closed_loop(plant, k, (1.0, 0.0))
    for r in (0.0, 0.3, 0.5, 1.0):
        assert_allclose(closed_loop(plant, k, (r, 1.0 - r)), A1, atol=1e-12)
    # half the force only: the loop changes
    assert np.max(np.abs(closed_loop(plant, k, (0.5, 0.0)) - A1)) > 1e-3


def test_controller_statespace_and_validation():
    k = paper_controller(T)
    sys = k.as_statespace()
    assert sys.dt == T and sys.ninputs == 2 and sys.noutputs == 1 and sys.nstates == 2
    assert_allclose(sys.D, paper.DK_PRINTED)
    with pytest.raises(DesignError, match="shapes"):
        LinearController(np.eye(2), np.eye(3), np.ones((1, 2)), np.ones((1, 2)), T)
    with pytest.raises(DesignError, match="sample period"):
        LinearController(np.eye(2), np.eye(2), np.ones((1, 2)), np.ones((1, 2)), 0.0)


def test_redesign_refuses_unstable_closed_loop():
    plant = printed_plant()
    with pytest.raises(DesignError, match="unit circle"):
        redesign_controller(T, observer_pole=1.2)
    # no input: the unstable pendulum mode is not stabilisable, the LQR must fail loudly
    with pytest.raises(DesignError, match="LQR design failed"):
        redesign_controller(T, plant=LinearPlant(plant.A, np.zeros_like(plant.B), plant.C))
    # a hand mounted mirrored (force sign reversed): the design for Sigma destabilises it
    mirrored = LinearPlant(plant.A, -plant.B, plant.C)
    with pytest.raises(DesignError, match="does not stabilise"):
        redesign_controller(T, verify_plant=mirrored)


def test_redesign_on_printed_sigma_stabilises_the_physical_linearisation():
    from shared.pendulum import SIGMA_PENDULUM, linearise

    for params in (SIGMA_PENDULUM, paper.PRINTED_PENDULUM):
        k = redesign_controller(T, verify_plant=linearise(params))
        assert spectral_radius(closed_loop(linearise(params), k)) < 1.0


def test_comparison_table_rows():
    rows = {r.quantity: r for r in comparison_table(T)}
    assert rows["DK[1]"].paper == pytest.approx(-1592.658)
    assert abs(rows["DK[1]"].relative_difference) < 0.01
    assert abs(rows["DK[0]"].relative_difference) < 0.02
    assert rows["closed-loop spectral radius"].paper < 1.0
    assert rows["closed-loop spectral radius"].redesign < 1.0
    assert rows["max rel |K(e^jwT)| diff[0]"].redesign < 0.1


def test_redesign_reproduces_the_printed_realisation_elementwise():
    # Same state coordinates (w = v_hat - L p): not only the transfer function matches.
    k = redesign_controller(T)
    assert_allclose(k.AK, paper.AK_PRINTED, atol=0.002)
    assert_allclose(k.BK, paper.BK_PRINTED, rtol=0.005)
    assert_allclose(k.CK, paper.CK_PRINTED, rtol=0.005)


def test_design_command_report_and_bad_arguments():
    from handover.commands.design import build_report
    from shared.errors import ConfigError

    report = build_report(T, 0.02)
    assert report["T"] == T
    for name in ("paper", "redesign"):
        assert set(report[name]) >= {"AK", "BK", "CK", "DK", "spectral_radius"}
        assert report[name]["spectral_radius"] < 1.0
    times = report["dbf"]["t_rho1_below"]
    assert list(times) == ["0.9", "0.5", "0.1"]
    assert 4.0 < times["0.1"] < 6.0
    assert report["linearisation"]["fitted_params"]["M_kg"] == pytest.approx(0.50, abs=0.01)
    with pytest.raises(ConfigError, match="--T"):
        build_report(0.0, 0.02)
    with pytest.raises(ConfigError, match="--omega"):
        build_report(T, 0.0)
