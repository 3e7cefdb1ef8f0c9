"""Stability certificate of the blended closed loop (eq. 7, Definition 3, Lemma 2) in sampled form.

Every controller here is sampled (``shared.design.LinearController``), so quadratic stability
(Definition 3, stated in the paper for continuous time) becomes its discrete-time
counterpart: a common ``P = P^T > 0`` with

.. math::

    A_{cl}(\\rho)^T P A_{cl}(\\rho) - P < 0 \\quad \\forall \\rho \\in \\text{simplex}.

Blend of ``n`` controllers, each with its own state, controller ``i`` driving hand ``i``
with ``f_i = rho_i u_i`` (column ``i`` of B; ZOH plant ``Ad, Bd`` at the common ``T_s``)::

    A_cl(rho) = [ Ad + sum_i rho_i b_i DK_i C | rho_1 b_1 CK_1 ... rho_n b_n CK_n ]
                [ BK_1 C                      | AK_1                            ]
                [   ...                       |        ...                      ]
                [ BK_n C                      |                        AK_n     ]

``A_cl`` is affine in ``rho``. By the Schur complement the condition is equivalent to
``[[P, A^T P], [P A, P]] > 0``, which is affine in ``A``; so if it holds strictly at the
vertices of the simplex (one controller alone) it holds for every convex combination.
For identical controllers with merged states (eq. 7 proper) and the paper's equal B
columns, ``A_cl`` does not depend on ``rho`` at all, and one discrete Lyapunov
equation is the whole certificate (Lemma 2).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import scipy.linalg

from shared.design import LinearController, closed_loop, discretise, spectral_radius
from shared.errors import DesignError
from shared.pendulum import LinearPlant


@dataclass(frozen=True)
class LyapunovCertificate:
    """A common quadratic Lyapunov matrix for the blended closed loop, verified numerically.

    ``P`` (ns, ns); ``min_eig_P`` > 0; ``max_lmi_eig_vertices`` and ``max_lmi_eig_grid`` are
    the largest eigenvalues of ``A_cl^T P A_cl - P`` over the simplex vertices and over a
    grid of ``rho`` between them (both < 0); ``max_spectral_radius_grid`` the largest
    ``max |eig A_cl(rho)|`` on that grid; ``solver_status`` is cvxpy's status or
    ``"lyapunov"`` for the closed-form (identical-controller) case.
    """

    P: np.ndarray
    min_eig_P: float
    max_lmi_eig_vertices: float
    max_lmi_eig_grid: float
    max_spectral_radius_grid: float
    solver_status: str


def blended_closed_loop(
    plant: LinearPlant, controllers: Sequence[LinearController], rho: Sequence[float]
) -> np.ndarray:
    """``A_cl(rho)`` (module docstring) for ``n`` controllers with separate states, shape (nx + sum nk,)*2."""
    rho_v = np.asarray(rho, dtype=float)
    n = len(controllers)
    if n == 0 or n > plant.B.shape[1]:
        raise DesignError(f"need 1..{plant.B.shape[1]} controllers (one per hand), got {n}")
    if rho_v.shape != (n,):
        raise DesignError(f"rho must have {n} entries, got shape {rho_v.shape}")
    T_s = controllers[0].T_s
    if any(k.T_s != T_s for k in controllers):
        raise DesignError("all blended controllers must share one sample period")
    sysd = discretise(plant, T_s)
    C = plant.C
    nx = plant.A.shape[0]
    sizes = [k.AK.shape[0] for k in controllers]
    ns = nx + sum(sizes)
    A_cl = np.zeros((ns, ns))
    A_cl[:nx, :nx] = sysd.A
    offset = nx
    for i, (k, nk) in enumerate(zip(controllers, sizes)):
        b_i = sysd.B[:, [i]]
        A_cl[:nx, :nx] += rho_v[i] * (b_i @ k.DK @ C)
        A_cl[:nx, offset : offset + nk] = rho_v[i] * (b_i @ k.CK)
        A_cl[offset : offset + nk, :nx] = k.BK @ C
        A_cl[offset : offset + nk, offset : offset + nk] = k.AK
        offset += nk
    return A_cl


def simplex_grid(n: int, points_per_edge: int) -> np.ndarray:
    """``rho`` values on the simplex (rows sum to 1): vertices and ``points_per_edge`` per edge.

    For ``n = 2`` this is the segment ``rho1 = 0 .. 1``; for larger ``n`` the grid covers
    every edge and the barycentre.
    """
    eye = np.eye(n)
    rows = [eye[i] for i in range(n)]
    s = np.linspace(0.0, 1.0, points_per_edge + 2)[1:-1]
    for i in range(n):
        for j in range(i + 1, n):
            rows += [(1 - t) * eye[i] + t * eye[j] for t in s]
    if n > 2:
        rows.append(np.full(n, 1.0 / n))
    return np.array(rows)


def _lmi_max_eig(A: np.ndarray, P: np.ndarray) -> float:
    M = A.T @ P @ A - P
    return float(np.max(np.linalg.eigvalsh(0.5 * (M + M.T))))


def _verify(
    P: np.ndarray, vertices: Sequence[np.ndarray], grid: Sequence[np.ndarray], status: str
) -> LyapunovCertificate:
    P = 0.5 * (P + P.T)
    min_eig = float(np.min(np.linalg.eigvalsh(P)))
    cert = LyapunovCertificate(
        P=P,
        min_eig_P=min_eig,
        max_lmi_eig_vertices=max(_lmi_max_eig(A, P) for A in vertices),
        max_lmi_eig_grid=max(_lmi_max_eig(A, P) for A in grid),
        max_spectral_radius_grid=max(spectral_radius(A) for A in grid),
        solver_status=status,
    )
    if not (cert.min_eig_P > 0.0 and cert.max_lmi_eig_vertices < 0.0 and cert.max_lmi_eig_grid < 0.0):
        raise DesignError(
            "Lyapunov certificate failed verification: "
            f"min eig P = {cert.min_eig_P:.3e}, max eig(A'PA - P) at vertices = "
            f"{cert.max_lmi_eig_vertices:.3e}, on the rho grid = {cert.max_lmi_eig_grid:.3e}"
        )
    return cert


def certify_identical(
    plant: LinearPlant, controller: LinearController, grid_points: int = 21, Q: np.ndarray | None = None
) -> LyapunovCertificate:
    """Lemma 2 for ``n = 2`` identical controllers: ``P`` from ``A^T P A - P = -Q`` (default ``Q = I``).

    Uses eq. 7 with merged controller state and ``f_i = rho_i u`` (``shared.design.closed_loop``).
    Raises ``DesignError`` if the single loop is not stable or ``P`` fails verification on
    the ``rho`` grid.
    """
    n_hands = plant.B.shape[1]
    vertices = [closed_loop(plant, controller, np.eye(n_hands)[i]) for i in range(n_hands)]
    radius = max(spectral_radius(A) for A in vertices)
    if not radius < 1.0:
        raise DesignError(
            f"the controller alone does not stabilise the plant (spectral radius {radius:.6f} >= 1); "
            "no Lyapunov matrix exists"
        )
    A0 = vertices[0]
    Q = np.eye(A0.shape[0]) if Q is None else Q
    P = scipy.linalg.solve_discrete_lyapunov(A0.T, Q)
    grid = [closed_loop(plant, controller, r) for r in simplex_grid(n_hands, grid_points)]
    return _verify(P, vertices, grid, "lyapunov")


def certify_blend(
    plant: LinearPlant,
    controllers: Sequence[LinearController],
    decay_margin: float = 1e-4,
    grid_points: int = 21,
    solver: str = "CLARABEL",
) -> LyapunovCertificate:
    """A common ``P`` for the blend of (possibly different) controllers, by LMIs solved with cvxpy.

    Solves: minimise ``t`` s.t. ``I <= P <= t I`` and, at every vertex ``A_v``,
    ``A_v^T P A_v <= (1 - decay_margin) P``, which certifies (Schur argument in the module
    docstring) ``x' P x`` decreasing by at least the factor ``1 - decay_margin`` per
    sample for every frozen ``rho`` and for any ``rho(t)`` on the simplex. The result is
    checked on a grid of ``simplex_grid(n, grid_points)``.

    Raises ``DesignError`` naming the cause: a controller that does not stabilise the
    plant alone (a vertex), or an infeasible LMI (no common quadratic Lyapunov function).
    """
    n = len(controllers)
    eye_n = np.eye(n)
    vertices = [blended_closed_loop(plant, controllers, eye_n[i]) for i in range(n)]
    for i, A in enumerate(vertices):
        radius = spectral_radius(A)
        if not radius < 1.0:
            raise DesignError(
                f"controller {i + 1} alone does not stabilise the plant "
                f"(vertex rho = e{i + 1}, spectral radius {radius:.6f} >= 1): the pair is not jointly stabilising"
            )
    grid_rho = simplex_grid(n, grid_points)
    grid = [blended_closed_loop(plant, controllers, r) for r in grid_rho]
    worst = int(np.argmax([spectral_radius(A) for A in grid]))
    worst_radius = spectral_radius(grid[worst])
    if not worst_radius < 1.0:
        raise DesignError(
            f"the blend is unstable at rho = {np.round(grid_rho[worst], 4).tolist()} "
            f"(spectral radius {worst_radius:.6f} >= 1) although every controller stabilises alone: "
            "the controllers are not jointly stabilising"
        )
    # Balance first: the loop mixes metres, radians and controller states and is sampled
    # fast (spectral radius ~0.99), so P is ill-conditioned (cond ~1e6) in natural
    # coordinates and interior-point solvers stall. In coordinates x = T z, with
    # T^{-T} T^{-1} the mean of the vertices' Lyapunov solutions, the LMI is well scaled.
    ns = vertices[0].shape[0]
    eye = np.eye(ns)
    P0 = np.mean([scipy.linalg.solve_discrete_lyapunov(A.T, eye) for A in vertices], axis=0)
    L0 = np.linalg.cholesky(0.5 * (P0 + P0.T))  # P0 = L0 L0^T, T = L0^{-T}
    T = np.linalg.inv(L0.T)
    vertices_z = [L0.T @ A @ T for A in vertices]
    Pz = cp.Variable((ns, ns), symmetric=True)
    t = cp.Variable()
    constraints = [Pz >> eye, Pz << t * eye]
    for Az in vertices_z:
        lmi = Az.T @ Pz @ Az - (1.0 - decay_margin) * Pz
        constraints.append(0.5 * (lmi + lmi.T) << 0)
    problem = cp.Problem(cp.Minimize(t), constraints)
    try:
        # "optimal_inaccurate" is accepted here because _verify re-checks P in double precision.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Solution may be inaccurate")
            problem.solve(solver=solver)
    except cp.error.SolverError as exc:
        raise DesignError(f"LMI solver {solver} failed: {exc}") from exc
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or Pz.value is None:
        raise DesignError(
            f"no common quadratic Lyapunov matrix found (LMI status {problem.status!r}) with decay margin "
            f"{decay_margin}: quadratic stability over the simplex is not certified"
        )
    T_inv = L0.T
    P = T_inv.T @ Pz.value @ T_inv
    return _verify(P, vertices, grid, str(problem.status))
