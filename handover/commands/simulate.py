"""``handover simulate``: the whole hand-over in one process, deterministic for a seed."""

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
    p.add_argument("--json", action="store_true", help="print the summary as JSON only")


def run(args: argparse.Namespace) -> int:
    from handover.sim import SimConfig
    from handover.sim import run as run_sim
    from handover.tools.record import write_run

    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out} exists and is not a directory")
    config = SimConfig(run=run_config_from_args(args))
    if not args.json:
        logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)

    def progress(t: float, phase: str) -> None:
        if not args.json:
            print(f"  t = {t:5.1f} s  {phase}", file=sys.stderr)

    result = run_sim(config, progress)
    if args.out is not None:
        write_run(args.out, result.arrays, result.summary)
    print(json.dumps(result.summary) if args.json else json.dumps(result.summary, indent=2))
    return 0 if result.summary["completed"] else 1
