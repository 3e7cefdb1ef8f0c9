"""``handover margin``: the latency margins of the loop, predicted (linear model) and measured (hand-over).

Predicted (:mod:`shared.margin`, the printed Sigma at the run's period, the design's K, the
controller's own Kalman filter gains, eq. 12 as the identity):

* ``torque_delay_periods``: the largest delay of the torque path, in whole periods, at which the
  rig's loop (K on ``[r, r + 2 l theta_hat]``, the filter predicting with the commanded force) has
  every eigenvalue of its monodromy matrix inside the unit circle; beside it the paper's loop (K on
  the true ``y``) and its frequency-domain delay margin, and the other loops the torque path
  carries (the free arm's and the base's task-space PD through eq. 12, ``torque_delay_pd_loops_periods``);
* ``tip_age_ms``: the largest tip latency at which the guard does not go safe (the filter's predicted
  theta std, ``tip_stale_s``); the linear loop's eigenvalues do not depend on the age at all while the
  buffer covers it (``separation``: the spectral radius at the nominal latency and at the limit).

Measured (:func:`handover.sim.run`, deterministic, the same sequence as ``handover up --lockstep``):
the largest torque delay (``SimConfig.torque_delay_periods``) and the largest ``tip_latency_s`` (in
whole periods) at which the hand-over completes within ``--max-duration-s`` (default
:data:`MEASURED_BUDGET_S`) with the internal force below the paper's 4 N. Each search starts at the
prediction (for the torque delay the tightest of the predicted loops) and brackets from there
(:func:`shared.margin.largest_passing`; a longer delay is assumed never to help, which the trials
near the tip-age limit show is only roughly true), so it costs a few runs per design when the
prediction is close. The trials and the wall time are in the result.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np

from shared import margin, paper
from shared.config import RunConfig, add_run_arguments, run_config_from_args
from shared.errors import ConfigError

DESIGN_CHOICES = ("paper", "redesign", "both")
MEASURED_BUDGET_S = 20.0
"""Sim-time budget of a measured hand-over unless ``--max-duration-s`` is given: the nominal one is done
at 14.1 s; one not done by then fails (a run that never gets there would cost the scenario's 40 s)."""
MAX_TORQUE_DELAY_PERIODS = 40
"""The largest torque delay searched (periods), for the prediction and the measurement."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the result as one line of JSON")
    p.add_argument("--quiet", action="store_true", help="no line per measured hand-over on stderr")
    p.add_argument(
        "--measure",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run the hand-overs for the measured margins (default on; about 10 s of CPU per run)",
    )
    p.add_argument(
        "--tip-step-ms",
        type=float,
        default=15.0,
        metavar="MS",
        help="resolution of the measured tip age (default 15 ms, 5 periods at 3 ms)",
    )
    p.add_argument(
        "--figure",
        type=Path,
        default=None,
        metavar="PNG",
        help="also draw the spectral radius against the torque delay, with the limits, to PNG",
    )
    # the run settings of `handover simulate`; its --design takes "both" here too (the default)
    add_run_arguments(p, "simulate")


def _designs(choice: str) -> tuple[str, ...]:
    return ("paper", "redesign") if choice == "both" else (choice,)


def predict(run: RunConfig, design: str) -> dict:
    """The predicted margins of ``design`` at ``run``'s period, camera rate and tip latency."""
    from services.controller.build import controller_config
    from services.controller.estimator import H_Z1, TipDelayEstimator
    from services.controller.guard import THETA_STD_MAX_RAD
    from shared.design import linear_controller
    from shared.pendulum import printed_plant

    T = run.period_s
    K = linear_controller(design, T)
    plant = printed_plant()
    est_cfg = controller_config(replace(run, design=design)).estimator
    est = TipDelayEstimator(np.asarray(plant.A), np.asarray(plant.B)[:, :1], np.asarray(plant.C), T, est_cfg)
    N = run.camera_every_periods
    loop = margin.rig_loop(K, est.L1, H_Z1, est.L2, N)
    m_nominal = margin.tip_delay_ticks(run.tip_latency_s, T)
    radii = []
    for d in range(MAX_TORQUE_DELAY_PERIODS + 1):
        radii.append(margin.rig_spectral_radius(loop, d, m_nominal))
        if radii[-1] >= 1.0 and len(radii) > 3 and radii[-2] >= 1.0:
            break  # two unstable in a row: past the limit (the curve rises monotonically beyond it)
    d_rig = margin.largest_stable(lambda d: radii[d], len(radii) - 1)
    one_axis = margin.one_input(plant)
    d_paper = margin.largest_stable(lambda d: margin.paper_loop_radius(one_axis, K, d), MAX_TORQUE_DELAY_PERIODS)
    dm = margin.delay_margin(one_axis, K)
    ctl = controller_config(replace(run, design=design))
    pd_loops = {"free_arm_pd": (ctl.free_kp_lin, ctl.free_kd_lin), "base_pd": (ctl.base_kp_lin, ctl.base_kd_lin)}
    d_pd = {
        name: margin.largest_stable(partial(margin.pd_loop_radius, kp, kd, T), MAX_TORQUE_DELAY_PERIODS)
        for name, (kp, kd) in pd_loops.items()
    }
    age_s = margin.tip_age_limit_s(est.theta_std_rad, THETA_STD_MAX_RAD, run.tip_stale_s, T, N)
    m_limit = round(age_s / T)
    buffer_ms = (est_cfg.buffer_len - 1) * T * 1e3
    return {
        "torque_delay_periods": d_rig,
        "torque_delay_paper_loop_periods": d_paper,
        "torque_delay_pd_loops_periods": d_pd,
        "free_arm_pd_radius_by_torque_delay": [
            round(margin.pd_loop_radius(*pd_loops["free_arm_pd"], T, d), 6) for d in range(len(radii))
        ],
        "spectral_radius_by_torque_delay": [round(r, 6) for r in radii],
        "delay_margin": {
            "phase_margin_deg": round(dm.phase_margin_deg, 3),
            "crossover_rad_s": round(dm.crossover_rad_s, 4),
            "delay_ms": round(dm.delay_s * 1e3, 3),
            "delay_periods": round(dm.delay_periods, 3),
            "gain_margins": [round(g, 4) for g in dm.gain_margins if g > 1e-2],
        },
        "tip_age_ms": round(age_s * 1e3, 3),
        "tip_age_bound": f"guard: theta std <= {THETA_STD_MAX_RAD} rad and age <= tip_stale_s {run.tip_stale_s:g} s",
        "separation": {
            "spectral_radius_nominal_tip_age": round(radii[0], 9),
            "spectral_radius_at_tip_age_limit": round(margin.rig_spectral_radius(loop, 0, m_limit), 9),
            "spectral_radius_without_tips": round(margin.rig_spectral_radius(loop, 0, m_nominal, tips=False), 6),
        },
        "tip_buffer_ms": round(buffer_ms, 3),
    }


def _trial_row(value: float, summary: dict, wall_s: float) -> dict:
    f_int = summary.get("max_internal_force_N")
    return {
        "value": value,
        "passed": _passes(summary),
        "completed": summary["completed"],
        "max_internal_force_N": None if f_int is None else round(f_int, 3),
        "fallen": summary["fallen"],
        "last_phase": max(summary["phase_times"], key=summary["phase_times"].get) if summary["phase_times"] else "",
        "last_fault": summary["last_fault"],
        "tip_rejected_stale": summary["tip_rejected_stale"],
        "wall_s": round(wall_s, 2),
    }


def _passes(summary: dict) -> bool:
    f_int = summary.get("max_internal_force_N")
    return bool(summary["completed"]) and f_int is not None and f_int < paper.INTERNAL_FORCE_BOUND_N


def measure(run: RunConfig, design: str, predicted: dict, tip_step_ticks: int, log_line: Callable[[str], None]) -> dict:
    """The measured margins of ``design``: two searches of in-process hand-overs from the prediction."""
    from handover.sim import SimConfig
    from handover.sim import run as run_sim

    T = run.period_s
    base = replace(run, design=design)
    rows: dict[str, list] = {"torque_delay_periods": [], "tip_age_ms": []}

    def hand_over(kind: str, value: float, config: SimConfig) -> bool:
        t0 = time.perf_counter()
        summary = run_sim(config).summary
        row = _trial_row(value, summary, time.perf_counter() - t0)
        rows[kind].append(row)
        log_line(
            f"{design}: {kind} {value}: {'pass' if row['passed'] else 'FAIL'} "
            f"(completed {row['completed']}, max internal force {row['max_internal_force_N']} N, "
            f"{row['wall_s']} s)"
        )
        return row["passed"]

    d_search = margin.largest_passing(
        lambda d: hand_over("torque_delay_periods", d, SimConfig(run=base, torque_delay_periods=d)),
        start=max(0, min(predicted["torque_delay_periods"], *predicted["torque_delay_pd_loops_periods"].values())),
        lo=0,
        hi=MAX_TORQUE_DELAY_PERIODS,
    )
    m_hi = math.ceil(run.tip_stale_s / T - 1e-9) - 1  # RunConfig refuses a latency at or beyond tip_stale_s
    m_start = max(0, min(round(predicted["tip_age_ms"] * 1e-3 / T), m_hi))
    m_search = margin.largest_passing(
        lambda m: hand_over("tip_age_ms", round(m * T * 1e3, 3), SimConfig(run=replace(base, tip_latency_s=m * T))),
        start=m_start,
        lo=0,
        hi=m_hi,
        step=tip_step_ticks,
        resolution=tip_step_ticks,
    )
    return {
        "torque_delay_periods": d_search.largest,
        "torque_delay_bracketed": d_search.bracketed,
        "tip_age_ms": round(m_search.largest * T * 1e3, 3),
        "tip_age_resolution_ms": round(tip_step_ticks * T * 1e3, 3),
        "tip_age_bracketed": m_search.bracketed,
        "trials": rows,
    }


def run(args: argparse.Namespace) -> int:
    choice = args.run_design or "both"
    if choice not in DESIGN_CHOICES:
        raise ConfigError(f"--design must be one of {DESIGN_CHOICES}, got {choice!r}")
    # "both" is not a RunConfig design: validate with the printed K (it refuses a period other than
    # 3 ms, as each run would); each design is set per run below
    args.run_design = "redesign" if choice == "redesign" else "paper"
    run_cfg = run_config_from_args(args)
    if not args.tip_step_ms > 0.0:
        raise ConfigError(f"--tip-step-ms must be > 0, got {args.tip_step_ms}")
    designs = _designs(choice)
    logging.basicConfig(level=logging.ERROR, format="%(message)s", stream=sys.stderr)
    budget_s = run_cfg.max_duration_s or MEASURED_BUDGET_S
    measured_run = replace(run_cfg, max_duration_s=budget_s)
    tip_step_ticks = max(1, round(args.tip_step_ms * 1e-3 / run_cfg.period_s))

    def log_line(text: str) -> None:
        if not args.quiet:
            print(f"handover margin: {text}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    result: dict = {
        "period_s": run_cfg.period_s,
        "camera_every_periods": run_cfg.camera_every_periods,
        "tip_latency_s": run_cfg.tip_latency_s,
        "scenario": run_cfg.scenario,
        "seed": run_cfg.seed,
        "criterion": f"completed within {budget_s:g} s of sim time with max internal force "
        f"< {paper.INTERNAL_FORCE_BOUND_N:g} N",
        "designs": {},
    }
    for design in designs:
        pred = predict(run_cfg, design)
        meas = measure(measured_run, design, pred, tip_step_ticks, log_line) if args.measure else None
        result["designs"][design] = {
            "torque_delay_periods": {
                "predicted": pred["torque_delay_periods"],
                "measured": None if meas is None else meas["torque_delay_periods"],
            },
            "tip_age_ms": {"predicted": pred["tip_age_ms"], "measured": None if meas is None else meas["tip_age_ms"]},
            "delay_margin": pred["delay_margin"],
            "prediction": {
                k: v for k, v in pred.items() if k not in ("torque_delay_periods", "tip_age_ms", "delay_margin")
            },
            "measurement": None
            if meas is None
            else {k: v for k, v in meas.items() if k not in ("torque_delay_periods", "tip_age_ms")},
        }
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    if args.figure is not None:
        write_figure(args.figure, result)
    print(json.dumps(result) if args.json else table(result))
    return 0


def table(result: dict) -> str:
    """The human form: one row per design, predicted beside measured."""
    lines = [
        f"latency margins at T = {result['period_s'] * 1e3:g} ms (measured: {result['criterion']}; "
        f"{result['wall_s']} s)",
        "| design | torque delay, predicted | measured | delay margin (paper's loop) | tip age, predicted | measured |",
        "|---|---|---|---|---|---|",
    ]
    for name, d in result["designs"].items():
        td, ta, dm = d["torque_delay_periods"], d["tip_age_ms"], d["delay_margin"]

        def show(v: float | None, unit: str) -> str:
            return "not measured" if v is None else f"{v:g} {unit}"

        lines.append(
            f"| {name} | {td['predicted']} periods | {show(td['measured'], 'periods')} | "
            f"{dm['delay_ms']:.1f} ms = {dm['delay_periods']:.2f} periods (PM {dm['phase_margin_deg']:.1f} deg "
            f"at {dm['crossover_rad_s']:.2f} rad/s) | {ta['predicted']:g} ms | {show(ta['measured'], 'ms')} |"
        )
    return "\n".join(lines)


def write_figure(path: Path, result: dict) -> None:
    """Predicted beside measured: the rig loop's per-tick spectral radius against the torque delay, and
    the measured trials' internal force against the torque delay and against the tip age (PNG)."""
    from handover.tools.reports.common import pyplot as _plt

    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    colours = {"paper": "tab:blue", "redesign": "tab:orange"}
    for name, d in result["designs"].items():
        c = colours[name]
        radii = d["prediction"]["spectral_radius_by_torque_delay"]
        axes[0].plot(
            range(len(radii)),
            radii,
            "o-",
            ms=3,
            color=c,
            label=f"{name}: predicted {d['torque_delay_periods']['predicted']}",
        )
        if d["torque_delay_periods"]["measured"] is not None:
            axes[0].axvline(
                d["torque_delay_periods"]["measured"],
                color=c,
                ls="--",
                label=f"{name}: measured {d['torque_delay_periods']['measured']}",
            )
        axes[0].axvline(
            d["delay_margin"]["delay_periods"],
            color=c,
            ls=":",
            lw=1,
            label=f"{name}: delay margin {d['delay_margin']['delay_periods']:.2f}",
        )
        if d["measurement"] is None:
            continue
        for ax, kind in ((axes[1], "torque_delay_periods"), (axes[2], "tip_age_ms")):
            trials = sorted(d["measurement"]["trials"][kind], key=lambda r: r["value"])
            for r in trials:
                f = r["max_internal_force_N"]
                y = f if (f is not None and r["completed"]) else 9.5
                ax.plot(r["value"], min(y, 9.5), "o" if r["passed"] else "x", color=c, ms=6)
            ax.plot([], [], "o", color=c, label=f"{name}: pass")
            ax.plot([], [], "x", color=c, label=f"{name}: fail (not done or fallen: top)")
        axes[2].axvline(d["tip_age_ms"]["predicted"], color=c, ls=":", lw=1, label=f"{name}: predicted (guard)")
    first = next(iter(result["designs"].values()))
    pd = first["prediction"]["free_arm_pd_radius_by_torque_delay"]
    pd_stable = first["prediction"]["torque_delay_pd_loops_periods"]["free_arm_pd"]
    axes[0].plot(
        range(len(pd)), pd, "s-", ms=3, color="tab:gray", label=f"free arm's PD through eq. 12: stable to {pd_stable}"
    )
    axes[0].axhline(1.0, color="k", lw=0.8)
    axes[0].set(
        xlabel="torque-path delay (periods of 3 ms)",
        ylabel="spectral radius per tick",
        ylim=(0.975, 1.005),
        title="predicted: rig loop (K, Kalman filter, eq. 12 = I)",
    )
    for ax, label in ((axes[1], "torque-path delay (periods)"), (axes[2], "tip latency (ms)")):
        ax.axhline(paper.INTERNAL_FORCE_BOUND_N, color="r", lw=0.8)
        ax.set(xlabel=label, ylabel="max internal force (N)", ylim=(0, 10), title="measured hand-overs")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
