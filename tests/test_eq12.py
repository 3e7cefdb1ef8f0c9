"""Eq. 12 term by term: ``tau = M J^-1 (a - Jdot qd) + F + J^T w`` against MuJoCo, not against itself.

Each term is checked by a route the code under test does not take:

* ``Jdot qd``: central differences of the hand twist along ``q(t) = q + qd t``;
* ``J qdd + Jdot qd = a``: central differences of the hand twist along the motion that
  ``qdd`` starts, ``q(t) = q + qd t + qdd t^2 / 2``;
* ``M qdd + F + J^T w``: MuJoCo's inverse dynamics (``mj_inverse``) and forward dynamics
  (``mj_forward``) with the object's reaction ``-w`` put on the hand body as
  ``xfrc_applied`` (force, and torque about the body's centre of mass), so MuJoCo maps
  the wrench into joint space on its own.

The hand twist is read from MuJoCo's ``mj_objectVelocity`` rather than from a Jacobian.
The arm models are the controller's (``setup.build_arm_models``), at seeded random states
around the rig's initial configuration, inside every joint's range by :data:`LIMIT_MARGIN_RAD` so that
MuJoCo adds no joint-limit force (no constraint row: eq. 12 models none).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.controller.arm_model import ArmModel
from services.controller.build import build_arm_models
from shared import rig
from shared.arms import ARMS, Arm

pytestmark = pytest.mark.unit

N_STATES = 5
H_S = 1e-5
"""Central-difference step (s): truncation ~ H^2 |d3V/dt3|, rounding ~ 1e-16 |V| / H ~ 1e-11."""
FD_ATOL = 1e-7
"""Finite differences against the analytic terms (m/s^2, rad/s^2). Measured errors are below
1e-10 (Jdot qd) and 3e-9 (hand acceleration); the terms themselves are of order 1."""
DYN_RTOL = 1e-9
DYN_ATOL = 1e-9
"""Eq. 12 against MuJoCo's dynamics (N m, rad/s^2): the same rigid-body model, so only rounding
differs (measured below 1e-14)."""
LIMIT_MARGIN_RAD = 0.05
"""How far inside its range (rad) every sampled joint stays: arm 2's wrist (joint 5, 1.49 rad at the start,
limit 1.745 rad) is within the +-0.3 rad of the samples, and beyond the limit MuJoCo's joint-limit
constraint adds a force that eq. 12 does not model."""


@pytest.fixture(scope="module")
def arms() -> dict[Arm, ArmModel]:
    return dict(zip(ARMS, build_arm_models(rig.DEFAULT_PARAMS)))


@pytest.fixture(scope="module")
def q_initial() -> dict[Arm, np.ndarray]:
    """The rig's initial joint positions (rad) per arm: arm 1 on its handle, arm 2 at home."""
    _, model = rig.build_rig()
    qpos = rig.initial_state(rig.DEFAULT_PARAMS, model)
    return {arm: qpos[rig.arm_qpos_adr(model, arm)] for arm in ARMS}


def _eq12_at_states(arm: ArmModel, q0: np.ndarray, seed: int):
    """Eq. 12 of ``arm`` at N_STATES seeded states around ``q0`` (6,): joints +-0.3 rad (within their
    ranges less :data:`LIMIT_MARGIN_RAD`) and +-1 rad/s, hand acceleration +-2 m/s^2 and rad/s^2, wrench
    +-10 N and +-1 N m (world frame).

    Yields ``(q, qd, a_hand, w_hand, qdd, tau)`` after ``arm.update(q, qd)``, with ``qdd`` and
    ``tau`` the outputs :meth:`ArmModel.torque` filled.
    """
    rng = np.random.default_rng(seed)
    lo, hi = arm.model.jnt_range.T
    assert arm.model.jnt_limited.all() and np.all(hi - lo > 1.5)  # every joint limited, ranges of 3.5-9.3 rad
    for _ in range(N_STATES):
        q = rng.uniform(np.maximum(q0 - 0.3, lo + LIMIT_MARGIN_RAD), np.minimum(q0 + 0.3, hi - LIMIT_MARGIN_RAD))
        assert np.all((lo + 0.049 < q) & (q < hi - 0.049)), "a joint sampled within 0.05 rad of its limit"
        qd = rng.uniform(-1.0, 1.0, 6)
        a_hand = rng.uniform(-2.0, 2.0, 6)
        w_hand = np.concatenate([rng.uniform(-10.0, 10.0, 3), rng.uniform(-1.0, 1.0, 3)])
        arm.update(q, qd)
        qdd, tau = np.zeros(6), np.zeros(6)
        assert arm.torque(a_hand, w_hand, qdd_out=qdd, tau_out=tau) is tau
        yield q, qd, a_hand, w_hand, qdd, tau


