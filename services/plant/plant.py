"""The simulated plant: the two-arm rig of :mod:`shared.rig` as a pure step function (no I/O).

Hardware-shaped: the plant takes joint torques and returns what the joint encoders
read (quantised angles, velocities from encoder differences by default). Ground truth
(base pose, pendulum angles, tip position, hand-on-base wrenches) is a separate,
evaluation-only call, :meth:`Plant.ground_truth`.

Grasping: a weld equality per arm (``grasp1``, ``grasp2``). Closing is refused
unless the hand site is within ``grip_tolerance_m`` and ``grip_tolerance_rad`` of its
handle site. On closing, the weld's relative pose is set to the CURRENT hand-to-base
pose, so closing creates no jump in force or position; the weld point (anchor) is the
handle's grasp point.

Watchdog (:class:`Watchdog`): the drive electronics' hold when torque commands stop
arriving, given the commands' ages by its caller; the plant service feeds it the ages on
its clock, the in-process loop ages of zero.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import mujoco
import numpy as np

from shared import model_error, rig
from shared.arms import ARMS, Arm, arms_of
from shared.config import DEFAULTS, RunConfig
from shared.errors import ConfigError, SimulationDiverged

_T = TypeVar("_T")

_DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)
"""MuJoCo's instability checks; each one resets the simulation data (auto-reset) when it fires."""
_W_QPOS, _W_QVEL, _W_QACC = (int(w) for w in _DIVERGENCE_WARNINGS)
"""Their indices in ``data.warning.number`` (the counters, read as three numbers per step)."""

VELOCITY_MODES = ("difference", "true_noisy")


@dataclass(frozen=True)
class PlantConfig:
    """Plant options.

    ``encoder_resolution_rad``: joint-side quantum (6,) of every arm's encoders; ``None``
    takes the Puma 560's (2 pi / (1000 counts x |gear ratio|), 0.6e-4 to 1.2e-4 rad).
    ``quantise_encoders``: round the reported angles to that quantum.
    ``velocity_mode``: ``"difference"`` (reported ``qd`` = difference of quantised
    readings over the drive's velocity window ``velocity_window_s``, as a real drive
    computes it) or
    ``"true_noisy"`` (simulator velocity plus white noise of ``velocity_noise_std_radps``).
    ``initial_grip``: which arms hold the base after :meth:`Plant.reset`.
    ``encoder_offset_rad``: each encoder's zero error (n, 6) rad (model error,
    :mod:`shared.model_error`): the reported angles are those of ``q_true + offset``; None: none.
    """

    rig_params: rig.RigParams = rig.DEFAULT_PARAMS
    encoder_resolution_rad: tuple[float, ...] | None = None
    quantise_encoders: bool = True
    velocity_mode: str = "difference"
    velocity_noise_std_radps: float = 0.0
    velocity_window_s: float = DEFAULTS.period_s
    """Difference velocity: ``qd = (q(t) - q(t - window)) / window`` over the readings returned so
    far (the oldest one until the window is filled). The default control period (3 ms): a plant stepped
    1 ms at a time (the service's 1 kHz readings) reports at each period start exactly what a
    plant stepped 3 ms at a time (the in-process loop) reports, and quantisation noise stays
    ``resolution / window`` instead of tripling at 1 ms."""
    grip_tolerance_m: float = 0.010
    grip_tolerance_rad: float = 0.10
    initial_grip: tuple[bool, bool] = (True, False)
    p_W_base_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Initial base position relative to its nominal one (m, world); the arms start on it."""
    initial_theta_rad: tuple[float, float] = (0.0, 0.0)
    """Initial pendulum tilt [theta_x, theta_y] (rad)."""
    grip_close_time_s: float = 0.15
    """A hand's fingers take time to close: over this time the weld stiffens from a soft
    spring (time constant ``grip_soft_timeconst_s``) to the rig's ``weld_solref``, so a
    small hand-to-handle velocity at closing is taken up smoothly, not as an impulse."""
    grip_soft_timeconst_s: float = 0.25
    seed: int = 0
    encoder_offset_rad: tuple[tuple[float, ...], ...] | None = None

    def __post_init__(self) -> None:
        n = self.rig_params.n_arms
        if self.encoder_offset_rad is not None and np.shape(self.encoder_offset_rad) != (n, rig.N_ARM_JOINTS):
            raise ConfigError(f"encoder_offset_rad must be ({n}, 6) angles, got {self.encoder_offset_rad!r}")
        if self.velocity_mode not in VELOCITY_MODES:
            raise ConfigError(f"velocity_mode must be one of {VELOCITY_MODES}, got {self.velocity_mode!r}")
        if self.encoder_resolution_rad is not None:
            res = np.asarray(self.encoder_resolution_rad, dtype=float)
            if res.shape != (rig.N_ARM_JOINTS,) or not np.all(np.isfinite(res)) or np.any(res <= 0):
                raise ConfigError(
                    f"encoder_resolution_rad must be 6 positive numbers, got {self.encoder_resolution_rad!r}"
                )
        if not (self.velocity_window_s > 0.0):
            raise ConfigError(f"velocity_window_s must be > 0, got {self.velocity_window_s!r}")
        if not (self.velocity_noise_std_radps >= 0.0):
            raise ConfigError(f"velocity_noise_std_radps must be >= 0, got {self.velocity_noise_std_radps!r}")
        if not (self.grip_close_time_s >= 0.0 and self.grip_soft_timeconst_s > 0.0):
            raise ConfigError("grip_close_time_s must be >= 0 and grip_soft_timeconst_s > 0")
        if not (self.grip_tolerance_m > 0.0 and self.grip_tolerance_rad > 0.0):
            raise ConfigError("grip tolerances must be positive")
        if not 1 <= len(self.initial_grip) <= n:
            raise ConfigError(f"initial_grip must be 1 to {n} booleans (the rest open), got {self.initial_grip!r}")

    def resolution_rad(self) -> np.ndarray:
        """The encoder quantum in use (6,), rad."""
        if self.encoder_resolution_rad is None:
            return np.array(self.rig_params.arm.drive.encoder_resolution_rad, dtype=float)
        return np.asarray(self.encoder_resolution_rad, dtype=float)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class EncoderReading:
    """One arm's encoder reading: sim time ``t_s`` (s), ``q`` (6,) rad, ``qd`` (6,) rad/s."""

    t_s: float
    q: np.ndarray
    qd: np.ndarray


