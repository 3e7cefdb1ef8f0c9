"""The relay along n arms (the paper's future work, §5): the base carried past a row of arms, the
stabilising force handed from each arm to the next by one n x n Double Bracket Flow whose terms follow
where the base is. No I/O.

The flow is the paper's, eq. 2, for ``n`` controllers (one per arm, the same ``K``):
``H_dot = [H, [H, N]] + [H, Omega]``, ``rho_i = H_ii``, ``H(0) = e_1 e_1'``. What changes is who sets
``N`` and ``Omega``, every tick, from the world instead of from a hand-written schedule:

* ``N = diag(m_i) / margin_scale_m``, with ``m_i`` arm ``i``'s **reach margin** where the base is now:
  the distance from the wrist centre its grasp would need (the handle's grasp point, ``tool_length_m``
  back along the approach axis) to the edge of the arm's reachable sphere about its shoulder (radius
  ``hypot(d3, a2 + hypot(a3, d4))`` of its Puma 560). ``[H, [H, N]]`` climbs ``tr(H N)``: authority
  flows to the best-placed arm, continuously, as the base moves.
* ``Omega`` couples only neighbours that both hold and have settled (``Omega_ij = omega`` for ``j = i +
  1``): an arm's row of ``H`` is zero until then, and with ``H`` a rank-one projector ``v v'`` an entry
  ``v_j = 0`` stays 0 while ``Omega``'s row ``j`` is zero (``[H, N]``'s row ``j`` is ``v_j v' (N - N_jj)``),
  so **an arm grips before its share rises above zero**, exactly.
* An arm lets go only when its share is below ``release_rho``; on its release ``H`` is projected off
  it (:meth:`~shared.dbf.DoubleBracketFlow.drop`, a jump of less than ``release_rho``).

The sequence is per arm (:data:`ARM_STATES`): the next arm in the row approaches when the base has come
within its reach (``m_i >= approach_margin_m``) and one arm holds alone; it tracks its handle, grips,
holds; the flow moves the force; the last holder lets go and retreats. The relay is done when the last
arm holds alone, every other has retreated, the base's reference has stopped and ``hold_after_retreat_s``
has passed. Every blend the flow reaches is of ``n`` copies of one ``K``, each hand applying ``rho_i u``:
:func:`relay_certificate` checks the vertex LMI over the ``n`` controllers before a run.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

from services.controller.arm_model import ArmModel
from services.controller.controller import DONE, Controller, ControllerConfig, ControllerInputs, RigGeometry
from services.controller.guard import unexpected_grip
from shared import paper
from shared.arms import Arm
from shared.dbf import DoubleBracketFlow
from shared.errors import ConfigError, DesignError
from shared.scenario import Scenario

PARKED, APPROACH, TRACK, GRIP, HOLD, RELEASE, RETREAT, AWAY = (
    "parked",
    "approach",
    "track",
    "grip",
    "hold",
    "release",
    "retreat",
    "away",
)
ARM_STATES = (PARKED, APPROACH, TRACK, GRIP, HOLD, RELEASE, RETREAT, AWAY)
"""An arm's states in the relay, in order: waiting at home; moving to a stand-off in front of its handle;
closing in on it; grip requested; holding (its share set by the flow); release requested; moving away;
away (it took its turn)."""


@dataclass(frozen=True)
class RelayConfig:
    """The relay's own settings (the rest is the :class:`ControllerConfig`'s, as with two arms)."""

    margin_scale_m: float = 0.05
    """Reach margin per unit of ``N`` (m): neighbours' margins differ by up to ~0.07 m along the path
    (0.32 m stations), so ``N``'s gaps are of the paper's order (``N = diag(0, 1)``)."""
    approach_margin_m: float = 0.16
    """The next arm sets off when its reach margin is at least this (m): with the rig's 0.32 m stations,
    about 0.3 m from its station, so it grips ~3 s later, about when the base is midway."""
    omega: float = float(paper.DBF_OMEGA[0, 1])
    """``Omega``'s entry between two settled holders (1/s): the paper's 0.02."""

    def __post_init__(self) -> None:
        if not (self.margin_scale_m > 0.0 and math.isfinite(self.margin_scale_m)):
            raise ConfigError(f"margin_scale_m must be > 0, got {self.margin_scale_m}")
        if not self.omega > 0.0:
            raise ConfigError(f"omega must be > 0 (it moves authority down the row), got {self.omega}")


@dataclass(frozen=True)
class Reach:
    """What bounds each arm's reach: ``p_W_shoulder`` (n, 3) m, ``radius_m`` (n,) m (the wrist centre's
    sphere about the shoulder), and the hand's ``tool_length_m`` beyond the wrist centre."""

    p_W_shoulder: np.ndarray
    radius_m: np.ndarray
    tool_length_m: float


