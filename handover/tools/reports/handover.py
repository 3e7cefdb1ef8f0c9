"""The hand-over report: the paper's Figures 4/5 panels of a run (or two side by side)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from handover.metrics import internal_force
from handover.tools.mcap.reader import iter_recorded, read_metadata, read_run_config
from shared import keys
from shared.config import DEFAULTS
from shared.errors import ConfigError
from shared.processes import CONTROLLERS

if TYPE_CHECKING:
    from matplotlib.axes import Axes

from handover.tools.reports.common import Progress, controller_of_topic, fmt, pyplot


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
    return f"{path.name}: max |f_int| {fmt(m, 2)} N, max |theta| {np.degrees(numbers['max_abs_theta_rad']):.2f} deg"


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
    plt = pyplot()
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
        lines.append(f"| {label} | " + " | ".join(fmt(r[name], digits) for r in runs) + " |")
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
