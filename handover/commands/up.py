"""``handover up``: plant, vision and controller as separate processes on loopback, run to ``done``.

See :mod:`handover.live.up` for the orchestration and the summary; ``--view [PORT]``: the browser view
beside the rig, ``--foxglove [PORT]``: a Foxglove WebSocket server beside it (:mod:`handover.view.launch`).
"""

from __future__ import annotations

import argparse

from handover.live import up
from handover.view.foxglove_server import DEFAULT_PORT as FOXGLOVE_PORT
from handover.view.launch import DEFAULT_WEB_PORT
from shared.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    up.add_arguments(p)
    p.add_argument(
        "--view",
        nargs="?",
        type=int,
        const=DEFAULT_WEB_PORT,
        default=None,
        metavar="PORT",
        help="also start 'handover view' on the rig and print its URL (page on PORT, default %(const)s; "
        "needs the [view] extra)",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        type=int,
        const=FOXGLOVE_PORT,
        default=None,
        metavar="PORT",
        help="also serve the live rig to Foxglove (ws://127.0.0.1:PORT, default %(const)s; needs the [foxglove] extra)",
    )
    p.add_argument(
        "--view-hold",
        type=float,
        default=None,
        metavar="S",
        help="with --view: keep the view up S s after the run (default: until Ctrl-C in a terminal, else not)",
    )


def run(args: argparse.Namespace) -> int:
    if args.view is None and args.view_hold is not None:
        raise ConfigError("--view-hold needs --view")
    if args.view is None and args.foxglove is None:
        return up.run(args)
    from handover.view.launch import run_with_view

    return run_with_view(args, up.run)
