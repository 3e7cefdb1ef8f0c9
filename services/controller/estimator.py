"""Pendulum state estimation with delay compensation of the camera's tip estimates.

Per horizontal axis the state is the paper's ``x = [r, theta, r_dot, theta_dot]``
(§4.1), propagated with the printed plant ``Sigma`` (§4.2) discretised at the
control period (zero-order hold). Two measurements enter a steady-state
Kalman filter:

* every control tick, ``z1 = [r, r_dot]`` from the holding arm's forward
  kinematics (encoders, low noise);
* at the camera rate (60 Hz), ``z2 = r + 2 l theta``, the tip position, but
  stamped with the capture time of its frame, tens of milliseconds in the past.

Delay compensation: the filter keeps a ring buffer of the last ``buffer_len``
ticks (posterior state, input, ``z1``, time; one slot per control period, also for
periods the controller skipped, whose slots hold the prediction and no ``z1``). A tip estimate captured at
``t_c`` is applied at the buffered tick nearest ``t_c`` and the state is
re-propagated to the present through the stored inputs and ``z1`` readings, as
if the measurement had arrived on time (the classic "re-filtering" scheme for
out-of-sequence measurements). Both axes are processed together as the columns
of a (4, 2) state, held per tick as Python floats (numpy's per-call overhead is most of the
cost at this size).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from shared.config import DEFAULTS

_Z1 = tuple[tuple[float, float], tuple[float, float]]
"""One tick's ``z1 = ((r_x, r_y), (rd_x, rd_y))`` (m, m/s), as floats."""

H_Z1 = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def buffer_len_covering(max_age_s: float, T_s: float) -> int:
    """Buffer slots that keep every tip estimate up to ``max_age_s`` (s) old at period ``T_s`` (s).

    The oldest of ``n`` slots is ``(n - 1) T_s`` back and a capture is matched to the nearest slot
    (half a period either way), so ``ceil(max_age_s / T_s) + 1`` slots cover the age; one more is the
    margin for a capture time a rounding error beyond it.
    """
    if not (max_age_s >= 0.0 and T_s > 0.0):
        raise ValueError(f"need max_age_s >= 0 and T_s > 0, got {max_age_s}, {T_s}")
    return math.ceil(max_age_s / T_s - 1e-9) + 2


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise model (standard deviations) and buffer of the delay-compensating filter."""

    sigma_r_m: float = 2e-4
    sigma_rdot_mps: float = 2e-2
    sigma_tip_m: float = 1.5e-3
    sigma_force_N: float = 2.0
    """Unmodelled force on the base (process noise entering through B)."""
    sigma_theta_ddot_radps2: float = 0.5
    """Unmodelled pendulum acceleration (process noise on theta_dot)."""
    buffer_len: int = buffer_len_covering(DEFAULTS.tip_stale_s, DEFAULTS.period_s)
    """Ticks kept for re-filtering (269 at the defaults: 0.8 s at 3 ms). The controller sizes it from the
    run (:func:`services.controller.build.controller_config`) to cover ``tip_stale_s``, the oldest tip
    estimate its guard accepts, so an estimate is dropped here only when the guard would call it stale
    anyway; the drops are counted (:attr:`TipDelayEstimator.tip_rejected_stale`) and reported."""
    camera_period_s: float = DEFAULTS.camera_period_s
    """Camera frame period (s): a run setting (``camera_rate_hz`` of :class:`~shared.config.RunConfig`)."""
    theta_std_ticks: int = 400
    """Length of the table of theta's predicted standard deviation without tip updates (1.2 s at 3 ms)."""
    tip_gate_sigmas: float = 8.0
    """A tip estimate whose innovation exceeds this many of its predicted standard deviations (on
    either axis) is an outlier: refused and counted (``tip_outliers``), never applied. Measured
    (``handover simulate``, both scenarios, the three switchings, the re-design, seeds 0 and 3): after
    the filter's first tip estimates, the largest innovation was 2.4 standard deviations (p99 1.8);
    the first ones after a reset reach 6.2-6.6 (the filter starts upright and at rest, not in its
    steady state), hence :attr:`tip_gate_after`."""
    tip_gate_after: int = 10
    """Tip estimates applied after a reset before the gate acts (170 ms at 60 Hz): the filter converges."""


