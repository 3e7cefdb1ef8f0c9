"""The controller's per-tick record while it runs: :class:`ControllerLog`, the one place its record
arrays are filled (the tick table of :data:`~shared.records.TICK_OUTPUTS` and the timing log); at the
end it becomes a :class:`~shared.records.ControllerRecord` (the file the harness reads)."""

from __future__ import annotations

from operator import attrgetter
from typing import Any

import numpy as np

from services.controller.controller import ControllerOutputs
from shared.records import OUTPUT_NAMES, TICK_OUTPUTS, TIMING_FIELDS, ControllerRecord, ControllerTimingRecord
from shared.rt import TimingLog


class TickRecord:
    """Per-tick controller outputs (every column of :data:`~shared.records.TICK_OUTPUTS`, under its
    name), ``k``, ``t_s``, the grip status after the tick (``holding``), the share of authority it
    held and the phase: what :class:`handover.metrics.RunRecord` needs besides ground truth.
    ``capacity`` ticks of a rig of ``n_arms``, preallocated (appends beyond it are dropped)."""

    def __init__(self, capacity: int, n_arms: int = 2) -> None:
        self.capacity = capacity
        self.n = 0
        self.k = np.zeros(capacity, dtype=np.int64)
        self.t_s = np.zeros(capacity)
        self.holding = np.zeros((capacity, n_arms), dtype=bool)
        self.share = np.zeros(capacity)
        self.outputs = {c.name: np.zeros((capacity, *c.shape_for(n_arms))) for c in TICK_OUTPUTS}
        self._columns = list(self.outputs.values())
        self._read = attrgetter(*OUTPUT_NAMES)  # the outputs in column order, in one call
        self.phase: list[str] = []

    def append(self, k: int, t_s: float, out: ControllerOutputs, holding: tuple[bool, ...], share: float = 1.0) -> None:
        """Book tick ``k`` (time ``t_s``): its outputs, the grip status after it, its share of authority."""
        i = self.n
        if i >= self.capacity:
            return
        self.k[i] = k
        self.t_s[i] = t_s
        for column, value in zip(self._columns, self._read(out)):
            column[i] = value
        self.holding[i] = holding
        self.share[i] = share
        self.phase.append(out.phase)
        self.n = i + 1

    def to_record(self, timing: TimingLog, **facts: Any) -> ControllerRecord:
        """The ticks so far and the timing log as the typed record; ``facts``: its other fields
        (:class:`~shared.records.ControllerRecord`: ``facts``, ``mode``, ``ticks`` ...)."""
        n = self.n
        return ControllerRecord(
            k=self.k[:n].copy(),
            t_s=self.t_s[:n].copy(),
            holding=self.holding[:n].copy(),
            phase=np.array(self.phase, dtype=str),
            outputs={name: column[:n].copy() for name, column in self.outputs.items()},
            share=self.share[:n].copy(),
            timing=ControllerTimingRecord(**{m: timing.values(m) for m in TIMING_FIELDS}),
            **facts,
        )


class ControllerLog:
    """Where the controller service books its computed ticks, in lockstep and in real time alike:
    the tick table (:class:`TickRecord`), the timing log (:class:`~shared.rt.TimingLog`) and the
    counts (ticks, overruns, skipped periods); ``capacity`` ticks."""

    def __init__(self, capacity: int, n_arms: int = 2) -> None:
        self.record = TickRecord(capacity, n_arms)
        self.timing = TimingLog(capacity=capacity)
        self.ticks = 0
        self.overruns = 0
        """Real time: ticks whose torques left more than a period after their release."""
        self.skipped = 0
        """Real time: released periods not computed because the loop was behind."""
        self.k = 0
        self.t_s = 0.0
        """Period index and time (s, sim) of the newest computed tick."""

    def book(
        self,
        k: int,
        t_s: float,
        out: ControllerOutputs,
        holding: tuple[bool, ...],
        share: float,
        timing: tuple[float, float, float, float, bool],
    ) -> None:
        """Book computed tick ``k`` (time ``t_s``): its outputs, the grip status after it, its share,
        and ``timing`` = (lateness_us, compute_us, joint_age_ms, tip_age_ms (-1: none), overran)."""
        self.timing.record(k, *timing)
        self.record.append(k, t_s, out, holding, share)
        self.overruns += timing[4]
        self.k, self.t_s = k, t_s
        self.ticks += 1

    def to_record(self, **facts: Any) -> ControllerRecord:
        """The ticks so far as the typed record; ``facts``: its fields besides the ticks and counts."""
        return self.record.to_record(
            self.timing, ticks=self.ticks, overruns=self.overruns, skipped=self.skipped, **facts
        )
