"""Controller design of §4.2: discrete LQR plus a reduced-order (Gopinath) velocity observer.

The printed controller K (``AK`` 2x2, ``BK`` 2x2, ``CK`` 1x2, ``DK`` 1x2) is a
*discrete-time* controller at the 3 ms control period of §4.3. Evidence
(:func:`interpretation_scan`, reproduced by ``tests/test_design.py``):

* ``eig(AK_printed) = 0.802, 0.745``: inside the unit circle; read as continuous
  matrices they would be unstable controller poles, and "observer poles at 0.8" only
  makes sense as z = 0.8 (a continuous observer pole at s = +0.8 is unstable).
* Re-designing with ``control.dlqr`` on the ZOH discretisation ``c2d(Sigma, T)`` with
  ``Q = diag(1000, 1, 1, 1)``, ``R = 1`` and the observer poles at z = 0.8 gives at
  ``T = 3 ms``: ``DK = [154.6, -1591.2]`` (printed ``[157.3, -1592.7]``) and
  ``eig(AK) = 0.800, 0.747`` (printed ``0.802, 0.745``), and even ``AK, BK, CK``
  element-wise within 0.3 % (same observer coordinates ``w = v_hat - L p``).
  ``T = 2 ms`` and ``5 ms`` miss ``DK`` by 48 % and 38 %; the continuous design by 92 %.

Controller shape (Definition 2 in sampled form), input ``y = [r, r + 2 l theta]`` (m),
output one hand force ``u`` (N)::

    xk[k+1] = AK xk[k] + BK y[k]
    u[k]    = CK xk[k] + DK y[k]

Sign: ``u`` is a hand force (``f1``), which pushes the base with ``-u`` (eq. 11).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from shared import paper
from shared.errors import DesignError
from shared.pendulum import LinearPlant, printed_plant

if TYPE_CHECKING:  # imported where used: the controller service runs the printed K without python-control
    import control as ct

_N_POSITIONS = 2  # r, theta: measured (through C); velocities r_dot, theta_dot are observed.


@dataclass(frozen=True)
class LinearController:
    """A sampled dynamic output-feedback controller ``[AK BK; CK DK]`` at period ``T_s`` (s).

    Shapes: ``AK`` (nk, nk), ``BK`` (nk, ny), ``CK`` (nu, nk), ``DK`` (nu, ny).
    """

    AK: np.ndarray
    BK: np.ndarray
    CK: np.ndarray
    DK: np.ndarray
    T_s: float

    def __post_init__(self) -> None:
        for name in ("AK", "BK", "CK", "DK"):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.ndim != 2 or not np.all(np.isfinite(arr)):
                raise DesignError(f"controller matrix {name} must be a finite 2-D array, got {arr!r}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        nk, ny, nu = self.AK.shape[0], self.BK.shape[1], self.CK.shape[0]
        if (
            self.AK.shape != (nk, nk)
            or self.BK.shape != (nk, ny)
            or self.CK.shape != (nu, nk)
            or self.DK.shape != (nu, ny)
        ):
            raise DesignError(
                f"inconsistent controller shapes AK{self.AK.shape} BK{self.BK.shape} "
                f"CK{self.CK.shape} DK{self.DK.shape}"
            )
        if not self.T_s > 0.0:
            raise DesignError(f"controller sample period must be > 0 s, got {self.T_s}")

    def as_statespace(self) -> ct.StateSpace:
        """The controller as a discrete-time python-control ``StateSpace`` with ``dt = T_s``."""
        import control as ct

        return ct.ss(self.AK, self.BK, self.CK, self.DK, self.T_s)

    def scaled(self, gain: float) -> LinearController:
        """The same controller with its output multiplied by ``gain`` (``CK``, ``DK`` scaled)."""
        return LinearController(self.AK, self.BK, gain * self.CK, gain * self.DK, self.T_s)


def paper_controller(T_s: float = paper.CONTROL_PERIOD_S) -> LinearController:
    """K1 = K2 as printed in §4.2, read as a discrete-time controller at ``T_s`` (default 3 ms)."""
    return LinearController(paper.AK_PRINTED, paper.BK_PRINTED, paper.CK_PRINTED, paper.DK_PRINTED, T_s)


def discretise(plant: LinearPlant, T_s: float) -> ct.StateSpace:
    """ZOH discretisation of the plant at ``T_s`` (s) with ``control.c2d``."""
    import control as ct

    if not T_s > 0.0:
        raise DesignError(f"sample period must be > 0 s, got {T_s}")
    return ct.c2d(plant.as_statespace(), T_s, method="zoh")


def lqr_gain(
    plant: LinearPlant,
    T_s: float | None,
    state_weights: Sequence[float] = paper.LQR_STATE_WEIGHTS,
    input_weight: float = paper.LQR_INPUT_WEIGHT,
    input_column: int = 0,
) -> np.ndarray:
    """LQR state-feedback gain ``K`` (1, 4) for one hand force, ``u = -K x`` (§4.2 weights).

    ``T_s`` None: continuous ``control.lqr``; otherwise ``control.dlqr`` on ``c2d(plant, T_s)``
    with the cost ``sum_k x'Qx + u'Ru`` (Q, R used per sample as printed).
    """
    import control as ct

    Q = np.diag(np.asarray(state_weights, dtype=float))
    R = np.array([[float(input_weight)]])
    b = plant.B[:, [input_column]]
    try:
        if T_s is None:
            K, _, _ = ct.lqr(plant.A, b, Q, R)
        else:
            sysd = discretise(LinearPlant(plant.A, b, plant.C), T_s)
            K, _, _ = ct.dlqr(sysd.A, sysd.B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(
            f"LQR design failed (is the plant stabilisable from hand {input_column + 1}?): {exc}"
        ) from exc
    return np.asarray(K, dtype=float)


def observer_controller(
    plant: LinearPlant,
    K: np.ndarray,
    T_s: float | None,
    observer_pole: float,
    input_column: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """LQR gain ``K`` combined with a reduced-order (Gopinath) observer of the velocities.

    Partition ``x = [p; v]`` with positions ``p = [r, theta]`` recovered from
    ``y = C_p p`` and velocities ``v`` observed. In discrete time (``x+ = Ad x + Bd u``)
    the observer state ``w = v_hat - L p`` obeys

    .. math::

        w^+ = F w + (F L + A_{21} - L A_{11}) p + G u, \\quad F = A_{22} - L A_{12},\\;
        G = B_2 - L B_1,

    with ``eig(F)`` all at ``observer_pole`` (z-plane). The continuous version (``T_s``
    None) has the same form with ``d/dt`` and the continuous A, B (pole in the s-plane).
    Substituting ``u = -K_p p - K_v (w + L p)`` gives the controller from ``y``.

    Returns ``(AK, BK, CK, DK)`` with shapes (2, 2), (2, 2), (1, 2), (1, 2).
    """
    b = plant.B[:, [input_column]]
    if T_s is None:
        Ad, Bd = plant.A, b
    else:
        sysd = discretise(LinearPlant(plant.A, b, plant.C), T_s)
        Ad, Bd = sysd.A, sysd.B
    n = _N_POSITIONS
    A11, A12, A21, A22 = Ad[:n, :n], Ad[:n, n:], Ad[n:, :n], Ad[n:, n:]
    B1, B2 = Bd[:n], Bd[n:]
    n_v = A22.shape[0]
    import control as ct

    # place() (scipy place_poles) accepts a pole repeated up to rank(A12) = 2 times.
    L = np.asarray(ct.place(A22.T, A12.T, [observer_pole] * n_v), dtype=float).T
    F = A22 - L @ A12
    G = B2 - L @ B1
    Kp, Kv = K[:, :n], K[:, n:]
    AK = F - G @ Kv
    BK_p = F @ L + A21 - L @ A11 - G @ (Kp + Kv @ L)
    CK = -Kv
    DK_p = -(Kp + Kv @ L)
    Cp_inv = np.linalg.inv(plant.C[:, :n])  # y -> p; C has no velocity columns (§4.1)
    return AK, BK_p @ Cp_inv, CK, DK_p @ Cp_inv


def closed_loop(
    plant: LinearPlant, controller: LinearController, rho: Sequence[float] | np.ndarray | None = None
) -> np.ndarray:
    """Sampled closed loop ``A_cl`` (n + nk square) of the plant (ZOH at ``controller.T_s``) and K.

    The single controller output ``u`` is shared between the hands as ``f_i = rho_i u``
    (default ``rho = (1, 0)``: arm 1 alone), i.e. the effective input vector is ``B rho``.
    With the paper's equal B columns and ``sum rho = 1`` this is eq. 7 in sampled form:

    .. math::

        A_{cl} = \\begin{bmatrix} A_d + b_d D_K C & b_d C_K \\\\ B_K C & A_K \\end{bmatrix}
    """
    rho_v = np.array([1.0] + [0.0] * (plant.B.shape[1] - 1) if rho is None else rho, dtype=float)
    if rho_v.shape != (plant.B.shape[1],):
        raise DesignError(f"rho must have {plant.B.shape[1]} entries, got {rho_v.shape}")
    sysd = discretise(plant, controller.T_s)
    bd = sysd.B @ rho_v.reshape(-1, 1)
    C = plant.C
    return np.block(
        [
            [sysd.A + bd @ controller.DK @ C, bd @ controller.CK],
            [controller.BK @ C, controller.AK],
        ]
    )


def spectral_radius(A: np.ndarray) -> float:
    """``max |eig(A)|``; a sampled loop is asymptotically stable iff this is < 1."""
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def redesign_controller(
    T_s: float = paper.CONTROL_PERIOD_S,
    plant: LinearPlant | None = None,
    state_weights: Sequence[float] = paper.LQR_STATE_WEIGHTS,
    input_weight: float = paper.LQR_INPUT_WEIGHT,
    observer_pole: float = paper.OBSERVER_POLE,
    input_column: int = 0,
    verify_plant: LinearPlant | None = None,
) -> LinearController:
    """The §4.2 recipe re-run: dlqr on ``c2d(plant, T_s)`` + reduced observer with poles at z = 0.8.

    ``plant`` (design model) defaults to the printed Sigma; the closed loop is checked
    on ``verify_plant`` (default: the design model), e.g. the linearisation of the
    physical parameters. Raises ``DesignError`` if the LQR fails, the observer pole is
    outside the unit circle, or the sampled closed loop (:func:`closed_loop`, hand
    ``input_column`` alone) is not asymptotically stable.
    """
    plant = printed_plant() if plant is None else plant
    verify_plant = plant if verify_plant is None else verify_plant
    if not abs(observer_pole) < 1.0:
        raise DesignError(f"observer pole z = {observer_pole} is not inside the unit circle")
    K = lqr_gain(plant, T_s, state_weights, input_weight, input_column)
    AK, BK, CK, DK = observer_controller(plant, K, T_s, observer_pole, input_column)
    controller = LinearController(AK, BK, CK, DK, T_s)
    rho = np.zeros(plant.B.shape[1])
    rho[input_column] = 1.0
    radius = spectral_radius(closed_loop(verify_plant, controller, rho))
    if not radius < 1.0:
        raise DesignError(
            f"re-designed controller does not stabilise the verification plant at T = {T_s} s "
            f"(closed-loop spectral radius {radius:.6f} >= 1)"
        )
    return controller


SLOW_WEIGHTS: tuple[tuple[float, float, float, float], float, float] = ((0.01, 1.0, 0.01, 1000.0), 0.1, 0.75)
"""The ``slow`` design's LQR state weights, input weight and observer pole: a very slow base-position
mode (spectral radius 0.9995), found by a search for a design stable alone whose blend with another is
not (a 91 % ``slow`` / 9 % ``paper`` blend has spectral radius 1.0002)."""


def linear_controller(design: str, T_s: float = paper.CONTROL_PERIOD_S) -> LinearController:
    """The controller of design ``design`` (:data:`shared.config.DESIGNS`) at ``T_s``: ``paper`` (the printed
    K), ``redesign`` (the §4.2 recipe at ``T_s``) or ``slow`` (:data:`SLOW_WEIGHTS`). DesignError otherwise."""
    if design == "paper":
        return paper_controller(T_s)
    if design == "redesign":
        return redesign_controller(T_s)
    if design == "slow":
        weights, input_weight, pole = SLOW_WEIGHTS
        return redesign_controller(T_s, state_weights=weights, input_weight=input_weight, observer_pole=pole)
    raise DesignError(f"unknown design {design!r}; the designs: paper, redesign, slow")


def frequency_grid(T_s: float, n_points: int = 200, w_min_rad_s: float = 0.01) -> np.ndarray:
    """Log-spaced angular frequencies (rad/s) from ``w_min_rad_s`` to just below Nyquist ``pi / T_s``."""
    return np.logspace(np.log10(w_min_rad_s), np.log10(0.999 * np.pi / T_s), n_points)


def frequency_response_difference(a: LinearController, b: LinearController, n_points: int = 200) -> np.ndarray:
    """Max over a log grid of ``| |K_a(e^{jwT})| - |K_b(e^{jwT})| | / |K_b(e^{jwT})|`` per channel.

    Returns shape (nu, ny). Both controllers must share ``T_s``.
    """
    if a.T_s != b.T_s:
        raise DesignError(f"controllers have different sample periods {a.T_s} and {b.T_s}")
    z = np.exp(1j * frequency_grid(a.T_s, n_points) * a.T_s)
    mag_a = np.abs(a.as_statespace()(z))
    mag_b = np.abs(b.as_statespace()(z))
    return np.max(np.abs(mag_a - mag_b) / mag_b, axis=-1)


@dataclass(frozen=True)
class InterpretationRow:
    """One candidate reading of the printed K: the design at ``T_s`` (None = continuous)."""

    T_s: float | None
    DK: np.ndarray
    eig_AK: np.ndarray
    dk_rel_error: float
    """Max over elements of ``|DK - DK_printed| / |DK_printed|``."""
    eig_error: float
    """Max distance between sorted ``eig(AK)`` and sorted printed ``eig(AK)``."""


def _sorted_eigs(A: np.ndarray) -> np.ndarray:
    e = np.linalg.eigvals(A)
    return e[np.lexsort((e.imag, e.real))]


def interpretation_scan(
    T_values: Sequence[float] = (0.001, 0.002, 0.003, 0.004, 0.005, 0.01, 0.02),
    include_continuous: bool = True,
) -> list[InterpretationRow]:
    """Re-design with the §4.2 recipe for each candidate period and compare with the printed K.

    The continuous candidate uses ``control.lqr`` and an s-plane observer pole at
    ``-OBSERVER_POLE`` (the only stable reading of "poles at 0.8" in continuous time).
    """
    plant = printed_plant()
    eig_printed = _sorted_eigs(paper.AK_PRINTED)
    candidates: list[float | None] = ([None] if include_continuous else []) + list(T_values)
    rows = []
    for T_s in candidates:
        K = lqr_gain(plant, T_s)
        pole = -paper.OBSERVER_POLE if T_s is None else paper.OBSERVER_POLE
        AK, _, _, DK = observer_controller(plant, K, T_s, pole)
        eig = _sorted_eigs(AK)
        rows.append(
            InterpretationRow(
                T_s=T_s,
                DK=DK,
                eig_AK=eig,
                dk_rel_error=float(np.max(np.abs(DK - paper.DK_PRINTED) / np.abs(paper.DK_PRINTED))),
                eig_error=float(np.max(np.abs(eig - eig_printed))),
            )
        )
    return rows


def best_sample_period(rows: Sequence[InterpretationRow]) -> float | None:
    """The candidate period whose design matches the printed ``DK`` best (None = continuous)."""
    return min(rows, key=lambda r: r.dk_rel_error).T_s


@dataclass(frozen=True)
class ComparisonRow:
    """One line of the paper-vs-redesign table: a quantity, its two values and their difference."""

    quantity: str
    paper: float
    redesign: float

    @property
    def relative_difference(self) -> float:
        return (self.redesign - self.paper) / abs(self.paper) if self.paper != 0.0 else float("inf")


def comparison_table(T_s: float = paper.CONTROL_PERIOD_S) -> list[ComparisonRow]:
    """Paper's K vs. re-design at ``T_s``: DK, eig(AK), DC gain, closed-loop spectral radius.

    The frequency-response rows compare |K| over the log grid: ``paper`` is NaN (not applicable),
    ``redesign`` the max relative difference (per channel) from :func:`frequency_response_difference`.
    """
    plant = printed_plant()
    k_paper = paper_controller(T_s)
    k_re = redesign_controller(T_s)
    rows = [ComparisonRow(f"DK[{j}]", float(k_paper.DK[0, j]), float(k_re.DK[0, j])) for j in range(2)]
    eig_p, eig_r = _sorted_eigs(k_paper.AK), _sorted_eigs(k_re.AK)
    rows += [ComparisonRow(f"|eig AK|[{i}]", float(abs(eig_p[i])), float(abs(eig_r[i]))) for i in range(2)]
    dc_p = k_paper.as_statespace().dcgain()
    dc_r = k_re.as_statespace().dcgain()
    rows += [ComparisonRow(f"DC gain[{j}]", float(np.ravel(dc_p)[j]), float(np.ravel(dc_r)[j])) for j in range(2)]
    fr = frequency_response_difference(k_re, k_paper)
    rows += [ComparisonRow(f"max rel |K(e^jwT)| diff[{j}]", float("nan"), float(fr[0, j])) for j in range(2)]
    rows.append(
        ComparisonRow(
            "closed-loop spectral radius",
            spectral_radius(closed_loop(plant, k_paper)),
            spectral_radius(closed_loop(plant, k_re)),
        )
    )
    return rows
