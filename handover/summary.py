"""The summary of a hand-over run, written once for ``handover simulate`` (:func:`handover.sim.run`)
and ``handover up`` (:func:`handover.live.harness.build_summary`): the completed rule and every field the
two share. The distributed summary adds its timing and the services' figures on top.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handover.metrics import summarise, two_hand_internal_force_N
from shared import model_error
from shared.config import RunConfig
from shared.records import ControllerFacts

DONE_PHASE = "done"
"""The controller's hand-over phase at the end of a completed run."""
GRIPS_AT_END = (False, True)
"""Who holds the base at the end of a completed run: arm 2 alone."""


def completed(fallen: bool, last_phase: str, grip_closed: tuple[bool, bool]) -> bool:
    """A run completed when the pendulum did not fall, the controller's last computed tick is in
    phase ``done`` and, after it, arm 2 alone holds (``grip_closed``: arm 1, arm 2)."""
    return (not fallen) and last_phase == DONE_PHASE and tuple(grip_closed) == GRIPS_AT_END


def run_summary(
    arrays: dict[str, np.ndarray],
    run: RunConfig,
    facts: ControllerFacts,
    fallen: bool,
    last_phase: str,
    grip_closed: tuple[bool, bool],
    swap: tuple[int | None, int | None] | None = None,
) -> dict[str, Any]:
    """The summary both runners print: :func:`~handover.metrics.summarise` of the per-tick
    ``arrays`` (:meth:`~handover.metrics.RunRecord.arrays`; with no tick only ``completed``), the
    run's scenario, switching, design and seed, ``fallen``, and the controller's ``facts`` (its tip
    counts and largest innovation, the guard's safe-state episodes and latest fault), and the run's
    drawn ``model_error`` (:func:`shared.model_error.summary_of_run`).
    ``last_phase``/``grip_closed``: the last computed tick's hand-over phase and the grip status
    after it (:func:`completed`). ``swap``: with a standby (in-process), the swap's ``(k0, done_k)``
    (:class:`~handover.swap.SwapPlan`; None each when none / never done): adds ``swap``
    (:func:`swap_facts`)."""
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


SWAP_AFTER_S = 1.0
""":func:`swap_facts` judges the internal force and the tilt from a swap's start to this long after it is done."""


def swap_facts(arrays: dict[str, np.ndarray], run: RunConfig, k0: int | None, done_k: int | None) -> dict[str, Any]:
    """The facts of a swap between ``controller`` and ``standby`` in a run whose record holds one tick
    per period from period 0 (``handover simulate``; ``arrays["shares"]`` (n, 2): the shares applied,
    :data:`~shared.processes.CONTROLLERS` order): ``mode``, the pair's designs and certificate
    (:func:`handover.swap.pair_certificate`, "" when certified), ``k0``/``t_start_s`` and
    ``done_k``/``t_done_s`` (None: no swap / not done within the run), the ``shares_at_end``, the largest
    ``|sigma_a + sigma_b - 1|`` (``max_share_sum_error``; 1 for ``both``) and, from the start to
    :data:`SWAP_AFTER_S` after the swap is done (to the run's end if never), the max internal force (N,
    two-hand ticks; None if none), the max tilt (rad), the largest commanded-torque jump (N m) and the
    largest part of one that is the shares' change (``max_blend_step_Nm``, ``arrays["blend_step_Nm"]``,
    :class:`~handover.swap.SwapRun`)."""
    from handover.swap import pair_certificate

    t, shares = arrays["t_s"], arrays["shares"]
    n = t.size

    def time_of(k: int | None) -> float | None:
        return float(t[k]) if k is not None and k < n else None

    facts: dict[str, Any] = {
        "mode": run.swap_mode,
        "from_design": run.design_of("controller"),
        "to_design": run.design_of("standby"),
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
    dtau = np.abs(np.diff(arrays["tau_cmd_Nm"][window], axis=0)).max(axis=(1, 2), initial=0.0)
    facts.update(
        {
            "max_internal_force_N": float(f_int.max()) if held.any() else None,
            "max_abs_theta_rad": float(np.abs(arrays["theta_rad"][window]).max()),
            "max_torque_jump_Nm": float(dtau.max(initial=0.0)),
            "max_blend_step_Nm": float(arrays["blend_step_Nm"][window].max()),
        }
    )
    return facts