@dataclass(frozen=True)
class GripResult:
    """Outcome of :meth:`Plant.grip`: ``accepted`` and a human-readable ``reason``."""

    accepted: bool
    reason: str


@dataclass(frozen=True)
class PlantTruth:
    """Evaluation-only truth, world frame ``W``.

    ``p_W_base`` (3,) m and ``quat_W_base`` (4,) (w, x, y, z); ``theta_rad`` (2,)
    ``[theta_x, theta_y]`` (hinges ``pend_x``, ``pend_y``) and ``theta_dot_radps`` (2,);
    ``p_W_tip`` (3,) m; ``f_W_hand_on_base_N`` (n, 3) and ``tau_W_hand_on_base_Nm`` (n, 3):
    the force and the torque (about the base origin = its centre of mass) that hand 1
    (row 0), hand 2 (row 1), ... exert on the base through their welds (zero when open).
    """

    t_s: float
    p_W_base: np.ndarray
    quat_W_base: np.ndarray
    theta_rad: np.ndarray
    theta_dot_radps: np.ndarray
    p_W_tip: np.ndarray
    f_W_hand_on_base_N: np.ndarray
    tau_W_hand_on_base_Nm: np.ndarray


def _frozen(cls: type[_T], fields: dict[str, Any]) -> _T:
    """An instance of the frozen dataclass ``cls`` with ``fields`` (every field, by name), made
    without its generated ``__init__`` (whose ``object.__setattr__`` per field costs more than the
    rest of building a reading); for the plant's per-step results, which need no checks."""
    obj: _T = object.__new__(cls)
    obj.__dict__.update(fields)
    return obj


