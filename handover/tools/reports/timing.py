"""The timing report: controller lateness and compute per tick, percentiles, misses, a verdict."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from handover.tools.mcap.reader import Recorded, read_run_config
from shared import keys
from shared.config import DEFAULTS
from shared.errors import ConfigError
from shared.processes import CONTROLLERS
from shared.rt import deadline_misses, percentiles

if TYPE_CHECKING:
    pass

from handover.tools.reports.common import (
    ERROR,
    LEVEL,
    MAX_LISTED_MISSES,
    NO_DATA,
    OK,
    WARN,
    Progress,
    controller_of_topic,
    fmt,
    messages_of_type,
    pyplot,
)


@dataclass(frozen=True)
class TimingThresholds:
    """Warn/error levels of the timing verdict (period ``period_s``; µs, ms, fractions).

    Every figure is on the controller's own clock (:class:`~shared.messages.ControllerTiming`), so
    the checks mean the same whichever host the plant runs on. Periodicity (ros2_control:
    ``periodicity.mean_error`` / ``standard_deviation``): p99 of the lateness (wake-up minus
    release). Execution time (``execution_time.mean_error``): p99 of the compute time. Deadline
    misses: fraction of ticks that missed their deadline (:func:`shared.rt.deadline_misses`: torques
    out more than one period after the release, or flagged as overrun; none in ``lockstep``). Input ages: p99
    of the time since the freshest joint state / tip estimate arrived, at the tick. A check whose
    figure has no data (no ticks, no input seen) is ``NO DATA``, never OK.
    """

    period_s: float = DEFAULTS.period_s
    lockstep: bool = False
    """Whether the recording is of a lockstep run (its run configuration's; no deadlines)."""
    lateness_p99_warn_us: float = 750.0
    lateness_p99_error_us: float = 1500.0
    compute_p99_warn_us: float = 1500.0
    compute_p99_error_us: float = 2700.0
    miss_fraction_warn: float = 1e-3
    miss_fraction_error: float = 1e-2
    joint_age_p99_warn_ms: float = 3.0
    joint_age_p99_error_ms: float = 6.0
    tip_age_p99_warn_ms: float = 40.0
    tip_age_p99_error_ms: float = 80.0


PERIOD_FLAG = "--period-ms"
"""The flag of ``handover report timing`` that gives the period of a recording without a run configuration."""


def timing_thresholds(
    path: str | Path, period_s: float | None = None, base: TimingThresholds = TimingThresholds()
) -> TimingThresholds:
    """``base`` at the control period of recording ``path``: its run configuration's ``period_s``.
    ``period_s`` (s, from :data:`PERIOD_FLAG`) is for a recording without a run configuration;
    ConfigError when such a recording gets none (the message names the flag), when ``period_s`` is
    not > 0, or when it disagrees with the period the recording carries."""
    if period_s is not None and not period_s > 0.0:
        raise ConfigError(f"{PERIOD_FLAG} must be > 0, got {period_s * 1e3:g}")
    run = read_run_config(path)
    if run is None:
        if period_s is None:
            raise ConfigError(
                f"{path} carries no run configuration (recorded before recordings held one): "
                f"give its control period with {PERIOD_FLAG} MS, e.g. {PERIOD_FLAG} "
                f"{DEFAULTS.period_s * 1e3:g}"
            )
        return replace(base, period_s=period_s)
    if period_s is not None and abs(period_s - run.period_s) > 1e-12:
        raise ConfigError(
            f"{path} was recorded with period_s = {run.period_s:g} s (its run configuration); "
            f"{PERIOD_FLAG} {period_s * 1e3:g} disagrees ({PERIOD_FLAG} is for recordings "
            f"without a run configuration)"
        )
    return replace(base, period_s=run.period_s, lockstep=run.lockstep)


def load_timings(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Each controller's ControllerTiming batches of a recording, concatenated in tick order: controller
    -> (n,) arrays, in :data:`shared.processes.CONTROLLERS` order; ConfigError when there are none."""
    batches = messages_of_type(Path(path), "ControllerTiming")
    if not batches:
        raise ConfigError(f"{path}: no ControllerTiming channel (record {keys.topic('controller_timing')})")
    by: dict[str, list[Recorded]] = {}
    for b in batches:
        by.setdefault(controller_of_topic(b.topic), []).append(b)
    return {c: _concat_timing(by[c]) for c in CONTROLLERS if c in by}


def load_timing(path: str | Path) -> dict[str, np.ndarray]:
    """The ControllerTiming batches of the recording's first controller (:func:`load_timings`)."""
    return next(iter(load_timings(path).values()))


def _concat_timing(batches: list[Recorded]) -> dict[str, np.ndarray]:
    names = ("tick", "lateness_us", "compute_us", "joint_age_ms", "tip_age_ms", "overrun")
    out = {n: np.concatenate([np.asarray(b.obj[n]) for b in batches]) for n in names}
    out["tick"] = out["tick"].astype(np.int64)
    out["overrun"] = out["overrun"].astype(bool)
    for n in names[1:5]:
        out[n] = out[n].astype(np.float64)
    order = np.argsort(out["tick"], kind="stable")
    return {n: v[order] for n, v in out.items()}


def _check(name: str, value: float, warn: float, error: float, unit: str) -> dict[str, Any]:
    if value is None or not np.isfinite(value):
        level = NO_DATA
    else:
        level = ERROR if value > error else WARN if value > warn else OK
    return {"check": name, "value": value, "warn": warn, "error": error, "unit": unit, "level": level}


def timing_summary(t: dict[str, np.ndarray], th: TimingThresholds = TimingThresholds()) -> dict[str, Any]:
    """Percentiles, misses, periodicity and verdict of concatenated timing records ``t``."""
    period_us = th.period_s * 1e6
    miss = deadline_misses(t["lateness_us"], t["compute_us"], t["overrun"], th.period_s, th.lockstep)
    t_s = t["tick"] * th.period_s
    # actual loop period between consecutive ticks (ros2_control's periodicity figure)
    wake_us = t["tick"] * period_us + t["lateness_us"]
    consecutive = np.diff(t["tick"]) == 1
    periods_us = np.diff(wake_us)[consecutive]
    ages = {n: t[n][t[n] >= 0.0] for n in ("joint_age_ms", "tip_age_ms")}
    stats = {
        "lateness_us": percentiles(t["lateness_us"]).as_dict(),
        "compute_us": percentiles(t["compute_us"]).as_dict(),
        "joint_age_ms": percentiles(ages["joint_age_ms"]).as_dict(),
        "tip_age_ms": percentiles(ages["tip_age_ms"]).as_dict(),
    }
    ticks = int(t["tick"].size)
    span = int(t["tick"][-1] - t["tick"][0] + 1) if ticks else 0
    checks = [
        _check(
            "periodicity (lateness p99)",
            stats["lateness_us"]["p99"],
            th.lateness_p99_warn_us,
            th.lateness_p99_error_us,
            "us",
        ),
        _check(
            "execution time (compute p99)",
            stats["compute_us"]["p99"],
            th.compute_p99_warn_us,
            th.compute_p99_error_us,
            "us",
        ),
        _check(
            "deadline misses (fraction)",
            float(miss.mean()) if ticks else float("nan"),
            th.miss_fraction_warn,
            th.miss_fraction_error,
            "",
        ),
        _check(
            "joint state age", stats["joint_age_ms"]["p99"], th.joint_age_p99_warn_ms, th.joint_age_p99_error_ms, "ms"
        ),
        _check("tip estimate age", stats["tip_age_ms"]["p99"], th.tip_age_p99_warn_ms, th.tip_age_p99_error_ms, "ms"),
    ]
    verdict = max((c["level"] for c in checks), key=LEVEL.__getitem__)
    return {
        "ticks": ticks,
        "ticks_missing": span - ticks,
        "period_us": period_us,
        **stats,
        "period_mean_us": float(periods_us.mean()) if periods_us.size else float("nan"),
        "period_std_us": float(periods_us.std()) if periods_us.size else float("nan"),
        "deadline_misses": int(miss.sum()),
        "overruns_flagged": int(t["overrun"].sum()),
        "miss_times_s": [round(float(x), 6) for x in t_s[miss][:MAX_LISTED_MISSES]],
        "checks": checks,
        "verdict": verdict,
        "thresholds": asdict(th),
    }


def timing_report(
    path: str | Path, out_dir: str | Path, th: TimingThresholds | None = None, progress: Progress | None = None
) -> dict[str, Any]:
    """Write ``timing_hist.png``, ``timing_series.png``, ``timing_summary.json``, ``timing.md`` to ``out_dir``.
    ``th`` None: the default thresholds at the recording's own period (:func:`timing_thresholds`). The
    figures and plots are of the recording's first controller (``controller``); ``controllers`` gives
    every controller found (the standby's too, ``handover up --standby``) in one line each: ticks,
    lateness and compute p99, deadline misses, verdict. The summary gains ``run_config``: the
    recording's run configuration (None if it carries none)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda s: None)
    say(f"reading {path}")
    th = timing_thresholds(path) if th is None else th
    timings = load_timings(path)
    name, t = next(iter(timings.items()))
    run = read_run_config(path)
    s = {
        **timing_summary(t, th),
        "controller": name,
        "controllers": {c: _controller_line(timing_summary(tc, th)) for c, tc in timings.items()},
        "run_config": run.as_dict() if run is not None else None,
    }
    say(f"{s['ticks']} ticks; plotting")
    _plot_timing(out_dir, t, s, th)
    (out_dir / "timing_summary.json").write_text(json.dumps(s, indent=2) + "\n")
    (out_dir / "timing.md").write_text(_timing_markdown(path, s))
    say(f"wrote {out_dir}")
    return s


def _plot_timing(out_dir: Path, t: dict[str, np.ndarray], s: dict[str, Any], th: TimingThresholds) -> None:
    """``timing_hist.png`` and ``timing_series.png`` of one controller's timing ``t`` (its summary ``s``)."""
    plt = pyplot()
    period_us = th.period_s * 1e6
    t_s = t["tick"] * th.period_s
    miss = deadline_misses(t["lateness_us"], t["compute_us"], t["overrun"], th.period_s, th.lockstep)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, name, warn, err in (
        (axes[0], "lateness_us", th.lateness_p99_warn_us, th.lateness_p99_error_us),
        (axes[1], "compute_us", th.compute_p99_warn_us, th.compute_p99_error_us),
    ):
        v = t[name]
        ax.hist(v, bins=100, log=True, color="tab:blue")
        for q, style in (("p50", ":"), ("p99", "--"), ("p99.9", "-.")):
            ax.axvline(s[name][q], color="k", ls=style, lw=1, label=f"{q} {s[name][q]:.0f} us")
        ax.axvline(warn, color="orange", lw=1, label=f"warn {warn:.0f} us")
        ax.axvline(err, color="red", lw=1, label=f"error {err:.0f} us")
        ax.set_xlabel(name.replace("_us", " [us]"))
        ax.set_ylabel("ticks")
        ax.legend(fontsize=7)
    fig.suptitle(f"controller timing, {s['ticks']} ticks, verdict {s['verdict']}")
    fig.tight_layout()
    fig.savefig(out_dir / "timing_hist.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    axes[0].plot(t_s, t["lateness_us"], lw=0.5, label="lateness")
    axes[0].plot(t_s[miss], t["lateness_us"][miss], "rx", ms=4, label=f"deadline miss ({int(miss.sum())})")
    axes[0].set_ylabel("lateness [us]")
    axes[0].legend(fontsize=7)
    axes[1].plot(t_s, t["compute_us"], lw=0.5, color="tab:green")
    axes[1].axhline(period_us, color="red", lw=1, label="period")
    axes[1].set_ylabel("compute [us]")
    axes[1].legend(fontsize=7)
    for name, label in (("joint_age_ms", "joint state age"), ("tip_age_ms", "tip estimate age")):
        v = np.where(t[name] >= 0.0, t[name], np.nan)
        axes[2].plot(t_s, v, lw=0.5, label=label)
    axes[2].set_ylabel("input age [ms]")
    axes[2].set_xlabel("controller time (tick x period) [s]")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "timing_series.png", dpi=110)
    plt.close(fig)


def _controller_line(s: dict[str, Any]) -> dict[str, Any]:
    """One controller's line of the timing report (:func:`timing_summary` ``s``)."""
    return {
        "ticks": s["ticks"],
        "lateness_p99_us": s["lateness_us"]["p99"],
        "compute_p99_us": s["compute_us"]["p99"],
        "deadline_misses": s["deadline_misses"],
        "verdict": s["verdict"],
    }


def _controllers_markdown(s: dict[str, Any]) -> list[str]:
    """The per-controller table of the timing report (every controller the recording holds)."""
    lines = [
        f"Controllers in the recording (the figures above: {s.get('controller', CONTROLLERS[0])}):",
        "",
        "| controller | ticks | lateness p99 [us] | compute p99 [us] | deadline misses | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for c, x in s.get("controllers", {}).items():
        lines.append(
            f"| {c} | {x['ticks']} | {fmt(x['lateness_p99_us'])} | {fmt(x['compute_p99_us'])} | "
            f"{x['deadline_misses']} | {x['verdict']} |"
        )
    return [*lines, ""]


def _timing_markdown(path: str | Path, s: dict[str, Any]) -> str:
    lines = [
        f"# Controller timing: {Path(path).name}",
        "",
        f"**Verdict: {s['verdict']}** ({s['ticks']} ticks, period {s['period_us']:.0f} us "
        f"{'from the recording' if s.get('run_config') else 'as given'}, "
        f"{s['ticks_missing']} ticks missing from the record)",
        "",
        "| figure | n | p50 | p99 | p99.9 | max | mean |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in ("lateness_us", "compute_us", "joint_age_ms", "tip_age_ms"):
        p = s[name]
        lines.append(
            f"| {name} | {p['n']} | " + " | ".join(fmt(p[q]) for q in ("p50", "p99", "p99.9", "max", "mean")) + " |"
        )
    lines += [
        "",
        f"Loop period between consecutive ticks: mean {fmt(s['period_mean_us'])} us, std {fmt(s['period_std_us'])} us.",
        "",
        "| check | value | warn | error | level |",
        "|---|---|---|---|---|",
    ]
    for c in s["checks"]:
        digits = 5 if c["unit"] == "" else 1
        lines.append(
            f"| {c['check']} | {fmt(c['value'], digits)} {c['unit']} | {c['warn']} | {c['error']} | {c['level']} |"
        )
    lines += ["", f"Deadline misses: {s['deadline_misses']} (flagged overruns {s['overruns_flagged']}).", ""]
    lines += _controllers_markdown(s)
    if s["miss_times_s"]:
        lines.append("Times of the first misses [s]: " + ", ".join(f"{x:.3f}" for x in s["miss_times_s"]))
        lines.append("")
    lines += ["![histograms](timing_hist.png)", "", "![time series](timing_series.png)", ""]
    return "\n".join(lines)