def _hand_twist(m: mujoco.MjModel, d: mujoco.MjData, arm_id: Arm, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """World-frame twist (6,) [v of the hand point (m/s); omega (rad/s)] at (q, qd), from MuJoCo's
    body velocities."""
    d.qpos[:] = q
    d.qvel[:] = qd
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    mujoco.mj_comVel(m, d)
    rot_lin = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, m.site(rig.hand_name(arm_id)).id, rot_lin, 0)
    return np.concatenate([rot_lin[3:], rot_lin[:3]])


def _put_reaction_on_hand_body(
    m: mujoco.MjModel, d: mujoco.MjData, arm_id: Arm, q: np.ndarray, w_hand: np.ndarray
) -> None:
    """Sets ``xfrc_applied`` to the object's reaction ``-w_hand`` at the hand point, moved to the
    hand body's centre of mass: [force (N); torque about ``xipos`` (N m)], world frame."""
    site = m.site(rig.hand_name(arm_id))
    body = int(site.bodyid[0])
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    f, t = -w_hand[:3], -w_hand[3:]
    lever = d.site_xpos[site.id] - d.xipos[body]  # from the COM to where the force acts
    d.xfrc_applied[:] = 0.0
    d.xfrc_applied[body] = np.concatenate([f, t + np.cross(lever, f)])


@pytest.mark.parametrize("arm_id", ARMS)
def test_jdot_qd_is_the_time_derivative_of_the_hand_twist_at_constant_joint_velocity(arms, q_initial, arm_id):
    """Jdot qd = d/dt (J(q(t)) qd) at t = 0 along q(t) = q + qd t: central difference, step H_S."""
    arm = arms[arm_id]
    d = mujoco.MjData(arm.model)
    for q, qd, *_ in _eq12_at_states(arm, q_initial[arm_id], seed=10 + arm_id.number):
        V_plus = _hand_twist(arm.model, d, arm_id, q + qd * H_S, qd)
        V_minus = _hand_twist(arm.model, d, arm_id, q - qd * H_S, qd)
        dV_dt = (V_plus - V_minus) / (2.0 * H_S)
        assert np.linalg.norm(dV_dt) > 0.1  # the term is not trivially zero at these states
        np.testing.assert_allclose(arm.Jdot_qd, dV_dt, rtol=0.0, atol=FD_ATOL)


@pytest.mark.parametrize("arm_id", ARMS)
def test_eq12_joint_acceleration_gives_the_commanded_hand_acceleration(arms, q_initial, arm_id):
    """The qdd eq. 12 returns makes the hand twist change at a_hand: central difference of
    V(q(t), qd(t)) along q(t) = q + qd t + qdd t^2 / 2, qd(t) = qd + qdd t."""
    arm = arms[arm_id]
    d = mujoco.MjData(arm.model)
    for q, qd, a_hand, _, qdd, _ in _eq12_at_states(arm, q_initial[arm_id], seed=20 + arm_id.number):
        V_plus = _hand_twist(arm.model, d, arm_id, q + qd * H_S + 0.5 * qdd * H_S**2, qd + qdd * H_S)
        V_minus = _hand_twist(arm.model, d, arm_id, q - qd * H_S + 0.5 * qdd * H_S**2, qd - qdd * H_S)
        np.testing.assert_allclose((V_plus - V_minus) / (2.0 * H_S), a_hand, rtol=0.0, atol=FD_ATOL)


