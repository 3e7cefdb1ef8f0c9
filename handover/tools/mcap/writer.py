"""A run's files: ``run.npz``, ``run.mcap`` (the per-tick arrays as MCAP channels) and ``summary.json``."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from handover.tools.mcap.recorder import McapRecorder
from handover.tools.mcap.schemas import (
    SCHEMA_PREFIX,
    jsonable,
)
from shared import keys
from shared.arms import MAX_ARMS
from shared.config import RunConfig
from shared.errors import ConfigError
from shared.messages import Message
from shared.processes import STANDBY_CONTROLLER

SIM_GROUND_TRUTH_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_PREFIX + "SimGroundTruth",
    "description": "Per-tick truth of an in-process run (handover/metrics.py RunRecord): base position "
    "p_W_base (3,) m, pendulum angles theta (2,) rad, hand forces on the base f_W_hand "
    "(n, 3) N (row i: arm i+1; n arms, 2 to 4), internal force f_int_xy (2,) N (with more than two arms: "
    "between the two that hold), holding (n,), and every further per-tick array of the record under its "
    "RunRecord name (u_N (2,) N, qdd_cmd (n, 6) rad/s^2, tau (n, 6) N m, ...).",
    "type": "object",
    "properties": {
        "t_sim_s": {"type": "number"},
        "k": {"type": "integer", "minimum": 0},
        "p_W_base": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
        "theta": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
        "f_W_hand": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "f_int_xy": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
        "holding": {"type": "array", "items": {"type": "boolean"}, "minItems": 2, "maxItems": MAX_ARMS},
    },
    "required": ["t_sim_s", "k", "p_W_base", "theta", "f_W_hand", "f_int_xy", "holding"],
    "additionalProperties": {"type": "array"},
}
SUMMARY_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_PREFIX + "RunSummary",
    "description": "The JSON summary of a run (handover/metrics.py summarise).",
    "type": "object",
}
_SIM_REQUIRED = (
    "t_s",
    "rho",
    "f_W_hand",
    "f_meas_N",
    "theta_rad",
    "theta_hat",
    "p_base_m",
    "p_W_base_hat",
    "holding",
    "phase",
)
"""Arrays of ``RunRecord.arrays()`` that write_sim_mcap maps to named fields; any other per-tick
array (``u_N``, ``qdd_cmd``, ``tau``, ...) goes into the ground-truth channel under its own name."""
SIM_TOPICS = {
    "state": keys.topic("controller_state"),
    "ground_truth": keys.topic("ground_truth"),
    "summary": "/summary",
    "timing": keys.topic("controller_timing"),
}
"""Channels of :func:`write_sim_mcap`: the wiring table's topics, and ``/summary`` (a recording-only
channel, no key of the rig)."""
SIM_SCENE_EVERY_TICKS = 3
"""With a per-tick ``qpos``, the Foxglove scene of every 3rd tick (111 Hz at 3 ms, the live scene's ~125 Hz)."""


def write_sim_mcap(
    path: str | Path,
    arrays: dict[str, np.ndarray],
    summary: dict,
    run: RunConfig,
    rig: str = keys.DEFAULT_RIG_NAME,
    progress: Callable[[int, int], None] | None = None,
    timing: dict[str, np.ndarray] | None = None,
    standby_timing: dict[str, np.ndarray] | None = None,
    authority: Sequence[Message] = (),
    controller: str = keys.PRIMARY_CONTROLLER,
) -> dict[str, int]:
    """Write the per-tick record of a run (``RunRecord.arrays()``), its summary and its run
    configuration ``run`` (the ``run_config`` metadata record) as MCAP.

    Channels (:data:`SIM_TOPICS`): the controller state topic (ControllerState per tick: phase,
    rho, commanded hand forces, estimates), the ground-truth topic (SimGroundTruth per tick, see its schema; the
    array names not in ``_SIM_REQUIRED`` are passed through),
    ``/summary`` (one message at the last tick). ``log_time`` = sim time. ``t_mono_ns`` of the
    ControllerState messages is the sim time in ns (an in-process run has no sender clock).
    ``timing`` (a distributed run's per-tick controller figures: ``tick``, ``lateness_us``,
    ``compute_us``, ``joint_age_ms``, ``tip_age_ms``, ``overrun``) adds the controller timing topic
    in ControllerTiming batches, as the live controller publishes them, so ``handover report
    timing`` reads the file (a batch's time: its last tick x ``run.period_s``); ``standby_timing``
    the same on the standby's timing topic. ``authority``: the plant's
    :class:`~shared.messages.Authority` messages, each on the authority topic at its period's time.
    ``controller``: whose outputs ``arrays`` are (a run with the standby: the one that led at the end),
    the state channel being its topic. Returns the message count per topic.
    """
    from handover.metrics import held_pair_internal_force

    missing = [name for name in _SIM_REQUIRED if name not in arrays]
    if missing:
        raise ConfigError(f"write_sim_mcap: arrays lack {missing}")
    t = np.asarray(arrays["t_s"], dtype=np.float64)
    n = t.size
    extra = [name for name, v in arrays.items() if name not in _SIM_REQUIRED and np.ndim(v) >= 1 and len(v) == n]
    f_int = held_pair_internal_force(arrays["f_meas_N"], arrays["rho"], arrays["holding"])
    state_topic = keys.topic("controller_state", controller=controller)
    with McapRecorder(path, rig, source="simulate", flush_interval_s=1e9, run=run) as rec:
        for i in range(n):
            t_ns = round(t[i] * 1e9)
            rec.write(state_topic, _sim_state(arrays, i, t_ns), t_ns)
            gt, schema = _sim_ground_truth(arrays, i, f_int, extra), SIM_GROUND_TRUTH_SCHEMA
            rec.write_json(SIM_TOPICS["ground_truth"], schema["title"], schema, gt, t_ns)
            if "qpos" in arrays and i % SIM_SCENE_EVERY_TICKS == 0 and np.isfinite(arrays["qpos"][i]).all():
                rec.write_scene(float(t[i]), arrays["qpos"][i], t_ns)
            if progress is not None and i % 2000 == 0:
                progress(i, n)
        _write_live_channels(rec, run.period_s, timing, standby_timing, authority)
        end_ns = round(t[-1] * 1e9) if n else 0
        rec.write_json(
            SIM_TOPICS["summary"],
            SUMMARY_SCHEMA["title"],
            SUMMARY_SCHEMA,
            json.loads(json.dumps(summary, default=jsonable)),
            end_ns,
        )
        return dict(rec.counts)


def _sim_state(arrays: dict[str, np.ndarray], i: int, t_ns: int) -> Message:
    """Tick ``i`` of ``arrays`` as a ControllerState (``t_mono_ns``: the sim time, ``t_ns``)."""
    from shared.messages import ControllerState

    return ControllerState(
        seq=i,
        t_sim_s=float(arrays["t_s"][i]),
        t_mono_ns=t_ns,
        k=i,
        phase=str(arrays["phase"][i]),
        rho=arrays["rho"][i],
        f_W_hand=arrays["f_W_hand"][i],
        theta_hat=arrays["theta_hat"][i],
        p_W_base_hat=arrays["p_W_base_hat"][i],
        fault="",
    )


def _sim_ground_truth(arrays: dict[str, np.ndarray], i: int, f_int: np.ndarray, extra: list[str]) -> dict[str, Any]:
    """Tick ``i`` of ``arrays`` as a SimGroundTruth object, the ``extra`` arrays passed through."""
    gt = {
        "t_sim_s": float(arrays["t_s"][i]),
        "k": i,
        "p_W_base": arrays["p_base_m"][i].tolist(),
        "theta": arrays["theta_rad"][i].tolist(),
        "f_W_hand": arrays["f_meas_N"][i].tolist(),
        "f_int_xy": f_int[i].tolist(),
        "holding": [bool(x) for x in arrays["holding"][i]],
    }
    for name in extra:
        gt[name] = arrays[name][i].tolist()
    return gt


def _write_live_channels(
    rec: McapRecorder,
    period_s: float,
    timing: dict[str, np.ndarray] | None,
    standby_timing: dict[str, np.ndarray] | None,
    authority: Sequence[Message],
) -> None:
    """A distributed run's channels of :func:`write_sim_mcap`: each controller's timing batches on
    its own topic, the Authority messages at their period's time."""
    if timing is not None:
        _write_timing_batches(rec, timing, period_s)
    if standby_timing is not None:
        _write_timing_batches(
            rec, standby_timing, period_s, keys.topic("controller_timing", controller=STANDBY_CONTROLLER)
        )
    for a in authority:
        rec.write(keys.topic("authority"), a, round(getattr(a, "k", 0) * period_s * 1e9))


def _write_timing_batches(
    rec: McapRecorder, timing: dict[str, np.ndarray], period_s: float, topic: str = SIM_TOPICS["timing"]
) -> None:
    """A run's per-tick controller ``timing`` as ControllerTiming batches of :data:`shared.keys.TIMING_BATCH_TICKS`
    ticks, each at its last tick x ``period_s`` (s), on ``topic`` (the controller's timing topic)."""
    from shared.messages import ControllerTiming

    ticks = np.asarray(timing["tick"], dtype=np.int64)
    for b, i0 in enumerate(range(0, ticks.size, keys.TIMING_BATCH_TICKS)):
        sl = slice(i0, i0 + keys.TIMING_BATCH_TICKS)
        t_ns = round(float(ticks[sl][-1]) * period_s * 1e9)
        batch = ControllerTiming(
            seq=b,
            t_sim_s=t_ns * 1e-9,
            t_mono_ns=t_ns,
            tick=ticks[sl],
            lateness_us=np.asarray(timing["lateness_us"][sl], dtype=float),
            compute_us=np.asarray(timing["compute_us"][sl], dtype=float),
            joint_age_ms=np.asarray(timing["joint_age_ms"][sl], dtype=float),
            tip_age_ms=np.asarray(timing["tip_age_ms"][sl], dtype=float),
            overrun=np.asarray(timing["overrun"][sl], dtype=bool),
        )
        rec.write(topic, batch, t_ns)


# ---------------------------------------------------------------------------------------------
# reader


def write_run(
    out_dir: Path,
    arrays: dict[str, np.ndarray],
    summary: dict,
    run: RunConfig,
    timing: dict | None = None,
    standby_timing: dict | None = None,
    authority: Sequence[Message] = (),
    controller: str = keys.PRIMARY_CONTROLLER,
) -> None:
    """``DIR/run.npz`` (per-tick arrays, see the README), ``DIR/run.mcap`` (the same as MCAP
    channels, for Foxglove, PlotJuggler and ``handover report``, with the run configuration ``run``;
    with a distributed run's controller ``timing`` too, and with the standby its ``standby_timing``,
    the plant's ``authority`` messages and the states on the topic of ``controller``, whose outputs
    ``arrays`` are) and ``DIR/summary.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # numpy's stub types **kwds beside its allow_pickle: bool, so a dict of arrays reads as a bool
    np.savez_compressed(out_dir / "run.npz", **arrays)  # type: ignore[arg-type]
    write_sim_mcap(
        out_dir / "run.mcap",
        arrays,
        summary,
        run,
        timing=timing,
        standby_timing=standby_timing,
        authority=authority,
        controller=controller,
    )
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


RELAY_GROUND_TRUTH_SCHEMA: dict = {
    "title": "handover.SimGroundTruth",
    "description": "One tick of an in-process relay (true state): sim time t_sim_s (s), tick k, base position "
    "p_W_base (3,) m, pendulum angles theta (2,) rad, each weld's force on the base f_W_hand (n, 3) N, each "
    "arm's grip holding (n,), its share rho (n,), and the MuJoCo state qpos (nq,) that moves the scene.",
    "type": "object",
}
"""The relay's ground-truth channel: the two-arm run's schema name (so ``handover view`` moves the scene
from its ``qpos``), the arrays with a row per arm."""


def write_relay_mcap(path: str | Path, arrays: dict[str, np.ndarray], summary: dict, run: RunConfig) -> dict[str, int]:
    """A relay as MCAP: the run configuration (metadata, so ``handover view`` builds the relay's arms),
    the ground truth of every tick (:data:`RELAY_GROUND_TRUTH_SCHEMA`), the Foxglove scene (every
    :data:`SIM_SCENE_EVERY_TICKS` ticks: all the arms, in Foxglove) and the
    summary at the last tick. Returns the messages per topic."""
    t = arrays["t_s"]
    with McapRecorder(path, keys.DEFAULT_RIG_NAME, source="simulate", flush_interval_s=1e9, run=run) as rec:
        for i in range(t.size):
            t_ns = round(float(t[i]) * 1e9)
            gt = {
                "t_sim_s": float(t[i]),
                "k": i,
                "p_W_base": arrays["p_base_m"][i].tolist(),
                "theta": arrays["theta_rad"][i].tolist(),
                "f_W_hand": arrays["f_meas_N"][i].tolist(),
                "holding": [bool(x) for x in arrays["holding"][i]],
                "rho": arrays["rho"][i].tolist(),
                "qpos": arrays["qpos"][i].tolist(),
            }
            title = RELAY_GROUND_TRUTH_SCHEMA["title"]
            rec.write_json(SIM_TOPICS["ground_truth"], title, RELAY_GROUND_TRUTH_SCHEMA, gt, t_ns)
            if i % SIM_SCENE_EVERY_TICKS == 0:
                rec.write_scene(float(t[i]), arrays["qpos"][i], t_ns)
        end_ns = round(float(t[-1]) * 1e9) if t.size else 0
        rec.write_json(SIM_TOPICS["summary"], SUMMARY_SCHEMA["title"], SUMMARY_SCHEMA, summary, end_ns)
        return dict(rec.counts)
