"""``handover simulate``: the whole hand-over in one process, deterministic for a seed.

Prints the summary of :func:`handover.sim.run` plus ``wall_s`` (wall time of the control loop,
model building excluded) and ``realtime_factor`` (sim seconds per wall second of that loop);
``--out DIR`` writes run.npz, summary.json and run.mcap, which carries the run configuration
(:func:`handover.tools.mcap.reader.read_run_config`, for ``handover report``); the relay
(``--scenario relay``, :mod:`handover.relay`) writes run.npz, summary.json, run_config.json,
relay.png (every share against the base's position) and run.mcap (its scene, for Foxglove and
``handover view``);
progress lines (one per phase change, :mod:`handover.progress`) go to stderr unless ``--quiet``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from shared.config import add_run_arguments, run_config_from_args
from shared.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p, "simulate")
    p.add_argument("--out", type=Path, default=None, help="write run.npz, run.mcap and summary.json to DIR")
    p.add_argument("--json", action="store_true", help="print the summary as one line of JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def run(args: argparse.Namespace) -> int:
    from handover.progress import Progress
    from handover.sim import SimConfig
    from handover.sim import run as run_sim
    from handover.tools.mcap.writer import write_run

    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out} exists and is not a directory")
    config = SimConfig(run=run_config_from_args(args))
    logging.basicConfig(
        level=logging.WARNING if args.json or args.quiet else logging.INFO, format="%(message)s", stream=sys.stderr
    )
    progress = Progress("handover simulate", enabled=not args.quiet)
    relay = config.run.scenario == "relay"
    if relay:
        from handover.relay import run_relay as run_sim
    result = run_sim(config, progress.phase if progress.enabled else None)
    wall_s = result.loop_wall_s
    summary = {
        **result.summary,
        "wall_s": round(wall_s, 3),
        "realtime_factor": round(result.summary["duration_s"] / wall_s, 3) if wall_s > 0 else None,
    }
    if args.out is not None and relay:
        from handover.relay import write_relay
        from handover.tools.mcap.writer import write_relay_mcap

        write_relay(args.out, result.arrays, summary, config.run)
        write_relay_mcap(args.out / "run.mcap", result.arrays, summary, config.run)
    elif args.out is not None:
        write_run(args.out, result.arrays, summary, config.run)
    print(json.dumps(summary) if args.json else json.dumps(summary, indent=2))
    return 0 if summary["completed"] else 1
