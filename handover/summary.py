"""The summary of a hand-over run, written once for ``handover simulate`` (:func:`handover.sim.run`)
and ``handover up`` (:func:`handover.live.harness.build_summary`): the completed rule and every field the
two share. The distributed summary adds its timing and the services' figures on top.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handover.metrics import summarise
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
) -> dict[str, Any]:
    """The summary both runners print: :func:`~handover.metrics.summarise` of the per-tick
    ``arrays`` (:meth:`~handover.metrics.RunRecord.arrays`; with no tick only ``completed``), the
    run's scenario, switching, design and seed, ``fallen``, and the controller's ``facts`` (its tip
    counts and largest innovation, the guard's safe-state episodes and latest fault), and the run's
    drawn ``model_error`` (:func:`shared.model_error.summary_of_run`).
    ``last_phase``/``grip_closed``: the last computed tick's hand-over phase and the grip status
    after it (:func:`completed`)."""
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
    return summary
