"""The pendulum on its base (paper §4.1): nonlinear equations of motion and their linearisation Sigma.

One horizontal axis. State ``x = [r, theta, r_dot, theta_dot]`` (m, rad, m/s, rad/s);
inputs the two hand forces ``f1, f2`` (N), whose reaction on the base is
``u = f = -(f1 + f2)`` (eq. 11); output ``y = [r, r + 2 l theta]`` (base and tip position, m).

The §4.1 equations of motion, with ``u`` the horizontal force on the base:

.. math::

    (M + m)\\ddot r + m l \\ddot\\theta\\cos\\theta - m l \\dot\\theta^2 \\sin\\theta = u

    m l \\ddot r\\cos\\theta + (J + m l^2)\\ddot\\theta - m l g \\sin\\theta = 0

Linearised at the upright equilibrium (``theta = 0``) with
``D = (M + m)(J + m l^2) - m^2 l^2``:

.. math::

    a_{32} = -m^2 l^2 g / D,\\quad a_{42} = (M + m) m l g / D,\\quad
    b_{3i} = -(J + m l^2) / D,\\quad b_{4i} = m l / D.

The printed Sigma of §4.2 does not follow from the printed parameters of §4.1
(e.g. ``a32`` = -5.76 derived vs. -7.51 printed); :data:`SIGMA_PENDULUM` holds the
parameters that do reproduce it, found by a least-squares fit at import.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import scipy.optimize

from shared import paper
from shared.paper import G_MPS2, PendulumParams

if TYPE_CHECKING:  # python-control (with matplotlib) costs ~1.5 s to import: only its users pay it
    import control as ct


@dataclass(frozen=True)
class LinearPlant:
    """Continuous-time plant ``x_dot = A x + B [f1, f2]``, ``y = C x`` (no feedthrough, §1).

    Shapes: ``A`` (4, 4), ``B`` (4, 2) (columns: hand force f1, f2 in N), ``C`` (2, 4).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray

    def __post_init__(self) -> None:
        for name in ("A", "B", "C"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        n = self.A.shape[0]
        if self.A.shape != (n, n) or self.B.shape[0] != n or self.C.shape[1] != n:
            raise ValueError(f"inconsistent plant shapes A{self.A.shape} B{self.B.shape} C{self.C.shape}")

    def as_statespace(self) -> ct.StateSpace:
        """The plant as a continuous-time python-control ``StateSpace`` (D = 0)."""
        import control as ct

        return ct.ss(self.A, self.B, self.C, np.zeros((self.C.shape[0], self.B.shape[1])))


def printed_plant() -> LinearPlant:
    """Sigma exactly as printed in §4.2."""
    return LinearPlant(paper.A_PRINTED, paper.B_PRINTED, paper.C_PRINTED)


def output_matrix(l_m: float) -> np.ndarray:
    """``C`` (2, 4) for ``y = [r, r + 2 l theta]`` (§4.1)."""
    return np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 2.0 * l_m, 0.0, 0.0]])


def _linear_coefficients(M: float, m: float, l: float, J: float, g: float) -> np.ndarray:
    """``[a32, a42, b3, b4]`` of the linearisation (module docstring), per hand force."""
    D = (M + m) * (J + m * l * l) - (m * l) ** 2
    return np.array([-((m * l) ** 2) * g / D, (M + m) * m * l * g / D, -(J + m * l * l) / D, m * l / D])


def linearise(params: PendulumParams, g_mps2: float = G_MPS2) -> LinearPlant:
    """Sigma derived from the §4.1 equations of motion at the upright equilibrium.

    Both input columns are equal: each hand force acts on the base as ``-f_i`` (eq. 11).
    """
    a32, a42, b3, b4 = _linear_coefficients(params.M_kg, params.m_kg, params.l_m, params.J_kgm2, g_mps2)
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    A[2, 1] = a32
    A[3, 1] = a42
    B = np.zeros((4, 2))
    B[2, :] = b3
    B[3, :] = b4
    return LinearPlant(A, B, output_matrix(params.l_m))


@dataclass(frozen=True)
class ElementComparison:
    """One element of Sigma: derived from parameters vs. printed in §4.2."""

    name: str
    derived: float
    printed: float

    @property
    def difference(self) -> float:
        return self.derived - self.printed

    @property
    def relative_difference(self) -> float:
        return self.difference / self.printed if self.printed != 0.0 else float("inf")


# The structurally non-trivial elements of Sigma (all others are 0 or 1 by construction).
_ELEMENTS: tuple[tuple[str, str, int, int], ...] = (
    ("a32", "A", 2, 1),
    ("a42", "A", 3, 1),
    ("b31", "B", 2, 0),
    ("b41", "B", 3, 0),
    ("b32", "B", 2, 1),
    ("b42", "B", 3, 1),
    ("c22", "C", 1, 1),
)


