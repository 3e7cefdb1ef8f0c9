"""The 3 ms controller step: estimation, the paper's controller, the DBF schedule,
the hand-over sequence and the force-to-torque law (eq. 12). No I/O.

What it sees is what a real controller sees: joint encoders of both arms, the
camera's timestamped tip estimates and the grip status. No ground truth.

Per tick (:meth:`Controller.step`):

1. Forward kinematics of each arm (its own model, :class:`ArmModel`) gives the
   hand pose; the base pose follows through the known handle geometry. With two
   hands on the base the two estimates are blended by the sharing weights.
2. :class:`TipDelayEstimator` fuses base position and the delayed tip estimates
   into ``x = [r, theta, r_dot, theta_dot]`` per horizontal axis.
3. The paper's controller ``K`` (§4.2) on each horizontal axis, driven by
   ``y = [r, r + 2 l theta]`` relative to the base reference, gives the hand force
   ``u`` (the force on the base is ``-u``, eq. 11).
4. The schedule ``rho(t)`` (Double Bracket Flow, eq. 2; or the baselines) shares
   ``u`` between the hands: ``f_i = rho_i u``. The base's height and orientation are
   held by a PD law whose wrench is shared the same way.
5. Eq. 12 turns each hand's wrench and the base acceleration predicted by the
   object model into joint torques.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from services.controller.arm_model import ArmModel
from services.controller.estimator import EstimatorConfig, TipDelayEstimator
from services.controller.guard import unexpected_grip
from shared import paper
from shared.arms import Arm
from shared.config import DEFAULTS, check_design_period
from shared.config import SWITCHING_MODES as SWITCHING_MODES
from shared.dbf import DoubleBracketFlow, initial_projector, omega_matrix
from shared.design import LinearController, linear_controller
from shared.errors import ConfigError
from shared.pendulum import printed_plant
from shared.scenario import Scenario

# Phases of the hand-over (§4.3), in order.
STABILISE_1 = "stabilise_1"  # (i) arm 1 alone; arm 2 waits at home
APPROACH_2 = "approach_2"  # (i) arm 2 moves to a stand-off in front of its handle
TRACK_2 = "track_2"  # (i) arm 2 closes in and tracks the handle until the error is small
GRIP_2 = "grip_2"  # grip requested, waiting for the plant's answer
SWITCH = "switch"  # (ii) both hold; rho moves from arm 1 to arm 2
RELEASE_1 = "release_1"  # release requested, waiting for the plant's answer
RETREAT_1 = "retreat_1"  # (iii) arm 2 alone; arm 1 moves away
STABILISE_2 = "stabilise_2"  # (iii) arm 2 alone, arm 1 parked
DONE = "done"
PHASES = (STABILISE_1, APPROACH_2, TRACK_2, GRIP_2, SWITCH, RELEASE_1, RETREAT_1, STABILISE_2, DONE)


@dataclass(frozen=True)
class ControllerConfig:
    """Typed configuration of the controller; defaults reproduce the paper's experiment.

    ``period_s``, ``switching`` and ``design`` are run settings: their defaults are the run
    configuration's (:data:`shared.config.DEFAULTS`), and a run builds this from its
    :class:`~shared.config.RunConfig` (:func:`services.controller.build.controller_config`).
    """

    period_s: float = DEFAULTS.period_s
    switching: str = DEFAULTS.switching
    """``dbf`` (the paper), ``hard`` (discontinuous switch), ``reliable`` (both apply full output)."""
    design: str = DEFAULTS.design
    """``paper`` (printed K) or ``redesign`` (K re-designed from the recipe of §4.2)."""
    dbf_omega: float = float(paper.DBF_OMEGA[0, 1])
    dbf_h0_offdiag: float = DEFAULTS.dbf_h0_offdiag
    """Off-diagonal entry of the flow's ``H(0)`` (:func:`shared.dbf.initial_projector`; 0: the paper's)."""
    release_rho: float = 0.01
    """Arm 1 lets go when its share rho_1 has fallen below this."""
    hard_switch_delay_s: float = 2.0
    """``hard``: the (arbitrary) time after the two-hand phase starts at which rho jumps."""
    two_hand_hold_s: float = 6.0
    """``hard`` and ``reliable``: how long both hands hold before arm 1 lets go."""
    t_approach_start_s: float = 1.0
    approach_duration_s: float = 2.0
    track_duration_s: float = 1.0
    standoff_m: float = 0.08
    grip_pos_tol_m: float = 0.004
    grip_vel_tol_mps: float = 0.03
    grip_dwell_s: float = 0.03
    grip_timeout_s: float = 0.3
    """Back to tracking when the plant has not closed the grip this long after the request."""
    closing_kp: float = 100.0
    """Hand-to-base PD of arm 2 while its grasp closes (1/s^2, 1/s), faded out over the settling."""
    closing_kd: float = 20.0
    settle_after_grip_s: float = 0.5
    resume_ramp_s: float = 0.05
    """After a safe state, the stabilising force ``u`` is ramped back in over this time (min-jerk, s; 0:
    a step). Measured in-process (``tests/test_tip_gap.py``, 1.0 s tip gap at 6.0 s): a step gave an
    internal-force bump of 17.8 N, a 30, 50, 100, 200 ms ramp 0.80 (0.9 s gap), 0.99, 1.15, 1.34 N, the
    pendulum's tilt peaking at 0.094, 0.104, 0.116, 0.138 rad: the shortest ramp that takes the bump,
    since a longer one lets the tilt grow."""
    retreat_m: float = 0.15
    retreat_duration_s: float = 1.5
    hold_after_retreat_s: float = 2.0
    base_kp_lin: float = 150.0
    """Base height PD (1/s^2, 1/s): ~2 Hz, well damped."""
    base_kd_lin: float = 25.0
    base_kp_rot: float = 150.0
    base_kd_rot: float = 25.0
    free_kp_lin: float = 400.0
    """Free-arm task-space PD (approach, retreat)."""
    free_kd_lin: float = 40.0
    free_kp_rot: float = 400.0
    free_kd_rot: float = 40.0
    qd_filter_s: float = 0.0
    """Time constant of an optional first-order low-pass on encoder velocities (s; 0 = off). The
    drives difference quantised angles (noise ~0.03 rad/s per joint at 3 ms). A 10 ms filter halves
    the torque noise but its lag made the grasp transient worse (max internal force 3.6-7.9 N vs
    1.9-3.1 N over seeds 0-2), so it is off by default."""
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)

    def __post_init__(self) -> None:
        if self.switching not in SWITCHING_MODES:
            raise ConfigError(f"switching must be one of {SWITCHING_MODES}, got {self.switching!r}")
        if not 0.0 < self.release_rho < 0.5:
            raise ConfigError(f"release_rho must be in (0, 0.5), got {self.release_rho}")
        if self.qd_filter_s < 0.0:
            raise ConfigError(f"qd_filter_s must be >= 0, got {self.qd_filter_s}")
        check_design_period(self.design, self.period_s)
        if self.dbf_omega == 0.0:
            raise ConfigError("dbf_omega must be non-zero: with Omega = 0 the flow never leaves H0")


@dataclass(frozen=True)
class RigGeometry:
    """What the controller knows of the rig's geometry (from the shared model builder)."""

    p_B_handle: np.ndarray
    """(2, 3) handle points in the base frame (m)."""
    R_B_handle: np.ndarray
    """(2, 3, 3) handle orientations in the base frame."""
    p_W_base_nominal: np.ndarray
    """(3,) nominal base position (m)."""
    R_W_base_nominal: np.ndarray
    """(3, 3) nominal base orientation."""
    base_mass_kg: float
    pendulum_mass_kg: float
    pendulum_half_length_m: float
    pivot_height_m: float
    """Height of the pendulum pivot above the base's reference point (m)."""
    I_B_base: np.ndarray
    """(3, 3) rotational inertia of base + pendulum about the base reference point (kg m^2)."""


