"""The plant step: torque clamping, encoders, grasping, weld strength, constraint-force accounting."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.plant.plant import Plant, PlantConfig, PlantTruth, plant_from_run, static_torques, weld_wrench_on_base
from shared import rig
from shared.arms import ARMS, Arm
from shared.config import DEFAULTS, PHYSICS_STEP_S, RunConfig
from shared.errors import ConfigError, SimulationDiverged

pytestmark = pytest.mark.unit

G = 9.81
PEND = rig.DEFAULT_PENDULUM
WEIGHT_N = (PEND.M_kg + PEND.m_kg) * G


def _hold(plant: Plant, n_steps: int, dt: float = PHYSICS_STEP_S, xfrc_base=None) -> None:
    m, d = plant.model, plant.data
    bid = m.body("base").id
    for _ in range(n_steps):
        t1, t2 = static_torques(m, d)
        if xfrc_base is not None:
            d.xfrc_applied[bid] = xfrc_base
        plant.step(t1, t2, dt)
    d.xfrc_applied[bid] = 0.0


def _move_arm2_to_handle(plant: Plant) -> None:
    m, d = plant.model, plant.data
    h = d.site("handle2")
    adr = rig.arm_qpos_adr(m, Arm.ARM2)
    q = rig.solve_arm_ik(m, d, Arm.ARM2, h.xpos.copy(), h.xmat.reshape(3, 3).copy(), d.qpos[adr].copy())
    d.qpos[adr] = q
    d.qvel[rig.arm_dof_adr(m, Arm.ARM2)] = 0.0
    mujoco.mj_forward(m, d)


def test_reset_starts_with_arm1_gripping(plant):
    assert plant.grip_status() == (True, False)
    s1, s2 = plant.reset(3)
    assert s1.t_s == 0.0 and s1.q.shape == (6,) and s2.qd.shape == (6,)
    np.testing.assert_allclose(
        s1.q, rig.initial_state(model=plant.model)[rig.arm_qpos_adr(plant.model, Arm.ARM1)], atol=1.2e-4 / 2
    )
    free = Plant(PlantConfig(initial_grip=(False, False)))
    assert free.grip_status() == (False, False)


def test_grip_refused_far_accepted_near(plant):
    r = plant.grip(Arm.ARM2, True)  # arm 2 starts retracted 0.20 m
    assert not r.accepted and "mm" in r.reason
    assert plant.grip_status() == (True, False)
    _move_arm2_to_handle(plant)
    r = plant.grip(Arm.ARM2, True)
    assert r.accepted, r.reason
    assert plant.grip_status() == (True, True)
    assert plant.grip(Arm.ARM1, False).accepted
    assert plant.grip_status() == (False, True)
    # Just outside the position tolerance: refused; just inside: accepted.
    m, d = plant.model, plant.data
    cfg = plant.config
    for offset_m, ok in ((cfg.grip_tolerance_m * 1.5, False), (cfg.grip_tolerance_m * 0.5, True)):
        d.qpos[:] = rig.initial_state(model=m)
        d.eq_active[:] = 0
        mujoco.mj_forward(m, d)
        h = d.site("handle1")
        R = h.xmat.reshape(3, 3).copy()
        adr = rig.arm_qpos_adr(m, Arm.ARM1)
        d.qpos[adr] = rig.solve_arm_ik(m, d, Arm.ARM1, h.xpos - offset_m * R[:, 2], R, d.qpos[adr].copy())
        mujoco.mj_forward(m, d)
        assert plant.grip(Arm.ARM1, True).accepted is ok


def test_closing_creates_no_jump(plant):
    """A grasp closed 5 mm off the handle holds that offset: the weld's first residual is zero."""
    m, d = plant.model, plant.data
    plant.grip(Arm.ARM1, False)
    h = d.site("handle1")
    R = h.xmat.reshape(3, 3).copy()
    adr = rig.arm_qpos_adr(m, Arm.ARM1)
    d.qpos[adr] = rig.solve_arm_ik(m, d, Arm.ARM1, h.xpos - 0.005 * R[:, 2], R, d.qpos[adr].copy())
    mujoco.mj_forward(m, d)
    assert plant.grip(Arm.ARM1, True).accepted
    mujoco.mj_forward(m, d)
    rows = d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    assert rows.sum() == 6
    assert np.max(np.abs(d.efc_pos[rows])) < 1e-9


