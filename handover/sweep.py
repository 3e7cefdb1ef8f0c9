"""Sweeps of the in-process hand-over over a grid of run settings (``handover sweep``).

* **Grid** (:func:`grid_points`): a base :class:`~shared.config.RunConfig` and axes, each a
  ``RunConfig`` field with a list of values (strings, coerced as ``--set`` coerces them); the points
  are the axes' cartesian product, in the axes' order, the last axis varying fastest.
* **Runner** (:func:`run_point`): one point's :func:`handover.sim.run` (the relay's
  :func:`handover.relay.run_relay`) as a JSON row (:data:`ROW_FIELDS`).
  A plain function of a plain dict, so a local process pool or a Dask cluster can ship it.
* **Execution** (:func:`execute`): the points not yet in ``runs.jsonl`` (one JSON line per finished run,
  appended as each finishes, so an interrupted sweep resumes where it stopped) on the local cores
  (``concurrent.futures.ProcessPoolExecutor``, one process per core) or on a Dask cluster
  (``dask.distributed.Client(address)``, the optional extra ``[sweep]``).
* **Table** (:func:`table`, :func:`markdown`) and **figure** (:func:`figure`): the rows grouped over the
  seeds: completion rate, internal force (max and rms), max tilt, against the error scale
  (:func:`shared.model_error.error_scale`), one curve per switching, the paper's 4 N line drawn.

Runs are deterministic (a point's row depends on its configuration only), so the table is the same
whichever way the runs were executed and in whatever order they finished.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

# Offscreen rendering through EGL unless the environment chose a backend, as `handover` itself does: a
# Dask worker that unpickles run_point imports MuJoCo (which picks its GL backend then) through here.
os.environ.setdefault("MUJOCO_GL", "egl")

from shared import model_error, paper
from shared.config import RunConfig, override
from shared.errors import ConfigError, SimulationDiverged

ROWS_FILE = "runs.jsonl"
SUMMARY_FIELDS = (
    "completed",
    "fallen",
    "max_internal_force_N",
    "rms_internal_force_N",
    "max_abs_theta_rad",
    "max_force_jump_N",
    "safe_state_events",
    "tip_updates",
    "duration_s",
    "t_rho1_below_0.1_s",
    "max_internal_force_sharing_N",
)
"""The summary fields a row keeps (:func:`handover.summary.run_summary`)."""
ROW_FIELDS = ("config", "error_scale", *SUMMARY_FIELDS, "error", "wall_s")
"""A row: the run's whole configuration (``RunConfig.as_dict``, also the resume key), its error scale,
the summary fields, ``error`` (why a run could not finish, "" if it did) and the run's wall time (s;
not in the table: the one value that is not deterministic)."""


@dataclass(frozen=True)
class Point:
    """One run of the grid: its ``run`` configuration and the axes' values that made it (``axes``)."""

    run: RunConfig
    axes: tuple[tuple[str, Any], ...]

    @property
    def key(self) -> str:
        """The resume key: the whole configuration as canonical JSON."""
        return config_key(self.run.as_dict())


def config_key(config: dict[str, Any]) -> str:
    return json.dumps(config, sort_keys=True)


CAMERA_AT_PERIOD = "period"
"""A ``camera_rate_hz`` axis value: one camera frame per control period (``1 / period_s``), the point's own."""


def grid_points(base: RunConfig, axes: Sequence[tuple[str, Sequence[str]]]) -> list[Point]:
    """Every point of ``base`` x the cartesian product of ``axes`` (field, values); ConfigError for an
    unknown field, a bad value or an axis given twice. A ``camera_rate_hz`` of :data:`CAMERA_AT_PERIOD`
    is the point's ``1 / period_s`` (its axis value stays the word, so the table groups the points by it)."""
    names = [name for name, _ in axes]
    if len(set(names)) != len(names):
        raise ConfigError(f"a sweep axis is given twice: {names}")
    points = []
    for combo in itertools.product(*(values for _, values in axes)):
        fields = dict(zip(names, combo))
        at_period = fields.get("camera_rate_hz") == CAMERA_AT_PERIOD
        if at_period:
            del fields["camera_rate_hz"]
        run = override(base, fields, "sweep grid")
        if at_period:
            run = override(run, {"camera_rate_hz": repr(1.0 / run.period_s)}, "sweep grid")
        values = {n: CAMERA_AT_PERIOD if n == "camera_rate_hz" and at_period else getattr(run, n) for n in names}
        points.append(Point(run, tuple(values.items())))
    return points


