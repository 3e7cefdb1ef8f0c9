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
All arrays are preallocated; :meth:`update` allocates nothing, :meth:`torque` only its right-hand
side and inside LAPACK's ``dgesv`` wrapper (the factor, pivots and solution of the 6x6 solve).
"""

from __future__ import annotations

from collections.abc import Sequence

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
        # One (19, 6) block [F^T; M; J; Jdot], so that ``J qd`` and ``Jdot qd`` are one product and
        # ``F + M qdd + J^T w`` another (M is symmetric): at 6x6 numpy's per-call overhead is most
        # of the cost.
        self._FMJJd = np.zeros((19, 6))
        self.bias = self._FMJJd[0]
        self.M = self._FMJJd[1:7]
        self.J = self._FMJJd[7:13]
        self._Jdot = self._FMJJd[13:]
        self._JJd = self._FMJJd[7:]
        self._FMJ = self._FMJJd[:13]
        self._FM = self._FMJJd[:7]
        self._VJdqd = np.zeros(12)  # [V_W_hand; Jdot qd]
        self.V_W_hand = self._VJdqd[:6]
        self.Jdot_qd = self._VJdqd[6:]
        self._1_qdd_w = np.zeros(13)  # [1; qdd; w_hand]: tau = [F^T; M; J]^T [1; qdd; w_hand]
        self._1_qdd_w[0] = 1.0
        self._1_qdd = self._1_qdd_w[:7]
        self._qdd = self._1_qdd_w[1:7]
        self._w = self._1_qdd_w[7:]
        self.p_W_hand = self.data.site_xpos[self._site]  # live views into MjData
        self.R_W_hand = self.data.site_xmat[self._site].reshape(3, 3)
        # Cached views into MjData: every attribute access of the bindings builds a new view (~0.3 us).
        self._qpos, self._qvel = self.data.qpos, self.data.qvel
        self._qfrc_bias, self._qfrc_passive = self.data.qfrc_bias, self.data.qfrc_passive
        # and the blocks' halves, for the same reason
        self._Jp, self._Jr, self._Jdot_p, self._Jdot_r = self.J[:3], self.J[3:], self._Jdot[:3], self._Jdot[3:]

    def update(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Evaluate every eq. 12 term at joint positions ``q`` (rad) and velocities ``qd`` (rad/s).

        Only the stages of ``mj_forward`` the terms need (kinematics, com frames, the inertia
        matrix; then velocities, passive and bias forces): ``mj_fwdPosition``'s collision and
        constraint stages cost twice the rest and none of the terms depends on them.
        """
        m, d = self.model, self.data
        self._qpos[:] = q
        self._qvel[:] = qd
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_makeM(m, d)
        mujoco.mj_fwdVelocity(m, d)
        mujoco.mj_jacSite(m, d, self._Jp, self._Jr, self._site)
        mujoco.mj_fullM(m, d, self.M)
        mujoco.mj_jacDot(m, d, self._Jdot_p, self._Jdot_r, self.p_W_hand, self._body)
        np.dot(self._JJd, qd, out=self._VJdqd)
        # F_i: bias (Coriolis, centrifugal, gravity) minus passive forces (joint damping acts against motion).
        np.subtract(self._qfrc_bias, self._qfrc_passive, out=self.bias)

    def torque(
        self,
        a_hand: np.ndarray | Sequence[float],
        w_hand: np.ndarray | Sequence[float] | None = None,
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
        j0, j1, j2, j3, j4, j5 = self.Jdot_qd.tolist()
        a0, a1, a2, a3, a4, a5 = a_hand
        # LAPACK's LU solve directly: numpy's solve wraps the same dgesv in ~15 us of checks.
        _, _, qdd, info = dgesv(self.J, [a0 - j0, a1 - j1, a2 - j2, a3 - j3, a4 - j4, a5 - j5])
        if info != 0:
            raise SingularJacobianError(f"hand Jacobian is singular (dgesv info={info}) at q={self._qpos}")
        if qdd_out is not None:
            qdd_out[:] = qdd
        return self.joint_space_torque(qdd, w_hand, tau_out)

    def joint_space_torque(
        self,
        qdd: np.ndarray | Sequence[float],
        w_hand: np.ndarray | Sequence[float] | None = None,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """Eq. 12 at a given joint acceleration: ``tau = M qdd + F + J^T w`` (N m, (6,)).

        ``qdd`` (6,) rad/s^2; ``w_hand`` (6,) as in :meth:`torque` (``None``: no wrench), any
        sequence of floats; ``out`` (6,) if given, receives the torques and is returned.
        """
        self._qdd[:] = qdd
        if w_hand is None:
            return np.dot(self._1_qdd, self._FM, out=out)
        self._w[:] = w_hand
        return np.dot(self._1_qdd_w, self._FMJ, out=out)
