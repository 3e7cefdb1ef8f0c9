"""What a viewer tells of the rig beyond its plots: the events its messages show, and the measured
internal force. No viewer is imported here: ``handover view`` (Rerun) and the Foxglove server
(:mod:`handover.view.foxglove_server`) both read the rig through :class:`RigEvents`.

Events, each ``(text, level)`` with level ``INFO`` or ``WARN``: the controller's phase changes and safe
states (``ControllerState``), deadline overruns (``ControllerTiming``), the plant's watchdog engaging
and releasing (``PlantFault``), a gripper closing or opening or a refused grip (``GripStatus``).
"""

from __future__ import annotations

import numpy as np

from shared.arms import ARMS, Arm
from shared.messages import ControllerState, ControllerTiming, GripStatus, GroundTruth, Message, PlantFault

Event = tuple[str, str]
"""One line of the event log: ``(text, level)``."""


def internal_force_N(f_W_hand: np.ndarray, rho: np.ndarray) -> float:
    """|f_int| (N) of hand forces ``f_W_hand`` (2, 3) N with weights ``rho`` (2,): ``f_1 - rho_1 (f_1 + f_2)``,
    horizontal part (as :func:`handover.metrics.internal_force`)."""
    f1, f2 = f_W_hand[0, :2], f_W_hand[1, :2]
    return float(np.linalg.norm(f1 - rho[0] * (f1 + f2)))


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
        controller's newest rho, while both grippers are closed (as the paper measures it); None otherwise."""
        if self.rho is None or not all(self.grips.get(arm) for arm in ARMS):
            return None
        return internal_force_N(msg.f_W_hand, self.rho)
