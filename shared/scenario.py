"""The two experiments of §4.3, the base standing still and the base moving at 3 cm/s, and the
relay along n arms (the paper's future work, §5).

A scenario is the task given to the controller (the base reference) and the
duration budget of a run; it carries no physics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared import paper
from shared.errors import ConfigError


@dataclass(frozen=True)
class Scenario:
    """Base reference ``p_W_ref(t) = p_W_start + v_W * min(t, t_stop)`` and the run's time budget;
    ``t_stop`` = :attr:`travel_s` (never, when ``travel_m`` is None)."""

    name: str
    v_W_base_mps: tuple[float, float, float]
    p_W_offset_start_m: tuple[float, float, float]
    """Offset of the reference at t = 0 from the base's nominal position (m, world)."""
    max_duration_s: float = 40.0
    travel_m: float | None = None
    """How far the reference travels before it stops (m); None: it never stops."""

    @property
    def travel_s(self) -> float:
        """When the reference stops (s): ``travel_m / |v|``; inf when it never does."""
        speed = float(np.linalg.norm(self.v_W_base_mps))
        return float("inf") if self.travel_m is None or speed == 0.0 else self.travel_m / speed

    def reference(self, t_s: float, p_W_nominal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Base reference position (3,) and velocity (3,) at time ``t_s`` (world, m and m/s)."""
        v = np.asarray(self.v_W_base_mps)
        t_stop = self.travel_s
        if t_s >= t_stop:
            return p_W_nominal + np.asarray(self.p_W_offset_start_m) + v * t_stop, np.zeros(3)
        return p_W_nominal + np.asarray(self.p_W_offset_start_m) + v * t_s, v


# Moving along y, across the line joining the two arms, from 20 cm to one side of the nominal
# position: 3 cm/s over a ~16 s hand-over covers ~48 cm, which keeps both hands within reach.
SCENARIOS: dict[str, Scenario] = {
    "stopped": Scenario("stopped", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    "moving": Scenario("moving", (0.0, paper.BASE_SPEED_MOVING_MPS, 0.0), (0.0, -0.2, 0.0)),
}


RELAY_STATION_SPACING_M = 0.32
"""The relay's distance between neighbouring arms along the path (m): three arms carry the base 0.64 m,
each holding it over about +/- 0.2 m of its own station, inside the +/- 0.28 m the two-arm moving run
already covers."""

RELAY_SETTLE_S = 12.0
"""The relay's time budget beyond its travel (s): the last hand-over's switch, the release, the retreat
and the final hold happen around and after the base stops."""


def relay_scenario(n_arms: int, station_spacing_m: float) -> Scenario:
    """The relay along ``n_arms`` stations ``station_spacing_m`` apart (:class:`shared.rig.RigParams`'s
    ``relay`` layout, centred on ``y = 0``): the base starts in front of arm 1's station and travels
    along +y at the paper's 3 cm/s to arm ``n_arms``'s, ``(n_arms - 1) * station_spacing_m``, where it
    stops."""
    travel = (n_arms - 1) * station_spacing_m
    speed = paper.BASE_SPEED_MOVING_MPS
    return Scenario(
        "relay",
        (0.0, speed, 0.0),
        (0.0, -0.5 * travel, 0.0),
        max_duration_s=travel / speed + RELAY_SETTLE_S,
        travel_m=travel,
    )


SCENARIO_NAMES = (*SCENARIOS, "relay")
"""Every scenario a run may name: :data:`SCENARIOS` and the relay (:func:`relay_scenario`, which
depends on the number of arms)."""


def scenario(name: str) -> Scenario:
    """The named scenario; a ConfigError lists the valid names."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ConfigError(f"unknown scenario {name!r}; choose one of {sorted(SCENARIOS)}") from None
