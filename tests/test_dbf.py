"""Double Bracket Flow (eqs. 1, 2) as the switching schedule rho(t)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.integrate
from numpy.testing import assert_allclose

from shared import paper
from shared.dbf import (
    DoubleBracketFlow,
    dbf_rhs,
    initial_projector,
    omega_matrix,
    simulate,
    switch_time_s,
    t_rho1_below,
)
from shared.errors import ConfigError

pytestmark = pytest.mark.unit

DT = paper.CONTROL_PERIOD_S


def _random_sym(rng, n):
    a = rng.normal(size=(n, n))
    return 0.5 * (a + a.T)


def test_paper_flow_is_symmetric_isospectral_and_a_partition_of_unity():
    traj = simulate(paper.DBF_H0, paper.DBF_N, paper.DBF_OMEGA, 20.0, DT)
    assert_allclose(traj.H, np.transpose(traj.H, (0, 2, 1)), atol=1e-12)
    eig = np.linalg.eigvalsh(traj.H)
    assert_allclose(eig, np.broadcast_to([0.0, 1.0], eig.shape), atol=1e-9)
    assert_allclose(traj.rho.sum(axis=1), 1.0, atol=1e-9)
    assert np.all(traj.rho >= -1e-12) and np.all(traj.rho <= 1 + 1e-12)
    # continuous: no jump of rho larger than the flow speed allows in one 3 ms step
    assert np.max(np.abs(np.diff(traj.rho[:, 0]))) < 0.01


def test_isospectral_for_random_4x4():
    rng = np.random.default_rng(7)
    H0 = _random_sym(rng, 4)
    N = np.diag([1.0, 2.0, 3.0, 4.0])
    W = rng.normal(size=(4, 4))
    W = 0.05 * (W - W.T)
    traj = simulate(H0, N, W, 3.0, 0.02)
    ev0 = np.linalg.eigvalsh(H0)
    for H in traj.H[::10]:
        assert_allclose(np.linalg.eigvalsh(H), ev0, atol=1e-9)
        assert_allclose(H, H.T, atol=1e-12)


def test_integrator_agrees_with_reference_ode_solution():
    rng = np.random.default_rng(3)
    H0 = _random_sym(rng, 3)
    N = np.diag([0.0, 0.5, 1.0])
    W = np.array([[0.0, 0.1, -0.2], [-0.1, 0.0, 0.3], [0.2, -0.3, 0.0]])
    t_end = 2.0
    ref = scipy.integrate.solve_ivp(
        lambda t, h: dbf_rhs(h.reshape(3, 3), N, W).ravel(), (0, t_end), H0.ravel(), rtol=1e-11, atol=1e-12
    )
    H_ref = ref.y[:, -1].reshape(3, 3)
    fast = simulate(H0, N, W, t_end, 0.002)
    slow = simulate(H0, N, W, t_end, 0.02)
    assert fast.t_s[-1] == pytest.approx(t_end, abs=1e-12) and slow.t_s[-1] == pytest.approx(t_end, abs=1e-12)
    H_fast, H_slow = fast.H[-1], slow.H[-1]
    err_fast = np.max(np.abs(H_fast - H_ref))
    err_slow = np.max(np.abs(H_slow - H_ref))
    assert err_fast < 1e-4
    # second order: 10x step -> ~100x error (allow 30x..300x)
    assert 30 < err_slow / err_fast < 300


def test_paper_flow_converges_to_the_stable_equilibrium():
    traj = simulate(paper.DBF_H0, paper.DBF_N, paper.DBF_OMEGA, 40.0, DT)
    H_end = traj.H[-1]
    # Lemma 1 with N = diag(0, 1): rho -> [0, 1] (the Omega term keeps an O(|omega|) offset)
    assert_allclose(traj.rho[-1], [0.0, 1.0], atol=1e-3)
    assert np.max(np.abs(dbf_rhs(H_end, paper.DBF_N, paper.DBF_OMEGA))) < 1e-9
    # stable: a perturbed start returns to the same point
    rot = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    traj2 = simulate(rot @ H_end @ rot.T, paper.DBF_N, paper.DBF_OMEGA, 30.0, DT)
    assert_allclose(traj2.H[-1], H_end, atol=1e-6)


def test_starting_at_diag_1_0_only_omega_moves_h():
    H0 = paper.DBF_H0
    assert_allclose(H0 @ paper.DBF_N - paper.DBF_N @ H0, 0.0)
    still = simulate(H0, paper.DBF_N, np.zeros((2, 2)), 10.0, DT)
    assert_allclose(still.rho[-1], [1.0, 0.0], atol=1e-15)
    moved = simulate(H0, paper.DBF_N, paper.DBF_OMEGA, 10.0, DT)
    assert moved.rho[-1, 0] < 0.01


def test_paper_settings_switch_in_about_5_seconds():
    times = t_rho1_below()
    assert times[0.9] < times[0.5] < times[0.1]
    # §4.2 "about 5 sec": rho1 reaches 0.1 at ~4.96 s after the start
    assert 4.0 < times[0.1] < 6.0
    # the 0.9 -> 0.1 transition itself takes ~2.1 s
    assert 1.5 < switch_time_s(times) < 3.0
    # independent of the step (structure-preserving second-order step)
    assert t_rho1_below(dt_s=0.0005)[0.1] == pytest.approx(times[0.1], abs=1e-3)


def test_larger_omega_switches_faster():
    t = [t_rho1_below(Omega=omega_matrix(w))[0.1] for w in (0.005, 0.02, 0.08, 0.3)]
    assert all(a > b for a, b in itertools.pairwise(t))
    assert t_rho1_below(Omega=omega_matrix(-0.02))[0.1] == pytest.approx(t_rho1_below()[0.1], abs=1e-9)


def test_step_api_and_preallocation():
    flow = DoubleBracketFlow(paper.DBF_H0, paper.DBF_N, paper.DBF_OMEGA)
    assert_allclose(flow.rho, [1.0, 0.0])
    buf = flow.step(DT)
    assert flow.step(DT) is buf  # same buffer, no per-step allocation of rho
    assert flow.t_s == pytest.approx(2 * DT)
    kept = flow.rho
    flow.step(DT)
    assert kept is not flow.rho


def test_bad_inputs_raise_config_error():
    with pytest.raises(ConfigError, match="skew"):
        DoubleBracketFlow(paper.DBF_H0, paper.DBF_N, np.eye(2))
    with pytest.raises(ConfigError, match="symmetric"):
        DoubleBracketFlow(np.array([[1.0, 1.0], [0.0, 0.0]]), paper.DBF_N, paper.DBF_OMEGA)
    with pytest.raises(ConfigError, match="non-zero"):
        omega_matrix(0.0)
    with pytest.raises(ConfigError):
        simulate(paper.DBF_H0, paper.DBF_N, paper.DBF_OMEGA, 1.0, 0.0)


@pytest.mark.parametrize("h", [0.0, 0.1, 0.3, 0.5])
def test_the_initial_projector_has_eigenvalues_1_and_0_and_the_asked_off_diagonal(h):
    """H(0) with off-diagonal h keeps the flow's spectrum {0, 1} (the shares a convex blend, ending at
    (0, 1)); h = 0 is the paper's diag(1, 0), h = 0.1 starts rho_1 at 0.98990, h = 0.5 at 1/2."""
    H0 = initial_projector(h)
    assert_allclose(H0, H0.T, atol=0.0)
    assert_allclose(np.linalg.eigvalsh(H0), [0.0, 1.0], atol=1e-15)
    assert H0[0, 1] == h and H0[0, 0] + H0[1, 1] == pytest.approx(1.0, abs=1e-15)
    expected_rho1 = {0.0: 1.0, 0.1: 0.98989794855663561, 0.3: 0.9, 0.5: 0.5}[h]
    assert H0[0, 0] == pytest.approx(expected_rho1, abs=1e-12)
    if h == 0.0:
        assert_allclose(H0, paper.DBF_H0, atol=0.0)


@pytest.mark.parametrize("h", [-0.01, 0.51, float("nan")])
def test_an_initial_projector_off_diagonal_outside_0_to_half_is_refused(h):
    with pytest.raises(ConfigError, match=r"off-diagonal entry must be in \[0, 0.5\]"):
        initial_projector(h)
