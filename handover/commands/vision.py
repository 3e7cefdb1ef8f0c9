"""``handover vision``: the overhead camera and tip tracker service, until SIGTERM/SIGINT."""

from __future__ import annotations

import argparse

from handover.commands._service import run_service
from shared.config import add_run_arguments, run_config_from_args
from shared.session import add_session_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    add_run_arguments(p, "vision")
    p.add_argument(
        "--frames",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="publish the raw camera frames besides the tip estimates (default on)",
    )
    p.add_argument(
        "--start-delay-s",
        type=float,
        default=0.0,
        metavar="S",
        help="fault injection for tests: wait S seconds before building the camera (default 0)",
    )


def run(args: argparse.Namespace) -> int:
    from services.vision.service import VisionServiceConfig, main

    cfg = VisionServiceConfig(
        run=run_config_from_args(args),
        rig=args.rig,
        publish_frames=args.frames,
        start_delay_s=args.start_delay_s,
    )
    return run_service("vision", args, cfg, main)
