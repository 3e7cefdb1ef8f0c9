"""``handover plant``: the plant service (MuJoCo rig behind the Zenoh keys), until SIGTERM/SIGINT."""

from __future__ import annotations

import argparse

from handover.commands._service import run_service
from shared.config import add_run_arguments, run_config_from_args
from shared.session import add_session_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    add_run_arguments(p, "plant")
    p.add_argument(
        "--await-harness",
        action="store_true",
        help="do not start before a ground-truth subscriber (the evaluation harness) is matched",
    )
    p.add_argument(
        "--eval-record",
        default=None,
        metavar="FILE.npz",
        help="on exit, write the arms' true joint accelerations per period (evaluation only)",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=None,
        metavar="S",
        help="exit 1 if the run has not started after S seconds (default: wait)",
    )


def run(args: argparse.Namespace) -> int:
    from services.plant.service import PlantServiceConfig, main

    cfg = PlantServiceConfig(
        run=run_config_from_args(args),
        rig=args.rig,
        await_harness=args.await_harness,
        start_timeout_s=args.start_timeout,
        eval_record_path=args.eval_record,
    )
    return run_service("plant", args, cfg, main)
