"""Authority between controller processes: the share each one holds, by the paper's Double Bracket Flow.

The paper moves the stabilising force from one hand to the other *continuously* (eqs. 1-2), with a
certificate that every blend on the way is stable (Lemma 2), instead of switching hard or letting
two controllers fight at full output ("reliable control", §1). The rig applies the same method one
level up, between two controller processes (``controller`` and ``standby``):

* **Shares**: at period ``k`` controller ``i`` holds the share ``sigma_i(k)``, applies
  ``sigma_i * tau_i`` of its own output (:class:`~shared.messages.TorqueCommand` ``share``), and the
  plant sums the commands it obeys; ``sum sigma = 1`` always.
* **A planned swap** from controller ``a`` to ``b`` begins at period ``k0`` and follows the 2x2 flow
  ``Hdot = [H,[H,N]] + [H,Omega]`` with ``H0 = diag(1, 0)`` (``a`` holds everything),
  ``N = diag(0, 1)`` (the stable equilibrium: ``b`` holds everything) and
  ``Omega = [[0, omega], [-omega, 0]]``, stepped once per control period
  (:class:`~shared.dbf.DoubleBracketFlow`, isospectral, so ``sigma_a + sigma_b = trace H = 1`` to
  rounding): ``(sigma_a, sigma_b) = (H_11, H_22)`` (:class:`SwapSchedule`). The swap is complete at
  the first period whose ``sigma_a`` is below :data:`SWAP_DONE_SHARE`; from then ``b`` holds exactly 1.
  Every controller and the plant compute the schedule alike from ``(k0, omega, period)``, so no share
  travels but the one each command carries, which the plant checks against its own.
* **The certificate** (:func:`certify_pair`): a swap is begun only when the blend of the two designs
  has a common quadratic Lyapunov function over every ``sigma`` (:func:`shared.stability.certify_blend`,
  the vertex LMI); both controllers drive the same hands through the same ``rho``, so the pair is
  certified on the paper's Sigma with its equal hand columns, controller ``i`` on column ``i``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from shared.dbf import DoubleBracketFlow
from shared.errors import ConfigError, DesignError
from shared.messages import Authority
from shared.processes import CONTROLLERS

if TYPE_CHECKING:
    from shared.config import RunConfig

SWAP_DONE_SHARE = 1e-3
"""A swap is complete at the first period whose outgoing share is below this; the incoming then holds
exactly 1 (the last step of the shares is at most this fraction of the two outputs' difference)."""
SWAP_LEAD_PERIODS = 2
"""A swap decided at the wake-up that ends period ``k`` begins at period ``k + SWAP_LEAD_PERIODS``: its
Authority is published before the readings of ``t_{k+1}`` (valid from ``k + 1``), so every controller
computes period ``k + 1`` knowing of it, and the first period with a share moved is the one after."""

CHANGE_KINDS = ("crash", "stall", "swap")
"""The kinds of a change of who commands: a failover of a gone process, a failover of a late one past
the ride-through, a planned swap (its begin and its end)."""

FAILOVER_KINDS = CHANGE_KINDS[:2]
"""The kinds of a failover (the reason of a ``failover`` event begins with its kind)."""

SHARE_TOLERANCE = 1e-9
"""How far the shares of one period may sum from 1, and a command's share from the plant's own
schedule, before the plant refuses them (the schedule is computed alike everywhere: rounding only)."""
MAX_SWAP_S = 120.0
"""A flow slower than this (``omega`` too small) is refused: a swap must end within a run."""


class SwapSchedule:
    """The shares of a swap begun at period ``k0`` with ``Omega_12 = omega`` (1/s), stepped every
    ``period_s``: :meth:`shares` ``(k) -> (sigma_from, sigma_to)``. The flow is stepped once per
    ``(omega, period_s)`` (:func:`_incoming_shares`), so a lookup per period costs nothing.
    ``done_k``: the first period at which the incoming controller holds exactly 1. Raises ConfigError
    for a flow that would not end within :data:`MAX_SWAP_S`."""

    def __init__(self, k0: int, omega: float, period_s: float) -> None:
        if k0 < 0:
            raise ConfigError(f"a swap needs k0 >= 0, got {k0}")
        self.k0, self.omega, self.period_s = k0, omega, period_s
        self._to = _incoming_shares(omega, period_s)
        self.done_k = k0 + len(self._to) - 1
        """The first period at which the incoming controller holds exactly 1."""

    @property
    def duration_s(self) -> float:
        """From the swap's first period to its completion (s)."""
        return (self.done_k - self.k0) * self.period_s

    def shares(self, k: int) -> tuple[float, float]:
        """``(sigma_from, sigma_to)`` at period ``k``: (1, 0) before ``k0``, (0, 1) from ``done_k``."""
        i = k - self.k0
        if i <= 0:
            return 1.0, 0.0
        if i >= len(self._to) - 1:
            return 0.0, 1.0
        s = self._to[i]
        return 1.0 - s, s


@functools.lru_cache(maxsize=8)
def _incoming_shares(omega: float, period_s: float) -> tuple[float, ...]:
    """The incoming share period by period from a swap's first period (0.0) to its completion (1.0):
    the flow does not depend on ``k0``, so it is stepped once per ``(omega, period_s)`` (~2,300 steps at
    the paper's Omega, ~10 ms of a loop's time: every process warms it at start-up, and a controller on
    the Zenoh thread that receives a swap of another omega). ConfigError for a flow slower than
    :data:`MAX_SWAP_S`."""
    if not omega > 0.0 or not period_s > 0.0:
        raise ConfigError(f"a swap needs omega > 0 and period_s > 0, got {omega}, {period_s}")
    flow = DoubleBracketFlow(np.diag([1.0, 0.0]), np.diag([0.0, 1.0]), np.array([[0.0, omega], [-omega, 0.0]]))
    to: list[float] = [0.0]  # at k0 the flow starts at H0
    n_max = int(MAX_SWAP_S / period_s)
    while 1.0 - to[-1] >= SWAP_DONE_SHARE:
        if len(to) > n_max:
            raise ConfigError(f"a swap with omega = {omega:g} 1/s would take longer than {MAX_SWAP_S:g} s; raise omega")
        to.append(float(flow.step(period_s)[1]))
    to[-1] = 1.0
    return tuple(to)


@functools.lru_cache(maxsize=8)
def swap_schedule(k0: int, omega: float, period_s: float) -> SwapSchedule:
    """:class:`SwapSchedule`, built once per swap (every period's lookup hits the cache)."""
    return SwapSchedule(k0, omega, period_s)


class HardSchedule:
    """The ``hard`` baseline of a swap (in-process only): ``(1, 0)`` before ``k0``, ``(0, 1)`` from it,
    done at ``k0``. ``omega`` is not used (the signature of :func:`swap_schedule`)."""

    def __init__(self, k0: int, omega: float, period_s: float) -> None:
        if k0 < 0:
            raise ConfigError(f"a swap needs k0 >= 0, got {k0}")
        self.k0, self.omega, self.period_s = k0, omega, period_s
        self.done_k: int | None = k0

    def shares(self, k: int) -> tuple[float, float]:
        return (1.0, 0.0) if k < self.k0 else (0.0, 1.0)


class BothSchedule(HardSchedule):
    """The ``both`` baseline (§1's "reliable control", in-process only): both controllers at full output
    from ``k0`` on, ``(1, 1)``, their torques summed; never done (the outgoing keeps the grips)."""

    def __init__(self, k0: int, omega: float, period_s: float) -> None:
        super().__init__(k0, omega, period_s)
        self.done_k = None

    def shares(self, k: int) -> tuple[float, float]:
        return (1.0, 0.0) if k < self.k0 else (1.0, 1.0)


Schedule = SwapSchedule | HardSchedule
"""A share schedule: ``shares(k) -> (sigma_from, sigma_to)`` and ``done_k`` (None: never done)."""


def schedule_of(mode: str) -> Callable[[int, float, float], Schedule]:
    """The share schedule of ``run.swap_mode`` ``mode`` as a function of ``(k0, omega, period_s)``: the DBF's
    :func:`swap_schedule` (the live rig's only one), or the :class:`HardSchedule` and :class:`BothSchedule`
    baselines."""
    schedules: dict[str, Callable[[int, float, float], Schedule]] = {
        "dbf": swap_schedule,
        "hard": HardSchedule,
        "both": BothSchedule,
    }
    if mode not in schedules:
        raise ConfigError(f"swap mode must be one of {', '.join(schedules)}, got {mode!r}")
    return schedules[mode]


def share_of(
    auth: Authority,
    name: str,
    epoch: int,
    k: int,
    period_s: float,
    schedule: Callable[[int, float, float], Schedule] = swap_schedule,
) -> float:
    """The share controller ``name`` (of epoch ``epoch``) holds at period ``k`` by ``auth``: the
    leader's 1 (or the outgoing share of a swap under way), the incoming controller's share of the
    swap, 0 for a standby, for another epoch of the same name (a restarted process) and for anyone else.
    ``schedule``: the swap's share schedule (:func:`schedule_of`; the live rig's is the DBF's)."""
    if name == auth.active and epoch == auth.active_epoch:
        lead = True
    elif name == auth.swap_to and auth.swap_k0 >= 0 and epoch == auth.standby_epoch:
        lead = False
    else:
        return 0.0
    if auth.swap_k0 < 0:
        return 1.0 if lead else 0.0
    s_from, s_to = schedule(auth.swap_k0, auth.omega, period_s).shares(k)
    return s_from if lead else s_to


@functools.lru_cache(maxsize=16)
def certify_pair(design_a: str, design_b: str, period_s: float) -> str:
    """Why the blend of designs ``design_a`` and ``design_b`` at ``period_s`` is not certified ("" when it
    is): a common quadratic Lyapunov matrix over every share (:func:`shared.stability.certify_blend` on
    the paper's Sigma). Cached; the first call imports cvxpy and solves the LMI (~1 s, then ~0.07 s)."""
    from shared.design import linear_controller
    from shared.pendulum import printed_plant
    from shared.stability import certify_blend

    try:
        certify_blend(printed_plant(), [linear_controller(design_a, period_s), linear_controller(design_b, period_s)])
    except DesignError as exc:
        return f"blend of {design_a} and {design_b} not certified: {exc}"
    return ""


def pair_certificate(run: RunConfig) -> str:
    """Why the blend of a run's leader and standby designs is not certified, "" when it is
    (:func:`certify_pair` of ``run.design_of`` each; the live plant refuses a swap unless ""; cached)."""
    return certify_pair(run.design_of(CONTROLLERS[0]), run.design_of(CONTROLLERS[1]), run.period_s)