def _model_arms(model: mujoco.MjModel) -> tuple[Arm, ...]:
    """The arms of rig model ``model`` (six motors each)."""
    return arms_of(model.nu // rig.N_ARM_JOINTS)


def weld_wrench_on_base(model: mujoco.MjModel, data: mujoco.MjData, arm: Arm) -> tuple[np.ndarray, np.ndarray]:
    """Force (3,) N and torque (3,) N m, world frame, that weld ``graspK`` exerts on the base.

    From the weld's constraint rows: ``qfrc = J_eq^T f_eq`` (``efc_J``, ``efc_force``),
    projected on the base's free joint (translational dofs: world force; rotational dofs:
    torque about the body origin in the body frame, rotated here to world). Requires a
    forward pass at the current state (``mj_forward``); zero if the weld is inactive.
    One-off form of :class:`WeldWrenches` (which looks the names up once).
    """
    f, tau = WeldWrenches(model).compute(data)
    return f[arm], tau[arm]


class WeldWrenches:
    """Every weld's wrench on the base, :func:`weld_wrench_on_base` with the lookups done once.

    ``compute(data)`` -> (``f`` (n, 3) N, ``tau`` (n, 3) N m), world frame, row ``k`` = arm
    ``k + 1``, new arrays. MuJoCo puts the equality rows first (``efc[:ne]``); all welds' wrenches
    come from one product over them, ``(w * f_eq) @ J_eq[:, base]`` with ``w`` the 0/1 row weights of
    each weld (a row of another weld adds an exact zero), reading only the base's six columns of
    ``efc_J``. Requires a forward pass at the current state and a dense constraint Jacobian (the
    rig's: ``nv`` < 60, ``mjJAC_AUTO``).
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        if mujoco.mj_isSparse(model):
            raise ConfigError("WeldWrenches reads a dense efc_J; the model uses a sparse constraint Jacobian")
        self._nv = model.nv
        arms = _model_arms(model)
        self._n = len(arms)
        self._eq = np.array([[model.equality(rig.grasp_name(arm)).id] for arm in arms])  # (n, 1)
        b = int(model.jnt_dofadr[model.joint("base").id])
        self._cols = slice(b, b + 6)
        self._base = model.body("base").id
        self._masks: dict[tuple[int, int], np.ndarray] | None = {} if model.neq == 2 else None
        """The row weights (2, ne) by ``(ne, efc_id[0])``, which fixes them when the two welds are the
        model's only equalities (the two-arm rig's); None: computed from ``efc_id`` every call."""
        self._data: mujoco.MjData | None = None
        self._R_T = np.eye(3)
        """The base's rotation matrix, transposed, as a view of ``self._data.xmat`` (the last data computed on)."""

    def compute(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        ne = data.ne
        if ne == 0:
            return np.zeros((self._n, 3)), np.zeros((self._n, 3))
        ids = data.efc_id
        masks = self._masks
        if masks is None:
            mask = (ids[:ne] == self._eq).astype(float)
        else:
            key = (ne, int(ids[0]))
            mask = masks.get(key)
            if mask is None:
                mask = masks[key] = (ids[:ne] == self._eq).astype(float)
        weights = mask * data.efc_force[:ne]  # (n, ne)
        qfrc = weights @ data.efc_J[: ne * self._nv].reshape(ne, self._nv)[:, self._cols]  # (n, 6)
        if data is not self._data:
            self._data, self._R_T = data, data.xmat[self._base].reshape(3, 3).T  # a view: xmat is updated in place
        return qfrc[:, :3], qfrc[:, 3:] @ self._R_T


def static_torques(model: mujoco.MjModel, data: mujoco.MjData, arms: Sequence[Arm] = ARMS) -> tuple[np.ndarray, ...]:
    """Torques (6,) N m of each of ``arms`` (the model's, in row order) that hold the rig static in its
    current pose (the watchdog's hold, an evaluation and test aid).

    Statics with MuJoCo's own constraint Jacobian: the active welds' forces ``f`` must
    carry the base and pendulum, ``J_eq[:, u]^T f = c[u]`` over the unactuated dofs ``u``
    (minimum-norm solution, i.e. no internal force, when both hands hold), and the arms
    supply ``tau = c[arm] - J_eq[:, arm]^T f`` with ``c = qfrc_bias`` (gravity at rest).
    Exact when the velocities are zero and the pendulum is upright. Calls ``mj_forward``.
    """
    mujoco.mj_forward(model, data)
    rows = np.flatnonzero(data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
    arm_dofs = [rig.arm_dof_adr(model, arm) for arm in arms]
    actuated = np.concatenate(arm_dofs)
    unactuated = np.setdiff1d(np.arange(model.nv), actuated)
    c = data.qfrc_bias.copy()
    if rows.size == 0:
        return tuple(c[dofs] for dofs in arm_dofs)
    J = data.efc_J.reshape(data.nefc, model.nv)[rows]
    f, *_ = np.linalg.lstsq(J[:, unactuated].T, c[unactuated], rcond=None)
    tau = c - J.T @ f
    return tuple(tau[dofs] for dofs in arm_dofs)


class Plant:
    """The rig's physics behind an encoder/torque interface (pure: no I/O, no wall clock).

    ``reset`` -> initial readings; ``step(tau_arm1, tau_arm2, duration_s)`` -> readings
    after ``duration_s`` of zero-order-hold torques; ``grip``/``grip_status`` for the
    welds; ``ground_truth`` for evaluation. ``model``/``data`` are exposed for rendering
    and evaluation and must be treated as read-only (a step after ``ground_truth`` reuses its
    forward pass's position and velocity stages: a state written in between would be stepped wrong).
    """

    def __init__(self, config: PlantConfig = PlantConfig()) -> None:
        self._config = config
        self._spec, self._model = rig.build_rig(config.rig_params)
        self._data = mujoco.MjData(self._model)
        self._qpos0 = rig.initial_state(
            config.rig_params, self._model, config.p_W_base_offset_m, config.initial_theta_rad
        )
        self.arms = config.rig_params.arms
        """The rig's arms, in row order (the paper's two, or the relay's)."""
        arms = self.arms
        self._qadr = [rig.arm_qpos_adr(self._model, arm) for arm in arms]
        self._dadr = [rig.arm_dof_adr(self._model, arm) for arm in arms]
        self._act = [np.array([self._model.actuator(n).id for n in rig.actuator_names(arm)]) for arm in arms]
        self._tau_max = [self._model.actuator_ctrlrange[ids, 1].copy() for ids in self._act]
        self._eq = [self._model.equality(rig.grasp_name(arm)).id for arm in arms]
        self._solref_tc = float(self._model.eq_solref[self._eq[0], 0])
        self._closing_left_s = np.zeros(len(arms))  # remaining closing time of each hand
        self._closing = False  # whether any hand is closing (a flag, not a reduction, on the step's path)
        self._res = config.resolution_rad()
        offset = config.encoder_offset_rad
        self._encoder_offset = None if offset is None else np.array(offset, dtype=float)
        self._rng = np.random.default_rng(config.seed)
        self._history: deque = deque()  # (t_s, (q_arm1, q_arm2)) of the readings within the velocity window
        self._fast = _StepIndex(self._model, self._data, self._qadr, self._dadr, self._act, self._tau_max, self._res)
        self._welds = WeldWrenches(self._model)
        self._warn = self._data.warning.number  # a view: MuJoCo's warning counters
        self._integrate = _single_step_integrator(self._model)
        self._forward_done = False
        """Whether ``data``'s position and velocity stages are those of the current state (a
        :meth:`ground_truth` since the last step, grip or reset): the next step's first physics step
        then skips them (:meth:`_step_after_forward`)."""
        self.reset(config.seed)

    @property
    def config(self) -> PlantConfig:
        return self._config

    @property
    def model(self) -> mujoco.MjModel:
        """The rig model (read-only by convention; the plant writes weld poses into ``eq_data``)."""
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The simulation state (read-only by convention)."""
        return self._data

    @property
    def tau_applied(self) -> np.ndarray:
        """Torques (n, 6) N m applied during the last step, after clamping (a new array)."""
        return np.clip(self._fast.ctrl, self._fast.tau_min, self._fast.tau_max)

    def reset(self, seed: int | None = None) -> tuple[EncoderReading, ...]:
        """Back to :func:`shared.rig.initial_state`, welds per ``initial_grip``; returns the readings."""
        m, d = self._model, self._data
        mujoco.mj_resetData(m, d)
        self._forward_done = False
        d.qpos[:] = self._qpos0
        d.eq_active[:] = 0
        self._closing_left_s[:] = 0.0
        self._closing = False
        m.eq_solref[self._eq, 0] = self._solref_tc
        mujoco.mj_forward(m, d)
        self._rng = np.random.default_rng(self._config.seed if seed is None else seed)
        for arm, close in zip(self.arms, self._config.initial_grip):
            if close:
                result = self.grip(arm, True)
                if not result.accepted:
                    raise ConfigError(f"initial grip of arm {arm.number} refused: {result.reason}")
        mujoco.mj_forward(m, d)
        q0 = self._quantise_both(self._fast.qpos)
        q0.setflags(write=False)
        self._warnings_seen = self._divergence_warnings()
        self._history.clear()
        self._history.append((float(d.time), q0))
        self.last_q = q0
        """Every arm's newest reading (n, 6), read-only, rad (rows: arm 1, arm 2, ...; the readings' ``q``
        are its rows)."""
        self.last_qd = np.zeros((len(self.arms), rig.N_ARM_JOINTS))
        """Their velocities (n, 6), rad/s."""
        self.last_qd.setflags(write=False)
        return tuple(
            EncoderReading(float(d.time), _readonly(q0[k]), _readonly(np.zeros(rig.N_ARM_JOINTS)))
            for k in range(len(self.arms))
        )

    def step(self, tau_arm1: np.ndarray, tau_arm2: np.ndarray, duration_s: float) -> tuple[EncoderReading, ...]:
        """:meth:`step_arms` of the two-arm rig: ``tau_arm1``, ``tau_arm2`` (6,) N m each."""
        return self.step_arms((tau_arm1, tau_arm2), duration_s)

    def step_arms(self, taus: Sequence[np.ndarray] | np.ndarray, duration_s: float) -> tuple[EncoderReading, ...]:
        """Apply each arm's joint torques (6,) N m (``taus``, one per arm in row order) for ``duration_s``
        s (a whole number of physics steps).

        Torques are clamped to the motors' ``ctrlrange`` (Puma 560 peak torques) and held
        constant (zero-order hold). Returns each arm's encoder reading at the end.
        Raises :class:`ConfigError` for wrong shapes, non-finite torques or a duration
        that is not a positive multiple of the physics timestep, and
        :class:`~shared.errors.SimulationDiverged` when MuJoCo found the step unstable
        (it resets the data then: the readings would belong to another world).
        """
        m, d, ix = self._model, self._data, self._fast
        tau = ix.tau_in
        if len(taus) != len(tau):
            raise ConfigError(f"the rig has {len(tau)} arms, got torques for {len(taus)}")
        for k, t in enumerate(taus):
            if type(t) is not np.ndarray or t.shape != (rig.N_ARM_JOINTS,):
                t = np.asarray(t, dtype=float)
                if t.shape != (rig.N_ARM_JOINTS,):
                    self._refuse_torques(k, t)
            tau[k] = t
        flat = ix.tau_flat  # a nan or inf makes the sum of squares non-finite (one C call); an overflow of
        if not math.isfinite(flat.dot(flat)) and not np.isfinite(tau).all():  # finite torques goes on to the exact test
            k = next(k for k in range(len(tau)) if not np.isfinite(tau[k]).all())
            self._refuse_torques(k, tau[k].copy())
        ix.ctrl[:] = tau  # unclamped: MuJoCo clamps to ctrlrange (every actuator ctrllimited), tau_applied says so
        n_sub = ix.n_sub.get(duration_s) or ix.steps_of(duration_s)
        t_before = d.time
        if self._closing:
            for _ in range(n_sub):
                self._advance_closing(m.opt.timestep)
                mujoco.mj_step(m, d)
        else:
            integrate = self._integrate
            if self._forward_done and integrate is not None:
                self._step_after_forward(integrate)
                n_sub -= 1
            if n_sub:
                mujoco.mj_step(m, d, nstep=n_sub)
        self._forward_done = False
        w = self._warn
        if w[_W_QPOS] + w[_W_QVEL] + w[_W_QACC] != self._warnings_seen:  # in this step, or in an mj_forward since
            self._raise_diverged(t_before)
        t = d.time
        q_meas = self._quantise_both(ix.qpos)
        hist = self._history
        window = self._config.velocity_window_s
        while len(hist) > 1 and hist[1][0] <= t - window + 1e-9:
            hist.popleft()  # keep the newest reading at least one window old (or the oldest one)
        t_then, q_then = hist[0]
        if self._config.velocity_mode == "difference":
            qd_meas = np.subtract(q_meas, q_then)
            np.divide(qd_meas, t - t_then, out=qd_meas)
        else:
            qd_meas = ix.qvel.copy()
            for k in range(len(qd_meas)):
                qd_meas[k] += self._config.velocity_noise_std_radps * self._rng.standard_normal(rig.N_ARM_JOINTS)
        q_meas.setflags(write=False)
        qd_meas.setflags(write=False)
        hist.append((t, q_meas))
        self.last_q, self.last_qd = q_meas, qd_meas
        return tuple(_frozen(EncoderReading, {"t_s": t, "q": q_meas[k], "qd": qd_meas[k]}) for k in range(len(tau)))

    def _step_after_forward(self, integrate: Callable[[mujoco.MjModel, mujoco.MjData], None]) -> None:
        """One ``mj_step`` whose forward pass starts at the actuation stage: MuJoCo's own sequence
        (check position and velocity, forward, check acceleration, integrate) with the position and
        velocity stages, computed by :meth:`ground_truth`'s ``mj_forward`` at this very state, not
        recomputed (same inputs, so the same numbers, bit for bit). The new torques enter there;
        ``integrate`` is the model's single-step integrator (:func:`_single_step_integrator`)."""
        m, d = self._model, self._data
        mujoco.mj_checkPos(m, d)
        mujoco.mj_checkVel(m, d)
        mujoco.mj_forwardSkip(m, d, mujoco.mjtStage.mjSTAGE_VEL, 0)
        mujoco.mj_checkAcc(m, d)
        integrate(m, d)

    @staticmethod
    def _refuse_torques(k: int, t: np.ndarray) -> None:
        raise ConfigError(f"tau_arm{k + 1} must be 6 finite torques (N m), got {t!r}")

    def _quantise_both(self, q: np.ndarray) -> np.ndarray:
        """Every arm's quantised angles (n, 6), a new array, from ``q`` (n, 6) (plus the encoders' zero
        errors, if any)."""
        if self._encoder_offset is not None:
            q = q + self._encoder_offset
        if not self._config.quantise_encoders:
            return q.copy()
        r = self._fast.res2
        out = np.divide(q, r)
        np.rint(out, out=out)  # what np.round(x) does at 0 decimals
        np.multiply(out, r, out=out)
        return out

    def _raise_diverged(self, t_before: float) -> None:
        m, d = self._model, self._data
        fired = [w.name for w in _DIVERGENCE_WARNINGS if d.warning[int(w)].number]
        dof = max(int(d.warning[int(w)].lastinfo) for w in _DIVERGENCE_WARNINGS)
        raise SimulationDiverged(
            f"the physics diverged by the step from t={t_before:.4f} s ({', '.join(fired)} at DOF {dof}, "
            f"joint {m.joint(int(m.dof_jntid[dof])).name if 0 <= dof < m.nv else '?'}); MuJoCo reset the "
            f"simulation, so this run cannot go on"
        )

    def _divergence_warnings(self) -> int:
        w = self._warn
        return int(w[_W_QPOS] + w[_W_QVEL] + w[_W_QACC])

    def _advance_closing(self, dt: float) -> None:
        """Stiffen the welds of closing hands: time constant geometric from soft to nominal."""
        cfg = self._config
        for k in range(len(self._closing_left_s)):
            if self._closing_left_s[k] <= 0.0:
                continue
            self._closing_left_s[k] = max(0.0, self._closing_left_s[k] - dt)
            s = 1.0 - self._closing_left_s[k] / cfg.grip_close_time_s
            tc = cfg.grip_soft_timeconst_s * (self._solref_tc / cfg.grip_soft_timeconst_s) ** s
            self._model.eq_solref[self._eq[k], 0] = tc
        self._closing = bool(self._closing_left_s.max() > 0.0)

    def grasp_pose_error(self, arm: Arm) -> tuple[float, float]:
        """Distance (m) and angle (rad) between hand site ``armK/hand`` and site ``handleK``."""
        m, d = self._model, self._data
        mujoco.mj_kinematics(m, d)
        h = d.site(rig.handle_name(arm))
        return rig.site_pose_error(d, rig.hand_name(arm), h.xpos, h.xmat.reshape(3, 3))

    def grip(self, arm: Arm, close: bool) -> GripResult:
        """Close or open arm ``arm``'s grasp weld.

        Opening always succeeds. Closing is refused (no change) unless the hand site is
        within ``grip_tolerance_m`` and ``grip_tolerance_rad`` of its handle site; when
        accepted, the weld holds the current hand-to-base relative pose.
        """
        rig.arm_prefix(arm)
        m, d = self._model, self._data
        self._forward_done = False  # the welds' rows may change
        k = int(arm)
        if not close:
            was = bool(d.eq_active[self._eq[k]])
            d.eq_active[self._eq[k]] = 0
            return GripResult(True, "opened" if was else "already open")
        if d.eq_active[self._eq[k]]:
            return GripResult(True, "already closed")
        dp, dr = self.grasp_pose_error(arm)
        if dp > self._config.grip_tolerance_m or dr > self._config.grip_tolerance_rad:
            return GripResult(
                False,
                f"hand {arm.number} is {dp * 1e3:.1f} mm / {dr:.3f} rad from handle {arm.number} "
                f"(tolerance {self._config.grip_tolerance_m * 1e3:.1f} mm / {self._config.grip_tolerance_rad:.3f} rad)",
            )
        hand = d.body(rig.hand_name(arm))
        base = d.body("base")
        p_B_anchor = m.site(rig.handle_name(arm)).pos.copy()  # handle site's grasp point, base frame
        R_W_H = hand.xmat.reshape(3, 3)
        p_W_anchor = base.xpos + base.xmat.reshape(3, 3) @ p_B_anchor
        p_H_anchor = R_W_H.T @ (p_W_anchor - hand.xpos)
        quat_H_inv = np.zeros(4)
        mujoco.mju_negQuat(quat_H_inv, hand.xquat)
        quat_H_B = np.zeros(4)
        mujoco.mju_mulQuat(quat_H_B, quat_H_inv, base.xquat)
        rig.set_weld_relpose(m, rig.grasp_name(arm), p_B_anchor, p_H_anchor, quat_H_B)
        d.eq_active[self._eq[k]] = 1
        if self._config.grip_close_time_s > 0.0 and d.time > 0.0:
            self._closing_left_s[k] = self._config.grip_close_time_s
            self._closing = True
            m.eq_solref[self._eq[k], 0] = self._config.grip_soft_timeconst_s
        return GripResult(True, f"closed at {dp * 1e3:.2f} mm / {dr:.4f} rad")

    def grip_status(self) -> tuple[bool, ...]:
        """Whether each arm's weld (``grasp1``, ``grasp2``, ...) is closed, in row order."""
        active, eq = self._data.eq_active, self._eq
        if len(eq) == 2:
            return bool(active[eq[0]]), bool(active[eq[1]])
        return tuple(bool(active[e]) for e in eq)

    def ground_truth(self) -> PlantTruth:
        """Evaluation-only truth at the current state (runs ``mj_forward``; state unchanged)."""
        m, d, ix = self._model, self._data, self._fast
        mujoco.mj_forward(m, d)
        self._forward_done = True
        f, tau = self._welds.compute(d)
        buf = np.concatenate((*ix.truth, f, tau), axis=None)  # one copy; the fields are read-only views of it
        buf.setflags(write=False)
        n = len(self._eq)
        return _frozen(
            PlantTruth,
            {
                "t_s": float(d.time),
                "p_W_base": buf[0:3],
                "quat_W_base": buf[3:7],
                "theta_rad": buf[7:9],
                "theta_dot_radps": buf[9:11],
                "p_W_tip": buf[11:14],
                "f_W_hand_on_base_N": buf[14 : 14 + 3 * n].reshape(n, 3),
                "tau_W_hand_on_base_Nm": buf[14 + 3 * n : 14 + 6 * n].reshape(n, 3),
            },
        )


def plant_from_run(run: RunConfig) -> tuple[Plant, tuple[EncoderReading, ...]]:
    """The plant of run ``run`` and its first readings (at ``t = 0``), as every runner builds it.

    The run's TRUE rig (:func:`shared.model_error.true_rig_params`: the default parameters
    :data:`shared.rig.DEFAULT_PARAMS` with the run's drawn model error, and its encoders' zero errors;
    physics step :data:`shared.config.PHYSICS_STEP_S`), the scenario's base start offset, the run's initial
    tilt and seed, and the run's period as the encoders' velocity window: then a plant stepped one
    physics step at a time (the service) reports at each period start what a plant stepped a period
    at a time (the in-process loop) reports, at any period. Reset once more after construction, so
    the readings are :meth:`Plant.reset`'s. Used by :func:`handover.sim.run` and the plant service,
    so a lockstep run starts, and steps, as ``handover simulate`` does.
    """
    plant = Plant(
        PlantConfig(
            rig_params=model_error.true_rig_params(run),
            encoder_offset_rad=model_error.encoder_offsets(run),
            seed=run.seed,
            p_W_base_offset_m=run.scenario_spec.p_W_offset_start_m,
            initial_theta_rad=run.initial_theta_rad,
            velocity_window_s=run.period_s,
        )
    )
    return plant, plant.reset(run.seed)


def _single_step_integrator(model: mujoco.MjModel) -> Callable[[mujoco.MjModel, mujoco.MjData], None] | None:
    """The function ``mj_step`` integrates with after its forward pass and ``mj_checkAcc``
    (``mj_Euler``; ``mj_implicit`` for implicit and implicitfast); None for the other integrators or
    with ``mjENBL_FWDINV`` (``mj_step`` does more there), when :meth:`Plant.step` always calls ``mj_step``."""
    if model.opt.enableflags & mujoco.mjtEnableBit.mjENBL_FWDINV:
        return None
    integrator = model.opt.integrator
    if integrator == mujoco.mjtIntegrator.mjINT_EULER:
        return mujoco.mj_Euler
    if integrator in (mujoco.mjtIntegrator.mjINT_IMPLICIT, mujoco.mjtIntegrator.mjINT_IMPLICITFAST):
        return mujoco.mj_implicit
    return None


def _as_slice(idx: np.ndarray) -> slice:
    """The slice of consecutive indices ``idx``; ConfigError if they are not (the rig numbers each
    arm's joints, dofs and actuators consecutively, arm 1 first)."""
    lo = int(idx[0])
    if not np.array_equal(idx, np.arange(lo, lo + len(idx))):
        raise ConfigError(f"the plant expects the arms' indices consecutive, got {idx.tolist()}")
    return slice(lo, lo + len(idx))


class _StepIndex:
    """What :meth:`Plant.step` and :meth:`Plant.ground_truth` look up once: the arms' qpos, dof and
    actuator indices (6 n,), the torque limits and encoder quanta (n, 6), the physics steps of each
    duration asked so far, and views of the ground truth's state fields (base, pendulum, tip)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        qadr: list,
        dadr: list,
        act: list,
        tau_max: list,
        res: np.ndarray,
    ) -> None:
        if (
            not model.actuator_ctrllimited[np.concatenate(act)].all()
            or model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL
        ):
            raise ConfigError("the plant relies on MuJoCo clamping every arm actuator to its ctrlrange")
        shape = (len(qadr), rig.N_ARM_JOINTS)
        self.qpos = data.qpos[_as_slice(np.concatenate(qadr))].reshape(shape)
        """Views of ``data`` (n, 6): the arms' joint angles, velocities and controls."""
        self.qvel = data.qvel[_as_slice(np.concatenate(dadr))].reshape(shape)
        self.ctrl = data.ctrl[_as_slice(np.concatenate(act))].reshape(shape)
        self.tau_max = np.array(tau_max, dtype=float)
        self.tau_min = -self.tau_max
        self.tau_in = np.zeros(shape)
        self.tau_flat = self.tau_in.reshape(-1)  # a view (6 n,)
        self.res2 = np.broadcast_to(np.asarray(res, dtype=float), shape).copy()
        self.timestep = float(model.opt.timestep)
        self.n_sub: dict[float, int] = {}
        jx, jy = model.joint("pend_x").id, model.joint("pend_y").id
        base, tip = model.body("base").id, model.site("tip").id
        self.truth = (
            data.xpos[base],
            data.xquat[base],
            data.qpos[_as_slice(np.array([model.jnt_qposadr[jx], model.jnt_qposadr[jy]]))],
            data.qvel[_as_slice(np.array([model.jnt_dofadr[jx], model.jnt_dofadr[jy]]))],
            data.site_xpos[tip],
        )
        """Views of ``data``: the base's position (3,) and quaternion (4,), [theta_x, theta_y] (2,), their
        rates (2,) and the tip site's position (3,): :class:`PlantTruth`'s fields in its order."""

    def steps_of(self, duration_s: float) -> int:
        """Physics steps in ``duration_s`` (remembered); ConfigError unless a positive whole number."""
        n_sub = round(duration_s / self.timestep)
        if n_sub < 1 or abs(n_sub * self.timestep - duration_s) > 1e-9:
            raise ConfigError(f"duration_s={duration_s!r} is not a positive multiple of the timestep {self.timestep} s")
        self.n_sub[duration_s] = n_sub
        return n_sub


HOLD_KP_PER_S2 = 400.0
"""Watchdog hold: joint-space stiffness per unit of the joint's own inertia (1/s^2), ~3 Hz."""
HOLD_KD_PER_S = 40.0
"""Watchdog hold: damping per unit inertia (1/s), damping ratio 1."""


@dataclass(frozen=True)
class WatchdogEvent:
    """A watchdog transition: ``engaged`` (True: the hold began, False: it ended) at sim time
    ``t_s`` (s) and period ``k``; ``reason`` says which arms' commands were stale (on release:
    the reason of the hold that ended)."""

    engaged: bool
    t_s: float
    k: int
    reason: str


class Watchdog:
    """The plant's drive-electronics watchdog: hold every arm where it is when commands stop.

    The rule, per call of :meth:`update` with each arm's newest torque command's age (s, on
    the receiver's clock): it engages when any arm's age exceeds ``limit_s``
    (:attr:`shared.config.RunConfig.watchdog_s`) and releases when all are within it. At
    engagement it remembers the arms' joint positions ``q_hold`` (true positions, rad);
    while engaged, :meth:`torques` holds them with the static torques of the
    plant's own model (:func:`static_torques`) plus a joint-space PD scaled by
    each joint's own inertia ``M_jj`` (diagonal of the joint-space inertia matrix):

    .. math:: \\tau_j = \\tau_{static,j} + M_{jj} (K_p (q_{hold,j} - q_j) - K_d \\dot q_j)

    with ``K_p`` = :data:`HOLD_KP_PER_S2`, ``K_d`` = :data:`HOLD_KD_PER_S` (critically damped,
    ~3 Hz). Pure: no I/O, no clock; the caller supplies the ages and applies the torques.
    """

    def __init__(self, plant: Plant, limit_s: float) -> None:
        if not limit_s > 0.0:
            raise ConfigError(f"watchdog limit_s must be > 0, got {limit_s!r}")
        self._plant = plant
        self.limit_s = limit_s
        self.engaged = False
        self.reason = ""
        """Why the hold is engaged ("" when not)."""
        self.events = 0
        """Engagements so far."""
        self.k_engaged = -1
        """Period of the latest engagement (-1: never engaged)."""
        self.arms = plant.arms
        n = len(self.arms)
        self.hold_drift_rad = np.zeros(n)
        """Largest |q - q_hold| per arm (rad) since the watchdog last engaged (updated by :meth:`torques`)."""
        m = plant.model
        self.q_hold = np.zeros((n, rig.N_ARM_JOINTS))
        self._M = np.zeros((m.nv, m.nv))
        self._qadr = [rig.arm_qpos_adr(m, arm) for arm in self.arms]
        self._dadr = [rig.arm_dof_adr(m, arm) for arm in self.arms]

    def update(self, ages_s: Sequence[float], k: int) -> WatchdogEvent | None:
        """Apply the rule to the newest commands' ages (s), one per arm in row order, at period ``k``;
        the transition, if any."""
        limit = self.limit_s
        stale = [age > limit for age in ages_s]
        if any(stale):
            if self.engaged:
                return None
            arms = [arm.key for arm, s in zip(self.arms, stale) if s]
            return self._engage(f"no torque command from {', '.join(arms)} for more than {limit * 1e3:.0f} ms", k)
        if self.engaged:
            return self._release(k)
        return None

    def _engage(self, reason: str, k: int) -> WatchdogEvent:
        d = self._plant.data
        for i, adr in enumerate(self._qadr):
            self.q_hold[i] = d.qpos[adr]
        self.engaged = True
        self.reason = reason
        self.k_engaged = k
        self.hold_drift_rad[:] = 0.0
        self.events += 1
        return WatchdogEvent(True, float(d.time), k, reason)

    def _release(self, k: int) -> WatchdogEvent:
        event = WatchdogEvent(False, float(self._plant.data.time), k, self.reason)
        self.engaged = False
        self.reason = ""
        return event

    def torques(self) -> tuple[np.ndarray, ...]:
        """The hold torques (6,) N m of each arm at the current state; also updates :attr:`hold_drift_rad`.

        Runs ``mj_forward`` (through :func:`static_torques`). Meaningful once engaged
        (before, ``q_hold`` is zero).
        """
        m, d = self._plant.model, self._plant.data
        tau_static = static_torques(m, d, self.arms)  # runs mj_forward: qM is current
        mujoco.mj_fullM(m, d, self._M)
        out = []
        for i in range(len(self.arms)):
            dofs = self._dadr[i]
            m_diag = self._M[dofs, dofs]
            q = d.qpos[self._qadr[i]]
            qd = d.qvel[dofs]
            out.append(tau_static[i] + m_diag * (HOLD_KP_PER_S2 * (self.q_hold[i] - q) - HOLD_KD_PER_S * qd))
            self.hold_drift_rad[i] = max(self.hold_drift_rad[i], float(np.abs(self.q_hold[i] - q).max()))
        return tuple(out)