@pytest.mark.parametrize("arm_id", ARMS)
def test_eq12_torque_is_mujoco_inverse_dynamics_with_the_object_reaction_on_the_hand(arms, q_initial, arm_id):
    """At qacc = qdd of eq. 12, mj_inverse's total joint force is the motors' tau plus what the
    object's reaction -w on the hand body (xfrc_applied) contributes, as MuJoCo maps it."""
    arm = arms[arm_id]
    m = arm.model
    d = mujoco.MjData(m)
    for q, qd, _, w_hand, qdd, tau in _eq12_at_states(arm, q_initial[arm_id], seed=30 + arm_id.number):
        # The reaction's joint force: MuJoCo's forward pass with the motors off adds J_body^T
        # xfrc_applied to qfrc_smooth = qfrc_passive - qfrc_bias + (that).
        _put_reaction_on_hand_body(m, d, arm_id, q, w_hand)
        d.qpos[:], d.qvel[:], d.ctrl[:], d.qfrc_applied[:] = q, qd, 0.0, 0.0
        mujoco.mj_forward(m, d)
        assert d.nefc == 0  # no joint limit (nor contact) adds a constraint force
        qfrc_reaction = d.qfrc_smooth - d.qfrc_passive + d.qfrc_bias
        assert np.linalg.norm(qfrc_reaction) > 0.1  # the wrench term is not trivially zero

        # mj_inverse: M qacc + qfrc_bias - qfrc_passive, the joint force all sources must supply.
        d.qacc[:] = qdd
        mujoco.mj_inverse(m, d)
        assert d.nefc == 0
        np.testing.assert_allclose(tau + qfrc_reaction, d.qfrc_inverse, rtol=DYN_RTOL, atol=DYN_ATOL)


@pytest.mark.parametrize("arm_id", ARMS)
def test_eq12_torque_on_the_motors_with_the_reaction_on_the_hand_gives_qdd_in_mujoco(arms, q_initial, arm_id):
    """Forward dynamics, as the plant does it: tau on the motors (gear 1) and -w on the hand body
    make MuJoCo's qacc the qdd of eq. 12."""
    arm = arms[arm_id]
    m = arm.model
    d = mujoco.MjData(m)
    for q, qd, _, w_hand, qdd, tau in _eq12_at_states(arm, q_initial[arm_id], seed=40 + arm_id.number):
        lo, hi = m.actuator_ctrlrange.T
        assert np.all((lo < tau) & (tau < hi)), "the motors would clamp this tau"
        _put_reaction_on_hand_body(m, d, arm_id, q, w_hand)
        d.qpos[:], d.qvel[:], d.ctrl[:], d.qfrc_applied[:] = q, qd, tau, 0.0
        mujoco.mj_forward(m, d)
        assert d.nefc == 0 and not d.qfrc_constraint.any()  # no joint-limit row: MuJoCo adds no force
        np.testing.assert_allclose(d.qacc, qdd, rtol=DYN_RTOL, atol=DYN_ATOL)


@pytest.mark.parametrize("arm_id", ARMS)
def test_joint_space_torque_without_a_wrench_is_mujoco_inverse_dynamics(arms, q_initial, arm_id):
    """The free arm's law, M qdd + F (w = None), equals mj_inverse at qacc = qdd."""
    arm = arms[arm_id]
    d = mujoco.MjData(arm.model)
    for q, qd, a_hand, *_ in _eq12_at_states(arm, q_initial[arm_id], seed=50 + arm_id.number):
        qdd = np.zeros(6)
        tau = arm.torque(a_hand, qdd_out=qdd)
        d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, qdd
        mujoco.mj_inverse(arm.model, d)
        assert d.nefc == 0
        np.testing.assert_allclose(tau, d.qfrc_inverse, rtol=DYN_RTOL, atol=DYN_ATOL)
        np.testing.assert_allclose(arm.joint_space_torque(qdd), d.qfrc_inverse, rtol=DYN_RTOL, atol=DYN_ATOL)