def compare_with_printed(params: PendulumParams, g_mps2: float = G_MPS2) -> list[ElementComparison]:
    """Element-by-element comparison of :func:`linearise` with the printed Sigma (one row per element).

    Also checks that every structural element (the zeros and ones) agrees exactly;
    raises ``ValueError`` if not, since that would mean a different state ordering.
    """
    derived = linearise(params, g_mps2)
    printed = printed_plant()
    for mat in ("A", "B", "C"):
        d, p = getattr(derived, mat), getattr(printed, mat)
        mask = np.ones(d.shape, dtype=bool)
        for _, m_name, i, j in _ELEMENTS:
            if m_name == mat:
                mask[i, j] = False
        if not np.array_equal(d[mask], p[mask]):
            raise ValueError(f"structural elements of {mat} differ from the printed Sigma")
    return [
        ElementComparison(name, float(getattr(derived, m_name)[i, j]), float(getattr(printed, m_name)[i, j]))
        for name, m_name, i, j in _ELEMENTS
    ]


@dataclass(frozen=True)
class SigmaFit:
    """Parameters that reproduce the printed Sigma, and how well.

    ``residual_rel`` (4,) are the relative residuals of ``[a32, a42, b3, b4]``;
    ``max_abs_residual`` the largest absolute residual of any Sigma element (the
    printed numbers carry 2 decimals, so about 0.005 is the rounding floor).
    """

    params: PendulumParams
    residual_rel: np.ndarray
    max_abs_residual: float


@lru_cache(maxsize=1)
def fit_printed_sigma(g_mps2: float = G_MPS2) -> SigmaFit:
    """Least-squares ``M, m, J`` (``l`` fixed by C's ``0.8 = 2 l``) that reproduce the printed A and B.

    Four equations (``a32, a42, b3, b4``), three unknowns; relative residuals so that
    the large ``a42`` does not dominate.
    """
    l_m = paper.C_PRINTED[1, 1] / 2.0
    target = np.array([paper.A_PRINTED[2, 1], paper.A_PRINTED[3, 1], paper.B_PRINTED[2, 0], paper.B_PRINTED[3, 0]])
    start = paper.PRINTED_PENDULUM

    def residual(p: np.ndarray) -> np.ndarray:
        return (_linear_coefficients(p[0], p[1], l_m, p[2], g_mps2) - target) / np.abs(target)

    sol = scipy.optimize.least_squares(
        residual,
        x0=[start.M_kg, start.m_kg, start.J_kgm2],
        bounds=([1e-3, 1e-3, 1e-6], [10.0, 10.0, 1.0]),
        xtol=1e-14,
        ftol=1e-14,
    )
    if not sol.success:
        raise RuntimeError(f"fit of the printed Sigma failed: {sol.message}")
    params = PendulumParams(M_kg=float(sol.x[0]), m_kg=float(sol.x[1]), l_m=float(l_m), J_kgm2=float(sol.x[2]))
    rows = compare_with_printed(params, g_mps2)
    return SigmaFit(
        params=params,
        residual_rel=np.asarray(sol.fun, dtype=float),
        max_abs_residual=max(abs(r.difference) for r in rows),
    )


SIGMA_PENDULUM: PendulumParams = fit_printed_sigma().params
"""Pendulum parameters whose linearisation is the printed Sigma (computed at import, see :func:`fit_printed_sigma`)."""


def accelerations(x: np.ndarray, f_base_N: float, params: PendulumParams, g_mps2: float = G_MPS2) -> np.ndarray:
    """``[r_ddot, theta_ddot]`` (m/s^2, rad/s^2) from the nonlinear §4.1 equations.

    ``x`` (4,) = ``[r, theta, r_dot, theta_dot]``; ``f_base_N`` is the horizontal force
    ``u`` on the base (N), i.e. ``-(f1 + f2)`` for hand forces f1, f2 (eq. 11).
    The 2x2 mass matrix is solved in closed form (no allocation beyond the result).
    """
    M, m, l, J = params.M_kg, params.m_kg, params.l_m, params.J_kgm2
    theta, theta_dot = x[1], x[3]
    c, s = np.cos(theta), np.sin(theta)
    m11, m12, m22 = M + m, m * l * c, J + m * l * l
    rhs1 = f_base_N + m * l * theta_dot * theta_dot * s
    rhs2 = m * l * g_mps2 * s
    det = m11 * m22 - m12 * m12
    return np.array([(m22 * rhs1 - m12 * rhs2) / det, (m11 * rhs2 - m12 * rhs1) / det])


def state_derivative(
    x: np.ndarray, f_hands_N: np.ndarray, params: PendulumParams, g_mps2: float = G_MPS2
) -> np.ndarray:
    """``x_dot`` (4,) of the nonlinear model for hand forces ``f_hands_N = [f1, f2]`` (N).

    The base force is ``-(f1 + f2)`` (eq. 11); the Jacobian at ``x = 0, f = 0`` is
    ``linearise(params)``'s ``(A, B)``.
    """
    acc = accelerations(x, -(f_hands_N[0] + f_hands_N[1]), params, g_mps2)
    return np.array([x[2], x[3], acc[0], acc[1]])
