"""Evaluation of a hand-over run from its per-tick record (ground truth + controller outputs).

Internal force (issue text, after §4.3 of the paper): per horizontal axis, the part
of the two hand forces on the base that deviates from the commanded sharing,
``f_int = f_1 - rho_1 (f_1 + f_2)`` (equal to ``-(f_2 - rho_2 (f_1 + f_2))``), with
``f_i`` the constraint force hand ``i`` exerts on the base, measured by the plant.
Its maximum norm over the two-hand phase is ``max_internal_force_N``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from operator import attrgetter
from typing import Any

import numpy as np

from shared.records import OUTPUT_NAMES, TICK_OUTPUTS

THETA_FALLEN_RAD = 0.5
"""A tilt beyond which the pendulum is counted as fallen and the run stops (in-process and ``handover up``)."""

_read_outputs = attrgetter(*OUTPUT_NAMES)


@dataclass
class RunRecord:
    """Per-tick arrays of one run, appended by the simulation loop (preallocated by capacity): the
    controller's outputs (the tick table, :data:`~shared.records.TICK_OUTPUTS`, under its names) and
    the ground truth beside them, for a rig of ``n_arms``."""

    capacity: int
    n_arms: int = 2
    t_s: np.ndarray = field(init=False)
    outputs: dict[str, np.ndarray] = field(init=False)
    """Every column of :data:`~shared.records.TICK_OUTPUTS` by its name, (capacity, *shape)."""
    f_meas_N: np.ndarray = field(init=False)
    theta_rad: np.ndarray = field(init=False)
    p_base_m: np.ndarray = field(init=False)
    qacc_meas: np.ndarray = field(init=False)
    holding: np.ndarray = field(init=False)
    phase: list = field(init=False)
    qpos: list = field(init=False)
    """The MuJoCo ``qpos`` (nq,) of each tick, when the loop gives it (the in-process run: the view and
    the recording's Foxglove scene pose the rig from it); empty otherwise."""
    n: int = 0

    def __post_init__(self) -> None:
        c = self.capacity
        self.t_s = np.zeros(c)
        a = self.n_arms
        self.outputs = {col.name: np.zeros((c, *col.shape_for(a))) for col in TICK_OUTPUTS}
        self.f_meas_N = np.zeros((c, a, 3))
        self.theta_rad = np.zeros((c, 2))
        self.p_base_m = np.zeros((c, 3))
        self.qacc_meas = np.zeros((c, a, 6))
        self.holding = np.zeros((c, a), dtype=bool)
        self.phase = []
        self.qpos = []

    @property
    def rho(self) -> np.ndarray:
        """The ``rho`` column (capacity, arms): the commanded sharing."""
        return self.outputs["rho"]

    def append(
        self,
        t_s: float,
        out: Any,
        theta_rad: np.ndarray,
        p_W_base: np.ndarray,
        f_W_hand_on_base_N: np.ndarray,
        holding: np.ndarray | tuple[bool, ...],
        qacc_meas: np.ndarray | None = None,
        qpos: np.ndarray | None = None,
    ) -> None:
        """Store one tick at sim time ``t_s`` (s).

        ``out``: the controller's outputs, every column of :data:`~shared.records.TICK_OUTPUTS` and
        ``phase`` as attributes (a :class:`~services.controller.controller.ControllerOutputs`, or
        :meth:`~shared.records.ControllerRecord.row` of a recorded tick). Ground truth, world frame: ``theta_rad`` (2,),
        ``p_W_base`` (3,) m, ``f_W_hand_on_base_N`` (2, 3) (the force each hand exerts on the base);
        plain arrays, so the in-process run (the plant's truth) and the harness (the wire message)
        fill it alike. ``holding`` (2,) grip status; ``qacc_meas`` (2, 6) the arms' true joint
        accelerations (evaluation only; zeros when None); ``qpos`` (nq,) the whole MuJoCo state (copied;
        give it every tick or never). Raises IndexError when full."""
        i = self.n
        if i >= self.capacity:
            raise IndexError("RunRecord is full")
        self.t_s[i] = t_s
        for name, value in zip(OUTPUT_NAMES, _read_outputs(out)):
            self.outputs[name][i] = value
        self.f_meas_N[i] = f_W_hand_on_base_N
        self.theta_rad[i] = theta_rad
        self.p_base_m[i] = p_W_base
        if qacc_meas is not None:
            self.qacc_meas[i] = qacc_meas
        self.holding[i] = holding
        self.phase.append(out.phase)
        if qpos is not None:
            self.qpos.append(np.array(qpos, dtype=np.float64))
        self.n = i + 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The filled part of every array, by name (the run's data file): ``t_s``, the outputs under
        their column names, the ground truth ``f_meas_N``, ``theta_rad``, ``p_base_m``, ``qacc_meas``,
        ``holding``, ``phase`` (and ``qpos``)."""
        n = self.n
        return {
            "t_s": self.t_s[:n],
            **{name: column[:n] for name, column in self.outputs.items()},
            "f_meas_N": self.f_meas_N[:n],
            "theta_rad": self.theta_rad[:n],
            "p_base_m": self.p_base_m[:n],
            "qacc_meas": self.qacc_meas[:n],
            "holding": self.holding[:n],
            "phase": np.array(self.phase),
        } | ({"qpos": np.array(self.qpos)} if self.qpos else {})


def internal_force(f_meas_N: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """``f_int = f_1 - rho_1 (f_1 + f_2)`` per horizontal axis, (n, 2), from (n, 2, 3) forces and (n, 2) rho."""
    f1 = f_meas_N[:, 0, :2]
    f2 = f_meas_N[:, 1, :2]
    return f1 - rho[:, :1] * (f1 + f2)


def two_hand_internal_force_N(f_meas_N: np.ndarray, rho: np.ndarray, holding: np.ndarray) -> np.ndarray:
    """``|f_int|`` (N) of the ticks where two hands hold, (m,): what ``max_internal_force_N`` and
    ``rms_internal_force_N`` are taken over. ``f_meas_N`` (n, arms, 3), ``rho`` (n, arms), ``holding``
    (n, arms) bool; with more than two arms (the relay) between the two that hold
    (:func:`held_pair_internal_force`), ticks of one or three holders left out."""
    if holding.shape[1] == 2:
        both = holding.all(axis=1)
        return np.linalg.norm(internal_force(f_meas_N[both], rho[both]), axis=1)
    two = holding.sum(axis=1) == 2
    return np.linalg.norm(held_pair_internal_force(f_meas_N[two], rho[two], holding[two]), axis=1)


def pair_internal_force(f_meas_N: np.ndarray, rho: np.ndarray, i: int, j: int) -> np.ndarray:
    """``f_int`` (m, 2) N per tick between hands ``i`` and ``j`` sharing the base: ``f_i - s_i (f_i + f_j)``
    horizontally with ``s_i = rho_i / (rho_i + rho_j)`` (:func:`internal_force` for the pair).
    ``f_meas_N`` (m, n, 3) the welds' forces on the base, ``rho`` (m, n)."""
    total = rho[:, i] + rho[:, j]
    s = np.divide(rho[:, i], total, out=np.ones_like(total), where=total > 0.0)
    return internal_force(f_meas_N[:, [i, j]], np.column_stack((s, 1.0 - s)))


def pair_internal_force_N(f_meas_N: np.ndarray, rho: np.ndarray, i: int, j: int) -> np.ndarray:
    """``|f_int|`` (N) per tick (m,) of :func:`pair_internal_force`."""
    return np.linalg.norm(pair_internal_force(f_meas_N, rho, i, j), axis=1)


def held_pair_internal_force(f_meas_N: np.ndarray, rho: np.ndarray, holding: np.ndarray) -> np.ndarray:
    """``f_int`` (m, 2) N per tick of a rig of n arms: :func:`internal_force` with two arms; with more, between
    the two hands that hold (:func:`pair_internal_force`), 0 at a tick where one or three hold."""
    if holding.shape[1] == 2:
        return internal_force(f_meas_N, rho)
    out = np.zeros((holding.shape[0], 2))
    two = np.flatnonzero(holding.sum(axis=1) == 2)
    pairs = [(int(i), int(j)) for i, j in (np.flatnonzero(holding[t]) for t in two)]
    for i, j in set(pairs):
        ticks = two[[p == (i, j) for p in pairs]]
        out[ticks] = pair_internal_force(f_meas_N[ticks], rho[ticks], i, j)
    return out


def summarise(a: dict[str, np.ndarray], phase_times: dict[str, float], completed: bool) -> dict:
    """The run's JSON summary (see the README for every field)."""
    t = a["t_s"]
    both = np.all(a["holding"], axis=1)
    f_int_both = two_hand_internal_force_N(a["f_meas_N"], a["rho"], a["holding"])
    switch_start = _switch_start(a["rho"], t)
    below = np.nonzero((a["rho"][:, 0] < 0.1) & (t >= (switch_start if switch_start is not None else np.inf)))[0]
    # jumps from one control tick to the next, over the two-hand phase and its edges
    df = np.linalg.norm(np.diff(a["f_W_hand"], axis=0), axis=2).max(axis=1)
    dtau = np.abs(np.diff(a["tau"], axis=0)).max(axis=(1, 2))
    dqacc = np.abs(np.diff(a["qacc_meas"], axis=0)).max(axis=(1, 2))
    window = both[1:] & both[:-1]  # tick pairs inside the two-hand phase
    # horizontal input the hands were told to apply beyond what the stabilising controller asks for
    excess = np.linalg.norm(a["f_W_hand"][:, :, :2].sum(axis=1) + a["u_N"], axis=1)
    # the sharing itself: from the flow's first moved share on, past the grasp's transient
    sharing = both[both] & (t[both] >= (switch_start if switch_start is not None else np.inf))
    return {
        "completed": bool(completed),
        "max_abs_theta_rad": float(np.abs(a["theta_rad"]).max()),
        "max_internal_force_N": float(f_int_both.max()) if both.any() else None,
        "rms_internal_force_N": float(np.sqrt(np.mean(f_int_both**2))) if both.any() else None,
        "max_internal_force_sharing_N": float(f_int_both[sharing].max()) if sharing.any() else None,
        "max_commanded_excess_N": float(excess[both].max()) if both.any() else None,
        "max_force_jump_N": float(df[window].max()) if window.any() else None,
        "max_torque_jump_Nm": float(dtau[window].max()) if window.any() else None,
        "max_joint_acc_jump_radps2": float(dqacc[window].max()) if window.any() else None,
        "two_hand_duration_s": float(both.sum() * (t[1] - t[0])) if both.any() and t.size > 1 else 0.0,
        "switch_start_s": switch_start,
        "t_rho1_below_0.1_s": float(t[below[0]] - switch_start) if below.size else None,
        "phase_times": {k: round(float(v), 4) for k, v in phase_times.items()},
        "duration_s": float(t[-1]) if t.size else 0.0,
        "ticks": int(t.size),
    }


def _switch_start(rho: np.ndarray, t: np.ndarray) -> float | None:
    """First time the sharing leaves arm 1 alone (rho_1 < 1)."""
    moved = np.nonzero(rho[:, 0] < 1.0 - 1e-9)[0]
    return float(t[moved[0]]) if moved.size else None