def _posterior_gain(P_prior: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    S = H @ P_prior @ H.T + R
    return scipy.linalg.solve(S, H @ P_prior, assume_a="pos").T


def zoh(A: np.ndarray, B: np.ndarray, T_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation ``(Ad, Bd)`` of ``x' = A x + B u`` at period ``T_s`` (s).

    ``expm(T_s [[A, B], [0, 0]]) = [[Ad, Bd], [0, I]]``: the computation of
    ``control.c2d(..., method="zoh")`` (``scipy.signal.cont2discrete``), done here so the
    controller service does not import python-control (~1.5 s at start-up). Shapes as A, B.
    """
    n, m = B.shape
    em = np.vstack((np.hstack((A, B)), np.zeros((m, n + m))))
    ms = scipy.linalg.expm(T_s * em)[:n, :]
    return ms[:, :n], ms[:, n:]


class TipDelayEstimator:
    """Steady-state Kalman filter for both horizontal axes with out-of-sequence tip updates.

    Args:
        A, B, C: continuous plant of one axis (4x4, 4x1, 2x4), input the hand force ``u`` (N).
        T_s: control period (s).
        config: noise model and buffer length.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, T_s: float, config: EstimatorConfig):
        self.Ad, self.Bd = zoh(A, B, T_s)
        self.H_tip = np.asarray(C[1:2])  # r + 2 l theta
        self.T_s = T_s
        self.config = config
        G = np.column_stack(
            [self.Bd[:, 0] * config.sigma_force_N, np.array([0.0, 0.0, 0.0, T_s]) * config.sigma_theta_ddot_radps2]
        )
        Qn = G @ G.T + 1e-12 * np.eye(4)
        R1 = np.diag([config.sigma_r_m**2, config.sigma_rdot_mps**2])
        R2 = np.array([[config.sigma_tip_m**2]])
        self.L1, self.L2, P_tip = self._periodic_gains(Qn, R1, R2, max(1, round(config.camera_period_s / T_s)))
        self.theta_std_rad, self.innovation_std_m = self._std_without_tips(P_tip, Qn, R1, R2, config.theta_std_ticks)
        """Predicted standard deviation of theta (rad) ``j`` ticks after the capture of the newest tip
        estimate applied, ``theta_std_rad[j]`` for ``j < theta_std_ticks`` (see :meth:`theta_std`),
        and of a tip estimate's innovation (m) captured then, ``innovation_std_m[j]`` (the gate)."""
        # The per-tick arithmetic is on Python floats (lists of the 4 state rows, 2 axes each): at
        # (4, 2) numpy's per-call overhead is most of the cost. The buffer holds references to
        # the rows' lists, which are never changed in place once stored.
        self._Ad = self.Ad.tolist()
        self._Bd = self.Bd[:, 0].tolist()
        self._L1 = self.L1.tolist()
        self._L2 = self.L2[:, 0].tolist()
        self._H_tip = self.H_tip[0].tolist()
        # the rows [Ad_k, Bd_k] and L1 as one flat tuple each: _predict and _correct unpack them at once
        self._AdBd_flat = tuple(v for row, b in zip(self._Ad, self._Bd) for v in (*row, b))
        self._L1_flat = tuple(v for row in self._L1 for v in row)
        n = config.buffer_len
        self._n = n
        self._x_post: list = [None] * n
        self._u: list = [(0.0, 0.0)] * n
        self._z1: list = [None] * n  # (r, r_dot) per slot, each (2,) floats; None: a skipped period
        self._t = np.full(n, -np.inf)
        self._k = -1
        self.xf: list[list[float]] = [[0.0, 0.0] for _ in range(4)]
        """The state ``x`` as rows ``[r, theta, r_dot, theta_dot]`` of ``[x axis, y axis]`` floats."""
        self.tip_updates = 0
        self.tip_rejected_stale = 0
        """Tip estimates dropped because they were captured before the oldest buffered tick."""
        self.tip_outliers = 0
        self._tips_since_reset = 0
        self.max_innovation_sigmas = 0.0
        """The largest innovation of an applied tip estimate, in its predicted standard deviations."""
        self.t_tip_capture_s = -np.inf
        """Capture time (s) of the newest tip estimate applied (-inf: none since the last reset)."""

    def _periodic_gains(
        self, Qn: np.ndarray, R1: np.ndarray, R2: np.ndarray, n_cam: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gains of the periodic steady state: ``z1`` every tick, a tip estimate every ``n_cam`` ticks;
        and the posterior covariance (4, 4) of one axis right after a tip update in that steady state."""
        Ad = self.Ad
        P = scipy.linalg.solve_discrete_are(Ad.T, H_Z1.T, Qn, R1)  # prior covariance, z1 only
        L1 = L2 = P_tip = np.empty((0, 0))  # each set on the first pass (k = 0)
        for k in range(200 * n_cam):
            L1 = _posterior_gain(P, H_Z1, R1)
            P = (np.eye(4) - L1 @ H_Z1) @ P
            if k % n_cam == 0:
                L2 = _posterior_gain(P, self.H_tip, R2)
                P = (np.eye(4) - L2 @ self.H_tip) @ P
                P_tip = P
            P = Ad @ P @ Ad.T + Qn
        return L1, L2, P_tip

    def _std_without_tips(
        self, P_tip: np.ndarray, Qn: np.ndarray, R1: np.ndarray, R2: np.ndarray, n: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """``sqrt(P_j[1, 1])`` and the tip innovation's ``sqrt(H_tip P_j H_tip' + R2)`` for
        ``j = 0 .. n - 1`` ticks after a tip update without further tips: ``P_0 = P_tip``, then per
        tick the prediction ``Ad P Ad' + Qn`` and the ``z1`` correction with the filter's own (fixed)
        gain, Joseph form ``(I - L1 H) P (I - L1 H)' + L1 R1 L1'``."""
        I_LH = np.eye(4) - self.L1 @ H_Z1
        std, innov = np.empty(n), np.empty(n)
        P = P_tip
        for j in range(n):
            std[j] = np.sqrt(P[1, 1])
            innov[j] = np.sqrt((self.H_tip @ P @ self.H_tip.T + R2)[0, 0])
            P = self.Ad @ P @ self.Ad.T + Qn
            P = I_LH @ P @ I_LH.T + self.L1 @ R1 @ self.L1.T
        return std, innov

    def theta_std(self, t_s: float) -> float:
        """Predicted standard deviation (rad) of theta at time ``t_s`` (s), from the filter's covariance
        propagated without tip updates since the newest tip estimate applied (its capture time:
        :attr:`t_tip_capture_s`): ``theta_std_rad[round((t_s - t_capture) / T_s)]``, the last entry
        beyond the table, ``inf`` before any tip estimate. The filter is a periodic steady-state one,
        so its covariance depends only on the ticks since the newest capture, and the table is it."""
        j = (t_s - self.t_tip_capture_s) / self.T_s
        if not j < len(self.theta_std_rad):
            return float(self.theta_std_rad[-1]) if np.isfinite(j) else float("inf")
        return float(self.theta_std_rad[max(0, round(j))])

    def reset(
        self,
        t_s: float,
        r: np.ndarray | Sequence[float],
        r_dot: np.ndarray | Sequence[float],
        theta: np.ndarray | None = None,
        t_tip_capture_s: float = -np.inf,
    ) -> None:
        """Start at base position ``r`` (2,) and velocity ``r_dot`` (2,), upright at rest, or at the
        tilt ``theta`` (2,, rad; at rest) measured from a tip estimate captured at ``t_tip_capture_s``
        (its covariance then counts from that capture: :meth:`theta_std`). The buffer is emptied."""
        self._t[:] = -np.inf
        self._k = -1
        self._tips_since_reset = 0
        self.t_tip_capture_s = t_tip_capture_s
        r_f, r_dot_f = (float(r[0]), float(r[1])), (float(r_dot[0]), float(r_dot[1]))
        th = (0.0, 0.0) if theta is None else (float(theta[0]), float(theta[1]))
        self.xf = [list(r_f), list(th), list(r_dot_f), [0.0, 0.0]]
        self._store(t_s, (r_f, r_dot_f), advance=True)

    def _store(self, t_s: float, z1: _Z1 | None, advance: bool) -> int:
        """Write the posterior of tick ``t_s`` and its ``z1 = (r, r_dot)`` (``None``: a skipped period)."""
        if advance:
            self._k += 1
        i = self._k % self._n
        self._x_post[i] = self.xf
        self._z1[i] = z1
        self._t[i] = t_s
        return i

    def step(
        self, t_s: float, r: np.ndarray | Sequence[float], r_dot: np.ndarray | Sequence[float], n_periods: int = 1
    ) -> None:
        """Advance to the tick at ``t_s``, ``n_periods`` (>= 1) control periods after the last one:
        predict with the input of the last tick, held over all ``n_periods`` (zero-order hold: the
        plant held the torques), then correct with this tick's ``z1 = [r, r_dot]`` (m, m/s; (2,)
        each, per axis, any sequence of floats).

        The ``n_periods - 1`` periods the controller skipped get buffer slots of their own, at
        ``t_s - j T_s``, with the prediction, the held input and no ``z1``: a tip estimate captured
        in a skipped period is applied there, and re-filtering steps through them with the
        prediction only.
        """
        if n_periods < 1:
            raise ValueError(f"n_periods must be >= 1, got {n_periods}")
        u_prev = self._u[self._k % self._n]
        for j in range(n_periods - 1, 0, -1):
            self.xf = self._predict(self.xf, u_prev)
            i = self._store(t_s - j * self.T_s, None, advance=True)
            self._u[i] = u_prev
        z1 = ((float(r[0]), float(r[1])), (float(r_dot[0]), float(r_dot[1])))
        self.xf = self._correct(self._predict(self.xf, u_prev), z1)
        self._store(t_s, z1, advance=True)

    @property
    def t_s(self) -> float:
        """Time of the newest tick the state ``x`` is for (s); ``-inf`` before :meth:`reset`."""
        return float(self._t[self._k % self.config.buffer_len]) if self._k >= 0 else -np.inf

    def _predict(self, x: list[list[float]], u: tuple[float, float]) -> list[list[float]]:
        """State one period after ``x`` (rows of 2 floats) under the input ``u`` (2 floats) held over
        the period: ``Ad x + Bd u``."""
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = x
        ux, uy = u
        a00, a01, a02, a03, b0, a10, a11, a12, a13, b1, a20, a21, a22, a23, b2, a30, a31, a32, a33, b3 = self._AdBd_flat
        # written out row by row (a list comprehension over the rows costs twice as much)
        return [
            [a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3 + b0 * ux, a00 * y0 + a01 * y1 + a02 * y2 + a03 * y3 + b0 * uy],
            [a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3 + b1 * ux, a10 * y0 + a11 * y1 + a12 * y2 + a13 * y3 + b1 * uy],
            [a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3 + b2 * ux, a20 * y0 + a21 * y1 + a22 * y2 + a23 * y3 + b2 * uy],
            [a30 * x0 + a31 * x1 + a32 * x2 + a33 * x3 + b3 * ux, a30 * y0 + a31 * y1 + a32 * y2 + a33 * y3 + b3 * uy],
        ]

    def _correct(self, x: list[list[float]], z1: _Z1) -> list[list[float]]:
        """Posterior of the prior ``x`` (rows of 2 floats) after ``z1 = ((r_x, r_y), (rd_x, rd_y))``:
        ``x + L1 (z1 - H_Z1 x)``."""
        (rx, ry), (rdx, rdy) = z1
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = x
        ex, ey, edx, edy = rx - x0, ry - y0, rdx - x2, rdy - y2
        l00, l01, l10, l11, l20, l21, l30, l31 = self._L1_flat
        return [
            [x0 + (l00 * ex + l01 * edx), y0 + (l00 * ey + l01 * edy)],
            [x1 + (l10 * ex + l11 * edx), y1 + (l10 * ey + l11 * edy)],
            [x2 + (l20 * ex + l21 * edx), y2 + (l20 * ey + l21 * edy)],
            [x3 + (l30 * ex + l31 * edx), y3 + (l30 * ey + l31 * edy)],
        ]

    def set_input(self, u: np.ndarray | Sequence[float]) -> None:
        """Record the hand force ``u`` (2 floats: N, per axis) applied from this tick to the next."""
        self._u[self._k % self._n] = (float(u[0]), float(u[1]))

    @property
    def x(self) -> np.ndarray:
        """The state (4, 2) (a new array): rows ``[r, theta, r_dot, theta_dot]``, the axes as columns."""
        return np.array(self.xf)

    def tip_update(self, t_capture_s: float, p_tip_xy: np.ndarray) -> bool:
        """Apply a tip estimate captured at ``t_capture_s`` and re-propagate to the present.

        Returns False (and counts it) when the capture time is older than the buffer
        (``tip_rejected_stale``), or when, :attr:`~EstimatorConfig.tip_gate_after` tip estimates after
        the last reset, its innovation on either axis exceeds ``tip_gate_sigmas`` standard deviations
        predicted for a capture that long after the newest one applied (``tip_outliers``): a forged or
        mistracked tip is not applied, and if real ones stop passing, the covariance grows until the
        guard goes safe (whose resume re-initialises the filter).
        """
        n = self.config.buffer_len
        oldest = self._t[(self._k + 1) % n] if self._k + 1 >= n else self._t[0]
        if t_capture_s < oldest - 0.5 * self.T_s:
            self.tip_rejected_stale += 1
            return False
        i = int(np.argmin(np.abs(self._t - t_capture_s)))  # slot nearest the capture time
        back = (self._k - i) % n  # ticks from that slot to the present one
        x = self._x_post[i]
        h0, h1, h2, h3 = self._H_tip
        innovation = [float(p_tip_xy[j]) - (h0 * x[0][j] + h1 * x[1][j] + h2 * x[2][j] + h3 * x[3][j]) for j in (0, 1)]
        if self._tips_since_reset >= self.config.tip_gate_after:
            j = (t_capture_s - self.t_tip_capture_s) / self.T_s
            std = self.innovation_std_m[min(max(0, round(j)), len(self.innovation_std_m) - 1)]
            sigmas = max(abs(innovation[0]), abs(innovation[1])) / std
            if not sigmas <= self.config.tip_gate_sigmas:
                self.tip_outliers += 1
                return False
            self.max_innovation_sigmas = max(self.max_innovation_sigmas, sigmas)
        e_x, e_y = innovation
        x = [[xk[0] + gain * e_x, xk[1] + gain * e_y] for xk, gain in zip(x, self._L2)]
        self._x_post[i] = x
        for _ in range(back):
            u = self._u[i]
            i = (i + 1) % n
            z1 = self._z1[i]
            x = self._predict(x, u) if z1 is None else self._correct(self._predict(x, u), z1)
            self._x_post[i] = x
        self.xf = x
        self.t_tip_capture_s = max(self.t_tip_capture_s, t_capture_s)
        self.tip_updates += 1
        self._tips_since_reset += 1
        return True

    @property
    def theta(self) -> np.ndarray:
        """Estimated pendulum tilt per axis (rad), (2,) (a new array)."""
        return np.array(self.xf[1])
