"""The controller's own rigid-body model of one arm: the terms of the paper's eq. 12.

The controller never reads the plant's physics state. It owns a separate MuJoCo
model of each arm alone (fixed base at the arm's mount, same links, same joint
friction as the nominal design) and evaluates, from the encoder readings only:

* ``M`` (6x6), the joint-space inertia matrix ``M_i(q_i)``,
* ``bias`` (6,), ``F_i(q_i, qd_i)``: Coriolis, centrifugal, gravity and joint friction,
* ``J`` (6x6), the hand Jacobian ``J_i(q_i)`` in the world frame, rows
  ``[v_W_hand; w_W_hand]`` (linear velocity of the hand point, then angular),
* ``Jdot_qd`` (6,), the bias acceleration ``Jdot_i(q_i) qd_i`` of the hand,
* the hand pose ``p_W_hand`` (3,), ``R_W_hand`` (3x3) and twist ``V_W_hand`` (6,).

Eq. 12, ``tau_i = M_i J_i^-1 (a_hand - Jdot_i qd_i) + F_i - J_i^T f_i``, is
:meth:`ArmModel.torque`, with the wrench written as the one the hand applies to
the object, ``w_i = -f_i`` (eq. 11 defines ``f_i`` as the force on the hand).
Given ``qdd`` in place of ``a_hand`` the same law, ``M_i qdd + F_i + J_i^T w_i``, is
:meth:`ArmModel.joint_space_torque`, which ``torque`` calls: the only place the law is
written. The controller calls these two for every arm, holding or free.
All arrays are preallocated; :meth:`update` allocates nothing, :meth:`torque` only inside
LAPACK's ``dgesv`` wrapper (the factor, pivots and solution of the 6x6 solve).
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.linalg.lapack import dgesv


class SingularJacobianError(np.linalg.LinAlgError):
    """The hand Jacobian is singular at the current joint configuration (eq. 12 has no ``J^-1``)."""


class ArmModel:
    """Kinematics and dynamics of one 6-DOF arm from joint readings (eq. 12 terms).

    Args:
        model: a MuJoCo model holding exactly this arm, six hinge joints, nv = 6.
        hand_site: name of the grasp-point site.
    """

    def __init__(self, model: mujoco.MjModel, hand_site: str):
        if model.nv != 6:
            raise ValueError(f"ArmModel expects a 6-DOF arm model, got nv={model.nv}")
        self.model = model
        self.data = mujoco.MjData(model)
        self._site = model.site(hand_site).id
        self._body = int(model.site_bodyid[self._site])
        self.M = np.zeros((6, 6))
        self.J = np.zeros((6, 6))
        self._Jdot = np.zeros((6, 6))
        self.bias = np.zeros(6)
        self.Jdot_qd = np.zeros(6)
        self._a_rel = np.zeros(6)  # a_hand - Jdot qd
        self._JT_w = np.zeros(6)
        self.p_W_hand = self.data.site_xpos[self._site]  # live views into MjData
        self.R_W_hand = self.data.site_xmat[self._site].reshape(3, 3)
        self.V_W_hand = np.zeros(6)
        # Cached views into MjData: every attribute access of the bindings builds a new view (~0.3 us).
        self._qpos, self._qvel = self.data.qpos, self.data.qvel
        self._qfrc_bias, self._qfrc_passive = self.data.qfrc_bias, self.data.qfrc_passive

    def update(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Evaluate every eq. 12 term at joint positions ``q`` (rad) and velocities ``qd`` (rad/s)."""
        m, d = self.model, self.data
        self._qpos[:] = q
        self._qvel[:] = qd
        mujoco.mj_fwdPosition(m, d)
        mujoco.mj_fwdVelocity(m, d)
        mujoco.mj_jacSite(m, d, self.J[:3], self.J[3:], self._site)
        mujoco.mj_fullM(m, d, self.M)
        mujoco.mj_jacDot(m, d, self._Jdot[:3], self._Jdot[3:], self.p_W_hand, self._body)
        np.dot(self._Jdot, qd, out=self.Jdot_qd)
        np.dot(self.J, qd, out=self.V_W_hand)
        # F_i: bias (Coriolis, centrifugal, gravity) minus passive forces (joint damping acts against motion).
        np.subtract(self._qfrc_bias, self._qfrc_passive, out=self.bias)

    def torque(
        self,
        a_hand: np.ndarray,
        w_hand: np.ndarray | None = None,
        qdd_out: np.ndarray | None = None,
        tau_out: np.ndarray | None = None,
    ) -> np.ndarray:
        """Eq. 12: joint torques (N m, (6,)) giving the hand the acceleration ``a_hand`` while it
        applies ``w_hand`` to the object it holds, at the state of the last :meth:`update`.

        Args:
            a_hand: (6,) hand spatial acceleration, world frame: [linear of the hand point (m/s^2);
                angular (rad/s^2)], the time derivative of ``V_W_hand``.
            w_hand: (6,) wrench the hand applies to the object, world frame: [force (N); torque
                about the hand point (N m)]; ``None`` for a hand that holds nothing.
            qdd_out: (6,) if given, receives ``qdd = J^-1 (a_hand - Jdot qd)`` (rad/s^2).
            tau_out: (6,) if given, receives the torques and is returned.

        Raises:
            SingularJacobianError: ``J`` is singular (the arm is at a kinematic singularity).
        """
        np.subtract(a_hand, self.Jdot_qd, out=self._a_rel)
        # LAPACK's LU solve directly: numpy's solve wraps the same dgesv in ~15 us of checks.
        _, _, qdd, info = dgesv(self.J, self._a_rel)
        if info != 0:
            raise SingularJacobianError(f"hand Jacobian is singular (dgesv info={info}) at q={self._qpos}")
        if qdd_out is not None:
            qdd_out[:] = qdd
        return self.joint_space_torque(qdd, w_hand, tau_out)

    def joint_space_torque(
        self, qdd: np.ndarray, w_hand: np.ndarray | None = None, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Eq. 12 at a given joint acceleration: ``tau = M qdd + F + J^T w`` (N m, (6,)).

        ``qdd`` (6,) rad/s^2; ``w_hand`` (6,) as in :meth:`torque` (``None``: no wrench);
        ``out`` (6,) if given, receives the torques and is returned.
        """
        tau = np.matmul(self.M, qdd, out=out)
        tau += self.bias
        if w_hand is not None:
            tau += np.matmul(self.J.T, w_hand, out=self._JT_w)
        return tau