class RelayController(Controller):
    """The hand-over controller for ``n`` arms in a row (module docstring). ``reach``: each arm's
    workspace; ``relay``: the relay's settings. Outputs as :class:`Controller`'s, with ``n`` rows."""

    def __init__(
        self,
        arms: tuple[ArmModel, ...],
        geometry: RigGeometry,
        scenario: Scenario,
        home_q: np.ndarray,
        config: ControllerConfig,
        reach: Reach,
        relay: RelayConfig = RelayConfig(),
    ):
        if config.switching != "dbf":
            raise ConfigError(f"the relay shares by its flow: switching must be dbf, not {config.switching!r}")
        super().__init__(arms, geometry, scenario, home_q, config)
        n = self._n
        self.relay = relay
        self.reach = reach
        self.states = [HOLD] + [PARKED] * (n - 1)
        """Each arm's state (:data:`ARM_STATES`)."""
        self.t_state = [0.0] * n
        """When each arm entered its state (s, the hand-over's clock)."""
        self._gripped = [False] * n  # gripped during the run (arm 1 holds from the start)
        self._dwells = [0.0] * n
        self._p_B_lock = np.zeros((n, 3))
        self.margins_m = np.zeros(n)
        """Each arm's reach margin at the newest tick (m, module docstring)."""
        self._N = np.zeros((n, n))
        self._Omega = np.zeros((n, n))
        self.flow = DoubleBracketFlow(np.diag(self.rho), self._N, self._Omega)
        self.handovers: list[dict] = []
        """One entry per hand-over begun: ``from``, ``to`` (arm numbers), ``t_start`` (the new holder's
        grip closed, s) and ``t_done`` (the old one's grip open, s; None while it holds)."""
        self.phase = "stabilise_1"
        self._t_last_away = 0.0
        g = self.geom
        self._c_B = np.array(
            [g.p_B_handle[i] - reach.tool_length_m * g.R_B_handle[i][:, 2] for i in range(n)]
        )  # each grasp's wrist centre in the base frame (the handle less the tool along the hand's z)
        self._radius = np.asarray(reach.radius_m, dtype=np.float64)

    # ----- the world: each arm's reach margin ---------------------------------------------------

    def _update_margins(self) -> None:
        """Each arm's margin: its sphere's radius less the distance from its shoulder to the wrist centre its
        grasp needs where the base is now (``p + R c_i``, ``c_i`` the base-frame wrist centre), all arms at once."""
        wrist = self.p_W_base + self._c_B @ self.R_W_base.T
        np.subtract(self._radius, np.linalg.norm(wrist - self.reach.p_W_shoulder, axis=1), out=self.margins_m)

    # ----- the sequence -------------------------------------------------------------------------

    def _set(self, i: int, state: str, t: float, phase: str | None = None) -> None:
        self.states[i] = state
        self.t_state[i] = t
        label = phase or f"{state}_{i + 1}"
        self._enter(label, t)

    def _may_approach(self, i: int, t: float) -> bool:
        holders = [j for j in range(self._n) if self._holding[j]]
        busy = any(s in (APPROACH, TRACK, GRIP, RELEASE) for s in self.states)
        return (
            not busy
            and len(holders) == 1
            and i == holders[0] + 1
            and t >= self.cfg.t_approach_start_s
            and self.margins_m[i] >= self.relay.approach_margin_m
        )

    def _schedule(self, t: float, inp: ControllerInputs, n_periods: int) -> tuple[Arm, bool] | None:
        """Advance every arm's state (module docstring); the one grip request due, if any."""
        cfg = self.cfg
        self._update_margins()
        request: tuple[Arm, bool] | None = None
        holders = [j for j in range(self._n) if self._holding[j]]
        for i in range(self._n):
            state, tp = self.states[i], t - self.t_state[i]
            if state == PARKED and self._may_approach(i, t):
                self._mark_start(i)
                self._set(i, APPROACH, t)
            elif state == APPROACH and tp >= cfg.approach_duration_s:
                self._set(i, TRACK, t)
                self._dwells[i] = 0.0
            elif state == TRACK and tp >= cfg.track_duration_s and request is None:
                self._dwells[i] = self._dwells[i] + n_periods * cfg.period_s if self._on_handle(i) else 0.0
                if self._dwells[i] >= cfg.grip_dwell_s:
                    self._set(i, GRIP, t)
                    self._p_B_lock[i] = self._lock_point(i)
                    request = (Arm(i), True)
            elif state == GRIP and inp.grip_closed[i]:
                self._holding[i] = True
                self._gripped[i] = True
                prev = max(j for j in holders if j != i)
                self._set(i, HOLD, t, f"switch_{prev + 1}_{i + 1}")
                self.handovers.append({"from": prev + 1, "to": i + 1, "t_start": t, "t_done": None})
            elif state == GRIP and tp > cfg.grip_timeout_s:
                self._set(i, TRACK, t - cfg.track_duration_s)  # refused or lost: track again, then retry
                self._dwells[i] = 0.0
            elif state == HOLD and request is None and self._may_release(i, t, holders):
                self._set(i, RELEASE, t)
                request = (Arm(i), False)
            elif state == RELEASE and not inp.grip_closed[i]:
                self._holding[i] = False
                self.rho[:] = np.clip(self.flow.drop(i), 0.0, 1.0)
                self._mark_start(i)
                self._set(i, RETREAT, t)
                for h in self.handovers:
                    if h["from"] == i + 1 and h["t_done"] is None:
                        h["t_done"] = t
            elif state == RETREAT and tp >= cfg.retreat_duration_s:
                self._set(i, AWAY, t, f"stabilise_{max(j for j in range(self._n) if self._holding[j]) + 1}")
                self._t_last_away = t
        last = self._n - 1
        if (
            self.phase != DONE
            and self.states[last] == HOLD
            and all(s == AWAY for s in self.states[:last])
            and t >= self.scenario.travel_s
            and t - self._t_last_away >= cfg.hold_after_retreat_s
        ):
            self._enter(DONE, t)
        return request

    def _may_release(self, i: int, t: float, holders: list[int]) -> bool:
        """Whether holder ``i`` lets go: it hands over (a holder further down the row holds beside it,
        settled, with most of the force) and its own share is below ``release_rho``."""
        others = [j for j in holders if j > i]
        return (
            bool(others)
            and self.rho[i] < self.cfg.release_rho
            and max(float(self.rho[j]) for j in others) > 0.5
            and all(self._settled(j, t) for j in others)
        )

    def _settled(self, i: int, t: float) -> bool:
        """Whether arm ``i`` holds and its grasp has settled (``settle_after_grip_s`` after it closed)."""
        return self._holding[i] and (not self._gripped[i] or t - self.t_state[i] >= self.cfg.settle_after_grip_s)

    def _update_rho(self, t: float, n_periods: int) -> None:
        """The flow's terms from the world (module docstring), then one flow step per elapsed period
        while two neighbours hold and have settled."""
        settled = [i for i in range(self._n) if self._settled(i, t)]
        N, Om = self._N, self._Omega
        N.fill(0.0)
        Om.fill(0.0)
        for i in range(self._n):
            N[i, i] = self.margins_m[i] / self.relay.margin_scale_m
        pairs = [(i, j) for i, j in itertools.pairwise(settled) if j == i + 1]
        if not pairs:
            return
        for i, j in pairs:
            Om[i, j], Om[j, i] = self.relay.omega, -self.relay.omega
        self.flow.set_terms(N, Om)
        rho = self.flow.rho
        for _ in range(n_periods):
            rho = self.flow.step(self.cfg.period_s)
        self.rho[:] = np.clip(rho, 0.0, 1.0)

    # ----- the hands -------------------------------------------------------------------------------

    def _estimate_base(self) -> None:
        """The base from the holding hands' kinematics, blended by their shares (two at most hold)."""
        holders = [i for i in range(self._n) if self._holding[i]]
        if len(holders) == 1:
            self._set_base_estimate(holders[0], holders[0], 1.0, 0.0)
            return
        i, j = holders[0], holders[-1]
        wi, wj = float(self.rho[i]), float(self.rho[j])
        if wi + wj <= 0.0:
            wi = wj = 1.0
        self._set_base_estimate(i, j, wi / (wi + wj), wj / (wi + wj))

    def _moves_with_base(self, i: int) -> bool:
        return self._holding[i] or self.states[i] == GRIP

    def _closing_lock(self, i: int) -> tuple[np.ndarray, float] | None:
        state = self.states[i]
        if state == GRIP:
            return self._p_B_lock[i], 1.0
        if state == HOLD and self._gripped[i]:
            s = (self._t_rel - self.t_state[i]) / self.cfg.settle_after_grip_s
            return (self._p_B_lock[i], 1.0 - s) if s < 1.0 else None
        return None

    def _free_target(self, i: int, tp: float) -> tuple[list, np.ndarray, list] | None:
        """As :meth:`Controller._free_target`, by arm ``i``'s own state and its time in it (not ``tp``, the
        global phase's)."""
        state, tp_i = self.states[i], self._t_rel - self.t_state[i]
        if state == APPROACH:
            return self._approach_target(i, tp_i)
        if state in (TRACK, GRIP):
            return self._track_target(i, tp_i if state == TRACK else None)
        if state in (RETREAT, AWAY):
            return self._retreat_target(i, tp_i if state == RETREAT else None)
        return None

    # ----- what the guard and the runner ask -------------------------------------------------------

    def awaited_grip(self) -> tuple[Arm, bool] | None:
        for i, state in enumerate(self.states):
            if state in (GRIP, RELEASE):
                return (Arm(i), state == GRIP)
        return None

    def grip_fault(self, grip_closed: tuple[bool, ...]) -> str:
        pending = tuple(s in (GRIP, RELEASE) for s in self.states)
        return unexpected_grip(grip_closed, tuple(self._holding), pending)

    def follow_grips(self, grip_closed: tuple[bool, ...]) -> None:
        """As :meth:`Controller.follow_grips` (a standby in shadow beside the leader, which alone grips), arm
        by arm: a grip that closed while its arm approaches or tracks is taken as this controller's grasp,
        requested at the last tick (state grip, its lock point where the hand is now; the next step holds);
        a holder's grip that opened is taken as its release (the next step retreats). Any other change
        stays a grip fault (:meth:`grip_fault`)."""
        t = self._t_rel
        for i, closed in enumerate(grip_closed):
            state = self.states[i]
            if closed and state in (APPROACH, TRACK):
                self._set(i, GRIP, t)
                self._p_B_lock[i] = self._lock_point(i)
            elif not closed and state == HOLD:
                self._set(i, RELEASE, t)


@functools.lru_cache(maxsize=8)
def relay_certificate(design: str, period_s: float, n_arms: int) -> str:
    """Why the blends of ``n_arms`` copies of design ``design``'s ``K`` at ``period_s`` are not certified
    ("" when they are): the vertex LMI over the ``n_arms`` controllers (:func:`shared.stability.certify_blend`,
    one hand per controller, every hand on the same base: the paper's Sigma with its hand column
    repeated), which covers every ``rho`` on the simplex, so every blend the flow can reach."""
    from shared.design import linear_controller
    from shared.pendulum import LinearPlant, printed_plant
    from shared.stability import certify_blend

    sigma = printed_plant()
    B = np.asarray(sigma.B)
    plant = LinearPlant(np.asarray(sigma.A), np.repeat(B[:, :1], n_arms, axis=1), np.asarray(sigma.C))
    K = linear_controller(design, period_s)
    try:
        certify_blend(plant, [K] * n_arms)
    except DesignError as exc:
        return f"the relay's blend of {n_arms} x {design} not certified: {exc}"
    return ""
