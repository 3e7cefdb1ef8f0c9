"""The controller service's status snapshot (``<name>/status``, queried by the harness and
``handover status``): what it is, how it leads, what it waits for, what it received and refused, and
how its loop keeps time. A plain dict, built on demand on the querying thread."""

from __future__ import annotations

from typing import TYPE_CHECKING

from shared import keys

if TYPE_CHECKING:
    from services.controller.service import _ControllerNode


def tip_counts(node: _ControllerNode) -> dict[str, int | float]:
    """What became of the tip estimates: applied, refused by the estimator (outliers, older than its
    buffer) and its largest innovation (sigmas), as in the record's
    :class:`~shared.records.ControllerFacts`, and refused by the gate
    (:meth:`~services.controller.tips.TipGate.counts`)."""
    f = node.sup.facts() if node.sup.attached else None
    return {
        "tip_updates": f.tip_updates if f else 0,
        "tip_outliers": f.tip_outliers if f else 0,
        "tip_rejected_stale": f.tip_rejected_stale if f else 0,
        "max_innovation_sigmas": f.max_innovation_sigmas if f else 0.0,
        **node.tip_gate.counts(),
    }


def status_snapshot(node: _ControllerNode) -> dict:
    """The status of controller ``node`` (the README lists the fields)."""
    cfg, run, guard, tl = node.cfg, node.cfg.run, node.sup.guard, node.tick_log
    plant = node.plant_inbox.latest()[0]
    return {
        "name": cfg.name,
        "design": run.design_of(cfg.name),
        **node.authority.status(),
        "grip_disagreement": node.sup.controller.grip_fault(node.grip()) if node.sup.attached else "",
        "mode": run.clock,
        "status_phase": node.sup.status_phase,
        "waiting_for": node.waiting_for,
        "fault": guard.fault or node.start_fault_text,
        "last_fault": guard.last_fault or node.start_fault_text,
        "safe_state_events": guard.safe_state_events,
        "k": tl.k,
        "ticks": tl.ticks,
        "run": run.as_dict(),
        "declared": node.ports.declared(),
        "rates_hz": {
            "torque_cmd": keys.row("torque_cmd").rate_hz(run),
            "controller_state": keys.row("controller_state").rate_hz(run),
        },
        "received": {
            "period_state": node.js_inbox.received,
            "tip_estimate": node.tip_inbox.received,
            "grip_status": sum(ib.received for ib in node.grip_inbox),
            "plant_fault": node.plant_inbox.received,
            "authority": node.authority.inbox.received,
        },
        "rejected": node.rejects.counts(),
        "rejected_total": node.rejects.total,
        **tip_counts(node),
        "overruns": tl.overruns,
        "skipped_periods": tl.skipped,
        "plant_epoch": node.release.epoch if node.release is not None else None,
        "stale_period_messages": node.release.stale if node.release is not None else 0,
        "plant_watchdog": bool(plant.watchdog_engaged) if plant else None,
        "realtime": node.rt_report.summary() if node.rt_report else "not requested",
        "gc_frozen_objects": node.gc_report.frozen_objects if node.gc_report else 0,
        "timing": tl.timing.summary() if tl.timing.count else None,
    }