def test_torque_clamping(plant):
    limits = rig.PUMA560.drive.tau_max_Nm
    tau = np.array([1e3, -1e3, 50.0, -30.0, 5.0, 1e4])
    plant.step(tau, -tau, DEFAULTS.period_s)
    applied = plant.tau_applied
    np.testing.assert_allclose(applied[0], np.clip(tau, -limits, limits))
    np.testing.assert_allclose(applied[1], np.clip(-tau, -limits, limits))
    ids = [plant.model.actuator(a).id for a in rig.actuator_names(Arm.ARM1)]
    np.testing.assert_allclose(plant.data.actuator_force[ids], applied[0])
    with pytest.raises(ConfigError):
        plant.step(np.full(6, np.nan), np.zeros(6), DEFAULTS.period_s)
    with pytest.raises(ConfigError):
        plant.step(np.zeros(5), np.zeros(6), DEFAULTS.period_s)
    with pytest.raises(ConfigError):
        plant.step(np.zeros(6), np.zeros(6), 0.0025)


def test_encoder_quantisation_and_difference_velocity(plant):
    res = plant.config.resolution_rad()
    np.testing.assert_allclose(res[:3], [1.0035e-4, 5.828e-5, 1.1699e-4], rtol=1e-3)
    m, d = plant.model, plant.data
    adr = rig.arm_qpos_adr(m, Arm.ARM2)
    q_prev = plant.step(np.zeros(6), np.zeros(6), DEFAULTS.period_s)[1].q  # arm 2 free: it falls under gravity
    s2 = plant.step(np.zeros(6), np.zeros(6), DEFAULTS.period_s)[1]
    counts = s2.q / res
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert np.all(np.abs(s2.q - d.qpos[adr]) <= res / 2 + 1e-12)
    np.testing.assert_allclose(s2.qd, (s2.q - q_prev) / DEFAULTS.period_s, rtol=1e-12)
    assert np.max(np.abs(s2.qd)) > 0.01  # it really is moving
    exact = Plant(PlantConfig(quantise_encoders=False, velocity_mode="true_noisy", velocity_noise_std_radps=0.0))
    e2 = exact.step(np.zeros(6), np.zeros(6), DEFAULTS.period_s)[1]
    np.testing.assert_allclose(e2.q, exact.data.qpos[adr], atol=0)
    np.testing.assert_allclose(e2.qd, exact.data.qvel[rig.arm_dof_adr(m, Arm.ARM2)], atol=0)
    with pytest.raises(ConfigError):
        PlantConfig(velocity_mode="magic")


def _assert_period_steps_equal_physics_steps(a: Plant, b: Plant, period_s: float, n_periods: int, seed: int):
    """Step ``a`` a period at a time (the in-process loop) and ``b`` a physics step at a time (the
    service) under the same torques (static plus noise, held over each period); assert the same
    readings, bit for bit, at every period start. Returns the last period's torques."""
    tau1, tau2 = static_torques(a.model, a.data)
    rng = np.random.default_rng(seed)
    for _ in range(n_periods):
        u1, u2 = tau1 + rng.normal(0.0, 2.0, 6), tau2 + rng.normal(0.0, 2.0, 6)
        sa = a.step(u1, u2, period_s)
        for _ in range(round(period_s / PHYSICS_STEP_S)):
            sb = b.step(u1, u2, PHYSICS_STEP_S)
        for x, y in zip(sa, sb):
            assert x.t_s == y.t_s
            np.testing.assert_array_equal(x.q, y.q)
            np.testing.assert_array_equal(x.qd, y.qd)
    return u1, u2


