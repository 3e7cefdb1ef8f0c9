"""The summary of a hand-over run, written once for ``handover simulate`` (:func:`handover.sim.run`)
and ``handover up`` (:func:`handover.live.harness.build_summary`): the completed rule and every field the
two share. The distributed summary adds its timing and the services' figures on top.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from handover.metrics import pair_internal_force_N, summarise, two_hand_internal_force_N
from shared import model_error
from shared.authority import CHANGE_KINDS, FAILOVER_KINDS, SWAP_LEAD_PERIODS, pair_certificate
from shared.config import RunConfig
from shared.processes import PRIMARY_CONTROLLER, STANDBY_CONTROLLER
from shared.records import AuthorityEvent, ControllerFacts

DONE_PHASE = "done"
"""The controller's hand-over phase at the end of a completed run."""
GRIPS_AT_END = (False, True)
"""Who holds the base at the end of a completed run: arm 2 alone."""


def completed(fallen: bool, last_phase: str, grip_closed: tuple[bool, ...]) -> bool:
    """A run completed when the pendulum did not fall, the controller's last computed tick is in
    phase ``done`` and, after it, arm 2 alone holds (``grip_closed``: arm 1, arm 2)."""
    return (not fallen) and last_phase == DONE_PHASE and tuple(grip_closed) == GRIPS_AT_END


def run_summary(
    arrays: dict[str, np.ndarray],
    run: RunConfig,
    facts: ControllerFacts,
    fallen: bool,
    last_phase: str,
    grip_closed: tuple[bool, ...],
    swap: tuple[int | None, int | None] | None = None,
) -> dict[str, Any]:
    """The summary both runners print: :func:`~handover.metrics.summarise` of the per-tick
    ``arrays`` (:meth:`~handover.metrics.RunRecord.arrays`; with no tick only ``completed``), the
    run's scenario, switching, design and seed, ``fallen``, and the controller's ``facts`` (its tip
    counts and largest innovation, the guard's safe-state episodes and latest fault), and the run's
    drawn ``model_error`` (:func:`shared.model_error.summary_of_run`).
    ``last_phase``/``grip_closed``: the last computed tick's hand-over phase and the grip status
    after it (:func:`completed`). ``swap``: with a standby (in-process), the swap's ``(k0, done_k)``
    (the arbiter's ``swap`` event, :meth:`handover.sim.InProcessRig.swap_span`; None each when none /
    never done): adds ``swap`` (:func:`swap_facts`)."""
    done = completed(fallen, last_phase, grip_closed)
    summary = summarise(arrays, facts.phase_times, done) if arrays["t_s"].size else {"completed": False}
    summary.update(
        {
            "scenario": run.scenario,
            "switching": run.switching,
            "design": run.design,
            "seed": run.seed,
            "fallen": fallen,
            "tip_updates": facts.tip_updates,
            "tip_outliers": facts.tip_outliers,
            "max_innovation_sigmas": facts.max_innovation_sigmas,
            "tip_rejected_stale": facts.tip_rejected_stale,
            "safe_state_events": facts.safe_state_events,
            "last_fault": facts.last_fault,
            "model_error": model_error.summary_of_run(run),
        }
    )
    if swap is not None:
        summary["swap"] = swap_facts(arrays, run, *swap)
    return summary


FAILOVER_WINDOW_S = 1.0
"""The internal force and tilt through a failover are taken from its time to this much later (s)."""
COMMAND_CHANGES = ("start", "swap", "swap_done", "failover")
"""The authority events that change who commands (the summary's ``authority`` list)."""


