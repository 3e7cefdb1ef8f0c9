"""The plant's watchdog (:class:`services.plant.plant.Watchdog`): the engage/release rule on the
commands' ages, the event count, and the hold law (static torques + inertia-scaled PD)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.plant.plant import HOLD_KP_PER_S2, Plant, PlantConfig, Watchdog, static_torques
from shared import rig
from shared.arms import ARMS, Arm
from shared.config import PHYSICS_STEP_S
from shared.errors import ConfigError

pytestmark = pytest.mark.unit

LIMIT_S = 0.100
ZERO = np.zeros(rig.N_ARM_JOINTS)


def _arm_q(plant: Plant) -> np.ndarray:
    return np.array([plant.data.qpos[rig.arm_qpos_adr(plant.model, arm)] for arm in ARMS])


def _sag(plant: Plant, n_steps: int = 30) -> None:
    """Let the arms fall under zero torques for ``n_steps`` ms: they move (~0.4 rad/s) when the hold takes over."""
    for _ in range(n_steps):
        plant.step(ZERO, ZERO, PHYSICS_STEP_S)


def test_engages_past_the_limit_and_not_before(plant):
    wd = Watchdog(plant, LIMIT_S)
    assert wd.update((0.0, 0.0), 1) is None
    assert wd.update((LIMIT_S, LIMIT_S), 2) is None  # at the limit: still fresh
    assert not wd.engaged and wd.events == 0 and wd.k_engaged == -1 and wd.reason == ""
    ev = wd.update((0.0, LIMIT_S + 1e-6), 3)
    assert ev is not None and ev.engaged and ev.k == 3 and ev.t_s == plant.data.time
    assert ev.reason == "no torque command from arm2 for more than 100 ms"
    assert wd.engaged and wd.reason == ev.reason and wd.k_engaged == 3 and wd.events == 1
    np.testing.assert_array_equal(wd.q_hold, _arm_q(plant))


def test_reason_names_every_stale_arm(plant):
    wd = Watchdog(plant, 0.25)
    ev = wd.update((0.3, 0.3), 0)
    assert ev.reason == "no torque command from arm1, arm2 for more than 250 ms"


def test_releases_only_when_both_arms_are_fresh_and_counts_events(plant):
    wd = Watchdog(plant, LIMIT_S)
    first = wd.update((0.5, 0.5), 10)
    assert wd.update((0.0, 0.5), 11) is None and wd.engaged  # arm 2 still stale: hold on
    assert wd.update((0.5, 0.0), 12) is None and wd.engaged
    ev = wd.update((0.01, 0.02), 13)
    assert ev is not None and not ev.engaged and ev.k == 13 and ev.reason == first.reason
    assert not wd.engaged and wd.reason == "" and wd.events == 1 and wd.k_engaged == 10
    assert wd.update((0.0, 0.0), 14) is None  # released stays released: no event
    wd.update((0.2, 0.0), 20)
    assert wd.engaged and wd.events == 2 and wd.k_engaged == 20
    assert wd.reason == "no torque command from arm1 for more than 100 ms"


def test_hold_torques_at_the_hold_position_at_rest_are_the_static_torques(plant):
    wd = Watchdog(plant, LIMIT_S)
    assert np.all(plant.data.qvel == 0.0)
    wd.update((1.0, 1.0), 0)
    hold = wd.torques()
    static = static_torques(plant.model, plant.data)
    for arm in ARMS:
        np.testing.assert_allclose(hold[arm], static[arm], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(wd.hold_drift_rad, [0.0, 0.0])


def test_hold_pd_is_scaled_by_the_joints_own_inertia(plant):
    """At rest, displaced by dq from q_hold: tau - tau_static = M_jj Kp dq per joint."""
    m, d = plant.model, plant.data
    wd = Watchdog(plant, LIMIT_S)
    wd.update((1.0, 0.0), 0)
    dq = 0.01
    adr = rig.arm_qpos_adr(m, Arm.ARM2)
    d.qpos[adr[1]] += dq  # arm 2 holds nothing: its second joint alone, no weld to fight
    hold = wd.torques()  # mj_forward inside: static torques and M at the displaced pose
    static = static_torques(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    dof = rig.arm_dof_adr(m, Arm.ARM2)[1]
    expected = np.zeros(rig.N_ARM_JOINTS)
    expected[1] = -M[dof, dof] * HOLD_KP_PER_S2 * dq  # pulled back towards q_hold
    np.testing.assert_allclose(hold[1] - static[1], expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(wd.hold_drift_rad, [0.0, dq], rtol=1e-9)


def test_hold_keeps_moving_arms_in_place_for_half_a_second(plant):
    """Engaged while the arms sag (arm 1 holding the base): over 0.5 s of 1 ms steps they stay
    within 0.01 rad of the hold position and end within 2 mrad of it; the static torques alone
    (no PD) let them drift more than 0.05 rad."""
    _sag(plant)
    assert np.abs(plant.data.qvel).max() > 0.2
    wd = Watchdog(plant, LIMIT_S)
    wd.update((LIMIT_S * 2, 0.0), 0)
    for _ in range(500):
        plant.step(*wd.torques(), PHYSICS_STEP_S)
    assert wd.hold_drift_rad.max() < 0.01, wd.hold_drift_rad
    assert np.abs(_arm_q(plant) - wd.q_hold).max() < 2e-3
    assert wd.hold_drift_rad.min() > 0.0  # the arms were moving: the bound is not vacuous

    free = Plant(PlantConfig())
    _sag(free)
    q0 = _arm_q(free)
    for _ in range(500):
        free.step(*static_torques(free.model, free.data), PHYSICS_STEP_S)
    assert np.abs(_arm_q(free) - q0).max() > 0.05


def test_limit_must_be_positive(plant):
    with pytest.raises(ConfigError, match="limit_s"):
        Watchdog(plant, 0.0)
