"""``handover controller [--as controller|standby]``: the 3 ms hand-over controller service, until
SIGTERM/SIGINT. ``--as standby`` is the second controller process of ``handover up --standby``: the same
program in shadow, under its own name (keys, status, liveliness, identity) and design."""

from __future__ import annotations

import argparse

from handover.commands._service import run_service
from shared.config import add_run_arguments, run_config_from_args
from shared.processes import CONTROLLERS, PRIMARY_CONTROLLER
from shared.session import add_session_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    add_run_arguments(p, "controller")
    p.add_argument(
        "--as",
        dest="name",
        default=PRIMARY_CONTROLLER,
        choices=CONTROLLERS,
        help="which controller process this is (default controller: it starts with authority; standby: "
        "runs in shadow, with the run's standby_design); its keys, status and identity",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="start-up fault (exit 1) if an input of the first tick (joint states, grip status, the "
        "plant's torque subscriber; real time: a found tip estimate) is missing after S s (default 30)",
    )
    p.add_argument(
        "--record",
        default=None,
        metavar="FILE.npz",
        help="write the per-tick record here when the hand-over is done (and on exit)",
    )


def run(args: argparse.Namespace) -> int:
    from services.controller.service import ControllerServiceConfig, main

    cfg = ControllerServiceConfig(
        run=run_config_from_args(args),
        rig=args.rig,
        record_path=args.record,
        start_timeout_s=args.start_timeout,
        name=args.name,
    )
    return run_service(cfg.name, args, cfg, main)
