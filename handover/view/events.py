"""What a viewer tells of the rig beyond its plots: the events its messages show, and the measured
internal force. No viewer is imported here: ``handover view`` (Rerun) and the Foxglove server
(:mod:`handover.view.foxglove_server`) both read the rig through :class:`RigEvents`.

Events, each ``(text, level)`` with level ``INFO`` or ``WARN``: the controller's phase changes and safe
states (``ControllerState``), deadline overruns (``ControllerTiming``), the plant's watchdog engaging
and releasing (``PlantFault``), a gripper closing or opening or a refused grip (``GripStatus``).
"""

from __future__ import annotations

import numpy as np

from shared.arms import Arm
from shared.messages import ControllerState, ControllerTiming, GripStatus, GroundTruth, Message, PlantFault

Event = tuple[str, str]
"""One line of the event log: ``(text, level)``."""


def internal_force_N(f_W_hand: np.ndarray, rho: np.ndarray, i: int = 0, j: int = 1) -> float:
    """|f_int| (N) between hands ``i`` and ``j`` of hand forces ``f_W_hand`` (n, 3) N with weights ``rho``
    (n,): ``f_i - s (f_i + f_j)``, horizontal part, ``s = rho_i`` of the paper's two arms and
    ``rho_i / (rho_i + rho_j)`` of a pair of the relay's (as :func:`handover.metrics.pair_internal_force`)."""
    fi, fj = f_W_hand[i, :2], f_W_hand[j, :2]
    s = rho[i] if rho.shape[0] == 2 else rho[i] / max(rho[i] + rho[j], 1e-12)
    return float(np.linalg.norm(fi - s * (fi + fj)))


class RigEvents:
    """The little state the events need (last phase, fault, watchdog, grips, the controller's rho):
    :meth:`of` a message gives its events; :meth:`internal_force` the measured one while both hold."""

    def __init__(self) -> None:
        self.phase: str | None = None
        self.fault = ""
        self.watchdog: bool | None = None
        self.grips: dict[Arm, bool] = {}
        self.rho: np.ndarray | None = None
        """The controller's newest rho (None before its first state)."""

    def of(self, msg: Message) -> list[Event]:
        """The events ``msg`` shows (none for a type without events)."""
        if isinstance(msg, ControllerState):
            return self._state(msg)
        if isinstance(msg, ControllerTiming):
            overruns = int(np.count_nonzero(msg.overrun))
            if overruns:
                return [(f"{overruns} deadline overrun(s) in ticks {int(msg.tick[0])}..{int(msg.tick[-1])}", "WARN")]
            return []
        if isinstance(msg, PlantFault):
            return self._plant_fault(msg)
        if isinstance(msg, GripStatus):
            return self._grip(msg)
        return []

    def _state(self, msg: ControllerState) -> list[Event]:
        self.rho = msg.rho
        out = []
        if msg.phase != self.phase:
            out.append((f"phase {msg.phase} (rho1 {msg.rho[0]:.3f})", "INFO"))
            self.phase = msg.phase
        if msg.fault != self.fault:
            out.append((f"safe state: {msg.fault}", "WARN") if msg.fault else ("safe state left", "INFO"))
            self.fault = msg.fault
        return out

    def _plant_fault(self, msg: PlantFault) -> list[Event]:
        out = []
        if msg.watchdog_engaged != self.watchdog:
            if self.watchdog is not None or msg.watchdog_engaged:
                state = "engaged" if msg.watchdog_engaged else "released"
                out.append((f"plant watchdog {state}: {msg.reason}", "WARN" if msg.watchdog_engaged else "INFO"))
            self.watchdog = msg.watchdog_engaged
        return out

    def _grip(self, msg: GripStatus) -> list[Event]:
        if self.grips.get(msg.arm) == msg.closed:
            return []
        self.grips[msg.arm] = msg.closed
        refused = "" if msg.accepted else f" (refused: {msg.reason})"
        return [(f"{msg.arm} gripper {'closed' if msg.closed else 'open'}{refused}", "INFO")]

    def internal_force(self, msg: GroundTruth) -> float | None:
        """The measured |f_int| (N): the plant's hand forces on the base (its evaluation key) with the
        controller's newest rho, while two grippers are closed (as the paper measures it; the relay's pair
        that shares); None otherwise."""
        holders = sorted(int(arm) for arm, closed in self.grips.items() if closed)
        if self.rho is None or len(holders) != 2 or self.rho.shape[0] != msg.f_W_hand.shape[0]:
            return None
        return internal_force_N(msg.f_W_hand, self.rho, *holders)