@dataclass
class ControllerInputs:
    """One tick's inputs. ``q``, ``qd``: (n, 6) encoder readings (rad, rad/s) of arms 1, 2, ..."""

    t_s: float
    q: np.ndarray
    qd: np.ndarray
    grip_closed: tuple[bool, ...]
    tip_t_capture_s: float | None = None
    """Capture time of a tip estimate that arrived since the last tick (None: none arrived)."""
    p_W_tip_xy: np.ndarray | None = None


@dataclass
class ControllerOutputs:
    """One tick's outputs; arrays are the controller's buffers, valid until the next step."""

    tau: np.ndarray
    """(2, 6) joint torques (N m)."""
    grip_request: tuple[Arm, bool] | None
    """(arm, close) when the sequence asks the plant to grip or release."""
    phase: str
    rho: np.ndarray
    """(2,) the commanded sharing of the stabilising force (sums to 1)."""
    u_N: np.ndarray
    """(2,) the controller output per horizontal axis (hand-force convention of eq. 11)."""
    f_W_hand: np.ndarray
    """(2, 3) commanded force of each hand on the base (N, world)."""
    theta_hat: np.ndarray
    """(2,) estimated pendulum tilts [theta_x, theta_y] (rad)."""
    p_W_base_hat: np.ndarray
    """(3,) estimated base position (m)."""
    qdd_cmd: np.ndarray
    """(2, 6) commanded joint accelerations (rad/s^2)."""