@pytest.mark.parametrize("period_s", [0.002, 0.004, 0.006])
def test_physics_steps_report_at_each_period_start_what_whole_periods_report_at_any_period(period_s):
    """plant_from_run's velocity window is the run's period, so the two ways of stepping agree at
    periods other than the default too."""
    run = RunConfig(design="redesign", period_s=period_s)
    _assert_period_steps_equal_physics_steps(plant_from_run(run)[0], plant_from_run(run)[0], period_s, 30, 5)


def test_1ms_steps_report_at_each_period_start_what_3ms_steps_report():
    """The service steps 1 ms at a time (1 kHz readings), the in-process loop 3 ms: with the 3 ms
    velocity window both report the same readings, bit for bit, at every period start."""
    b = Plant(PlantConfig())
    u1, u2 = _assert_period_steps_equal_physics_steps(Plant(PlantConfig()), b, DEFAULTS.period_s, 40, 3)
    # in between, the 1 ms readings' velocity is still the 3 ms difference, not the 1 ms one
    q_hist = []
    for _ in range(4):
        q_hist.append(b.step(u1, u2, PHYSICS_STEP_S)[1].q)
    last = b.step(u1, u2, PHYSICS_STEP_S)[1]
    np.testing.assert_allclose(last.qd, (last.q - q_hist[-DEFAULTS.steps_per_period]) / DEFAULTS.period_s, rtol=1e-12)
    with pytest.raises(ConfigError):
        PlantConfig(velocity_window_s=0.0)


def test_unstable_physics_raises_instead_of_reporting_a_reset_world(plant):
    """MuJoCo resets the data when a step goes unstable; the plant must not pass that world off as
    the next reading (the velocity difference would even divide by a zero time step later)."""
    tau1, tau2 = static_torques(plant.model, plant.data)
    for _ in range(5):
        plant.step(tau1, tau2, PHYSICS_STEP_S)
    plant.data.qvel[2] = 1e200  # arm 1's elbow
    with pytest.raises(SimulationDiverged, match=r"by the step from t=0\.0050 s .*arm1/j3"):
        plant.step(tau1, tau2, PHYSICS_STEP_S)


def test_weld_holds_base_one_arm_and_force_balances_weight(plant):
    """Arm 1 alone, static torques: the base stays put and hand 1 carries (M + m) g."""
    _hold(plant, 500)
    gt = plant.ground_truth()
    assert isinstance(gt, PlantTruth)
    np.testing.assert_allclose(gt.p_W_base, [0, 0, rig.DEFAULT_PARAMS.base_height_m], atol=5e-4)
    np.testing.assert_allclose(gt.f_W_hand_on_base_N[0], [0, 0, WEIGHT_N], atol=0.02 * WEIGHT_N)
    np.testing.assert_allclose(gt.f_W_hand_on_base_N[1], 0.0, atol=0)
    # Torque about the base COM balances the pendulum's (near-zero) moment: small.
    assert np.linalg.norm(gt.tau_W_hand_on_base_Nm[0]) < 0.02
    assert plant.grasp_pose_error(Arm.ARM1)[0] < 1e-4


def test_both_arms_hold_sum_balances_weight(plant):
    _move_arm2_to_handle(plant)
    assert plant.grip(Arm.ARM2, True).accepted
    _hold(plant, 300)
    gt = plant.ground_truth()
    total = gt.f_W_hand_on_base_N.sum(axis=0)
    np.testing.assert_allclose(total, [0, 0, WEIGHT_N], atol=0.02 * WEIGHT_N)
    # Both hands carry part of the load.
    assert gt.f_W_hand_on_base_N[0, 2] > 0.2 * WEIGHT_N and gt.f_W_hand_on_base_N[1, 2] > 0.2 * WEIGHT_N


