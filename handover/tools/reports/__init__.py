"""Reports from MCAP recordings: controller timing jitter, the paper's Figures 4/5, camera video
(:mod:`.timing`, :mod:`.handover`, :mod:`.video`; what they share in :mod:`.common`).

* :func:`timing_report`: histograms and time series of lateness and compute time,
  percentiles (p50, p99, p99.9, max), deadline misses with their times, input ages and a
  verdict against stated thresholds in the manner of ros2_control's controller-manager
  diagnostics (periodicity and execution time, each with a warn and an error level).
* :func:`handover_report`: the panels of the paper's Figures 4 and 5 (a: base position,
  b: pendulum angle, c: force of each arm, d: internal force, e: switching parameters
  rho) with the controller phases marked; with a second recording, both side by side.
* :func:`video_report`: the camera frames with the tracked tip drawn, as MP4 (mp4v).

Every report takes the run's settings from the recording itself: its run configuration (the
``run_config`` metadata record, :func:`handover.tools.mcap.reader.read_run_config`), which ``handover
simulate --out``, ``handover up --out`` and ``handover record`` write. The timing report's period is
the recorded ``period_s`` (:func:`timing_thresholds`); only a recording without a run configuration
(made before recordings carried one) needs it given (``handover report timing --period-ms``), and a
period given for a recording that has one must agree with it. The hand-over report lists each run's
configuration beside its figures.

Plots use matplotlib's Agg backend (no display).
"""

from __future__ import annotations

from handover.tools.reports.common import ERROR, NO_DATA, OK, WARN, controller_of_topic
from handover.tools.reports.handover import (
    handover_numbers,
    handover_report,
    leader_states,
    leaders_at,
    load_run,
    phase_spans,
    sigma_of,
)
from handover.tools.reports.timing import (
    PERIOD_FLAG,
    TimingThresholds,
    load_timing,
    load_timings,
    timing_report,
    timing_summary,
    timing_thresholds,
)
from handover.tools.reports.video import video_report

__all__ = [
    "ERROR",
    "NO_DATA",
    "OK",
    "PERIOD_FLAG",
    "WARN",
    "TimingThresholds",
    "controller_of_topic",
    "handover_numbers",
    "handover_report",
    "leader_states",
    "leaders_at",
    "load_run",
    "load_timing",
    "load_timings",
    "phase_spans",
    "sigma_of",
    "timing_report",
    "timing_summary",
    "timing_thresholds",
    "video_report",
]