def authority_summary(
    events: Sequence[AuthorityEvent | dict[str, Any]], arrays: dict[str, np.ndarray] | None, period_s: float
) -> dict:
    """The summary's record of who commanded when, from the plant's authority events
    (:class:`~shared.records.AuthorityEvent`, the PlantEvalRecord's ``authority_events``; or their fields,
    :meth:`~shared.records.AuthorityEvent.from_dict`) and the run's per-tick ``arrays``
    (:meth:`~handover.metrics.RunRecord.arrays`; None: no figures through the events):

    * ``authority``: ``[{t, controller, epoch, share, event}]``, one entry per change of who commands:
      the start (the controller, share 1), a swap's begin (the incoming controller, from its first
      period, :data:`~shared.authority.SWAP_LEAD_PERIODS` after the decision, share 0 rising by the
      flow), its end (the incoming, share 1), a failover (the new leader from period ``k_missing + 1``,
      share 1);
    * ``swaps``: ``[{t_request, t_start, t_done, from, to, completed, max_internal_force_N,
      max_abs_theta_rad}]``, the figures from ``t_start`` to ``t_done`` (the run's end when not done);
    * ``swaps_refused``: ``[{t, to, reason}]``;
    * ``failovers``: ``[{t, from, to, kind, k_missing, k_takeover, takeover_periods, decided_periods,
      applied_periods, max_internal_force_N, max_abs_theta_rad}]``, the figures from ``t`` to ``t +``
      :data:`FAILOVER_WINDOW_S`; ``takeover_periods`` = ``k_takeover - k_missing`` (None when the plant
      never saw the takeover), the sum of ``decided_periods`` (from the first missing period to the new
      authority's first, the event's ``k``: for a crash, how long the process's death took to reach the
      plant) and ``applied_periods`` (from there to the new leader's first applied command);
      ``kind`` (:func:`change_kind`) ``crash`` (the process gone) or ``stall`` (late past the ride-through);
    * ``authority_events``: how many of each event the plant announced;
    * ``authority_changes``: how many changes of who commands of each kind
      (:data:`~shared.authority.CHANGE_KINDS`: ``crash``, ``stall``, ``swap``; a swap, begun and done,
      is one change), and ``failovers_by_kind`` the failovers' (``crash``, ``stall``).
    """
    events = [AuthorityEvent.of(e, f"authority event {i}") for i, e in enumerate(events)]
    counts: dict[str, int] = {}
    for e in events:
        counts[e.event] = counts.get(e.event, 0) + 1
    changes = dict.fromkeys(CHANGE_KINDS, 0)
    for e in events:
        if e.event in ("swap", "failover"):
            kind = change_kind(e)
            changes[kind] = changes.get(kind, 0) + 1
    return {
        "authority": authority_timeline(events, period_s),
        "swaps": swaps_of(events, arrays, period_s),
        "swaps_refused": [
            {"t": e.t_sim_s, "to": e.swap_to or e.standby, "reason": e.reason}
            for e in events
            if e.event == "swap_refused"
        ],
        "failovers": failovers_of(events, arrays),
        "authority_events": counts,
        "authority_changes": changes,
        "failovers_by_kind": {kind: n for kind, n in changes.items() if kind != "swap"},
    }


def change_kind(e: AuthorityEvent) -> str:
    """The kind of authority event ``e`` (:data:`~shared.authority.CHANGE_KINDS`): its ``kind`` as the
    plant recorded it, else (an event the harness heard announced) ``swap`` for a swap's begin and end and,
    for a failover, the kind its reason begins with (``crash: ...``, ``stall: ...``; ``unknown`` if none);
    "" for an event that changes nobody."""
    if e.kind:
        return e.kind
    if e.event in ("swap", "swap_done"):
        return "swap"
    if e.event == "failover":
        head = e.reason.split(":", 1)[0]
        return head if head in FAILOVER_KINDS else "unknown"
    return ""


def _swap_k0(e: AuthorityEvent) -> int:
    """A swap event's first period: its ``swap_k0`` (the plant's events carry it), else the event's ``k``
    taken as the decision's period, plus :data:`~shared.authority.SWAP_LEAD_PERIODS`."""
    return e.swap_k0 if e.swap_k0 is not None else e.k + SWAP_LEAD_PERIODS


def authority_timeline(events: list[AuthorityEvent], period_s: float) -> list[dict[str, Any]]:
    """The ``authority`` list of :func:`authority_summary`."""
    out = []
    for e in events:
        ev = e.event
        if ev not in COMMAND_CHANGES:
            continue
        if ev == "swap":
            who, epoch, t, share = e.swap_to or e.standby, e.standby_epoch, _swap_k0(e) * period_s, 0.0
        elif ev == "failover":
            t = ((e.k_missing if e.k_missing is not None else e.k) + 1) * period_s
            who, epoch, share = e.active, e.active_epoch, 1.0
        else:
            who, epoch, t, share = e.active, e.active_epoch, e.t_sim_s, 1.0
        out.append({"t": round(t, 6), "controller": who, "epoch": epoch, "share": share, "event": ev})
    return out


