"""The shares of a swap (shared/authority.py), pure: the stepped flow against the Double Bracket Flow
integrated by scipy, and who holds which share by name and epoch."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from shared.authority import SwapSchedule, share_of
from shared.messages import Authority

pytestmark = pytest.mark.unit

A, B, C = 0xA, 0xB, 0xC
"""The controller's and the standby's epochs, and a restarted standby process's."""


def _dbf_by_scipy(omega: float, t_s: list[float]) -> np.ndarray:
    """``(H_11, H_22)`` at each of ``t_s`` of ``Hdot = [H,[H,N]] + [H,Omega]``, ``H0 = diag(1, 0)``,
    ``N = diag(0, 1)``, ``Omega = [[0, omega], [-omega, 0]]``: scipy's DOP853 to 1e-12, not the flow
    stepped by the code under test."""
    N = np.diag([0.0, 1.0])
    Om = np.array([[0.0, omega], [-omega, 0.0]])

    def bracket(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        return X @ Y - Y @ X

    def rhs(_t: float, h: np.ndarray) -> np.ndarray:
        H = h.reshape(2, 2)
        return (bracket(H, bracket(H, N)) + bracket(H, Om)).ravel()

    sol = solve_ivp(
        rhs, (0.0, max(t_s)), np.diag([1.0, 0.0]).ravel(), t_eval=t_s, rtol=1e-12, atol=1e-14, method="DOP853"
    )
    assert sol.success
    return sol.y[[0, 3]].T


def test_a_swaps_shares_follow_the_flow_integrated_by_scipy_and_end_at_the_97th_period():
    """Omega_12 = 5 1/s stepped every 3 ms, begun at period 100: the incoming share 0.0230, 0.5121 and
    0.9833 after 10, 50 and 90 periods (to 1e-5: the step's own error is ~2e-6); the outgoing share first
    below 1e-3 after 97 periods (1.457e-3 after 96, 5.33e-4 after 97), from when the incoming holds 1."""
    periods = [10, 30, 50, 70, 90, 96, 97]
    want = _dbf_by_scipy(5.0, [i * 0.003 for i in periods])
    np.testing.assert_allclose(want[:, 1][[0, 2, 4]], [0.02300, 0.51208, 0.98328], atol=1e-5)
    assert want[5, 0] == pytest.approx(1.457e-3, abs=1e-6) and want[6, 0] == pytest.approx(5.33e-4, abs=1e-6)
    schedule = SwapSchedule(100, 5.0, 0.003)
    assert schedule.done_k == 197 and schedule.duration_s == pytest.approx(0.291)
    for i, (s_from, s_to) in zip(periods[:-1], want[:-1]):
        got = schedule.shares(100 + i)
        assert got == pytest.approx((s_from, s_to), abs=1e-5), i
        assert abs(sum(got) - 1.0) < 1e-12
    assert schedule.shares(99) == (1.0, 0.0) and schedule.shares(100) == (1.0, 0.0)
    assert schedule.shares(197) == (0.0, 1.0) and schedule.shares(10_000) == (0.0, 1.0)
    # a blend, not a switch: the shares move a little every period
    steps = np.diff([schedule.shares(k)[1] for k in range(100, 198)])
    assert np.all(steps > 0.0) and steps.max() < 0.03


def _authority(swap_k0: int = -1) -> Authority:
    swapping = swap_k0 >= 0
    return Authority(
        seq=0,
        t_sim_s=0.0,
        k=max(swap_k0, 0),
        active="controller",
        active_epoch=A,
        standby="standby",
        standby_epoch=B,
        swap_k0=swap_k0,
        swap_to="standby" if swapping else "",
        omega=5.0 if swapping else 0.0,
        event="swap" if swapping else "start",
        reason="",
        events=2 if swapping else 1,
        request_id=-1,
    )


def test_the_shares_go_to_the_bound_epochs_only():
    """No swap: the leader's epoch holds 1, the standby 0, another epoch of either name 0. Mid-swap (50
    periods in: 0.4879 / 0.5121): the outgoing and incoming shares to the bound epochs only; a restarted
    standby process (another epoch) holds nothing."""
    auth = _authority()
    assert share_of(auth, "controller", A, 50, 0.003) == 1.0
    assert share_of(auth, "controller", C, 50, 0.003) == 0.0
    assert share_of(auth, "standby", B, 50, 0.003) == 0.0
    swap = _authority(swap_k0=100)
    assert share_of(swap, "controller", A, 150, 0.003) == pytest.approx(0.48792, abs=1e-5)
    assert share_of(swap, "standby", B, 150, 0.003) == pytest.approx(0.51208, abs=1e-5)
    assert share_of(swap, "standby", C, 150, 0.003) == 0.0
    assert share_of(swap, "controller", C, 150, 0.003) == 0.0
    assert share_of(swap, "standby", B, 99, 0.003) == 0.0 and share_of(swap, "controller", A, 99, 0.003) == 1.0
