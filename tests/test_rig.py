"""The rig model: names, parameters, reach, single-arm model, free-fall of the pendulum."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from shared import rig
from shared.arms import ARMS, Arm
from shared.config import PHYSICS_STEP_S
from shared.puma560 import PUMA560

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def built():
    spec, model = rig.build_rig()
    return spec, model, rig.initial_state(model=model)


def test_names_exist(built):
    _, m, _ = built
    for arm in ARMS:
        for j, a in zip(rig.joint_names(arm), rig.actuator_names(arm)):
            assert m.joint(j).type == mujoco.mjtJoint.mjJNT_HINGE
            assert m.actuator(a).trnid[0] == m.joint(j).id
        m.site(rig.hand_name(arm))
        m.body(rig.hand_name(arm))
        m.site(rig.handle_name(arm))
        eq = m.equality(rig.grasp_name(arm))
        assert eq.type == mujoco.mjtEq.mjEQ_WELD
        assert m.eq_active0[eq.id] == 0
    assert m.joint("base").type == mujoco.mjtJoint.mjJNT_FREE
    for name in ("pend_x", "pend_y"):
        assert m.joint(name).type == mujoco.mjtJoint.mjJNT_HINGE
    np.testing.assert_allclose(m.joint("pend_x").axis, [0, 1, 0])
    np.testing.assert_allclose(m.joint("pend_y").axis, [-1, 0, 0])
    m.site("tip"), m.geom("tip_marker"), m.camera("overhead"), m.body("pendulum")
    assert (m.nq, m.nv, m.nu) == (21, 20, 12)
    assert m.opt.timestep == PHYSICS_STEP_S


def test_masses_inertias_limits(built):
    _, m, _ = built
    pend = rig.DEFAULT_PENDULUM
    assert m.body("base").mass[0] == pytest.approx(pend.M_kg, rel=1e-12)
    pb = m.body("pendulum")
    assert pb.mass[0] == pytest.approx(pend.m_kg, rel=1e-12)
    np.testing.assert_allclose(pb.ipos, [0, 0, pend.l_m], atol=1e-12)
    np.testing.assert_allclose(pb.inertia[:2], [pend.J_kgm2, pend.J_kgm2], rtol=1e-9)
    assert m.site("tip").pos[2] == pytest.approx(2 * pend.l_m)
    for arm in ARMS:
        p = rig.arm_prefix(arm)
        masses = [m.body(f"{p}link{i}").mass[0] for i in range(2, 7)]
        np.testing.assert_allclose(masses, PUMA560.links.mass_kg[1:], rtol=1e-12)
        # Principal moments of link 2 as tabulated (MuJoCo may reorder the axes).
        np.testing.assert_allclose(np.sort(m.body(f"{p}link2").inertia), np.sort([0.13, 0.524, 0.539]), rtol=1e-9)
        dofs = rig.arm_dof_adr(m, arm)
        np.testing.assert_allclose(m.dof_armature[dofs], PUMA560.drive.armature_kgm2, rtol=1e-12)
        np.testing.assert_allclose(m.dof_damping[dofs], PUMA560.drive.damping_Nms, rtol=1e-12)
        ids = [m.actuator(a).id for a in rig.actuator_names(arm)]
        np.testing.assert_allclose(m.actuator_ctrlrange[ids, 1], PUMA560.drive.tau_max_Nm)
        np.testing.assert_allclose(m.actuator_ctrlrange[ids, 0], -PUMA560.drive.tau_max_Nm)
        jids = [m.joint(j).id for j in rig.joint_names(arm)]
        np.testing.assert_allclose(m.jnt_range[jids, 0], PUMA560.drive.q_min_rad)
        np.testing.assert_allclose(m.jnt_range[jids, 1], PUMA560.drive.q_max_rad)


def test_dh_kinematics_at_zero(built):
    """At q = 0 the wrist centre is at (a2, -d3, d4 + ...) of the DH chain: [0.4521, -0.15005, 0.4318] in frame 0."""
    _, m, _ = built
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    p0, R0 = rig.mount_pose(Arm.ARM1)
    p_wrist = R0.T @ (d.body("arm1/link5").xpos - p0)
    np.testing.assert_allclose(p_wrist, [0.4318 + 0.0203, -0.15005, 0.4318], atol=1e-9)


def test_hand_reaches_handles_and_home(built):
    _, m, q0 = built
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    h = d.site("handle1")
    dp, dr = rig.site_pose_error(d, "arm1/hand", h.xpos, h.xmat.reshape(3, 3))
    assert dp < 1e-6 and dr < 1e-5
    # Hand z points horizontally from arm 1 toward the base (+x).
    np.testing.assert_allclose(d.site("arm1/hand").xmat.reshape(3, 3)[:, 2], [1, 0, 0], atol=1e-5)
    h2 = d.site("handle2")
    offset = d.site("arm2/hand").xpos - h2.xpos
    assert np.linalg.norm(offset) == pytest.approx(rig.DEFAULT_PARAMS.home_retract_m, abs=1e-6)
    assert offset[0] > 0.19  # retracted toward arm 2
    for arm in ARMS:
        q = q0[rig.arm_qpos_adr(m, arm)]
        assert abs(q[4]) > 0.5  # wrist far from the q5 = 0 singularity
        assert d.body(f"{arm.key}/link3").xpos[2] > rig.DEFAULT_PARAMS.shoulder_height_m + 0.1  # elbow up
        J = np.zeros((6, m.nv))
        mujoco.mj_jacSite(m, d, J[:3], J[3:], m.site(rig.hand_name(arm)).id)
        sv = np.linalg.svd(J[:, rig.arm_dof_adr(m, arm)], compute_uv=False)
        assert sv[-1] > 0.15


def test_single_arm_model_matches_rig(built):
    _, m, q0 = built
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    M_full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M_full)
    for arm in ARMS:
        ms = rig.build_single_arm_model(arm)
        assert (ms.nq, ms.nv, ms.nu) == (6, 6, 6)
        ds = mujoco.MjData(ms)
        ds.qpos[:] = q0[rig.arm_qpos_adr(m, arm)]
        mujoco.mj_forward(ms, ds)
        M_s = np.zeros((6, 6))
        mujoco.mj_fullM(ms, ds, M_s)
        dofs = rig.arm_dof_adr(m, arm)
        np.testing.assert_allclose(M_s, M_full[np.ix_(dofs, dofs)], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ds.qfrc_bias, d.qfrc_bias[dofs], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(ds.site(rig.hand_name(arm)).xpos, d.site(rig.hand_name(arm)).xpos, atol=1e-12)


def test_ik_rejects_unreachable(built):
    _, m, q0 = built
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    with pytest.raises(rig.ConfigError):
        rig.solve_arm_ik(m, d, Arm.ARM1, np.array([1.5, 0.0, 0.5]), np.eye(3), q0[rig.arm_qpos_adr(m, Arm.ARM1)])


def test_pendulum_fixed_base_acceleration():
    """Base fixed (r_ddot = 0): theta_ddot = m l g / (J + m l^2) theta for both tilt directions."""
    spec, _ = rig.build_rig()
    spec.delete(spec.joint("base"))
    m = spec.compile()
    d = mujoco.MjData(m)
    pend = rig.DEFAULT_PENDULUM
    expected = pend.m_kg * pend.l_m * 9.81 / (pend.J_kgm2 + pend.m_kg * pend.l_m**2)
    for name in ("pend_x", "pend_y"):
        mujoco.mj_resetData(m, d)
        j = m.joint(name)
        d.qpos[j.qposadr[0]] = 0.01
        mujoco.mj_forward(m, d)
        assert d.qacc[j.dofadr[0]] == pytest.approx(expected * 0.01, rel=0.02)
    # The tip moves toward +x for positive pend_x, toward +y for positive pend_y.
    mujoco.mj_resetData(m, d)
    d.qpos[m.joint("pend_x").qposadr[0]] = 0.01
    d.qpos[m.joint("pend_y").qposadr[0]] = 0.02
    mujoco.mj_kinematics(m, d)
    tip = d.site("tip").xpos
    base = d.body("base").xpos
    np.testing.assert_allclose(tip[:2] - base[:2], 2 * pend.l_m * np.array([0.01, 0.02]), rtol=0.01)


def test_overhead_camera_sees_tip(built):
    _, m, q0 = built
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    cam = d.camera("overhead")
    np.testing.assert_allclose(cam.xmat.reshape(3, 3)[:, 2], [0, 0, 1], atol=1e-12)  # looks along -z
    tip_z = d.site("tip").xpos[2]
    half_width = (rig.DEFAULT_PARAMS.camera_height_m - tip_z) * np.tan(
        np.deg2rad(rig.DEFAULT_PARAMS.camera_fovy_deg) / 2
    )
    assert half_width > 0.35  # +-0.3 m workspace plus the marker stays in view