def swaps_of(events: list[AuthorityEvent], arrays: dict[str, np.ndarray] | None, period_s: float) -> list[dict]:
    """The ``swaps`` list of :func:`authority_summary`: each swap begun, to its ``swap_done`` (or the
    failover that cancelled it: not completed)."""
    out = []
    for i, e in enumerate(events):
        if e.event != "swap":
            continue
        end = next((f for f in events[i + 1 :] if f.event in ("swap_done", "failover")), None)
        done = end is not None and end.event == "swap_done"
        t_start = _swap_k0(e) * period_s
        t_done = end.t_sim_s if done and end is not None else None
        out.append(
            {
                "t_request": e.t_sim_s,
                "t_start": round(t_start, 6),
                "t_done": t_done,
                "from": e.active,
                "to": e.swap_to or e.standby,
                "completed": done,
                **figures_between(arrays, t_start, t_done),
            }
        )
    return out


def failovers_of(events: list[AuthorityEvent], arrays: dict[str, np.ndarray] | None) -> list[dict]:
    """The ``failovers`` list of :func:`authority_summary`; ``from`` is who led before (the previous
    event's ``active``)."""
    out = []
    for i, e in enumerate(events):
        if e.event != "failover":
            continue
        before = next((f.active for f in reversed(events[:i])), "")
        k_missing, k_takeover = e.k_missing, e.k_takeover
        applied = k_takeover - e.k if k_takeover is not None and k_takeover >= 0 else None
        decided = e.k - k_missing if k_missing is not None else None
        takeover = decided + applied if decided is not None and applied is not None else None
        t = e.t_sim_s
        out.append(
            {
                "t": t,
                "from": before,
                "to": e.active,
                "kind": change_kind(e),
                "k_missing": k_missing,
                "k_takeover": k_takeover,
                "takeover_periods": takeover,
                "decided_periods": decided,
                "applied_periods": applied,
                **figures_between(arrays, t, t + FAILOVER_WINDOW_S),
            }
        )
    return out


def figures_between(arrays: dict[str, np.ndarray] | None, t0: float, t1: float | None) -> dict[str, float | None]:
    """``max_internal_force_N`` (over the ticks both hands hold, None if none) and
    ``max_abs_theta_rad`` of the ticks with ``t0 <= t_s <= t1`` (``t1`` None: to the end) of ``arrays``."""
    if arrays is None or not arrays["t_s"].size:
        return {"max_internal_force_N": None, "max_abs_theta_rad": None}
    t = arrays["t_s"]
    inside = (t >= t0 - 1e-9) & (t <= (np.inf if t1 is None else t1 + 1e-9))
    f = two_hand_internal_force_N(arrays["f_meas_N"][inside], arrays["rho"][inside], arrays["holding"][inside])
    theta = np.abs(arrays["theta_rad"][inside])
    return {
        "max_internal_force_N": float(f.max()) if f.size else None,
        "max_abs_theta_rad": float(theta.max()) if theta.size else None,
    }


SWAP_AFTER_S = 1.0
""":func:`swap_facts` judges the internal force and the tilt from a swap's start to this long after it is done."""