def test_weld_slip_under_20N_below_1mm(plant):
    _hold(plant, 200)
    errors = []
    for direction in np.eye(3):
        _hold(plant, 100, xfrc_base=np.concatenate([20.0 * direction, np.zeros(3)]))
        errors.append(plant.grasp_pose_error(Arm.ARM1)[0])
    assert max(errors) < 1e-3


def test_pendulum_falls_when_not_stabilised(plant):
    """Held by a statically compensated arm 1, a 0.02 rad tilt grows (unstable)."""
    m, d = plant.model, plant.data
    d.qpos[m.joint("pend_x").qposadr[0]] = 0.02
    mujoco.mj_forward(m, d)
    thetas = []
    for _ in range(100):
        _hold(plant, 5)
        thetas.append(plant.ground_truth().theta_rad[0])
    thetas = np.array(thetas)
    # After the grasp settles (first ~50 ms) the tilt grows monotonically and quickly.
    assert np.all(np.diff(thetas[10:]) > 0)
    assert thetas[-1] > 5 * 0.02
    assert abs(plant.ground_truth().theta_rad[1]) < 1e-3  # no cross-coupling into theta_y


def test_reset_is_deterministic(plant):
    tau = np.array([0.0, 40.0, 8.0, 0.0, 2.0, 0.0])
    a = [plant.step(tau, np.zeros(6), DEFAULTS.period_s)[0].q for _ in range(20)]
    plant.reset()
    b = [plant.step(tau, np.zeros(6), DEFAULTS.period_s)[0].q for _ in range(20)]
    np.testing.assert_array_equal(np.array(a), np.array(b))


