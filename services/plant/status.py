"""The plant service's status: the snapshot a status query receives (:func:`snapshot`, taken by the loop
every :data:`~STATUS_SNAPSHOT_S` and at every change, so a query computes nothing)
and its fixed part's publication rates (:func:`rates_hz`). Read-only views of the node's state."""

from __future__ import annotations

from typing import TYPE_CHECKING

from services.plant.arbiter import PRIMARY
from shared import keys

if TYPE_CHECKING:
    from services.plant.service import _PlantNode

STATUS_SNAPSHOT_S = 0.1
"""The status a query receives is the loop's snapshot, refreshed at this interval (and at every status-phase
change, watchdog transition and fault): a query never waits for the plant to compute."""


def snapshot(node: _PlantNode) -> dict:
    """The plant's status now (the loop's thread; a query gets the newest one)."""
    return {
        **node._status_fixed,
        "status_phase": node.status_phase,
        "k": node.k,
        "t_sim_s": float(node.plant.data.time),
        "status_interval_s": STATUS_SNAPSHOT_S,
        "t_deadline_mono_s": node.clock.deadline_ns * 1e-9 if node.clock is not None and node.clock.k >= 0 else None,
        "published": dict(node.counts),
        "received": {
            "torque_cmd": sum(i.received for arms in node.torque_inbox.values() for i in arms),
            "grip_cmd": sum(i.received for i in node.grip_inbox.values()),
            "swap_request": node.swap_inbox.received,
        },
        "torque_pairs_applied": node.pairs_applied,
        "rejected_window": node.gate.rejected_window,
        **{f"rejected_{reason}": n for reason, n in node.arbiter.refused.items()},
        "refusals": {"window": node.gate.rejected_window, **node.arbiter.refused},
        "controller_epoch": node.arbiter.slots[PRIMARY].epoch,
        **_authority_status(node),
        "rejected": node.rejects.counts(),
        "rejected_total": node.rejects.total,
        "grip_closed": list(node.plant.grip_status()),
        **_watchdog_status(node),
        "overruns": node.overruns,
        "slipped_steps": node.slipped_steps,
        "loop_timing": node._loop_summary,
        "realtime": node.rt_report.summary() if node.rt_report is not None else "not requested",
    }


def _authority_status(node: _PlantNode) -> dict:
    """``authority``: who leads now (the fields of the newest Authority, the certificate's reason, "" when
    certified, None while not known) and ``authority_events``: every event so far."""
    auth = {**node.arbiter.authority_fields(), "certificate": node.certificate} if node.arbiter.started else None
    return {"authority": auth, "authority_events": [dict(e) for e in node.arbiter.events]}


def rates_hz(node: _PlantNode) -> dict:
    """The publication rates (Hz): the wiring table's, the lockstep scene's per camera period."""
    run = node.cfg.run
    return {
        "joint_state": keys.row("joint_state").rate_hz(run),
        "period_state": keys.row("period_state").rate_hz(run),
        "scene_state": (
            1.0 / (node.cam_every * run.period_s) if run.lockstep else keys.row("scene_state").rate_hz(run)
        ),
        "ground_truth": keys.row("ground_truth").rate_hz(run),
    }


def _watchdog_status(node: _PlantNode) -> dict:
    wd = node.watchdog
    engaged, reason = node.hold_state
    return {
        "watchdog_s": wd.limit_s,
        "watchdog_engaged": engaged,
        "watchdog_events": wd.events,
        "watchdog_k_engaged": wd.k_engaged,
        "hold_drift_rad": wd.hold_drift_rad.tolist(),
        "fault": reason,
    }