def min_jerk(s: float) -> float:
    """Minimum-jerk blend 0 -> 1 for s in [0, 1] (clamped)."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def cross3(a: Sequence[float], b: Sequence[float]) -> list[float]:
    """``a x b`` for 3-vectors given as sequences of floats, as a list of floats.

    The eq. 12 wrench is built from 3-vectors in Python floats: at this size numpy's
    per-call overhead (~1 us per operation and temporary) is most of the cost.
    """
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _rows_times(G: list, z: list) -> list:
    """``G z`` for ``G`` (m, n) and ``z`` (n, 2) given as lists of rows of floats: rows of 2 floats."""
    out = []
    for row in G:
        a = b = 0.0
        for g, (z0, z1) in zip(row, z):
            a += g * z0
            b += g * z1
        out.append([a, b])
    return out


class RotationBlend:
    """The rotation nearest a weighted sum of two rotations, on preallocated work arrays."""

    def __init__(self) -> None:
        self._Q = np.zeros((3, 3))
        self._P = np.zeros((3, 3))
        self._quat = np.zeros(4)

    def polar(self, R0: np.ndarray, R1: np.ndarray, w0: float, w1: float, out: np.ndarray) -> np.ndarray:
        """The polar factor (the nearest rotation, what an SVD's ``U Vt`` gives) of ``w0 R0 + w1 R1``
        for rotations ``R0``, ``R1`` ((3, 3) C-contiguous) and weights ``w0, w1 >= 0`` (not both 0),
        written into ``out`` (3, 3) and returned.

        Closed form: with ``R0' R1`` the rotation by ``phi`` (<= pi) about ``n``, ``w0 I + w1 R0' R1``
        is a normal matrix, ``w0 + w1`` along ``n`` and a scaled rotation by
        ``psi = atan2(w1 sin phi, w0 + w1 cos phi)`` across it, so its polar factor is the rotation by
        ``psi`` about ``n``, and the blend's is ``R0`` times that. A quarter of the SVD's cost
        (LAPACK's dgesdd alone is ~7 us at 3x3), equal to it to rounding.
        """
        Q, quat = self._Q, self._quat
        mujoco.mju_mulMatTMat(Q, R0, R1)
        mujoco.mju_mat2Quat(quat, Q.reshape(9))
        qw, qx, qy, qz = quat.tolist()
        if qw < 0.0:  # the same rotation, with phi <= pi
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        s = math.sqrt(qx * qx + qy * qy + qz * qz)  # sin(phi / 2)
        if s == 0.0:
            out[:] = R0
            return out
        phi = 2.0 * math.atan2(s, qw)
        psi = math.atan2(w1 * math.sin(phi), w0 + w1 * math.cos(phi))
        k = math.sin(0.5 * psi) / s
        quat[:] = (math.cos(0.5 * psi), k * qx, k * qy, k * qz)
        mujoco.mju_quat2Mat(self._P.reshape(9), quat)
        mujoco.mju_mulMatMat(out, R0, self._P)
        return out


class _LinearK:
    """Both horizontal axes of a sampled dynamic controller, states as columns.

    The per-tick arithmetic is on Python floats, ``[u; xc_next] = [[CK, DK], [AK, BK]] [xc; y]``:
    with ``nk = 2`` (the printed K) numpy's per-call overhead would be most of the cost.
    """

    def __init__(self, K: LinearController):
        self.AK, self.BK, self.CK, self.DK = (np.array(M) for M in (K.AK, K.BK, K.CK, K.DK))
        self._G = np.block([[self.CK, self.DK], [self.AK, self.BK]]).tolist()
        self._G_state = self._G[1:]  # the state update alone, for the periods that were skipped
        # nk = 2 (the printed K): G (3, 4) flat, for the step written out (a third of the loops' cost)
        self._G_flat = tuple(g for row in self._G for g in row) if self.AK.shape == (2, 2) else None
        self._xc = [[0.0, 0.0] for _ in range(self.AK.shape[0])]  # rows of the state, (x axis, y axis)
        self._y_held = [[0.0, 0.0], [0.0, 0.0]]  # the last input, held over periods that were skipped
        self.u = np.zeros(2)

    @property
    def xc(self) -> np.ndarray:
        """The controller's state (nk, 2), a new array; the axes as columns."""
        return np.array(self._xc)

    def copy(self) -> _LinearK:
        """An independent controller in the same state (bumpless start of a second one)."""
        other = object.__new__(_LinearK)
        other.AK, other.BK, other.CK, other.DK = self.AK, self.BK, self.CK, self.DK
        other._G, other._G_state, other._G_flat = self._G, self._G_state, self._G_flat
        other._xc = [list(r) for r in self._xc]
        other._y_held = [list(r) for r in self._y_held]
        other.u = self.u.copy()
        return other

    def step_floats(self, y: np.ndarray | Sequence[Sequence[float]], n_periods: int = 1) -> tuple[float, float]:
        """``y`` (2 outputs, 2 axes: rows ``[y_1 per axis], [y_2 per axis]`` of floats) -> ``u`` per
        axis (2 floats), and advance the state, ``n_periods`` (>= 1) periods after the last step.

        ``K`` is a discrete controller designed at the period ``T``; over the ``n_periods - 1``
        periods that were skipped its state advances at ``T`` under the last input, held
        (zero-order hold, as a sample-and-hold would have given it), before this step's output.
        """
        for _ in range(n_periods - 1):
            self._xc = _rows_times(self._G_state, self._xc + self._y_held)
        (y0x, y0y), (y1x, y1y) = y
        y0x, y0y, y1x, y1y = float(y0x), float(y0y), float(y1x), float(y1y)
        self._y_held = [[y0x, y0y], [y1x, y1y]]
        if self._G_flat is None:
            out = _rows_times(self._G, self._xc + self._y_held)
            self._xc = out[1:]
            return out[0][0], out[0][1]
        # _rows_times for G (3, 4), the same products summed in the same order
        c0, c1, d0, d1, a00, a01, b00, b01, a10, a11, b10, b11 = self._G_flat
        (s0x, s0y), (s1x, s1y) = self._xc
        self._xc = [
            [a00 * s0x + a01 * s1x + b00 * y0x + b01 * y1x, a00 * s0y + a01 * s1y + b00 * y0y + b01 * y1y],
            [a10 * s0x + a11 * s1x + b10 * y0x + b11 * y1x, a10 * s0y + a11 * s1y + b10 * y0y + b11 * y1y],
        ]
        return c0 * s0x + c1 * s1x + d0 * y0x + d1 * y1x, c0 * s0y + c1 * s1y + d0 * y0y + d1 * y1y

    def step(self, y: np.ndarray | Sequence[Sequence[float]], n_periods: int = 1) -> np.ndarray:
        """:meth:`step_floats` with ``y`` (2, 2) (outputs as rows, axes as columns); returns ``u``
        (2,) in an internal buffer, overwritten by the next step."""
        self.u[:] = self.step_floats(y, n_periods)
        return self.u


class Controller:
    """The hand-over controller. Construct once (loads models); then :meth:`step` every period.

    Args:
        arms: the controller's own models of arm 1 and arm 2.
        geometry: handle and base geometry.
        scenario: the base reference.
        home_q: (2, 6) park configurations of the arms (rad).
        config: typed configuration.
    """

    def __init__(
        self,
        arms: tuple[ArmModel, ...],
        geometry: RigGeometry,
        scenario: Scenario,
        home_q: np.ndarray,
        config: ControllerConfig,
    ):
        self.arms = arms
        self.geom = geometry
        self.scenario = scenario
        self.home_q = np.asarray(home_q, dtype=float)
        self.cfg = config
        plant = printed_plant()
        self._A_row = np.asarray(plant.A)[2]  # r_ddot row of Sigma
        self._B_r = float(np.asarray(plant.B)[2, 0])  # r_ddot per hand-force unit
        self._two_l = 2.0 * geometry.pendulum_half_length_m
        K = linear_controller(config.design, config.period_s)
        self._K = _LinearK(K)
        self.estimator = TipDelayEstimator(
            np.asarray(plant.A), np.asarray(plant.B)[:, :1], np.asarray(plant.C), config.period_s, config.estimator
        )
        self._m_total = geometry.base_mass_kg + geometry.pendulum_mass_kg
        self._I_B_base = np.asarray(geometry.I_B_base, dtype=float).tolist()  # rows, for float arithmetic
        n = self._n = len(arms)
        self.tau = np.zeros((n, 6))
        self.qdd_cmd = np.zeros((n, 6))
        self.rho = np.eye(n)[0]
        self.f_W_hand = np.zeros((n, 3))
        self.p_W_base = np.zeros(3)
        self.R_W_base = np.eye(3)
        self._holding = [True] + [False] * (n - 1)
        self.phase = STABILISE_1
        self.phase_times: dict[str, float] = {}
        self.handovers: list[dict] = []
        """The relay's hand-overs (:class:`~services.controller.relay.RelayController`); none here."""
        self._t_phase = 0.0
        self._t0: float | None = None
        self._t_origin = 0.0
        """The hand-over's time origin (s): the rig's sim time 0, not this controller's first tick, so a
        controller that joins a running rig (a standby started after the plant, ~0.5-0.8 s later) runs its
        sequence and the base reference on the same clock as the one that started it (measured: a standby
        timed from its own first tick was 0.8 s behind the leader, entered the two-hand phase from its
        approach with a 124 N m torque step and led its retreat with a 218 N m one). The rig starts at 0,
        so for the controller that starts it this is its first tick, bit for bit."""
        self._t_prev: float | None = None  # time of the last computed tick (s)
        self.skipped_periods = 0
        """Control periods the caller did not compute (gaps in ``ControllerInputs.t_s``), in total."""
        self._dbf: DoubleBracketFlow | None = None
        self._K2: _LinearK | None = None  # arm 2's own controller in the reliable baseline
        self._p_B_hand2 = np.zeros(3)
        self._t_rel = 0.0
        self._dwell = 0.0
        self._p_start = np.zeros((n, 3))
        self._R_start = np.zeros((n, 3, 3))
        self.tip_seen = False
        self._resume_tip: tuple[float, np.ndarray] | None = None  # set by resume()
        self._t_resumed: float | None = None  # time of the resume whose force ramp is running
        self._qd_alpha = float(np.exp(-config.period_s / config.qd_filter_s)) if config.qd_filter_s > 0.0 else 0.0
        self._qd_f = np.zeros((n, 6))
        # Per-tick work on Python floats and preallocated buffers (numpy's per-call overhead is most
        # of the cost of a 3-vector operation): the constants as floats, once.
        self._A_row_f = self._A_row.tolist()
        R_B_handle = np.asarray(geometry.R_B_handle, dtype=float)
        self._R_B_handle = [np.ascontiguousarray(R) for R in R_B_handle]  # contiguous, for mju_mulMatMat
        self._R_B_handle_T = [np.ascontiguousarray(R.T) for R in R_B_handle]
        self._R_W_base_nominal = np.ascontiguousarray(geometry.R_W_base_nominal, dtype=float)
        self._p_B_handle_f = np.asarray(geometry.p_B_handle, dtype=float).tolist()
        self._R_arm = np.zeros((n, 3, 3))  # each hand's own base orientation (the blend, the reliable baseline)
        self._blend = RotationBlend()
        p_nom = np.asarray(geometry.p_W_base_nominal, dtype=float).tolist()
        # Scenario.reference in floats: (p_nominal + offset) + v t, the same operations in the same order
        self._p_ref_0 = [p_nom[k] + float(scenario.p_W_offset_start_m[k]) for k in range(3)]
        self._v_ref = [float(v) for v in scenario.v_W_base_mps]
        self._t_ref_stop = scenario.travel_s  # when the reference stops (inf: never)
        self._pb, self._vb, self._wb = [0.0] * 3, [0.0] * 3, [0.0] * 3  # the base estimate as floats
        self._R_target = np.zeros((3, 3))  # _handle_target's orientation
        self._R_err = np.zeros((3, 3))  # rotation_error's work arrays
        self._R_err_flat = self._R_err.reshape(9)
        self._quat = np.zeros(4)
        self._rotvec = np.zeros(3)
        self._u_N = np.zeros(2)
        self._theta_hat = np.zeros(2)
        self._home_q_f = self.home_q.tolist()
        # the outputs' rows per arm, as views made once (indexing an array builds a new view, ~0.2 us)
        self._tau_rows, self._qdd_rows, self._f_rows = tuple(self.tau), tuple(self.qdd_cmd), tuple(self.f_W_hand)

    # ----- estimation -------------------------------------------------------------------------

    def _rotation_error(self, R_target: np.ndarray, R: np.ndarray) -> list[float]:
        """:func:`shared.rig.rotation_error` (world-frame rotation vector, rad, taking ``R`` to
        ``R_target``) on preallocated arrays, as 3 floats. Both (3, 3) C-contiguous float arrays:
        MuJoCo's own 3x3 product (``mju_mulMatMatT``, half the cost of numpy's matmul at this size)."""
        mujoco.mju_mulMatMatT(self._R_err, R_target, R)
        mujoco.mju_mat2Quat(self._quat, self._R_err_flat)
        mujoco.mju_quat2Vel(self._rotvec, self._quat, 1.0)
        return self._rotvec.tolist()

    def _base_from_arm(self, i: int, R_out: np.ndarray) -> tuple[list, np.ndarray, list, list]:
        """Base pose and twist ``(p_W_base, R_W_base, v_W_base, w_W_base)`` from hand ``i``'s kinematics:
        the vectors as 3 floats each, the orientation written into ``R_out`` (3, 3) and returned."""
        arm = self.arms[i]
        mujoco.mju_mulMatMat(R_out, arm.R_W_hand, self._R_B_handle_T[i])
        (r0, r1, r2), (b0, b1, b2) = R_out.tolist(), self._p_B_handle_f[i]
        (h0, h1, h2), (v0, v1, v2, w0, w1, w2) = arm.p_W_hand.tolist(), arm.V_W_hand.tolist()
        p = [
            h0 - (r0[0] * b0 + r0[1] * b1 + r0[2] * b2),
            h1 - (r1[0] * b0 + r1[1] * b1 + r1[2] * b2),
            h2 - (r2[0] * b0 + r2[1] * b1 + r2[2] * b2),
        ]
        d0, d1, d2 = p[0] - h0, p[1] - h1, p[2] - h2  # hand to base (w x d: cross3 written out)
        v = [v0 + (w1 * d2 - w2 * d1), v1 + (w2 * d0 - w0 * d2), v2 + (w0 * d1 - w1 * d0)]
        return p, R_out, v, [w0, w1, w2]

    def _estimate_base(self) -> None:
        """Base pose and twist from the holding hands' forward kinematics, blended by rho: the
        floats ``_pb``, ``_vb``, ``_wb`` (position, velocity, angular velocity) and the arrays ``p_W_base``,
        ``R_W_base``.

        In the reliable baseline's two-hand phase this is arm 1's own estimate (arm 2's own
        controller computes its estimate in :meth:`step`): the controllers share nothing.
        """
        hold_0, hold_1 = self._holding
        if self.cfg.switching == "reliable" and self.phase == SWITCH and hold_0 and hold_1:
            w0, w1 = 1.0, 0.0
        else:
            rho_0, rho_1 = self.rho.tolist()
            w0, w1 = rho_0 if hold_0 else 0.0, rho_1 if hold_1 else 0.0
        if w0 + w1 <= 0.0:
            w0, w1 = 1.0 if hold_0 else 0.0, 1.0 if hold_1 else 0.0
        w_sum = w0 + w1
        self._set_base_estimate(0, 1, w0 / w_sum, w1 / w_sum)

    def _set_base_estimate(self, i: int, j: int, w0: float, w1: float) -> None:
        """The base estimate (:meth:`_estimate_base`'s floats and arrays) from hands ``i`` and ``j`` with
        the normalised weights ``w0``, ``w1`` (sum 1): one hand's as it is when the other's weight is 0,
        else the weighted blend (the orientation projected back onto SO(3))."""
        if w1 == 0.0 or w0 == 0.0:  # one hand: its estimate as it is
            p, _, v, om = self._base_from_arm(i if w1 == 0.0 else j, self.R_W_base)
        else:
            (p0, R0, v0, om0), (p1, R1, v1, om1) = (
                self._base_from_arm(i, self._R_arm[i]),
                self._base_from_arm(j, self._R_arm[j]),
            )
            p = [w0 * p0[0] + w1 * p1[0], w0 * p0[1] + w1 * p1[1], w0 * p0[2] + w1 * p1[2]]
            v = [w0 * v0[0] + w1 * v1[0], w0 * v0[1] + w1 * v1[1], w0 * v0[2] + w1 * v1[2]]
            om = [w0 * om0[0] + w1 * om1[0], w0 * om0[1] + w1 * om1[1], w0 * om0[2] + w1 * om1[2]]
            self._blend.polar(R0, R1, w0, w1, self.R_W_base)  # the blend projected back onto SO(3)
        self._pb, self._vb, self._wb = p, v, om
        self.p_W_base[:] = p

    # ----- the sequence -------------------------------------------------------------------------

    def _enter(self, phase: str, t: float) -> None:
        self.phase = phase
        self._t_phase = t
        self.phase_times[phase] = t

    def _handle_target(self, i: int, standoff_m: float) -> tuple[list, np.ndarray, list]:
        """Pose and velocity of hand ``i``'s grasp target on the (estimated) moving base: position and
        velocity as 3 floats each, the orientation (3, 3) in a buffer valid until the next call."""
        R = self._R_target
        mujoco.mju_mulMatMat(R, self.R_W_base, self._R_B_handle[i])
        b0, b1, b2 = self._p_B_handle_f[i]
        r0, r1, r2 = [R_k[0] * b0 + R_k[1] * b1 + R_k[2] * b2 for R_k in self.R_W_base.tolist()]
        (_, _, z0), (_, _, z1), (_, _, z2) = R.tolist()
        (pb0, pb1, pb2), (vb0, vb1, vb2), (w0, w1, w2) = self._pb, self._vb, self._wb
        p = [pb0 + r0 - standoff_m * z0, pb1 + r1 - standoff_m * z1, pb2 + r2 - standoff_m * z2]
        v = [vb0 + (w1 * r2 - w2 * r1), vb1 + (w2 * r0 - w0 * r2), vb2 + (w0 * r1 - w1 * r0)]  # v + w x r
        return p, R, v

    def _schedule(self, t: float, inp: ControllerInputs, n_periods: int) -> tuple[Arm, bool] | None:
        """Advance the hand-over sequence by ``n_periods`` periods; return a grip request when one is due."""
        cfg = self.cfg
        tp = t - self._t_phase
        if self.phase == STABILISE_1 and t >= cfg.t_approach_start_s:
            self._mark_start(1)
            self._enter(APPROACH_2, t)
        elif self.phase == APPROACH_2 and tp >= cfg.approach_duration_s:
            self._enter(TRACK_2, t)
            self._dwell = 0.0
        elif self.phase == TRACK_2 and tp >= cfg.track_duration_s:
            self._dwell = self._dwell + n_periods * cfg.period_s if self._on_handle(1) else 0.0
            if self._dwell >= cfg.grip_dwell_s:
                self._enter_grip_2(t)
                return (Arm.ARM2, True)
        elif self.phase == GRIP_2 and not inp.grip_closed[1] and tp > cfg.grip_timeout_s:
            self._enter(TRACK_2, t - cfg.track_duration_s)  # refused or lost: track again, then retry
            self._dwell = 0.0
        elif self.phase == GRIP_2 and inp.grip_closed[1]:
            self._holding[1] = True
            self._enter(SWITCH, t)
            self._dbf = DoubleBracketFlow(
                initial_projector(cfg.dbf_h0_offdiag), paper.DBF_N, omega_matrix(cfg.dbf_omega)
            )
        elif self.phase == SWITCH:
            if cfg.switching == "dbf":
                release = self.rho[0] < cfg.release_rho
            else:  # hard, reliable
                release = tp >= cfg.settle_after_grip_s + cfg.two_hand_hold_s
            if release:
                self._enter(RELEASE_1, t)
                return (Arm.ARM1, False)
        elif self.phase == RELEASE_1 and not inp.grip_closed[0]:
            self._holding[0] = False
            self.rho[:] = (0.0, 1.0)
            self._mark_start(0)
            self._enter(RETREAT_1, t)
        elif self.phase == RETREAT_1 and tp >= cfg.retreat_duration_s:
            self._enter(STABILISE_2, t)
        elif self.phase == STABILISE_2 and tp >= cfg.hold_after_retreat_s:
            self._enter(DONE, t)
        return None

    def _enter_grip_2(self, t: float) -> None:
        self._enter(GRIP_2, t)
        self._p_B_hand2 = self._lock_point(1)

    def _mark_start(self, i: int) -> None:
        """Hand ``i``'s pose now, where its next free motion (an approach, a retreat) starts from."""
        self._p_start[i] = self.arms[i].p_W_hand
        self._R_start[i] = self.arms[i].R_W_hand

    def _on_handle(self, i: int) -> bool:
        """Whether hand ``i`` is on its handle's grasp point and moves with it, within the grip tolerances."""
        cfg, arm = self.cfg, self.arms[i]
        p, _, v = self._handle_target(i, 0.0)
        return (
            math.dist(arm.p_W_hand.tolist(), p) < cfg.grip_pos_tol_m
            and math.dist(arm.V_W_hand[:3].tolist(), v) < cfg.grip_vel_tol_mps
        )

    def _lock_point(self, i: int) -> np.ndarray:
        """Hand ``i``'s point in the base frame now: the hand-to-base pose its weld will lock (the plant
        closes where the hand is)."""
        return self.R_W_base.T @ (self.arms[i].p_W_hand - self.p_W_base)

    def follow_grips(self, grip_closed: tuple[bool, ...]) -> None:
        """Take a grip change this controller did not request as its own, for a controller whose grip
        requests the plant does not execute (a shadow beside the leader, which alone grips): arm 2
        closed while it still approaches or tracks -> its grasp is taken as requested at the last tick
        (:data:`GRIP_2`; the next step enters the two-hand phase); arm 1 opened while it still shares ->
        its release is (:data:`RELEASE_1`; the next step retreats). Any other change stays a grip fault
        (:meth:`grip_fault`). Call before the period's guard check, on the grip status it reads."""
        if grip_closed[1] and self.phase in (APPROACH_2, TRACK_2):
            self._enter_grip_2(self._t_rel)
        if not grip_closed[0] and self.phase == SWITCH:
            self._enter(RELEASE_1, self._t_rel)

    def awaited_grip(self) -> tuple[Arm, bool] | None:
        """The grip request ``(arm, close)`` the sequence waits to see answered by the plant's GripStatus
        (arm 2's grasp in :data:`GRIP_2`, arm 1's release in :data:`RELEASE_1`), None in other phases."""
        if self.phase == GRIP_2:
            return (Arm.ARM2, True)
        if self.phase == RELEASE_1:
            return (Arm.ARM1, False)
        return None

    def _update_rho(self, t: float, n_periods: int) -> None:
        """The sharing schedule during the two-hand phase, ``n_periods`` periods after the last tick."""
        if self.phase != SWITCH:
            return
        tp = t - self._t_phase
        if tp < self.cfg.settle_after_grip_s:
            return
        mode = self.cfg.switching
        if mode == "dbf":
            # One flow step of T per elapsed period from the settling on, not one step of n T: the
            # Lie midpoint rule freezes the generator over a step, so a longer step is a different
            # (less accurate) approximation of eq. 2, and the result would depend on the gaps.
            T = self.cfg.period_s
            rho, dbf = self.rho, self._dbf
            if dbf is None:
                raise RuntimeError("the flow is made on entering the switch phase")
            for j in range(n_periods - 1, -1, -1):  # the elapsed periods' ticks, oldest first
                if tp - j * T >= self.cfg.settle_after_grip_s:
                    rho = dbf.step(T)
            rho_0, rho_1 = rho.tolist()  # clipped to [0, 1] (floats: np.clip costs ~7 us at (2,))
            self.rho[:] = (min(max(rho_0, 0.0), 1.0), min(max(rho_1, 0.0), 1.0))
        elif mode == "hard":
            if tp >= self.cfg.settle_after_grip_s + self.cfg.hard_switch_delay_s:
                self.rho[:] = (0.0, 1.0)
        else:  # reliable: each hand applies its controller's full output; the sharing is equal
            self.rho[:] = (0.5, 0.5)

    def tip_theta(self, p_W_tip_xy: np.ndarray) -> np.ndarray:
        """Tilt (rad, per axis, (2,)) a tip estimate shows over the base of the last computed tick:
        ``(p_tip - r) / (2 l)``, the inverse of the estimator's tip output ``r + 2 l theta``. In the
        safe state the last tick is old, but the plant's watchdog holds the base where it was."""
        return (np.asarray(p_W_tip_xy) - self.p_W_base[:2]) / self._two_l

    def theta_std(self) -> float:
        """Predicted theta std (rad) at the newest tick (:meth:`TipDelayEstimator.theta_std`), for the
        guard's ride-through rule; 0 before any tip estimate was applied (``K`` does not act before)."""
        return self.estimator.theta_std(self.estimator.t_s) if self.tip_seen else 0.0

    def resumed_theta_std(self, t_s: float, t_capture_s: float) -> float:
        """Predicted theta std (rad) at ``t_s`` of the estimate :meth:`resume` would re-initialise from a
        tip estimate captured at ``t_capture_s``: the estimator's table at that capture's age, the same
        figure the guard's ride-through bound judges (:class:`~services.controller.guard.InputGuard`)."""
        table = self.estimator.theta_std_rad
        j = round((t_s - t_capture_s) / self.estimator.T_s)
        return float(table[min(max(0, j), len(table) - 1)])

    def resume(self, t_capture_s: float, p_W_tip_xy: np.ndarray) -> None:
        """Leave a safe state: the next :meth:`step` re-initialises the estimator from the encoders
        and this tip estimate (tilt :meth:`tip_theta`, at rest) instead of predicting over the periods
        it did not compute (a stale estimate a second old lets the pendulum fall), and ramps
        the stabilising force back in over ``resume_ramp_s``."""
        self._resume_tip = (t_capture_s, np.array(p_W_tip_xy, dtype=float))

    def grip_fault(self, grip_closed: tuple[bool, ...]) -> str:
        """The fault of a grip change this controller did not ask for, on the plant's grip status
        ``grip_closed`` (:func:`~services.controller.guard.unexpected_grip`; "" when none): the hands it
        holds with must be closed and the others open, except arm 2 while its grasp is requested
        (:data:`GRIP_2`) and arm 1 while its release is (:data:`RELEASE_1`). Judged on the state of the
        last tick, before the next one reads the status."""
        return unexpected_grip(
            grip_closed, (self._holding[0], self._holding[1]), (self.phase == RELEASE_1, self.phase == GRIP_2)
        )

    # ----- the step ------------------------------------------------------------------------------

    def step(self, inp: ControllerInputs) -> ControllerOutputs:
        """One control period: inputs of this tick -> torques for the next period (eq. 12).

        Ticks are ``period_s`` apart; when the caller skipped periods (a real-time loop that
        computes only the newest released period), every per-period integrator advances by the
        periods that elapsed, ``n = round((t_s - t_s_prev) / period_s)``, at least 1 (a tick at
        the same or an earlier time counts as one period): the estimator predicts ``n`` periods,
        the DBF takes ``n`` steps, ``K``'s state ``n`` updates (the skipped ones with the last
        input held), the grip dwell adds ``n`` periods, the velocity filter decays ``n`` periods.
        With no gap (``n = 1``) this is the one-period step, bit for bit.
        """
        cfg = self.cfg
        t = inp.t_s
        n = self._periods_elapsed(t)
        if self._qd_alpha == 0.0:  # filter off: the readings as they are
            qd = inp.qd
        elif self._t0 is None:  # first tick: the filter starts at the readings
            qd = self._qd_f
            qd[:] = inp.qd
        else:
            alpha = self._qd_alpha**n  # x**1 is x exactly
            qd = self._qd_f
            qd *= alpha
            qd += (1.0 - alpha) * inp.qd
        for i, arm in enumerate(self.arms):
            arm.update(inp.q[i], qd[i])
        self._estimate_base()
        t_ref = min(t - self._t_origin, self._t_ref_stop)
        (p0, p1, p2), (v0, v1, v2) = self._p_ref_0, self._v_ref
        p_ref = [p0 + v0 * t_ref, p1 + v1 * t_ref, p2 + v2 * t_ref]  # Scenario.reference
        pb, vb = self._pb, self._vb
        if self._t0 is None:
            self._t0 = t
            self.phase_times[STABILISE_1] = t
            self._t_phase = t
            self.estimator.reset(t, pb, vb)
        elif self._resume_tip is not None:
            t_c, p_tip = self._resume_tip
            self._resume_tip = None
            self.estimator.reset(t, pb, vb, self.tip_theta(p_tip), t_c)
            self._t_resumed = t
        else:
            self.estimator.step(t, pb, vb, n)
        if self.estimator.t_tip_capture_s == inp.tip_t_capture_s:
            pass  # the estimate the estimator was just re-initialised from
        elif inp.tip_t_capture_s is not None and inp.p_W_tip_xy is not None:
            self.tip_seen = self.estimator.tip_update(inp.tip_t_capture_s, inp.p_W_tip_xy) or self.tip_seen
        self._t_rel = t - self._t_origin
        grip_request = self._schedule(self._t_rel, inp, n)
        self._update_rho(self._t_rel, n)

        # (3) the paper's K on each horizontal axis, in coordinates relative to the reference
        xf = self.estimator.xf
        th_x, th_y = xf[1]
        two_l = self._two_l
        r_x, r_y = pb[0] - p_ref[0], pb[1] - p_ref[1]
        u = (
            self._K.step_floats(((r_x, r_y), (r_x + two_l * th_x, r_y + two_l * th_y)), n)
            if self.tip_seen
            else (0.0, 0.0)
        )
        if self._t_resumed is not None:  # ramp the stabilising force back in after a safe state
            s_r = (t - self._t_resumed) / cfg.resume_ramp_s if cfg.resume_ramp_s > 0.0 else 1.0
            if s_r >= 1.0:
                self._t_resumed = None
            else:
                s_r = min_jerk(s_r)
                u = (u[0] * s_r, u[1] * s_r)
        self.estimator.set_input(u)
        self._u_N[:] = u
        self._theta_hat[:] = xf[1]

        # (4) eq. 12 for every hand on the base
        reliable_both = cfg.switching == "reliable" and self.phase == SWITCH and self._holding[0] and self._holding[1]
        if reliable_both:
            # The reliable design (§1): two independent controllers, each regarding the other arm
            # as failed: its own base estimate (its own kinematics), its own K, the full output.
            if self._K2 is None:
                self._K2 = self._K.copy()
            for i, K_i in ((0, self._K), (1, self._K2)):
                p, R, v, om = self._base_from_arm(i, self._R_arm[i])
                rx_i, ry_i = p[0] - p_ref[0], p[1] - p_ref[1]
                u_i = u if i == 0 else K_i.step_floats(((rx_i, ry_i), (rx_i + two_l * th_x, ry_i + two_l * th_y)), n)
                self._hold_torque(i, 1.0, self._base_wrench(xf, u_i, p, R, v, om, p_ref[2]), p, R, v, om)
        else:
            base = None
            shares = self.rho.tolist()
            for i in range(self._n):
                if self._moves_with_base(i):
                    if base is None:  # the same base wrench for every hand on it
                        base = self._base_wrench(xf, u, pb, self.R_W_base, vb, self._wb, p_ref[2])
                    self._hold_torque(i, shares[i], base, pb, self.R_W_base, vb, self._wb)
                else:
                    self._f_rows[i][:] = 0.0  # a free hand applies no force
                    self._free_arm_torque(i, t - self._t_origin)
        return ControllerOutputs(
            tau=self.tau,
            grip_request=grip_request,
            phase=self.phase,
            rho=self.rho,
            u_N=self._u_N,
            f_W_hand=self.f_W_hand,
            theta_hat=self._theta_hat,
            p_W_base_hat=self.p_W_base,
            qdd_cmd=self.qdd_cmd,
        )

    def _moves_with_base(self, i: int) -> bool:
        """Whether hand ``i`` is driven as a hand on the base this tick (eq. 12 with its share): a holding
        hand, and from the grip request on arm 2 (share 0), so that the weld's closing finds it already
        doing what a holding arm does."""
        return self._holding[i] or (i == 1 and self.phase == GRIP_2)

    def _closing_lock(self, i: int) -> tuple[np.ndarray, float] | None:
        """For a hand whose grasp closes: the hand's point in the base frame the weld locks (3,) and the
        closing PD's weight (1 while the fingers close, fading to 0 over the settling); None for any
        other hand. Here arm 2 in :data:`GRIP_2` and :data:`SWITCH`."""
        if i != 1 or self.phase not in (GRIP_2, SWITCH):
            return None
        if self.phase == SWITCH:
            return self._p_B_hand2, 1.0 - min(1.0, (self._t_rel - self._t_phase) / self.cfg.settle_after_grip_s)
        return self._p_B_hand2, 1.0

    def _periods_elapsed(self, t: float) -> int:
        """Control periods from the last computed tick to ``t`` (s): ``round(dt / period_s)``, >= 1."""
        n = 1 if self._t_prev is None else max(1, round((t - self._t_prev) / self.cfg.period_s))
        self._t_prev = t
        self.skipped_periods += n - 1
        return n

    def _base_wrench(
        self,
        xf: list[list[float]],
        u: Sequence[float],
        p_b: list[float],
        R_base: np.ndarray,
        v_b: list[float],
        w_b: list[float],
        p_ref_z: float,
    ) -> tuple[list[float], list[float], list[float], list[float]]:
        """The base's acceleration and the wrench that produces it, world frame, 3 floats each:
        ``(a_lin, alpha, F_base, T_base)``; shared by the hands by :meth:`_hold_torque`.

        The acceleration is the object model's prediction for the horizontal output ``u`` (2 floats)
        on the estimate ``xf`` (§4.1, the printed Sigma) and a PD law on height and attitude; the
        wrench is ``-u`` horizontally, the weight plus the PD's force vertically, and the PD's
        torque plus the moment of the pendulum's pivot force.
        """
        cfg, geom = self.cfg, self.geom
        A0, A1, A2, A3 = self._A_row_f
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = xf
        u_x, u_y = u
        a_x = (A0 * x0 + A1 * x1 + A2 * x2 + A3 * x3) + self._B_r * u_x
        a_y = (A0 * y0 + A1 * y1 + A2 * y2 + A3 * y3) + self._B_r * u_y
        a_z = cfg.base_kp_lin * (p_ref_z - p_b[2]) - cfg.base_kd_lin * v_b[2]
        e0, e1, e2 = self._rotation_error(self._R_W_base_nominal, R_base)
        kp, kd = cfg.base_kp_rot, cfg.base_kd_rot
        al0, al1, al2 = kp * e0 - kd * w_b[0], kp * e1 - kd * w_b[1], kp * e2 - kd * w_b[2]
        F_base = [-u_x, -u_y, self._m_total * (paper.G_MPS2 + a_z)]
        Fp_x, Fp_y = (
            geom.base_mass_kg * a_x + u_x,
            geom.base_mass_kg * a_y + u_y,
        )  # force the pendulum exerts on the base
        h = geom.pivot_height_m
        (i00, i01, i02), (i10, i11, i12), (i20, i21, i22) = self._I_B_base
        T_base = [
            (i00 * al0 + i01 * al1 + i02 * al2) - h * Fp_y,
            (i10 * al0 + i11 * al1 + i12 * al2) + h * Fp_x,
            i20 * al0 + i21 * al1 + i22 * al2,
        ]
        return [a_x, a_y, a_z], [al0, al1, al2], F_base, T_base

    def _hold_torque(
        self, i: int, share: float, base: tuple, p_b: list, R_base: np.ndarray, v_b: list, w_b: list
    ) -> None:
        """Eq. 12 for hand ``i`` applying ``share`` of the base's wrench ``base`` (:meth:`_base_wrench`)
        at the base pose and twist ``p_b``, ``R_base``, ``v_b``, ``w_b``: fills ``tau[i]``,
        ``qdd_cmd[i]`` and ``f_W_hand[i]``."""
        cfg, arm = self.cfg, self.arms[i]
        (a0, a1, a2), alpha, (F0, F1, F2), (T0, T1, T2) = base
        # 3-vectors as Python floats, written out (see cross3): a list comprehension costs 3x more
        p_hand = arm.p_W_hand.tolist()
        r0, r1, r2 = p_hand[0] - p_b[0], p_hand[1] - p_b[1], p_hand[2] - p_b[2]
        f0, f1, f2 = share * F0, share * F1, share * F2
        T_i = [share * T0 - (r1 * f2 - r2 * f1), share * T1 - (r2 * f0 - r0 * f2), share * T2 - (r0 * f1 - r1 * f0)]
        (al0, al1, al2), (w0, w1, w2) = alpha, w_b
        c0, c1, c2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0  # w x r, then w x (w x r)
        a_lin = [
            a0 + (al1 * r2 - al2 * r1) + (w1 * c2 - w2 * c1),
            a1 + (al2 * r0 - al0 * r2) + (w2 * c0 - w0 * c2),
            a2 + (al0 * r1 - al1 * r0) + (w0 * c1 - w1 * c0),
        ]
        F_i = [f0, f1, f2]
        lock = self._closing_lock(i)
        if lock is not None:
            # While the fingers close, hold the hand still relative to the base at the pose the
            # weld locks: it damps the small hand-to-base velocity left from tracking, so the
            # stiffening weld has nothing to squeeze out. Fades out over the settling time.
            p_B_lock, fade = lock
            b0, b1, b2 = p_B_lock.tolist()
            r_lock = [R_k[0] * b0 + R_k[1] * b1 + R_k[2] * b2 for R_k in R_base.tolist()]
            w_x_r_lock = cross3(w_b, r_lock)
            v_hand = arm.V_W_hand[:3].tolist()
            for k in range(3):
                e_p = p_b[k] + r_lock[k] - p_hand[k]
                e_v = v_b[k] + w_x_r_lock[k] - v_hand[k]
                a_lin[k] += fade * (cfg.closing_kp * e_p + cfg.closing_kd * e_v)
        arm.torque(a_lin + alpha, F_i + T_i, qdd_out=self._qdd_rows[i], tau_out=self._tau_rows[i])
        self._f_rows[i][:] = F_i

    def _free_arm_torque(self, i: int, t: float) -> None:
        """Computed-torque motion control (eq. 12 without a wrench) of a hand that holds nothing:
        fills ``tau[i]`` and ``qdd_cmd[i]``."""
        if self._t0 is None:
            raise RuntimeError("a hand is moved only after the first tick set t0")
        target = self._free_target(i, t - (self._t_phase - self._t_origin))
        if target is None:
            self._park_torque(i)
        else:
            self._task_torque(i, *target)

    def _free_target(self, i: int, tp: float) -> tuple[list, np.ndarray, list] | None:
        """Hand ``i``'s task-space target ``(p (3 floats), R (3, 3), v (3 floats))`` ``tp`` s into the
        phase, None when it parks (:meth:`_park_torque`): arm 2's approach and tracking, arm 1's retreat."""
        if i == 1 and self.phase == APPROACH_2:
            return self._approach_target(1, tp)
        if i == 1 and self.phase in (TRACK_2, GRIP_2):
            return self._track_target(1, tp if self.phase == TRACK_2 else None)
        if i == 0 and self.phase in (RETREAT_1, STABILISE_2, DONE):
            return self._retreat_target(0, tp if self.phase == RETREAT_1 else None)
        return None

    def _approach_target(self, i: int, tp: float) -> tuple[list, np.ndarray, list]:
        """Hand ``i`` ``tp`` s into its approach: min-jerk from its start pose to the stand-off in front of
        its handle on the moving base."""
        cfg = self.cfg
        p_pre, R_t, v_pre = self._handle_target(i, cfg.standoff_m)
        s = min_jerk(tp / cfg.approach_duration_s)
        p0, p1, p2 = self._p_start[i].tolist()
        p_t = [(1.0 - s) * p0 + s * p_pre[0], (1.0 - s) * p1 + s * p_pre[1], (1.0 - s) * p2 + s * p_pre[2]]
        return p_t, R_t, [s * v_pre[0], s * v_pre[1], s * v_pre[2]]

    def _track_target(self, i: int, tp: float | None) -> tuple[list, np.ndarray, list]:
        """Hand ``i`` ``tp`` s into closing in on its handle (the stand-off shrinking, min-jerk); None: on it."""
        cfg = self.cfg
        s = min_jerk(tp / cfg.track_duration_s) if tp is not None else 1.0
        return self._handle_target(i, (1.0 - s) * cfg.standoff_m)

    def _retreat_target(self, i: int, tp: float | None) -> tuple[list, np.ndarray, list]:
        """Hand ``i`` ``tp`` s into its retreat, back along its approach axis from where it let go
        (min-jerk over ``retreat_m``); None: retreated."""
        cfg = self.cfg
        s = min_jerk(tp / cfg.retreat_duration_s) if tp is not None else 1.0
        R_t = self._R_start[i]
        p0, p1, p2 = self._p_start[i].tolist()
        (_, _, z0), (_, _, z1), (_, _, z2) = R_t.tolist()
        d = s * cfg.retreat_m
        return [p0 - d * z0, p1 - d * z1, p2 - d * z2], R_t, [0.0, 0.0, 0.0]

    def _park_torque(self, i: int) -> None:
        """Joint-space PD of hand ``i``'s arm to its home configuration (floats: 6 values)."""
        cfg, arm = self.cfg, self.arms[i]
        kp, kd = cfg.free_kp_lin * 0.25, cfg.free_kd_lin * 0.5
        qdd = [kp * (h - q) - kd * qd for h, q, qd in zip(self._home_q_f[i], arm._qpos.tolist(), arm._qvel.tolist())]
        self._qdd_rows[i][:] = qdd
        arm.joint_space_torque(qdd, out=self._tau_rows[i])

    def _task_torque(self, i: int, p_t: list, R_t: np.ndarray, v_t: list) -> None:
        """Computed-torque task-space PD of hand ``i`` to the pose ``p_t``, ``R_t`` moving at ``v_t``."""
        cfg, arm = self.cfg, self.arms[i]
        (h0, h1, h2), (V0, V1, V2, V3, V4, V5) = arm.p_W_hand.tolist(), arm.V_W_hand.tolist()
        e0, e1, e2 = self._rotation_error(R_t, arm.R_W_hand)
        kp, kd, kp_r, kd_r = cfg.free_kp_lin, cfg.free_kd_lin, cfg.free_kp_rot, cfg.free_kd_rot
        a_hand = [
            kp * (p_t[0] - h0) + kd * (v_t[0] - V0),
            kp * (p_t[1] - h1) + kd * (v_t[1] - V1),
            kp * (p_t[2] - h2) + kd * (v_t[2] - V2),
            kp_r * e0 - kd_r * V3,
            kp_r * e1 - kd_r * V4,
            kp_r * e2 - kd_r * V5,
        ]
        arm.torque(a_hand, qdd_out=self._qdd_rows[i], tau_out=self._tau_rows[i])
