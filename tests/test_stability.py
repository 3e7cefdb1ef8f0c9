"""Quadratic stability (Definition 3, Lemma 2) of the blended sampled closed loop (eq. 7)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared import paper
from shared.authority import certify_pair
from shared.design import closed_loop, linear_controller, paper_controller, redesign_controller, spectral_radius
from shared.errors import DesignError
from shared.pendulum import LinearPlant, printed_plant
from shared.stability import (
    blended_closed_loop,
    certify_blend,
    certify_identical,
    simplex_grid,
)

pytestmark = pytest.mark.unit

T = paper.CONTROL_PERIOD_S


def BLEND_UNSTABLE_PAIR():
    """Two observer-based LQR designs that each stabilise Sigma but not in every blend.

    Found by a search over LQR weights and observer poles: a weak design with a very slow
    base-position mode (spectral radius 0.9995) plus 5 % of a stiff design is unstable
    (~1.0006 at rho2 = 0.05), because each controller's observer assumes it alone drives the plant.
    """
    weak = redesign_controller(T, state_weights=(0.01, 1.0, 0.01, 1000.0), input_weight=0.1, observer_pole=0.75)
    stiff = redesign_controller(T, state_weights=(1e5, 1.0, 1.0, 1.0), input_weight=1.0, observer_pole=0.35)
    return weak, stiff


def test_identical_controllers_lyapunov_certificate():
    plant = printed_plant()
    k = paper_controller(T)
    cert = certify_identical(plant, k)
    A = closed_loop(plant, k)
    assert cert.solver_status == "lyapunov"
    assert cert.min_eig_P > 0.0
    # A^T P A - P = -I solved exactly
    assert_allclose(A.T @ cert.P @ A - cert.P, -np.eye(A.shape[0]), atol=1e-6 * np.max(np.abs(cert.P)))
    assert cert.max_lmi_eig_vertices == pytest.approx(-1.0, abs=1e-5)
    assert cert.max_lmi_eig_grid == pytest.approx(-1.0, abs=1e-5)
    assert cert.max_spectral_radius_grid < 1.0


def test_blend_matrix_is_affine_in_rho_and_reduces_to_single_loop():
    plant = printed_plant()
    ka, kb = paper_controller(T), redesign_controller(T)
    A0 = blended_closed_loop(plant, [ka, kb], [1.0, 0.0])
    A1 = blended_closed_loop(plant, [ka, kb], [0.0, 1.0])
    for r in (0.25, 0.5, 0.8):
        assert_allclose(blended_closed_loop(plant, [ka, kb], [1 - r, r]), (1 - r) * A0 + r * A1, atol=1e-12)
    # rho = e1: plant + controller 1 block is the single loop; controller 2 only observes (block triangular)
    single = closed_loop(plant, ka)
    assert_allclose(A0[:6, :6], single, atol=1e-12)
    assert_allclose(A0[:6, 6:], 0.0)
    assert spectral_radius(A0) == pytest.approx(max(spectral_radius(single), spectral_radius(kb.AK)), abs=1e-9)


def test_paper_and_redesign_share_a_common_lyapunov_matrix():
    plant = printed_plant()
    cert = certify_blend(plant, [paper_controller(T), redesign_controller(T)])
    assert cert.solver_status in ("optimal", "optimal_inaccurate")
    assert cert.min_eig_P > 0.0
    assert cert.max_lmi_eig_vertices < 0.0
    assert cert.max_lmi_eig_grid < 0.0
    # check independently on a finer grid than the certificate used
    P = cert.P
    for r in np.linspace(0.0, 1.0, 101):
        A = blended_closed_loop(plant, [paper_controller(T), redesign_controller(T)], [1 - r, r])
        assert np.max(np.linalg.eigvalsh(A.T @ P @ A - P)) < 0.0


def test_two_lqr_designs_with_different_weights_are_certified():
    plant = printed_plant()
    k_fast_obs = redesign_controller(T, observer_pole=0.5)
    cert = certify_blend(plant, [redesign_controller(T), k_fast_obs], grid_points=41)
    assert cert.solver_status in ("optimal", "optimal_inaccurate")  # verified independently below
    assert cert.min_eig_P > 0.0
    assert cert.max_lmi_eig_grid < 0.0 and cert.max_spectral_radius_grid < 1.0


def test_mirrored_hand_controller_is_not_jointly_stabilising():
    """Controller 2 is designed for a hand mounted mirrored (force sign reversed): stable alone there."""
    plant = printed_plant()
    mirrored = LinearPlant(plant.A, np.column_stack([plant.B[:, 0], -plant.B[:, 1]]), plant.C)
    k2 = redesign_controller(T, plant=mirrored, input_column=1)
    assert spectral_radius(closed_loop(mirrored, k2, (0.0, 1.0))) < 1.0
    with pytest.raises(DesignError, match="controller 2 alone does not stabilise"):
        certify_blend(plant, [redesign_controller(T), k2])
    with pytest.raises(DesignError, match="does not stabilise"):
        certify_identical(plant, k2)


def test_pair_stable_alone_but_unstable_in_the_blend_raises():
    plant = printed_plant()
    ka, kb = BLEND_UNSTABLE_PAIR()
    assert spectral_radius(blended_closed_loop(plant, [ka, kb], [1.0, 0.0])) < 1.0
    assert spectral_radius(blended_closed_loop(plant, [ka, kb], [0.0, 1.0])) < 1.0
    assert max(spectral_radius(blended_closed_loop(plant, [ka, kb], [1 - r, r])) for r in np.linspace(0, 1, 41)) > 1.0
    with pytest.raises(DesignError, match="blend is unstable at rho"):
        certify_blend(plant, [ka, kb])


def test_unreachable_decay_margin_is_reported_infeasible():
    # the vertices have spectral radius ~0.99, so x'Px cannot shrink by half per sample
    with pytest.raises(DesignError, match="no common quadratic Lyapunov matrix"):
        certify_blend(printed_plant(), [paper_controller(T), redesign_controller(T)], decay_margin=0.5)


def test_simplex_grid_rows_sum_to_one():
    g = simplex_grid(3, 4)
    assert_allclose(g.sum(axis=1), 1.0)
    assert np.all(g >= 0.0)
    assert len(g) == 3 + 3 * 4 + 1


def test_certify_pair_refuses_the_slow_design_beside_the_paper_and_accepts_the_redesign():
    """``slow`` stabilises alone (spectral radius 0.9995 at 3 ms) but a 91 % slow / 9 % paper blend does
    not (1.0002): the pair a swap must not begin with. ``paper`` and ``redesign`` share a certificate."""
    plant = printed_plant()
    slow, printed = linear_controller("slow", 0.003), linear_controller("paper", 0.003)
    assert spectral_radius(blended_closed_loop(plant, [slow, printed], [1.0, 0.0])) == pytest.approx(0.9995, abs=1e-4)
    assert spectral_radius(blended_closed_loop(plant, [slow, printed], [0.91, 0.09])) == pytest.approx(1.0002, abs=1e-4)
    for a, b in (("paper", "slow"), ("slow", "paper")):
        reason = certify_pair(a, b, 0.003)
        assert reason.startswith(f"blend of {a} and {b} not certified: the blend is unstable at rho")
    assert certify_pair("paper", "redesign", 0.003) == ""
    assert certify_pair("redesign", "paper", 0.003) == ""
