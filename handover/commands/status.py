"""``handover status``: each service's status queryable, side by side: plant, vision and controller
always, the standby (``handover up --standby``) and the tools when they hold their liveliness token.
Exit 1 when a service listed gave no answer."""

from __future__ import annotations

import argparse
import json

from shared.processes import SERVICES
from shared.session import add_session_arguments, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for each answer (default 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object {service: status}")


def run(args: argparse.Namespace) -> int:
    import zenoh

    from handover.tools.inspect import status_all, status_table

    with zenoh.open(config_from_args(args)) as session:
        statuses = status_all(session, args.rig, args.timeout)
    if args.json:
        print(json.dumps(statuses, indent=2))
    else:
        print(status_table(statuses))
    return 0 if all("error" not in v for k, v in statuses.items() if k in SERVICES) else 1