def _reference_weld_wrench(model, data, arm):
    """The formula of 5143262 (names looked up per call, all nv columns): the 1e-9 reference."""
    eq_id = model.equality(rig.grasp_name(arm)).id
    rows = np.flatnonzero((data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (data.efc_id == eq_id))
    if rows.size == 0:
        return np.zeros(3), np.zeros(3)
    qfrc = data.efc_J.reshape(data.nefc, model.nv)[rows].T @ data.efc_force[rows]
    b = model.jnt_dofadr[model.joint("base").id]
    return qfrc[b : b + 3], data.body("base").xmat.reshape(3, 3) @ qfrc[b + 3 : b + 6]


def test_ground_truth_wrenches_equal_the_full_jacobian_formula(plant):
    """Both hands holding, then hand 1 released, torques off their statics: the ground truth's
    wrenches (base columns of the weld rows only) equal J_eq^T f_eq over all dofs to 1e-9, and
    weld_wrench_on_base does too; an open hand's wrench is exactly zero."""
    _move_arm2_to_handle(plant)
    assert plant.grip(Arm.ARM2, True).accepted
    rng = np.random.default_rng(3)
    m, d = plant.model, plant.data
    seen = np.zeros(2)
    for i in range(120):
        if i == 80:
            assert plant.grip(Arm.ARM1, False).accepted
        t1, t2 = static_torques(m, d)
        plant.step(t1 + rng.normal(0, 2.0, 6), t2 + rng.normal(0, 2.0, 6), PHYSICS_STEP_S)
        gt = plant.ground_truth()
        for k, arm in enumerate(ARMS):
            f_ref, tau_ref = _reference_weld_wrench(m, d, arm)
            np.testing.assert_allclose(gt.f_W_hand_on_base_N[k], f_ref, rtol=0, atol=1e-9)
            np.testing.assert_allclose(gt.tau_W_hand_on_base_Nm[k], tau_ref, rtol=0, atol=1e-9)
            f_one, tau_one = weld_wrench_on_base(m, d, arm)
            np.testing.assert_allclose(f_one, f_ref, rtol=0, atol=1e-9)
            np.testing.assert_allclose(tau_one, tau_ref, rtol=0, atol=1e-9)
            seen[k] = max(seen[k], float(np.abs(f_ref).max()))
    assert seen.min() > 1.0, seen  # both welds carried load at some point: the comparison is not of zeros
    np.testing.assert_array_equal(gt.f_W_hand_on_base_N[0], 0.0)  # hand 1 open
    np.testing.assert_array_equal(gt.tau_W_hand_on_base_Nm[0], 0.0)


def test_refused_torques_change_nothing(plant):
    """A wrong shape or a non-finite torque of either arm raises before anything is applied."""
    t1, t2 = static_torques(plant.model, plant.data)
    plant.step(t1, t2, PHYSICS_STEP_S)
    applied, t = plant.tau_applied, plant.data.time
    bad = t2.copy()
    bad[3] = np.nan
    for args in ((t1, bad), (bad, t2), (t1, np.zeros(5)), ([0.0] * 7, t2), (t1, [np.inf] + [0.0] * 5)):
        with pytest.raises(ConfigError, match="must be 6 finite torques"):
            plant.step(*args, PHYSICS_STEP_S)
    np.testing.assert_array_equal(plant.tau_applied, applied)
    assert plant.data.time == t
    plant.step(list(t1), tuple(t2), PHYSICS_STEP_S)  # sequences are accepted


def test_step_after_ground_truth_equals_step_without_it_bit_for_bit():
    """A step after ground_truth skips the position/velocity stages its mj_forward computed; the
    physics must be the same numbers as a plant that never asked for the truth, through a grip that
    opens, one that closes (the weld's rows and stiffness change) and torques changing each period."""
    a, b = Plant(PlantConfig()), Plant(PlantConfig())
    rng = np.random.default_rng(1)
    for k in range(120):
        a.ground_truth()  # before the grips: their changes must not be skipped
        if k == 40:
            assert a.grip(Arm.ARM1, False).accepted and b.grip(Arm.ARM1, False).accepted
        if k == 42:  # re-close at once: accepted (the hand is still at the handle), then closing
            assert a.grip(Arm.ARM1, True).accepted and b.grip(Arm.ARM1, True).accepted
        t1, t2 = static_torques(b.model, b.data)
        t1, t2 = t1 + rng.normal(0.0, 0.5, 6), t2 + rng.normal(0.0, 0.5, 6)
        ra, rb = a.step(t1, t2, DEFAULTS.period_s), b.step(t1, t2, DEFAULTS.period_s)
        assert np.array_equal(a.data.qpos, b.data.qpos) and np.array_equal(a.data.qvel, b.data.qvel), k
        assert np.array_equal(ra[0].q, rb[0].q) and np.array_equal(ra[1].qd, rb[1].qd), k
    np.testing.assert_array_equal(a.ground_truth().f_W_hand_on_base_N, b.ground_truth().f_W_hand_on_base_N)


def test_plant_from_run_starts_where_the_run_says():
    """The moving scenario's base start offset, the run's tilt and seed; the readings are the plant's
    first ones (t = 0, no velocity) and its newest (``last_q``), as both runners read them."""
    run = RunConfig(scenario="moving", initial_theta_rad=(0.03, -0.01), seed=4)
    plant, (s1, s2) = plant_from_run(run)
    truth = plant.ground_truth()
    nominal = np.array([0.0, 0.0, rig.DEFAULT_PARAMS.base_height_m])
    np.testing.assert_allclose(truth.p_W_base, nominal + np.array([0.0, -0.2, 0.0]), atol=1e-12)
    np.testing.assert_allclose(truth.theta_rad, [0.03, -0.01], atol=1e-12)
    assert plant.config.seed == 4 and plant.model.opt.timestep == PHYSICS_STEP_S
    assert plant.config.velocity_window_s == DEFAULTS.period_s
    assert s1.t_s == s2.t_s == 0.0 and not s1.qd.any() and not s2.qd.any()
    np.testing.assert_array_equal(np.array([s1.q, s2.q]), plant.last_q)
    assert plant.grip_status() == (True, False)
