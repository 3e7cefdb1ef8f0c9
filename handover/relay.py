"""The relay along n arms in one process (``handover simulate --arms N --scenario relay``): the base
carried past a row of arms, handed from each to the next (:mod:`services.controller.relay`).

The same pieces as :mod:`handover.sim`, in the same order per period ``k``: the plant's readings of
``t_k`` and, every camera period, a frame rendered from its state and tracked (the estimate due
``tip_latency_s`` later, :class:`~services.controller.tips.TipSchedule`); the supervised controller's
period; its grip request executed by the plant; one period of physics under its torques (zero-order
hold). One controller, no standby, no arbiter: the plant applies the torques as computed (held through
a safe state, where the controller computes none). ``SimConfig.tip_gap_s`` stalls the camera as in the
two-arm run (no estimate at all over the window, the controller's guard rides through or goes safe).

Before the run the blends the flow can reach are certified (:func:`~services.controller.relay.relay_certificate`):
a run whose certificate fails is refused with the reason.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from handover.metrics import THETA_FALLEN_RAD, pair_internal_force_N
from handover.sim import CameraFeed, SimConfig, SimResult, _supervised
from handover.summary import relay_summary, tip_tracking
from services.controller.controller import DONE
from services.controller.relay import RelayController
from services.plant.plant import plant_from_run
from shared.config import RunConfig
from shared.errors import ConfigError

log = logging.getLogger(__name__)


def run_relay(
    config: SimConfig, progress: Callable[[float, str, float, float | None], None] | None = None
) -> SimResult:
    """Run the relay of ``config.run`` (``scenario`` relay) in one process; ``progress(t_s, phase, rho_1,
    None)`` at every phase change. ConfigError when the run is not a relay or its blends are not certified."""
    run = config.run
    if run.scenario != "relay":
        raise ConfigError(f"run_relay runs the relay scenario, got {run.scenario!r}")
    if run.standby:
        raise ConfigError(
            "the in-process relay runs one controller: the standby's relay runs on the live rig "
            "(handover up --arms N --scenario relay --standby)"
        )
    if config.torque_delay_periods:
        raise ConfigError("the relay's torques go to the plant as computed: no torque_delay_periods")
    plant, _ = plant_from_run(run)
    home_q = np.array(plant.last_q)
    sup = _supervised(config, run.design, home_q)
    controller = sup.controller
    if not isinstance(controller, RelayController):
        raise ConfigError("the relay layout builds a RelayController")
    camera = CameraFeed(config)  # tip_gap_s: a paused or dead vision service, no tip estimate at all
    n_max = int(run.scenario_spec.max_duration_s / run.period_s) + 1
    n = len(plant.arms)
    t_rec = np.zeros(n_max)
    rho_rec = np.zeros((n_max, n))
    f_rec = np.zeros((n_max, n, 3))
    theta_rec = np.zeros((n_max, 2))
    base_rec = np.zeros((n_max, 3))
    hold_rec = np.zeros((n_max, n), dtype=bool)
    qpos_rec = np.zeros((n_max, plant.model.nq))
    tau = np.zeros((n, 6))
    tip_err: list[float] = []  # per frame: |tip estimate - true tip| horizontally (m); nan: not found
    phase, fallen, m = "", False, 0
    t_loop = time.perf_counter()
    try:
        for k in range(n_max):
            t = plant.data.time
            gt = plant.ground_truth()
            tips = camera.tips(k, t, plant.data.qpos)
            if (meas := camera.last) is not None:
                tip_err.append(float(np.linalg.norm(meas.p_W_tip_xy - gt.p_W_tip[:2])) if meas.found else np.nan)
            grips = plant.grip_status()
            _, computed = sup.period(t, 0.0, tips, plant.last_q, plant.last_qd, grips)
            out = sup.outputs
            if computed:
                tau[:] = out.tau
                if out.grip_request is not None:
                    arm, close = out.grip_request
                    result = plant.grip(arm, close)
                    log.info("t=%.3f s grip %s %s: %s", t, arm.key, "close" if close else "open", result.reason)
            t_rec[m], rho_rec[m], f_rec[m] = t, out.rho, gt.f_W_hand_on_base_N
            theta_rec[m], base_rec[m], hold_rec[m] = gt.theta_rad, gt.p_W_base, plant.grip_status()
            qpos_rec[m] = plant.data.qpos
            m += 1
            if out.phase != phase:
                phase = out.phase
                if progress is not None:
                    progress(t, phase, float(out.rho[0]), None)
            if np.abs(gt.theta_rad).max() > THETA_FALLEN_RAD:
                fallen = True
                break
            if phase == DONE:
                break
            plant.step_arms(tau, run.period_s)
    finally:
        camera.vision.close()
    loop_wall_s = time.perf_counter() - t_loop
    arrays = {
        "t_s": t_rec[:m],
        "rho": rho_rec[:m],
        "f_meas_N": f_rec[:m],
        "theta_rad": theta_rec[:m],
        "p_base_m": base_rec[:m],  # the name of every run's arrays (handover.metrics.RunRecord)
        "holding": hold_rec[:m],
        "qpos": qpos_rec[:m],
    }
    summary = relay_summary(
        run,
        arrays["t_s"],
        arrays["rho"],
        arrays["f_meas_N"],
        arrays["theta_rad"],
        arrays["p_base_m"],
        plant.grip_status(),
        sup.facts(),
        fallen,
        phase,
    )
    summary.update(camera_frames=camera.vision.frames, tip_tracking=tip_tracking(np.array(tip_err)))
    return SimResult(summary, arrays, loop_wall_s)


def write_relay(out: Path, arrays: dict[str, np.ndarray], summary: dict, run: RunConfig) -> None:
    """Write a relay's run.npz (the per-tick arrays), summary.json, run_config.json and relay.png
    (:func:`relay_figure`) into ``out`` (made if missing); ``handover simulate`` adds run.mcap
    (:func:`handover.tools.mcap.writer.write_relay_mcap`)."""
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "run.npz", **arrays)  # type: ignore[arg-type]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    run.write(out / "run_config.json")
    relay_figure(arrays, summary, out / "relay.png")


def relay_figure(arrays: dict[str, np.ndarray], summary: dict, path: Path) -> Path:
    """Every arm's share ``rho_i`` and each hand-over's internal force against the base's position
    along the path (y, m), the hand-overs' two-hand windows shaded; written to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    y, rho, t = arrays["p_base_m"][:, 1], arrays["rho"], arrays["t_s"]
    fig, (ax_rho, ax_f) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i in range(rho.shape[1]):
        ax_rho.plot(y, rho[:, i], label=f"rho_{i + 1} (arm {i + 1})")
    for h in summary["relay"]:
        t1 = h["t_done"] if h["t_done"] is not None else t[-1]
        window = (t >= h["t_start"]) & (t <= t1)
        if not window.any():
            continue
        f_int = pair_internal_force_N(arrays["f_meas_N"][window], rho[window], h["from"] - 1, h["to"] - 1)
        ax_f.plot(y[window], f_int, label=f"arm {h['from']} -> {h['to']}")
        for ax in (ax_rho, ax_f):
            ax.axvspan(float(y[window][0]), float(y[window][-1]), color="0.9")
    ax_rho.set_ylabel("share rho_i")
    ax_rho.legend(loc="center right", fontsize="small")
    ax_f.set_ylabel("|f_int| (N)")
    ax_f.set_xlabel("base position along the path, y (m)")
    ax_f.legend(loc="upper right", fontsize="small")
    ax_rho.set_title(
        f"relay along {summary['arms']} arms ({summary['design']}, seed {summary['seed']}): "
        f"holder {summary['holder']}, base travel {summary['base_travel_m']:.2f} m"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def relay_report(path: Path, out: Path) -> Path:
    """``handover report handover`` of a relay's record (``path``: the ``--out`` directory of ``handover
    simulate --scenario relay`` or of ``handover up --scenario relay``, or its run.npz): relay.png
    (:func:`relay_figure`) and relay.md (the hand-overs' table) in ``out``; returns relay.md's path.
    ConfigError naming the file when it is not a relay's record."""
    run_dir = path if path.is_dir() else path.parent
    npz, summary_path = run_dir / "run.npz", run_dir / "summary.json"
    for f in (npz, summary_path):
        if not f.is_file():
            raise ConfigError(f"{path}: no {f.name} beside it: not a relay's record (simulate or up --out DIR)")
    try:
        summary = json.loads(summary_path.read_text())
        with np.load(npz) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: unreadable relay record: {exc}") from None
    if summary.get("scenario") != "relay":
        raise ConfigError(f"{summary_path}: not a relay's summary (scenario {summary.get('scenario')!r})")
    if missing := sorted({"rho", "p_base_m", "f_meas_N", "t_s"} - set(arrays)):
        raise ConfigError(f"{npz}: a relay's record lacks the arrays {missing}")
    out.mkdir(parents=True, exist_ok=True)
    relay_figure(arrays, summary, out / "relay.png")
    lines = [
        f"# Relay along {summary['arms']} arms ({summary['design']}, seed {summary['seed']})",
        "",
        f"completed: {summary['completed']}; holder at the end: arm {summary['holder']}; base travel "
        f"{summary['base_travel_m']:.3f} m; max tilt {summary['max_abs_theta_rad']:.4f} rad",
        "",
        "| hand-over | two-hand phase (s) | completed | max internal force (N) | max tilt (rad) |",
        "|---|---|---|---|---|",
    ]
    for h in summary["relay"]:
        t_done = "-" if h["t_done"] is None else f"{h['t_done']:.3f}"
        f_max = "-" if h["max_internal_force_N"] is None else f"{h['max_internal_force_N']:.2f}"
        tilt = "-" if h["max_abs_theta_rad"] is None else f"{h['max_abs_theta_rad']:.4f}"
        span = f"{h['t_start']:.3f} to {t_done}"
        lines.append(f"| arm {h['from']} -> arm {h['to']} | {span} | {h['completed']} | {f_max} | {tilt} |")
    lines += ["", "![every share against the base's position](relay.png)", ""]
    md = out / "relay.md"
    md.write_text("\n".join(lines))
    return md