def swap_facts(arrays: dict[str, np.ndarray], run: RunConfig, k0: int | None, done_k: int | None) -> dict[str, Any]:
    """The facts of a swap between ``controller`` and ``standby`` in a run whose record holds one tick
    per period from period 0 (``handover simulate``; ``arrays["shares"]`` (n, 2): the shares applied,
    :data:`~shared.processes.CONTROLLERS` order): ``mode``, the pair's designs and certificate
    (:func:`shared.authority.pair_certificate`, "" when certified), ``k0``/``t_start_s`` and
    ``done_k``/``t_done_s`` (None: no swap / not done within the run), the ``shares_at_end``, the largest
    ``|sigma_a + sigma_b - 1|`` (``max_share_sum_error``; 1 for ``both``) and, from the start to
    :data:`SWAP_AFTER_S` after the swap is done (to the run's end if never), the max internal force (N,
    two-hand ticks; None if none), the max tilt (rad), the largest commanded-torque jump (N m) and the
    largest part of one that is the shares' change (``max_blend_step_Nm``, ``arrays["blend_step_Nm"]``,
    :class:`~handover.sim.InProcessRig`)."""
    t, shares = arrays["t_s"], arrays["shares"]
    n = t.size

    def time_of(k: int | None) -> float | None:
        return float(t[k]) if k is not None and k < n else None

    facts: dict[str, Any] = {
        "mode": run.swap_mode,
        "from_design": run.design_of(PRIMARY_CONTROLLER),
        "to_design": run.design_of(STANDBY_CONTROLLER),
        "certificate": pair_certificate(run),
        "k0": k0,
        "t_start_s": time_of(k0),
        "done_k": done_k,
        "t_done_s": time_of(done_k),
        "shares_at_end": [float(x) for x in shares[-1]] if n else None,
        "max_share_sum_error": float(np.abs(shares.sum(axis=1) - 1.0).max()) if n else None,
    }
    if k0 is None or k0 >= n:
        return facts
    t_end = t[done_k] + SWAP_AFTER_S if done_k is not None and done_k < n else np.inf
    window = (t >= t[k0]) & (t <= t_end)
    held = window & arrays["holding"].all(axis=1)
    f_int = two_hand_internal_force_N(arrays["f_meas_N"][window], arrays["rho"][window], arrays["holding"][window])
    dtau = np.abs(np.diff(arrays["tau"][window], axis=0)).max(axis=(1, 2), initial=0.0)
    facts.update(
        {
            "max_internal_force_N": float(f_int.max()) if held.any() else None,
            "max_abs_theta_rad": float(np.abs(arrays["theta_rad"][window]).max()),
            "max_torque_jump_Nm": float(dtau.max(initial=0.0)),
            "max_blend_step_Nm": float(arrays["blend_step_Nm"][window].max()),
        }
    )
    return facts


