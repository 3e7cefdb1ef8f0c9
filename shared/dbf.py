"""Double Bracket Flow with a linear term (eqs. 1 and 2) as the switching schedule rho(t).

.. math::

    \\dot H = [H, [H, N]] + [H, \\Omega], \\qquad \\rho_i = H_{ii}

With ``H, N`` symmetric and ``Omega`` skew, ``X = [H, N] + Omega`` is skew and the flow
is ``H_dot = [H, X]``. For ``X`` frozen over a step the exact solution is
``H(t + dt) = e^{-X dt} H e^{X dt}`` with ``e^{X dt}`` orthogonal, so every step here is
an orthogonal similarity: ``H`` stays symmetric and isospectral to rounding error,
whatever ``dt``. The step is the second-order Lie midpoint rule (``X`` evaluated at the
half-step ``H``). For ``H0`` a rank-one projector (the paper's ``diag(1, 0)``) the
eigenvalues stay ``{1, 0}``, so every ``rho_i`` is in [0, 1] and ``sum rho = trace H = 1``
(eq. 6).

Lemma 1: of the ``n!`` equilibria (diagonal ``H``) exactly one is asymptotically stable;
for the paper's ``N = diag(0, 1)`` it is ``diag(0, 1)``, i.e. ``rho -> [0, 1]``
(the force handed over to arm 2). ``H0 = diag(1, 0)`` is the unstable equilibrium
(``[H0, N] = 0``); only ``Omega`` moves ``H`` off it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from shared import paper
from shared.errors import ConfigError

DEFAULT_THRESHOLDS: tuple[float, ...] = (0.9, 0.5, 0.1)
"""rho1 levels whose first crossing times the command reports (0.9 -> 0.1 is the switch)."""


def _validated(H0: np.ndarray, N: np.ndarray, Omega: np.ndarray, tol: float = 1e-12) -> tuple[np.ndarray, ...]:
    H0, N, Omega = (np.array(a, dtype=float) for a in (H0, N, Omega))
    n = H0.shape[0]
    for name, a in (("H0", H0), ("N", N), ("Omega", Omega)):
        if a.shape != (n, n) or not np.all(np.isfinite(a)):
            raise ConfigError(f"{name} must be a finite {n}x{n} matrix, got shape {a.shape}")
    if not np.allclose(H0, H0.T, atol=tol) or not np.allclose(N, N.T, atol=tol):
        raise ConfigError("H0 and N must be symmetric (eq. 2)")
    if not np.allclose(Omega, -Omega.T, atol=tol):
        raise ConfigError("Omega must be skew-symmetric (Lemma 1)")
    return H0, N, Omega


def dbf_rhs(H: np.ndarray, N: np.ndarray, Omega: np.ndarray) -> np.ndarray:
    """``H_dot = [H, [H, N]] + [H, Omega]`` (eq. 2), shape (n, n)."""
    X = H @ N - N @ H + Omega
    return H @ X - X @ H


def _expm_skew_into(X: np.ndarray, h: float, out: np.ndarray) -> None:
    """``out <- expm(X h)`` for skew ``X`` (n > 2; n = 2 is :meth:`DoubleBracketFlow._step_2`'s closed form).

    scipy's Pade expm: 14 us for a 3x3 on this host (thread CPU), against 44 us for a Taylor series to
    rounding summed by numpy products (measured, 2026-12-25): numpy's per-call cost at 3x3 outweighs
    LAPACK's. Its LAPACK call is why the services run one BLAS thread (:mod:`handover.cli`)."""
    out[...] = scipy.linalg.expm(X * h)


class DoubleBracketFlow:
    """Fixed-step, isospectral integrator of eq. 2 for ``n`` controllers.

    ``step(dt)`` advances ``H`` by ``dt`` seconds and returns ``rho`` (n,), the diagonal
    of ``H``; the returned array is an internal buffer, overwritten by the next step
    (copy it to keep it). All work arrays are preallocated; for n = 2 a step does not
    call ``expm`` and is done on Python floats (the closed-form rotation; at 2x2 numpy's
    per-call overhead would be most of the cost).
    """

    def __init__(self, H0: np.ndarray, N: np.ndarray, Omega: np.ndarray) -> None:
        H0, N, Omega = _validated(H0, N, Omega)
        n = H0.shape[0]
        self._H = 0.5 * (H0 + H0.T)
        self._N = N
        self._Omega = Omega
        self._X = np.empty((n, n))
        self._U = np.empty((n, n))
        self._tmp = np.empty((n, n))
        self._H_half = np.empty((n, n))
        self._rho = np.empty(n)
        self._N_f, self._Omega_01 = N.tolist(), float(Omega[0, 1])  # for the n = 2 step on floats
        self.t_s = 0.0
        np.copyto(self._rho, np.diagonal(self._H))

    @property
    def H(self) -> np.ndarray:
        """A copy of the current ``H`` (n, n)."""
        return self._H.copy()

    @property
    def rho(self) -> np.ndarray:
        """A copy of the current switching parameters ``rho_i = H_ii`` (n,)."""
        return self._rho.copy()

    def set_terms(self, N: np.ndarray, Omega: np.ndarray) -> None:
        """Take ``N`` (symmetric) and ``Omega`` (skew), both (n, n), for the steps from now on: a flow whose
        terms follow the world (the relay's, :mod:`services.controller.relay`). Not re-validated: the
        caller builds them symmetric and skew."""
        np.copyto(self._N, N)
        np.copyto(self._Omega, Omega)
        self._N_f, self._Omega_01 = self._N.tolist(), float(self._Omega[0, 1])

    def drop(self, i: int) -> np.ndarray:
        """Take controller ``i`` out of the blend: ``H`` (a rank-one projector ``v v'``) becomes the
        projector on ``v`` with its entry ``i`` zeroed and renormalised, so ``rho_i = 0`` and the other
        shares grow in proportion (a jump of the old ``rho_i``, which the caller keeps small). Returns
        ``rho`` (the internal buffer)."""
        H = self._H
        j = int(np.argmax(np.diagonal(H)))
        v = H[:, j] / math.sqrt(H[j, j])
        v[i] = 0.0
        v /= np.linalg.norm(v)
        np.outer(v, v, out=H)
        np.copyto(self._rho, np.diagonal(H))
        return self._rho

    def _generator_into(self, H: np.ndarray) -> None:
        # X = [H, N] + Omega, written into self._X without temporaries beyond self._tmp
        np.matmul(H, self._N, out=self._X)
        np.matmul(self._N, H, out=self._tmp)
        self._X -= self._tmp
        self._X += self._Omega

    def _conjugate_into(self, H: np.ndarray, h: float, out: np.ndarray) -> None:
        # out <- U^T H U with U = expm(X h): the exact flow of H_dot = [H, X] for frozen X
        _expm_skew_into(self._X, h, self._U)
        np.matmul(H, self._U, out=self._tmp)
        np.matmul(self._U.T, self._tmp, out=out)

    def step(self, dt: float) -> np.ndarray:
        """Advance by ``dt`` (s) with the Lie midpoint rule; return ``rho`` (internal buffer)."""
        if self._rho.shape[0] == 2:
            return self._step_2(dt)
        self._generator_into(self._H)
        self._conjugate_into(self._H, 0.5 * dt, self._H_half)
        self._generator_into(self._H_half)
        self._conjugate_into(self._H, dt, self._H_half)
        # Re-symmetrise against rounding drift; this is an orthogonal similarity already.
        np.add(self._H_half, self._H_half.T, out=self._H)
        self._H *= 0.5
        np.copyto(self._rho, np.diagonal(self._H))
        self.t_s += dt
        return self._rho

    def _step_2(self, dt: float) -> np.ndarray:
        """:meth:`step` for n = 2 on floats: ``X``'s one free entry ``X_01`` gives the rotation
        ``U = [[c, s], [-s, c]]`` (``c, s = cos, sin(X_01 h)``) and ``H <- U^T H U``."""
        (n00, n01), (_, n11) = self._N_f
        om01 = self._Omega_01
        (h00, h01), (h10, h11) = self._H.tolist()

        def x01(g00: float, g01: float, g11: float) -> float:  # [G, N]_01 + Omega_01: G's row 0 and column 1
            return (g00 * n01 + g01 * n11) - (n00 * g01 + n01 * g11) + om01

        def conjugate(a: float) -> tuple[float, float, float, float]:  # U^T H U, U = expm(X h) with X_01 h = a
            c, s = math.cos(a), math.sin(a)
            t00, t01, t10, t11 = h00 * c - h01 * s, h00 * s + h01 * c, h10 * c - h11 * s, h10 * s + h11 * c
            return c * t00 - s * t10, c * t01 - s * t11, s * t00 + c * t10, s * t01 + c * t11

        m00, m01, _, m11 = conjugate(x01(h00, h01, h11) * (0.5 * dt))
        g00, g01, g10, g11 = conjugate(x01(m00, m01, m11) * dt)
        off = 0.5 * (g01 + g10)  # re-symmetrise against rounding drift
        self._H[:] = ((g00, off), (off, g11))
        self._rho[:] = (g00, g11)
        self.t_s += dt
        return self._rho


@dataclass(frozen=True)
class Trajectory:
    """A simulated flow: times ``t_s`` (k,), ``H`` (k, n, n), ``rho`` (k, n); row 0 is ``t = 0``."""

    t_s: np.ndarray
    H: np.ndarray
    rho: np.ndarray


def simulate(H0: np.ndarray, N: np.ndarray, Omega: np.ndarray, t_end_s: float, dt_s: float) -> Trajectory:
    """Integrate eq. 2 from ``H0`` with the fixed step ``dt_s`` up to ``t_end_s`` (s)."""
    if not dt_s > 0.0 or not t_end_s > 0.0:
        raise ConfigError(f"t_end_s and dt_s must be > 0, got {t_end_s}, {dt_s}")
    flow = DoubleBracketFlow(H0, N, Omega)
    n_steps = int(np.ceil(t_end_s / dt_s - 1e-9))
    n = flow._H.shape[0]
    t = np.empty(n_steps + 1)
    Hs = np.empty((n_steps + 1, n, n))
    rho = np.empty((n_steps + 1, n))
    t[0], Hs[0], rho[0] = 0.0, flow._H, flow._rho
    for k in range(1, n_steps + 1):
        rho[k] = flow.step(dt_s)
        Hs[k] = flow._H
        t[k] = flow.t_s
    return Trajectory(t, Hs, rho)


def t_rho1_below(
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    H0: np.ndarray | None = None,
    N: np.ndarray | None = None,
    Omega: np.ndarray | None = None,
    t_end_s: float = 60.0,
    dt_s: float = paper.CONTROL_PERIOD_S,
) -> dict[float, float]:
    """First time (s) at which ``rho1`` falls below each threshold, linearly interpolated between steps.

    Defaults: the paper's ``H0, N, Omega`` (§4.2) and the 3 ms loop period. A threshold
    not reached by ``t_end_s`` maps to ``inf``.
    """
    H0 = paper.DBF_H0 if H0 is None else H0
    N = paper.DBF_N if N is None else N
    Omega = paper.DBF_OMEGA if Omega is None else Omega
    if not dt_s > 0.0 or not t_end_s > 0.0:
        raise ConfigError(f"t_end_s and dt_s must be > 0, got {t_end_s}, {dt_s}")
    levels = sorted(set(float(v) for v in thresholds), reverse=True)
    out = {level: float("inf") for level in levels}
    flow = DoubleBracketFlow(H0, N, Omega)
    r_prev, t_prev = float(flow._rho[0]), 0.0
    pending = [level for level in levels if not r_prev < level]
    for level in levels:
        if r_prev < level:
            out[level] = 0.0
    n_steps = int(np.ceil(t_end_s / dt_s - 1e-9))
    for _ in range(n_steps):
        if not pending:
            break
        r = float(flow.step(dt_s)[0])
        while pending and r < pending[0]:
            level = pending.pop(0)
            out[level] = t_prev + (r_prev - level) / (r_prev - r) * dt_s
        r_prev, t_prev = r, flow.t_s
    return {float(v): out[float(v)] for v in thresholds}


def switch_time_s(times: dict[float, float], start: float = 0.9, end: float = 0.1) -> float:
    """Switch duration: time from ``rho1 < start`` to ``rho1 < end`` (s)."""
    return times[end] - times[start]


H0_OFFDIAG_MAX = 0.5
"""The largest off-diagonal entry of a 2 x 2 projector (its eigenvalues 1 and 0): that of ``[[1/2, 1/2],
[1/2, 1/2]]``, which starts the two shares equal."""


def initial_projector(offdiag: float) -> np.ndarray:
    """``H(0)`` of the two-controller flow with eigenvalues 1 and 0 (so ``rho`` stays a convex blend and
    ends at ``(0, 1)``) and off-diagonal entry ``offdiag`` in ``[0, 1/2]``: ``[[c^2, h], [h, s^2]]`` with
    ``c s = h``, ``c^2 = (1 + sqrt(1 - 4 h^2)) / 2`` the first controller's starting share. ``offdiag``
    0 is the paper's ``diag(1, 0)``, a fixed point of ``[H, [H, N]]`` that only ``Omega`` moves off."""
    h = float(offdiag)
    if not 0.0 <= h <= H0_OFFDIAG_MAX:
        raise ConfigError(f"H(0)'s off-diagonal entry must be in [0, {H0_OFFDIAG_MAX:g}], got {offdiag}")
    c2 = 0.5 * (1.0 + math.sqrt(max(0.0, 1.0 - 4.0 * h * h)))
    return np.array([[c2, h], [h, 1.0 - c2]])


def omega_matrix(omega: float, n: int = 2) -> np.ndarray:
    """Skew ``Omega`` with ``omega`` on the first super-diagonal (``-omega`` below), as in §4.2."""
    if omega == 0.0 or not np.isfinite(omega):
        raise ConfigError(f"omega must be finite and non-zero, got {omega}")
    W = np.zeros((n, n))
    for i in range(n - 1):
        W[i, i + 1] = omega
        W[i + 1, i] = -omega
    return W
