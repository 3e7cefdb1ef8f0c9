"""The control loop's timing as the plant sees it, on the plant's own clock.

Per period ``k`` the plant knows when it sent the readings of ``t_k`` (``t1``) and when the
second arm's ``TorqueCommand(k)`` completed the pair (``t4``), both on its clock; each command
carries back when the controller received those readings (``t_recv_ns``, ``t2``) and when it
built the command (its header ``t_mono_ns``, ``t3``), on the controller's clock. From these,
with no assumption that the two clocks agree (:mod:`shared.clocksync`):

* ``rtt_us``: the loop's round trip, readings out to the pair in (``t4 - t1``, plant clock);
* ``residence_us``: the controller's time from receive to send (``t3 - t2``, its clock);
* the clock offset (controller minus plant, least-delay sample of the last second) and, with
  it, ``uplink_us`` (readings to the controller, the transport part of the joint-state age at
  the controller) and ``downlink_us`` (command back), each within the offset's bound;
* whether the pair was **in time for the plant**: the plant switches a pair in at the first
  physics step after it is complete, and the pair of period ``k`` is meant for the steps of
  period ``k`` (:mod:`services.plant.service`); a pair first applied at a later period, or
  never (a newer pair overtook it), is late. This is the loop's own deadline, the network's
  delay included, where the controller's deadline (publish within one period of receiving)
  is only its part.

Pure (no clock, no I/O): the service hands it the timestamps.
"""

from __future__ import annotations

import numpy as np

from shared.clocksync import ClockOffset
from shared.messages import TorqueCommand
from shared.records import AuthorityEvent, PlantEvalRecord
from shared.rt import percentiles


class LoopTiming:
    """Per-period round-trip figures of ``n_periods`` periods (NaN / -1 where a period had no pair)."""

    def __init__(self, n_periods: int, offset_window: int = 333) -> None:
        self.sent_ns = np.zeros(n_periods, dtype=np.int64)
        """When the readings of ``t_k`` left (plant clock), by k."""
        self.rtt_us = np.full(n_periods, np.nan)
        self.residence_us = np.full(n_periods, np.nan)
        self.uplink_us = np.full(n_periods, np.nan)
        self.downlink_us = np.full(n_periods, np.nan)
        self.applied_at = np.full(n_periods, -1, dtype=np.int64)
        """The plant period in which the pair of period k was switched in (-1: never)."""
        self.clock = ClockOffset(offset_window)
        self.in_time = 0
        self.late = 0
        self.last_k = 0
        """The newest period whose pair was switched in."""

    def sent(self, k: int, t_ns: int) -> None:
        """The readings of ``t_k`` left at ``t_ns`` (plant clock); the last send of a period counts."""
        if 0 <= k < self.sent_ns.shape[0]:
            self.sent_ns[k] = t_ns

    def applied(self, k: int, plant_k: int, cmd: TorqueCommand, r_ns: int) -> None:
        """The pair of period ``k`` was switched in at the plant's period ``plant_k``; ``cmd`` is the
        command that completed it (received at ``r_ns``, plant clock). Period 0 is left out: its
        readings are re-published while the plant waits for the first pair, so it has no round trip."""
        if plant_k == k:
            self.in_time += 1
        else:
            self.late += 1
        self.last_k = max(self.last_k, k)
        if not 0 < k < self.sent_ns.shape[0] or self.sent_ns[k] == 0:
            return
        self.applied_at[k] = plant_k
        t1 = int(self.sent_ns[k])
        self.rtt_us[k] = (r_ns - t1) * 1e-3
        if cmd.t_recv_ns == 0:  # a command that does not say when its readings arrived: no NTP sample
            return
        rt = self.clock.add(t1, cmd.t_recv_ns, cmd.t_mono_ns, r_ns)
        off = self.clock.offset_ns  # not None once a round trip is booked
        if rt is None or off is None:
            return
        self.residence_us[k] = rt.residence * 1e-3
        self.uplink_us[k] = (cmd.t_recv_ns - t1 - off) * 1e-3
        self.downlink_us[k] = (r_ns - cmd.t_mono_ns + off) * 1e-3

    def overtaken(self) -> int:
        """Periods up to the newest applied pair whose readings went out but whose own pair was never
        switched in (a newer one came first): late too, never counted by :meth:`applied`."""
        n = min(self.last_k, self.sent_ns.shape[0] - 1)
        return int(((self.sent_ns[1 : n + 1] > 0) & (self.applied_at[1 : n + 1] < 0)).sum())

    def summary(self, last_periods: int | None = None) -> dict:
        """JSON-ready: pairs in time, late and overtaken, percentiles of each figure (over the whole
        run, or of the newest ``last_periods`` periods up to the newest applied pair), the clock
        offset and its bound."""
        off, bound = self.clock.offset_ns, self.clock.bound_ns
        out: dict = {
            "pairs_in_time": self.in_time,
            "pairs_late": self.late,
            "pairs_overtaken": self.overtaken(),
            "clock_offset_ms": None if off is None else round(off * 1e-6, 6),
            "clock_offset_bound_us": None if bound is None else round(bound * 1e-3, 3),
            "round_trips": self.clock.samples,
            "round_trips_refused": self.clock.rejected,
        }
        for name in ("rtt_us", "residence_us", "uplink_us", "downlink_us"):
            lo = 0 if last_periods is None else max(0, self.last_k + 1 - last_periods)
            v = getattr(self, name)[lo : self.last_k + 1]  # the filled part only
            out[name] = percentiles(v[np.isfinite(v)]).as_dict()
        return out

    def eval_record(
        self,
        qacc_meas: np.ndarray,
        step_tick: np.ndarray,
        step_lateness_us: np.ndarray,
        step_work_us: np.ndarray,
        shares: np.ndarray | None = None,
        authority_events: tuple[dict, ...] = (),
        tau_applied: np.ndarray | None = None,
        qpos: np.ndarray | None = None,
    ) -> PlantEvalRecord:
        """The plant's evaluation record, read by the ``handover up`` harness: of the first
        ``n = len(qacc_meas)`` periods, ``qacc_meas`` (n, 2, 6) and every per-period figure here, the
        final clock offset and its bound (NaN before a round trip); the per-step ``step_*`` (m,); the
        arbiter's ``shares`` (n, 2) and ``tau_applied`` (n, 2, 6) of each period's applied pair (None: all
        NaN), ``authority_events`` (the arbiter's entries, as :class:`~shared.records.AuthorityEvent`) and
        ``qpos`` (n, nq), the MuJoCo state of each period's ground truth (None: none kept, (n, 0))."""
        n = qacc_meas.shape[0]
        off, bound = self.clock.offset_ns, self.clock.bound_ns
        return PlantEvalRecord(
            qacc_meas=qacc_meas,
            rtt_us=self.rtt_us[:n],
            residence_us=self.residence_us[:n],
            uplink_us=self.uplink_us[:n],
            downlink_us=self.downlink_us[:n],
            applied_at=self.applied_at[:n],
            clock_offset_ms=np.nan if off is None else off * 1e-6,
            clock_offset_bound_us=np.nan if bound is None else bound * 1e-3,
            step_tick=step_tick,
            step_lateness_us=step_lateness_us,
            step_work_us=step_work_us,
            shares=np.full((n, 2), np.nan) if shares is None else shares,
            tau_applied=np.full((n, 2, 6), np.nan) if tau_applied is None else tau_applied,
            qpos=np.zeros((n, 0)) if qpos is None else qpos,
            authority_events=tuple(AuthorityEvent.from_dict(e) for e in authority_events),
        )
