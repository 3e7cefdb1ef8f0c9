"""Linearisation of the §4.1 pendulum, the fit to the printed Sigma, and the nonlinear model."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared import paper
from shared.paper import PendulumParams
from shared.pendulum import (
    SIGMA_PENDULUM,
    accelerations,
    compare_with_printed,
    fit_printed_sigma,
    linearise,
    printed_plant,
    state_derivative,
)

pytestmark = pytest.mark.unit


def test_printed_parameters_do_not_give_printed_sigma():
    rows = {r.name: r for r in compare_with_printed(paper.PRINTED_PENDULUM)}
    # a32 = -m^2 l^2 g / D with M = 0.70: -5.755, printed -7.51 (23 % off)
    assert rows["a32"].derived == pytest.approx(-5.7552, abs=1e-3)
    assert rows["a32"].printed == -7.51
    assert rows["a42"].derived == pytest.approx(29.648, abs=1e-3)
    assert abs(rows["b31"].relative_difference) > 0.2
    assert rows["c22"].difference == 0.0


def test_linearisation_matches_hand_formula():
    p = PendulumParams(M_kg=1.0, m_kg=0.5, l_m=0.25, J_kgm2=0.01)
    g = 9.81
    D = 1.5 * (0.01 + 0.5 * 0.0625) - (0.125) ** 2
    plant = linearise(p, g)
    assert_allclose(plant.A[2, 1], -(0.125**2) * g / D, rtol=1e-12)
    assert_allclose(plant.A[3, 1], 1.5 * 0.125 * g / D, rtol=1e-12)
    assert_allclose(plant.B[2], [-(0.01 + 0.03125) / D] * 2, rtol=1e-12)
    assert_allclose(plant.B[3], [0.125 / D] * 2, rtol=1e-12)
    assert_allclose(plant.C, [[1, 0, 0, 0], [1, 0.5, 0, 0]])


def test_fitted_parameters_reproduce_printed_sigma():
    fit = fit_printed_sigma()
    assert fit.params == SIGMA_PENDULUM
    assert SIGMA_PENDULUM.l_m == pytest.approx(0.40, abs=1e-12)
    assert SIGMA_PENDULUM.M_kg == pytest.approx(0.50, abs=0.01)
    assert SIGMA_PENDULUM.m_kg == pytest.approx(0.66, abs=0.01)
    assert SIGMA_PENDULUM.J_kgm2 == pytest.approx(0.033, abs=0.001)
    # printed to 2 decimals: every element within 0.03 absolute and 0.1 % relative
    assert fit.max_abs_residual < 0.03
    assert np.max(np.abs(fit.residual_rel)) < 1e-3
    derived = linearise(SIGMA_PENDULUM)
    printed = printed_plant()
    assert_allclose(derived.A, printed.A, rtol=1e-3, atol=1e-12)
    assert_allclose(derived.B, printed.B, rtol=1e-3, atol=1e-12)
    assert_allclose(derived.C, printed.C, atol=1e-12)


@pytest.mark.parametrize("params", [paper.PRINTED_PENDULUM, SIGMA_PENDULUM])
def test_nonlinear_jacobian_equals_linearisation(params):
    x0 = np.zeros(4)
    f0 = np.zeros(2)
    h = 1e-6
    A_fd = np.column_stack(
        [
            (state_derivative(x0 + h * e, f0, params) - state_derivative(x0 - h * e, f0, params)) / (2 * h)
            for e in np.eye(4)
        ]
    )
    B_fd = np.column_stack(
        [
            (state_derivative(x0, f0 + h * e, params) - state_derivative(x0, f0 - h * e, params)) / (2 * h)
            for e in np.eye(2)
        ]
    )
    lin = linearise(params)
    assert_allclose(A_fd, lin.A, rtol=1e-6, atol=1e-7)
    assert_allclose(B_fd, lin.B, rtol=1e-6, atol=1e-7)


def test_nonlinear_model_satisfies_equations_of_motion():
    p = paper.PRINTED_PENDULUM
    g = paper.G_MPS2
    x = np.array([0.1, 0.7, -0.3, 1.9])
    u = 2.5
    r_dd, th_dd = accelerations(x, u, p, g)
    th, th_d = x[1], x[3]
    M, m, l, J = p.M_kg, p.m_kg, p.l_m, p.J_kgm2
    eq1 = (M + m) * r_dd + m * l * th_dd * np.cos(th) - m * l * th_d**2 * np.sin(th) - u
    eq2 = m * l * r_dd * np.cos(th) + (J + m * l * l) * th_dd - m * l * g * np.sin(th)
    assert abs(eq1) < 1e-12 and abs(eq2) < 1e-12


def test_upright_is_equilibrium_and_unstable():
    p = SIGMA_PENDULUM
    assert_allclose(state_derivative(np.zeros(4), np.zeros(2), p), 0.0, atol=1e-15)
    # a small tilt accelerates the pendulum further over (theta_ddot same sign as theta)
    assert accelerations(np.array([0.0, 0.01, 0.0, 0.0]), 0.0, p)[1] > 0.0
    eig = np.linalg.eigvals(linearise(p).A)
    assert np.max(eig.real) == pytest.approx(np.sqrt(paper.A_PRINTED[3, 1]), rel=2e-3)