def run_point(config: dict[str, Any]) -> dict[str, Any]:
    """Run one point (``config``: :meth:`RunConfig.as_dict`) in this process; its row (:data:`ROW_FIELDS`).

    A run the physics, the configuration or the model builder stops (:class:`SimulationDiverged`,
    :class:`ConfigError`, MuJoCo's ``ValueError``) is a row too, not completed, with ``error`` saying
    why: a sweep goes on past a point that breaks."""
    from handover.relay import run_relay
    from handover.sim import SimConfig
    from handover.sim import run as run_sim

    run = override(RunConfig(), config, "sweep point")
    if run.scenario == "relay":  # the relay along n arms (handover.relay); its summary has no flow times
        run_sim = run_relay
    t0 = time.perf_counter()
    row: dict[str, Any] = {"config": config, "error_scale": model_error.error_scale(run)}
    try:
        summary = run_sim(SimConfig(run)).summary
        row.update({f: summary.get(f) for f in SUMMARY_FIELDS}, error="")
    except (SimulationDiverged, ValueError) as exc:  # the point's own failure (ConfigError too), in its row
        row.update({f: None for f in SUMMARY_FIELDS}, completed=False, error=f"{type(exc).__name__}: {exc}")
    row["wall_s"] = round(time.perf_counter() - t0, 3)
    return row


def read_rows(path: Path) -> dict[str, dict[str, Any]]:
    """The rows already in ``path`` (``runs.jsonl``) by resume key; a torn last line (an interrupted
    write) is skipped."""
    rows: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return rows
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "config" in row:
            rows[config_key(row["config"])] = row
    return rows


def _drop_torn_tail(path: Path) -> None:
    """Cut a torn last line (an interrupted write: no newline at the end) off ``path``, so the next row
    appended starts a line of its own instead of continuing the fragment (which made both unreadable)."""
    if not path.exists():
        return
    with path.open("rb+") as f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return
        f.seek(0)
        keep = f.read().rfind(b"\n") + 1  # 0: the whole file is one torn line
        f.truncate(keep)


def _local(configs: list[dict[str, Any]], jobs: int) -> Iterator[dict[str, Any]]:
    """The rows of ``configs`` as they finish, on ``jobs`` local processes (spawned: no GL state or
    threads of this process are inherited)."""
    import multiprocessing

    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_point, c) for c in configs]
        for future in as_completed(futures):
            yield future.result()


def _dask(configs: list[dict[str, Any]], address: str) -> Iterator[dict[str, Any]]:
    """The rows of ``configs`` as they finish, on the Dask cluster at ``address`` (its workers must have
    this package installed)."""
    try:
        from dask.distributed import Client
        from dask.distributed import as_completed as dask_completed
    except ImportError:
        raise ConfigError(
            "--scheduler needs dask.distributed: pip install 'handover[sweep]' (or dask[distributed])"
        ) from None
    with Client(address) as client:
        futures = client.map(run_point, configs, pure=False)
        for future in dask_completed(futures):
            yield future.result()


def default_jobs() -> int:
    """One process per core this process may run on (``taskset`` respected)."""
    return max(1, len(os.sched_getaffinity(0)))


