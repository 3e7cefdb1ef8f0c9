"""``handover link --spec FILE``: the relays of a split rig's inter-host paths (see :mod:`handover.hosts.link`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from handover.hosts.link import serve
from shared.errors import ConfigError

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--spec", type=Path, required=True, help="JSON: link settings, relays (listen and target addresses), stats file"
    )


def run(args: argparse.Namespace) -> int:
    if not args.spec.is_file():
        raise ConfigError(f"--spec {args.spec}: no such file")
    return serve(args.spec)
