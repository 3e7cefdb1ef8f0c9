"""The relay's controller tick against the two-arm controller's, in one process and one run of this script.

Runs the in-process relay (``handover simulate --arms N --scenario relay``, its first ``--sim-s`` seconds:
the first hand-over, where the n x n flow integrates) and the paper's two-arm moving run (its whole
hand-over), timing every :meth:`SupervisedController.period` (the controller's tick: guard, estimator,
the relay's margins and flow, the torques) in thread CPU time, hot (the steps back to back, as the
in-process loop calls them). Prints the means (the CPU a second of ticks costs), medians, 90th and 99th
percentiles (us), the relay/two-arm ratios of the means and the medians and, as the host-speed figure,
the hot ``mj_step`` of the rig (:func:`bench_speed.host_speed`).
The live controller runs paced (a 3 ms sleep between ticks), where the same code takes 2-4x longer on
this VM: compare ratios, not absolute figures.

    PYTHONPATH=. MUJOCO_GL=egl .venv/bin/python bench/bench_relay.py --arms 3
"""

from __future__ import annotations

import argparse
import json
import time

import bench_speed
import numpy as np

import services.controller.supervised as supervised
from handover import sim
from handover.relay import run_relay
from shared.config import RunConfig


def _timed_ticks(run_it) -> np.ndarray:
    """Run ``run_it()`` with every controller tick timed (thread CPU, us)."""
    original = supervised.SupervisedController.period
    ticks: list[int] = []

    def timed(self, *args, **kwargs):
        t0 = time.thread_time_ns()
        out = original(self, *args, **kwargs)
        ticks.append(time.thread_time_ns() - t0)
        return out

    supervised.SupervisedController.period = timed  # type: ignore[method-assign]
    try:
        run_it()
    finally:
        supervised.SupervisedController.period = original  # type: ignore[method-assign]
    return np.array(ticks) / 1e3


def _figures(us: np.ndarray) -> dict[str, float]:
    p50, p90, p99 = np.percentile(us, [50, 90, 99])
    return {
        "ticks": int(us.size),
        "mean_us": round(float(us.mean()), 1),
        "p50_us": round(p50, 1),
        "p90_us": round(p90, 1),
        "p99_us": round(p99, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arms", type=int, default=3, help="the relay's arms (default 3)")
    ap.add_argument("--sim-s", type=float, default=14.0, help="sim seconds of the relay timed (default 14)")
    args = ap.parse_args()
    relay_run = RunConfig(arms=args.arms, scenario="relay", max_duration_s=args.sim_s)
    relay = _timed_ticks(lambda: run_relay(sim.SimConfig(relay_run)))
    two_arm = _timed_ticks(lambda: sim.run(sim.SimConfig(RunConfig(scenario="moving"))))
    out = {
        "host_speed": bench_speed.host_speed(),
        f"relay_{args.arms}_arms": _figures(relay),
        "two_arm_moving": _figures(two_arm),
        "ratio_p50_relay_over_two_arm": round(float(np.median(relay) / np.median(two_arm)), 2),
        "ratio_mean_relay_over_two_arm": round(float(relay.mean() / two_arm.mean()), 2),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
