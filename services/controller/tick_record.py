"""The controller's per-tick record while it runs; at the end it becomes a
:class:`~shared.records.ControllerRecord` (the file the harness reads)."""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import numpy as np

from services.controller.controller import ControllerOutputs
from shared.records import TIMING_FIELDS, ControllerRecord, ControllerTimingRecord
from shared.rt import TimingLog

RECORDED_OUTPUTS = tuple(f.name for f in fields(ControllerOutputs) if f.name not in ("grip_request", "phase"))
"""Array fields of ControllerOutputs kept per tick (all of them: the harness rebuilds the outputs);
:meth:`TickRecord.append` names them one by one (a loop over ``getattr`` cost twice as much)."""
if set(RECORDED_OUTPUTS) != {"tau", "rho", "u_N", "f_W_hand", "theta_hat", "p_W_base_hat", "qdd_cmd"}:
    raise RuntimeError(f"TickRecord.append does not record the outputs {RECORDED_OUTPUTS}: update it")


class TickRecord:
    """Per-tick controller outputs (every array field of ControllerOutputs), ``k``, ``t_s``, the grip
    status after the tick (``holding``), the share of authority it held and the phase: what
    :class:`handover.metrics.RunRecord` needs besides ground truth. ``capacity`` ticks, preallocated
    on the first append (appends beyond it are dropped)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.n = 0
        self.k = np.zeros(capacity, dtype=np.int64)
        self.t_s = np.zeros(capacity)
        self.holding = np.zeros((capacity, 2), dtype=bool)
        self.share = np.zeros(capacity)
        self.outputs: dict[str, np.ndarray] = {}
        self.phase: list[str] = []

    def append(
        self, k: int, t_s: float, out: ControllerOutputs, holding: tuple[bool, bool], share: float = 1.0
    ) -> None:
        """Book tick ``k`` (time ``t_s``): its outputs, the grip status after it, its share of authority."""
        i = self.n
        if i >= self.capacity:
            return
        if not self.outputs:
            self.outputs = {name: np.zeros((self.capacity, *np.shape(getattr(out, name)))) for name in RECORDED_OUTPUTS}
        self.k[i] = k
        self.t_s[i] = t_s
        o = self.outputs
        o["tau"][i], o["rho"][i], o["u_N"][i], o["f_W_hand"][i] = out.tau, out.rho, out.u_N, out.f_W_hand
        o["theta_hat"][i], o["p_W_base_hat"][i], o["qdd_cmd"][i] = out.theta_hat, out.p_W_base_hat, out.qdd_cmd
        self.holding[i] = holding
        self.share[i] = share
        self.phase.append(out.phase)
        self.n = i + 1

    def to_record(self, timing: TimingLog, **facts: Any) -> ControllerRecord:
        """The ticks so far and the timing log as the typed record; ``facts``: its other fields
        (:class:`~shared.records.ControllerRecord`: ``facts``, ``mode``, ``ticks`` ...)."""
        n = self.n
        o = self.outputs or {name: np.zeros((0, *shape)) for name, shape in _EMPTY_SHAPES.items()}
        return ControllerRecord(
            k=self.k[:n].copy(),
            t_s=self.t_s[:n].copy(),
            holding=self.holding[:n].copy(),
            phase=np.array(self.phase, dtype=str),
            tau=o["tau"][:n].copy(),
            rho=o["rho"][:n].copy(),
            u_N=o["u_N"][:n].copy(),
            f_W_hand=o["f_W_hand"][:n].copy(),
            theta_hat=o["theta_hat"][:n].copy(),
            p_W_base_hat=o["p_W_base_hat"][:n].copy(),
            qdd_cmd=o["qdd_cmd"][:n].copy(),
            share=self.share[:n].copy(),
            timing=ControllerTimingRecord(**{m: timing.values(m) for m in TIMING_FIELDS}),
            **facts,
        )


_EMPTY_SHAPES = {
    name: tuple(d for d in shape[1:] if d is not None)
    for name, shape in ControllerRecord.SHAPES.items()
    if name in RECORDED_OUTPUTS
}
"""The per-tick shape of each recorded output, for a record of no tick."""