def applied_torque_jumps(tau_applied: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plant's applied torque steps: for each applied pair after the first (rows of ``tau_applied``
    (n, 2, 6) N m that are finite; the plant's record, the sum of the obeyed controllers' commands), its
    period and the largest joint-torque change from the applied pair before it (N m). Returns
    ``(k, jump_Nm)``, both (m,)."""
    k = np.flatnonzero(np.isfinite(tau_applied).all(axis=(1, 2)))
    if k.size < 2:
        return np.zeros(0, dtype=int), np.zeros(0)
    jumps = np.abs(np.diff(tau_applied[k], axis=0)).max(axis=(1, 2))
    return k[1:], jumps


def with_torque_jumps(facts: dict[str, Any], tau_applied: np.ndarray | None, period_s: float) -> dict[str, Any]:
    """``facts`` (:func:`authority_summary`'s) with the applied torque steps of the plant's record: the
    run's largest (``max_applied_torque_jump_Nm``), the largest outside every swap
    (``max_applied_torque_jump_outside_swaps_Nm``), each swap's largest from its start to its end
    (``max_applied_torque_jump_Nm``) and each failover's from its first missing period to 1 s after
    (the same name). Unchanged without the record's torques."""
    if tau_applied is None or not np.isfinite(tau_applied).any():
        return facts
    k, jump = applied_torque_jumps(tau_applied)
    t = k * period_s
    inside = np.zeros(k.shape, dtype=bool)

    def largest(mask: np.ndarray) -> float | None:
        return float(jump[mask].max()) if mask.any() else None

    for swap in facts["swaps"]:
        t1 = swap["t_done"] if swap["t_done"] is not None else np.inf
        window = (t >= swap["t_start"] - 1e-9) & (t <= t1 + 1e-9)
        inside |= window
        swap["max_applied_torque_jump_Nm"] = largest(window)
    for fo in facts["failovers"]:
        t0 = (fo["k_missing"] if fo["k_missing"] is not None else fo["t"] / period_s) * period_s
        fo["max_applied_torque_jump_Nm"] = largest((t >= t0 - 1e-9) & (t <= t0 + FAILOVER_WINDOW_S))
    return {
        **facts,
        "max_applied_torque_jump_Nm": largest(np.ones(k.shape, dtype=bool)),
        "max_applied_torque_jump_outside_swaps_Nm": largest(~inside),
    }


def relay_entries(
    handovers: list[dict], t: np.ndarray, f_meas_N: np.ndarray, rho: np.ndarray, theta: np.ndarray
) -> list[dict]:
    """The summary's ``relay``: per hand-over ``from``, ``to`` (arm numbers), ``t_start`` (the new
    holder's grip closed), ``t_done`` (the old one's opened; None if it never did), ``completed``, and over
    that two-hand window the largest internal force between the two (:func:`pair_internal_force_N`) and
    the largest pendulum tilt (true, rad)."""
    out = []
    for h in handovers:
        t0, t1 = h["t_start"], h["t_done"]
        window = (t >= t0) & (t <= (t1 if t1 is not None else np.inf))
        i, j = h["from"] - 1, h["to"] - 1
        f_int = pair_internal_force_N(f_meas_N[window], rho[window], i, j)
        out.append(
            {
                "from": h["from"],
                "to": h["to"],
                "t_start": round(float(t0), 4),
                "t_done": None if t1 is None else round(float(t1), 4),
                "completed": t1 is not None,
                "max_internal_force_N": float(f_int.max()) if f_int.size else None,
                "max_abs_theta_rad": float(np.abs(theta[window]).max()) if window.any() else None,
            }
        )
    return out


def relay_summary(
    run: RunConfig,
    t: np.ndarray,
    rho: np.ndarray,
    f_meas_N: np.ndarray,
    theta: np.ndarray,
    p_W_base: np.ndarray,
    grips_end: tuple[bool, ...],
    facts: ControllerFacts,
    fallen: bool,
    phase: str,
) -> dict:
    """The relay's summary, in-process and live alike, from its per-tick arrays (``t`` (m,) s, ``rho``
    (m, n), the welds' forces ``f_meas_N`` (m, n, 3), the true tilt ``theta`` (m, 2), the base
    ``p_W_base`` (m, 3)), the grips at the end, the controller's ``facts`` (its hand-overs, phase times,
    safe states), whether the pendulum fell and the last phase. Completed: not fallen, phase done, arm
    n the only holder and every hand-over completed."""
    n = run.arms
    m = t.size
    relay = relay_entries(facts.handovers, t, f_meas_N, rho, theta)
    holders = [i + 1 for i, g in enumerate(grips_end) if g]
    completed = not fallen and phase == DONE_PHASE and holders == [n] and all(r["completed"] for r in relay)
    return {
        "completed": bool(completed),
        "scenario": "relay",
        "arms": n,
        "design": run.design,
        "seed": run.seed,
        "relay": relay,
        "handovers_completed": sum(r["completed"] for r in relay),
        "holder": holders[0] if len(holders) == 1 else None,
        "base_travel_m": round(float(np.linalg.norm(p_W_base[-1, :2] - p_W_base[0, :2])), 4) if m else 0.0,
        "max_abs_theta_rad": float(np.abs(theta).max()) if m else None,
        "max_internal_force_N": max((r["max_internal_force_N"] or 0.0 for r in relay), default=None),
        "fallen": fallen,
        "last_phase": phase,
        "duration_s": round(float(t[-1]), 4) if m else 0.0,
        "phase_times_s": {k: round(v, 4) for k, v in facts.phase_times.items()},
        "safe_state_events": facts.safe_state_events,
        "tip_updates": facts.tip_updates,
        "certificate": f"vertex LMI over {n} x {run.design}: certified",
    }


def tip_tracking(err_m: np.ndarray) -> dict:
    """The tracker along the path: of every frame (``err_m``, the horizontal distance of its tip estimate
    from the true tip, m; nan where the tip was not found) the share found and the error's median, 95th
    percentile and maximum (mm)."""
    found = err_m[np.isfinite(err_m)]
    if not found.size:
        return {
            "frames": int(err_m.size),
            "found_rate": 0.0,
            "error_p50_mm": None,
            "error_p95_mm": None,
            "error_max_mm": None,
        }
    p50, p95 = np.percentile(found, [50, 95]) * 1e3
    return {
        "frames": int(err_m.size),
        "found_rate": round(found.size / err_m.size, 4),
        "error_p50_mm": round(float(p50), 3),
        "error_p95_mm": round(float(p95), 3),
        "error_max_mm": round(float(found.max()) * 1e3, 3),
    }