def execute(
    points: Sequence[Point],
    out: Path,
    jobs: int | None = None,
    scheduler: str | None = None,
    progress: Callable[[int, int, dict[str, Any] | None], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the points not yet in ``out/runs.jsonl``, appending each row as it finishes; every point's
    row, in the points' order. ``scheduler``: a Dask scheduler address (None: ``jobs`` local
    processes, default :func:`default_jobs`). ``progress(done, total, row)`` after each run (and once
    before, with ``row`` None)."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / ROWS_FILE
    _drop_torn_tail(path)
    done = read_rows(path)
    todo = [p.run.as_dict() for p in points if p.key not in done]
    total, n_done = len(points), len(points) - len(todo)
    if progress is not None:
        progress(n_done, total, None)
    if todo:
        rows: Iterable[dict[str, Any]] = _dask(todo, scheduler) if scheduler else _local(todo, jobs or default_jobs())
        with path.open("a") as f:
            for row in rows:
                f.write(json.dumps(row) + "\n")
                f.flush()
                done[config_key(row["config"])] = row
                n_done += 1
                if progress is not None:
                    progress(n_done, total, row)
    return [done[p.key] for p in points]


class ProgressBar:
    """``sweep [#####.....] 12/72  ETA 3m10s`` on ``stream`` (stderr): redrawn in place on a terminal, one
    line per finished run otherwise; nothing when not ``enabled``."""

    def __init__(self, enabled: bool = True, stream: TextIO | None = None, width: int = 30) -> None:
        self.enabled, self._stream, self.width = enabled, stream, width
        self._t0 = time.monotonic()
        self._first: int | None = None

    def __call__(self, done: int, total: int, row: dict[str, Any] | None) -> None:
        if not self.enabled:
            return
        stream = self._stream or sys.stderr
        if self._first is None:
            self._first, self._t0 = done, time.monotonic()
        filled = self.width * done // max(total, 1)
        ran = done - self._first
        eta = (time.monotonic() - self._t0) / ran * (total - done) if ran else math.nan
        eta_text = "" if math.isnan(eta) else f"  ETA {int(eta // 60)}m{int(eta % 60):02d}s"
        line = f"sweep [{'#' * filled}{'.' * (self.width - filled)}] {done}/{total}{eta_text}"
        tty = stream.isatty()
        print(("\r" if tty else "") + line, end="" if tty and done < total else "\n", file=stream, flush=True)


def _group_key(point: Point) -> tuple[tuple[str, Any], ...]:
    return tuple((n, v) for n, v in point.axes if n != "seed")


def _values(rows: list[dict[str, Any]], name: str) -> list[float]:
    return [float(r[name]) for r in rows if r.get(name) is not None]


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def _stat(values: list[float], how: Callable[[list[float]], float]) -> float | None:
    return how(values) if values else None


def table(points: Sequence[Point], rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows grouped over the seeds (every axis but ``seed`` fixed), in the points' order: per group
    its axes' values, ``error_scale``, ``runs``, ``completion_rate``, ``below_4N_rate`` (runs completed
    with a largest internal force under the paper's 4 N), the largest internal force's mean and worst
    (N) and its standard deviation over the seeds (N, population), the rms internal force's mean (N),
    the largest tilt's mean and worst (rad) and the mean of the
    largest tick-to-tick jump of a hand's commanded force in the two-hand phase (N: where a hard
    switch shows), of the switch time (s, from the flow's start to rho_1 < 0.1), and the largest internal
    force from the switch's start on (the sharing's own, past the grasp's transient: mean and standard
    deviation, N)."""
    groups: dict[tuple[tuple[str, Any], ...], list[dict[str, Any]]] = {}
    for point, row in zip(points, rows):
        groups.setdefault(_group_key(point), []).append(row)
    out = []
    for key, members in groups.items():
        f_max, f_rms, tilt, jump = (_values(members, f) for f in SUMMARY_FIELDS[2:6])
        switch, sharing = (_values(members, f) for f in ("t_rho1_below_0.1_s", "max_internal_force_sharing_N"))
        n = len(members)
        below = sum(1 for r in members if r["completed"] and (r["max_internal_force_N"] or 0.0) < BOUND_N)
        out.append(
            {
                **dict(key),
                "error_scale": members[0]["error_scale"],
                "runs": n,
                "completion_rate": sum(1 for r in members if r["completed"]) / n,
                "below_4N_rate": below / n,
                "f_int_max_mean_N": _stat(f_max, _mean),
                "f_int_max_worst_N": _stat(f_max, max),
                "f_int_max_std_N": _stat(f_max, statistics.pstdev),
                "f_int_rms_mean_N": _stat(f_rms, _mean),
                "tilt_max_mean_rad": _stat(tilt, _mean),
                "tilt_max_worst_rad": _stat(tilt, max),
                "force_jump_mean_N": _stat(jump, _mean),
                "switch_time_mean_s": _stat(switch, _mean),
                "f_int_sharing_max_mean_N": _stat(sharing, _mean),
                "f_int_sharing_max_std_N": _stat(sharing, statistics.pstdev),
            }
        )
    return out


BOUND_N = paper.INTERNAL_FORCE_BOUND_N
"""The paper's bound on the internal force during the hand-over (§4.3), 4 N."""


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1e3 else f"{value:.0f}"
    return str(value)


def markdown(groups: Sequence[dict[str, Any]]) -> str:
    """The table (:func:`table`) as markdown, one row per group."""
    if not groups:
        return ""
    columns = list(groups[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(g.get(c)) for c in columns) + " |" for g in groups]
    return "\n".join(lines) + "\n"


_PANELS = (
    ("completion_rate", "completion rate", None),
    ("f_int_max_mean_N", "max internal force (N)", "f_int_max_worst_N"),
    ("f_int_rms_mean_N", "rms internal force (N)", None),
    ("tilt_max_mean_rad", "max tilt (rad)", "tilt_max_worst_rad"),
)
"""Each panel: the plotted mean, its axis label and the worst over the seeds drawn as a dashed line."""
_SWITCH_PANELS = (
    ("f_int_max_mean_N", "max internal force, grasp included (N)", "f_int_max_worst_N"),
    ("f_int_sharing_max_mean_N", "max internal force while sharing (N)", None),
    ("force_jump_mean_N", "largest force jump (N)", None),
    ("switch_time_mean_s", "switch time to rho1 < 0.1 (s)", None),
)
"""The panels against a setting of the switching itself (:data:`X_AXES`)."""
_STD_OF = {"f_int_max_mean_N": "f_int_max_std_N", "f_int_sharing_max_mean_N": "f_int_sharing_max_std_N"}
"""The panels drawn with error bars (the seeds' standard deviation) against an axis of :data:`X_AXES`."""
CURVE_AXES = ("switching", "scenario", "design", "camera_rate_hz")
"""The axes whose values name a figure's curves (those that vary give each curve its own)."""
X_AXES = {"period_s": ("control period T (ms)", 1e3), "dbf_h0_offdiag": ("off-diagonal entry of H(0)", 1.0)}
"""Sweep axes a figure is drawn against instead of the error scale: the first one the sweep has, with its
label and the factor from the setting's unit to the axis's."""


def figure(groups: Sequence[dict[str, Any]], path: Path, title: str = "") -> Path:
    """Four panels against the error scale (completion rate, max and rms internal force, max tilt), or,
    when the sweep has an axis of :data:`X_AXES` (the control period, H(0)), against it (max internal
    force, grasp included and while sharing, each with its standard deviation over the seeds as error
    bars, the largest force jump, the switch time); one curve per switching (and scenario, design, camera
    rate, if they vary), the seeds' mean (worst dashed), 4 N drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x_axis = next((a for a in X_AXES if any(a in g for g in groups)), None)
    x_label, x_scale = X_AXES[x_axis] if x_axis else ("model error scale (x calibrated)", 1.0)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    legend_ax = axes[0, 1]  # the max internal force's panel (with the 4 N line) carries the legend
    curves: dict[str, list[dict[str, Any]]] = {}
    for g in groups:
        label = ", ".join(_curve_value(k, v) for k, v in g.items() if k in CURVE_AXES) or "runs"
        curves.setdefault(label, []).append(g)
    for ax, (field, ylabel, worst) in zip(axes.flat, _SWITCH_PANELS if x_axis else _PANELS):
        for i, (label, members) in enumerate(curves.items()):
            members = sorted(members, key=lambda g: g[x_axis or "error_scale"])
            x = [g[x_axis or "error_scale"] * x_scale for g in members]
            colour, marker = f"C{i}", "os^vDP"[i % 6]
            y = [_nan(g[field]) for g in members]
            # later curves thinner with bigger hollow markers: curves that coincide stay visible
            style = {"marker": marker, "color": colour, "lw": 2.5 - 0.7 * min(i, 2), "ms": 5 + 2 * i}
            style["mfc"] = "none" if i else colour
            if x_axis and field in _STD_OF:
                err = [_nan(g[_STD_OF[field]]) for g in members]
                ax.errorbar(x, y, yerr=err, capsize=3, label=label, **style)
            else:
                ax.plot(x, y, label=label, **style)
            if worst is not None:
                ax.plot(x, [_nan(g[worst]) for g in members], "--", color=colour, alpha=0.6)
        if field == "f_int_max_mean_N":
            legend_ax = ax
            ax.axhline(BOUND_N, color="k", lw=1, ls=":", label="paper: < 4 N (§4.3)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel(x_label)
    legend_ax.legend(fontsize=8)
    default_title = (
        f"the hand-over against the {x_label}: seeds' mean, std bars (dashed: worst)"
        if x_axis
        else "hand-over under model error: seeds' mean (dashed: worst)"
    )
    fig.suptitle(title or default_title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _curve_value(axis: str, value: Any) -> str:
    if axis == "camera_rate_hz":
        return "camera at the period" if value == CAMERA_AT_PERIOD else f"camera {value:g} Hz"
    return str(value)


def _nan(value: float | None) -> float:
    return math.nan if value is None else value


def write_outputs(out: Path, points: Sequence[Point], rows: Sequence[dict[str, Any]]) -> dict[str, Path]:
    """``table.json``, ``table.md`` and ``sweep.png`` in ``out``; their paths."""
    groups = table(points, rows)
    paths = {"json": out / "table.json", "markdown": out / "table.md", "figure": out / "sweep.png"}
    paths["json"].write_text(json.dumps(groups, indent=2) + "\n")
    paths["markdown"].write_text(markdown(groups))
    figure(groups, paths["figure"])
    return paths
