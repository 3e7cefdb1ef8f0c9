"""Reports from MCAP recordings: controller timing jitter, the paper's Figures 4/5, camera video.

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

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from handover.metrics import internal_force
from handover.tools.mcap.reader import Recorded, iter_recorded, read_metadata, read_run_config
from handover.tools.mcap.schemas import COMPRESSED_IMAGE, RAW_IMAGE
from shared import keys
from shared.config import DEFAULTS
from shared.errors import ConfigError
from shared.processes import CONTROLLERS
from shared.rt import deadline_misses, percentiles

if TYPE_CHECKING:
    from matplotlib.axes import Axes

Progress = Callable[[str], None]

OK, NO_DATA, WARN, ERROR = "OK", "NO DATA", "WARN", "ERROR"
_LEVEL = {OK: 0, NO_DATA: 1, WARN: 2, ERROR: 3}
"""A check without data is never OK: the verdict of a report with one is at least NO DATA."""
MAX_LISTED_MISSES = 50


def _plt() -> ModuleType:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _topics_of_type(path: Path, message_type: str) -> list[Recorded]:
    return [r for r in iter_recorded(path) if r.message_type == message_type]


def _fmt(v: float, digits: int = 1) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


# ---------------------------------------------------------------------------------------------
# timing
# ---------------------------------------------------------------------------------------------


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


def controller_of_topic(topic: str) -> str:
    """The controller whose per-controller topic this is (``/standby/timing`` -> ``standby``; the first
    controller for a topic of no per-controller row)."""
    try:
        return keys.controller_of(keys.key_for_topic(topic, "RIG"))
    except ConfigError:
        return CONTROLLERS[0]


def load_timings(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Each controller's ControllerTiming batches of a recording, concatenated in tick order: controller
    -> (n,) arrays, in :data:`shared.processes.CONTROLLERS` order; ConfigError when there are none."""
    batches = _topics_of_type(Path(path), "ControllerTiming")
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
    verdict = max((c["level"] for c in checks), key=_LEVEL.__getitem__)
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
    plt = _plt()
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
            f"| {c} | {x['ticks']} | {_fmt(x['lateness_p99_us'])} | {_fmt(x['compute_p99_us'])} | "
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
            f"| {name} | {p['n']} | " + " | ".join(_fmt(p[q]) for q in ("p50", "p99", "p99.9", "max", "mean")) + " |"
        )
    lines += [
        "",
        f"Loop period between consecutive ticks: mean {_fmt(s['period_mean_us'])} us, "
        f"std {_fmt(s['period_std_us'])} us.",
        "",
        "| check | value | warn | error | level |",
        "|---|---|---|---|---|",
    ]
    for c in s["checks"]:
        digits = 5 if c["unit"] == "" else 1
        lines.append(
            f"| {c['check']} | {_fmt(c['value'], digits)} {c['unit']} | {c['warn']} | {c['error']} | {c['level']} |"
        )
    lines += ["", f"Deadline misses: {s['deadline_misses']} (flagged overruns {s['overruns_flagged']}).", ""]
    lines += _controllers_markdown(s)
    if s["miss_times_s"]:
        lines.append("Times of the first misses [s]: " + ", ".join(f"{x:.3f}" for x in s["miss_times_s"]))
        lines.append("")
    lines += ["![histograms](timing_hist.png)", "", "![time series](timing_series.png)", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# hand-over figures (paper Figures 4 and 5)
# ---------------------------------------------------------------------------------------------


def load_run(path: str | Path) -> dict[str, Any]:
    """Per-tick arrays of a recorded hand-over on the ground-truth time base, with the recording's
    ``metadata`` and ``run_config`` (its run configuration as a dict; None if it carries none).

    ``t_s`` (n,), ``p_base_m`` (n, 3), ``theta_rad`` (n, 2), ``f_meas_N`` (n, 2, 3) (hand
    forces on the base, truth), ``rho`` (n, 2) and ``phase`` (n,) (the newest state, at or before each
    truth sample, of the controller that led then: :func:`leader_states`), ``holding`` (n, 2),
    ``f_int_N`` (n, 2) (:func:`handover.metrics.internal_force`), ``sigma`` (n, 2) or None: the shares
    of controller and standby the plant applied (:func:`sigma_of`). Needs the ground-truth channel
    (GroundTruth or the in-process SimGroundTruth) and a controller state channel.
    """
    path = Path(path)
    gt: list[dict[str, Any]] = []
    states: dict[str, list[dict[str, Any]]] = {}
    auths: list[dict[str, Any]] = []
    for r in iter_recorded(path):
        if r.topic.endswith(keys.topic("ground_truth")):
            gt.append(r.obj)
        elif r.message_type == "ControllerState":
            states.setdefault(controller_of_topic(r.topic), []).append(r.obj)
        elif r.message_type == "Authority":
            auths.append(r.obj)
    if not gt or not states:
        raise ConfigError(
            f"{path}: needs {keys.topic('ground_truth')} and {keys.topic('controller_state')} channels "
            f"(found {len(gt)} and {sum(map(len, states.values()))} messages)"
        )
    t = np.array([g["t_sim_s"] for g in gt])
    f_meas = np.array([g["f_W_hand"] for g in gt], dtype=np.float64)
    if "holding" in gt[0]:
        holding = np.array([g["holding"] for g in gt], dtype=bool)
    else:  # live GroundTruth: a hand's weld force is exactly zero while it is open
        holding = np.linalg.norm(f_meas, axis=2) > 0.0
    run_config = _run_config_dict(path)
    period_s = float((run_config or {}).get("period_s", DEFAULTS.period_s))
    rho, phase = leader_states(t, states, auths, period_s)
    return {
        "t_s": t,
        "p_base_m": np.array([g["p_W_base"] for g in gt], dtype=np.float64),
        "theta_rad": np.array([g["theta"] for g in gt], dtype=np.float64),
        "f_meas_N": f_meas,
        "rho": rho,
        "phase": phase,
        "holding": holding,
        "f_int_N": internal_force(f_meas, rho),
        "sigma": sigma_of(t, gt, auths, period_s),
        "metadata": read_metadata(path),
        "run_config": run_config,
    }


def _newest_at(t_samples: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per time of ``t``, the index of the newest of the sorted ``t_samples`` at or before it (-1: none)."""
    return np.searchsorted(t_samples, t + 1e-9, side="right") - 1


def leaders_at(t: np.ndarray, auths: list[dict[str, Any]], period_s: float) -> np.ndarray:
    """(n,) the controller that led at each time of ``t`` by the recorded Authority messages (JSON,
    from period ``k`` on); the first controller before any and in a recording without any."""
    out = np.full(t.size, CONTROLLERS[0], dtype=object)
    if auths:
        a = sorted(auths, key=lambda x: x["k"])
        j = _newest_at(np.array([x["k"] * period_s for x in a]), t)
        out[j >= 0] = np.array([x["active"] for x in a], dtype=object)[j[j >= 0]]
    return out


def leader_states(
    t: np.ndarray, states: dict[str, list[dict[str, Any]]], auths: list[dict[str, Any]], period_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """``rho`` (n, 2) and ``phase`` (n,) at each time of ``t``: the newest ControllerState (JSON, per
    controller) at or before it of the controller that led then (:func:`leaders_at`), of the first
    controller with states when the leader has none."""
    rho, phase = np.zeros((t.size, 2)), np.full(t.size, "", dtype=object)
    who = leaders_at(t, auths, period_s)
    who[~np.isin(who, list(states))] = next(iter(states))
    for c, st in states.items():
        order = sorted(range(len(st)), key=lambda i: st[i]["t_sim_s"])
        t_state = np.array([st[i]["t_sim_s"] for i in order])
        mine = who == c
        idx = np.clip(_newest_at(t_state, t[mine]), 0, len(st) - 1)
        rho[mine] = np.array([st[i]["rho"] for i in order], dtype=np.float64)[idx]
        phase[mine] = np.array([st[i]["phase"] for i in order], dtype=object)[idx]
    return rho, phase.astype(str)


def sigma_of(
    t: np.ndarray, gt: list[dict[str, Any]], auths: list[dict[str, Any]], period_s: float
) -> np.ndarray | None:
    """(n, 2) the shares of :data:`~shared.processes.CONTROLLERS` applied at each time of ``t``: the
    plant's own record (the ground truth's ``sigma``, written by ``handover up --standby --out``), else
    as the recorded Authority messages say (:func:`shared.authority.swap_schedule` of a swap under way);
    None when the recording has neither (a run without the standby)."""
    if "sigma" in gt[0]:
        return np.array([g["sigma"] for g in gt], dtype=np.float64)
    if not auths:
        return None
    from shared.authority import swap_schedule

    a = sorted(auths, key=lambda x: x["k"])
    j = _newest_at(np.array([x["k"] * period_s for x in a]), t)
    out = np.zeros((t.size, len(CONTROLLERS)))
    out[:, 0] = 1.0  # before the plant's first word the controller holds all
    for i in np.nonzero(j >= 0)[0]:
        x = a[j[i]]
        shares = {x["active"]: 1.0}
        if x["swap_k0"] >= 0:
            s_from, s_to = swap_schedule(x["swap_k0"], x["omega"], period_s).shares(round(t[i] / period_s))
            shares = {x["active"]: s_from, x["swap_to"]: s_to}
        out[i] = [shares.get(c, 0.0) for c in CONTROLLERS]
    return out


def _run_config_dict(path: Path) -> dict[str, Any] | None:
    run = read_run_config(path)
    return run.as_dict() if run is not None else None


def phase_spans(t: np.ndarray, phase: np.ndarray) -> list[tuple[str, float, float]]:
    """``(phase, t_start, t_end)`` for each run of equal phase."""
    if t.size == 0:
        return []
    change = np.nonzero(phase[1:] != phase[:-1])[0] + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [t.size]])
    return [(str(phase[a]), float(t[a]), float(t[b - 1])) for a, b in zip(starts, ends)]


def handover_numbers(run: dict[str, Any]) -> dict[str, Any]:
    """The run's figures: max |theta|, internal force over the two-hand phase, phase start times, and
    ``sigma_end`` (the controllers' shares at the end; None without them)."""
    both = run["holding"].all(axis=1)
    f_int = np.linalg.norm(run["f_int_N"], axis=1)
    t = run["t_s"]
    return {
        "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
        "samples": int(t.size),
        "max_abs_theta_rad": float(np.abs(run["theta_rad"]).max()),
        "max_internal_force_N": float(f_int[both].max()) if both.any() else None,
        "rms_internal_force_N": float(np.sqrt(np.mean(f_int[both] ** 2))) if both.any() else None,
        "two_hand_samples": int(both.sum()),
        "base_travel_m": float(np.linalg.norm(run["p_base_m"][-1, :2] - run["p_base_m"][0, :2])),
        "phase_start_s": {p: round(a, 4) for p, a, _ in phase_spans(t, run["phase"])},
        "sigma_end": None if run.get("sigma") is None else [round(float(x), 6) for x in run["sigma"][-1]],
    }


_PANELS = (
    "(a) base position [m]",
    "(b) pendulum angle [deg]",
    "(c) force of each arm [N]",
    "(d) internal force [N]",
    "(e) switching parameters rho",
    "(f) controller shares sigma",
)
"""The panels: a-e the paper's, f the shares of the two controller processes (a run with the standby)."""


def _plot_run(axes: Sequence[Axes], run: dict[str, Any], title: str) -> None:
    t = run["t_s"]
    axes[0].plot(t, run["p_base_m"][:, 0], label="x")
    axes[0].plot(t, run["p_base_m"][:, 1], label="y")
    axes[1].plot(t, np.degrees(run["theta_rad"][:, 0]), label="about x")
    axes[1].plot(t, np.degrees(run["theta_rad"][:, 1]), label="about y")
    for i, color in ((0, "tab:blue"), (1, "tab:red")):
        axes[2].plot(t, run["f_meas_N"][:, i, 0], color=color, label=f"arm {i + 1} x")
        axes[2].plot(t, run["f_meas_N"][:, i, 1], color=color, ls="--", label=f"arm {i + 1} y")
    axes[3].plot(t, run["f_int_N"][:, 0], label="x")
    axes[3].plot(t, run["f_int_N"][:, 1], label="y")
    axes[3].plot(t, np.linalg.norm(run["f_int_N"], axis=1), color="k", lw=0.8, label="|f_int|")
    axes[4].plot(t, run["rho"][:, 0], label="rho1 (arm 1)")
    axes[4].plot(t, run["rho"][:, 1], label="rho2 (arm 2)")
    axes[4].set_ylim(-0.05, 1.05)
    if len(axes) > 5 and run.get("sigma") is not None:
        for i, c in enumerate(CONTROLLERS):
            axes[5].plot(t, run["sigma"][:, i], label=f"sigma {c}")
    if len(axes) > 5:
        axes[5].set_ylim(-0.05, 1.05)
    spans = phase_spans(t, run["phase"])
    for ax, label in zip(axes, _PANELS):
        ax.set_ylabel(label, fontsize=7)
        ax.legend(fontsize=6, loc="upper right")
        ax.grid(alpha=0.3)
        for _p, a, _b in spans[1:]:
            ax.axvline(a, color="gray", lw=0.6, ls=":")
    both = run["holding"].all(axis=1)
    if both.any():
        for ax in axes:
            ax.axvspan(t[both][0], t[both][-1], color="tab:green", alpha=0.06, lw=0)
    min_gap = 0.03 * (t[-1] - t[0]) if t.size else 0.0
    last = -np.inf
    for p, a, _b in spans:
        if a - last < min_gap:  # phases a few ticks long (grip -> switch): one label is enough
            continue
        last = a
        axes[0].annotate(
            p, xy=(a, 1.0), xycoords=("data", "axes fraction"), fontsize=6, rotation=45, ha="left", va="bottom"
        )
    axes[0].set_title(title, pad=28, fontsize=9)
    axes[-1].set_xlabel("t [s]")


def _run_title(path: Path, run: dict[str, Any], numbers: dict[str, Any]) -> str:
    m = numbers["max_internal_force_N"]
    return f"{path.name}: max |f_int| {_fmt(m, 2)} N, max |theta| {np.degrees(numbers['max_abs_theta_rad']):.2f} deg"


def handover_report(
    path: str | Path, out_dir: str | Path, compare: str | Path | None = None, progress: Progress | None = None
) -> dict[str, Any]:
    """Write ``handover.png`` (Figures 4/5 panels a-e), ``handover_summary.json``, ``handover.md``;
    with ``compare``, also ``handover_compare.png`` (the two runs side by side)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda s: None)
    paths = [Path(path)] + ([Path(compare)] if compare is not None else [])
    runs, numbers = [], []
    for p in paths:
        say(f"reading {p}")
        runs.append(load_run(p))
        numbers.append(handover_numbers(runs[-1]))
    plt = _plt()
    say("plotting")
    rows = 6 if any(r["sigma"] is not None for r in runs) else 5  # sigma beside rho: panel f
    fig, axes = plt.subplots(rows, 1, figsize=(8, 11 + 2 * (rows - 5)), sharex=True)
    _plot_run(axes, runs[0], _run_title(paths[0], runs[0], numbers[0]))
    fig.tight_layout()
    fig.savefig(out_dir / "handover.png", dpi=110)
    plt.close(fig)
    if compare is not None:
        fig, axes = plt.subplots(rows, 2, figsize=(14, 11 + 2 * (rows - 5)), sharex="col", sharey="row")
        for j in range(2):
            _plot_run(axes[:, j], runs[j], _run_title(paths[j], runs[j], numbers[j]))
        fig.tight_layout()
        fig.savefig(out_dir / "handover_compare.png", dpi=110)
        plt.close(fig)
    summary = {
        "runs": [
            {"file": str(p), "metadata": r["metadata"], "run_config": r["run_config"], **n}
            for p, r, n in zip(paths, runs, numbers)
        ]
    }
    (out_dir / "handover_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out_dir / "handover.md").write_text(_handover_markdown(summary, compare is not None))
    say(f"wrote {out_dir}")
    return summary


_LISTED_SETTINGS = ("scenario", "switching", "design", "period_s", "seed")
"""The run settings the hand-over report's table lists per run."""


def _setting(run_config: dict[str, Any] | None, name: str) -> str:
    return "n/a (no run configuration)" if run_config is None else f"{run_config.get(name, 'n/a')}"


def _handover_markdown(summary: dict[str, Any], compared: bool) -> str:
    runs = summary["runs"]
    lines = [
        "# Hand-over (paper Figures 4/5)",
        "",
        "| | " + " | ".join(Path(r["file"]).name for r in runs) + " |",
        "|---|" + "---|" * len(runs),
    ]
    rows = (
        ("duration [s]", "duration_s", 2),
        ("max abs theta [rad]", "max_abs_theta_rad", 4),
        ("max internal force, both holding [N]", "max_internal_force_N", 3),
        ("rms internal force, both holding [N]", "rms_internal_force_N", 3),
        ("base travel in xy [m]", "base_travel_m", 3),
    )
    for label, name, digits in rows:
        lines.append(f"| {label} | " + " | ".join(_fmt(r[name], digits) for r in runs) + " |")
    for name in _LISTED_SETTINGS:  # from each recording's run configuration
        lines.append(f"| {name} | " + " | ".join(_setting(r["run_config"], name) for r in runs) + " |")
    if any(r.get("sigma_end") is not None for r in runs):  # a run with the standby: panel f
        lines.append(
            "| controller shares sigma at the end | " + " | ".join(str(r.get("sigma_end")) for r in runs) + " |"
        )
    lines += ["", "Phase start times [s]:", ""]
    for r in runs:
        lines.append(f"- {Path(r['file']).name}: " + ", ".join(f"{p} {t:.3f}" for p, t in r["phase_start_s"].items()))
    lines += ["", "![hand-over](handover.png)", ""]
    if compared:
        lines += ["![comparison](handover_compare.png)", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# video
# ---------------------------------------------------------------------------------------------


def video_report(
    path: str | Path, out_file: str | Path, fps: float | None = None, progress: Progress | None = None
) -> dict[str, Any]:
    """Camera frames of a recording with the tracked tip (TipEstimate.pixel) drawn, as MP4 (mp4v).

    A frame's tip is the estimate with the same capture time (``t_capture_s``); frames
    without one show no marker. ``fps`` defaults to the recorded frame rate (sim time).
    Returns ``{"frames", "frames_with_tip", "fps", "file", "size"}``.
    """
    import cv2

    path = Path(path)
    say = progress or (lambda s: None)
    # first pass: tips by capture time, frame times and size (frames are streamed in the second pass,
    # a long raw recording does not fit in memory)
    tips: dict[int, tuple[float, float]] = {}
    t_capture, size = [], None
    for r in iter_recorded(path):
        if r.message_type == "TipEstimate" and r.obj["found"]:
            tips[round(r.obj["t_capture_s"] * 1e6)] = (r.obj["pixel"][0], r.obj["pixel"][1])
        elif r.schema_name in (RAW_IMAGE, COMPRESSED_IMAGE):
            t_capture.append(r.obj["t_capture_s"])
            if size is None:
                first = r.frame()
                size = (first.width, first.height)
    if size is None:
        raise ConfigError(f"{path}: no camera frames (record {keys.topic('camera_frame')})")
    if fps is None:
        d = np.diff(np.array(t_capture))
        d = d[d > 0]
        fps = float(1.0 / np.median(d)) if d.size else 30.0
    out_file = Path(out_file)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(out_file), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise ConfigError(f"cannot open {out_file} for writing with the mp4v codec")
    with_tip = 0
    try:
        frames = (r for r in iter_recorded(path) if r.schema_name in (RAW_IMAGE, COMPRESSED_IMAGE))
        for i, rec in enumerate(frames):
            frame = rec.frame()
            img = frame.image()
            if frame.encoding == "rgb8":
                img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            elif frame.encoding == "mono8":
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            else:
                img = img.copy()
            if (frame.width, frame.height) != size:
                img = cv2.resize(img, size)
            tip = tips.get(round(frame.t_capture_s * 1e6))
            if tip is not None:
                with_tip += 1
                u, v = round(tip[0]), round(tip[1])
                cv2.circle(img, (u, v), max(3, size[0] // 60), (0, 0, 255), 2)
                cv2.drawMarker(img, (u, v), (0, 255, 255), cv2.MARKER_CROSS, max(6, size[0] // 30), 1)
            cv2.putText(
                img,
                f"t={frame.t_capture_s:.3f}s",
                (4, 14),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
            writer.write(img)
            if i % 200 == 0:
                say(f"frame {i + 1}/{len(t_capture)}")
    finally:
        writer.release()
    say(f"wrote {out_file}")
    return {
        "frames": len(t_capture),
        "frames_with_tip": with_tip,
        "fps": fps,
        "file": str(out_file),
        "size": list(size),
    }
