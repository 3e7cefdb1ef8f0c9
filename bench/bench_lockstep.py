"""Lockstep's speed beside the host's simulate speed, and where a lockstep period's wall time goes.

    flock /tmp/handover-live.lock .venv/bin/python bench/bench_lockstep.py [--standby] [--json out.json]

Runs ``handover simulate`` (the in-process loop: sim seconds per wall second of its loop) and then
``handover up --lockstep`` (plant, vision and controller as processes on loopback; sim seconds of the
hand-over per wall second from all services alive to its end, ``handover_wall_s``) of the same run, and
prints both speeds and their ratio (lockstep / simulate: what the three processes and their round trips
cost against one process on this host, whatever its load). With ``--standby`` both run the standby and
the swap at 6 s (``--standby-design redesign --swap-at-s 6``).

Where a lockstep period goes, per period (p50, us), on the plant's clock (:class:`~services.plant.
looptiming.LoopTiming`, the same figures as in real time): ``period_wall_us`` (the hand-over's wall time
over its periods), ``rtt_us`` (a period's readings out to its last command in), of which
``controller_residence_us`` (the controller's receive to send: its compute and its waits for tip
estimates and grip replies) and the two one-way legs (``uplink_us`` plant to controller,
``downlink_us`` back); ``plant_work_us`` (the plant's own part: commands in to the period's end:
physics, the readings and ground truth out, the authority decisions); the controller's own
``compute_us`` (without its waits). ``period_wall_us - rtt_us - plant_work_us`` is what neither side's
stamps cover (the plant's wake-up on the commands' queue, the period state's put).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

from handover import sim  # noqa: E402
from handover.live import up  # noqa: E402
from handover.progress import Progress  # noqa: E402
from shared.config import RunConfig  # noqa: E402


def _p50(summary: dict, key: str) -> float | None:
    v = summary.get(key)
    return round(float(v["p50"]), 1) if isinstance(v, dict) and v.get("p50") is not None else None


def measure(run: RunConfig) -> dict[str, Any]:
    """Simulate, then lockstep, of ``run``: both speeds, their ratio and the lockstep period's breakdown."""
    simulated = sim.run(sim.SimConfig(run))
    sim_x = simulated.summary["duration_s"] / simulated.loop_wall_s
    got = up.run_up(  # no run files: the figures are the summary's
        up.UpConfig(replace(run, lockstep=True)), progress=Progress("handover up", stream=io.StringIO())
    )
    wall_s = got.get("handover_wall_s")
    lock_x = got["duration_s"] / wall_s if wall_s else None
    ticks = got.get("controller_ticks") or got.get("ticks")
    return {
        "run": {"standby": run.standby, "swap_at_s": run.swap_at_s},
        "completed": got.get("completed"),
        "simulate_realtime_x": round(sim_x, 3),
        "lockstep_realtime_x": round(lock_x, 3) if lock_x else None,
        "lockstep_over_simulate": round(lock_x / sim_x, 3) if lock_x else None,
        "period_wall_us": round(wall_s / ticks * 1e6, 1) if wall_s and ticks else None,
        "rtt_us": _p50(got, "joint_to_torque_rtt_us"),
        "controller_residence_us": _p50(got, "controller_residence_us"),
        "uplink_us": _p50(got, "uplink_us"),
        "downlink_us": _p50(got, "downlink_us"),
        "plant_work_us": _p50(got, "plant_step_work_us"),
        "compute_us": _p50(got, "compute_us"),
        "cpu_cores": got.get("cpu_cores"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--standby", action="store_true", help="with the standby and the swap at 6 s (redesign)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    run = RunConfig(standby=True, standby_design="redesign", swap_at_s=6.0) if args.standby else RunConfig()
    res = measure(run)
    for key, value in res.items():
        print(f"{key:>26}: {value}")
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2))
    return 0 if res["completed"] else 1


if __name__ == "__main__":
    sys.exit(main())
