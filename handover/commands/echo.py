"""``handover echo KEY_EXPR``: decoded messages on a key expression, readable (camera frames summarised)."""

from __future__ import annotations

import argparse
import json
import queue

from shared.errors import ConfigError
from shared.session import add_session_arguments, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument(
        "key_expr",
        metavar="KEY_EXPR",
        help="key expression; a relative one (controller/*/torque_cmd) is put under handover/<rig>/",
    )
    p.add_argument("--count", "-n", type=int, default=None, help="stop after N messages (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")


def absolute_key(key_expr: str, rig: str) -> str:
    """A relative key expression put under the rig (:func:`shared.keys.under_rig`); absolute ones
    unchanged. Raises ConfigError for an empty one."""
    from shared import keys

    if not key_expr:
        raise ConfigError("empty key expression")
    return keys.under_rig(key_expr, rig)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from handover.tools.inspect import decode_for_echo, format_echo

    if args.count is not None and args.count < 1:
        raise ConfigError(f"--count must be >= 1, got {args.count}")
    key_expr = absolute_key(args.key_expr, args.rig)
    q: queue.SimpleQueue = queue.SimpleQueue()
    with zenoh.open(config_from_args(args, key_exprs=[key_expr])) as session:
        sub = session.declare_subscriber(
            key_expr, lambda s: q.put((str(s.key_expr), s.payload.to_bytes(), str(s.encoding)))
        )
        n = 0
        while args.count is None or n < args.count:
            k, payload, encoding = q.get()
            d = decode_for_echo(payload, encoding)
            print(json.dumps({"key": k, **d}) if args.json else format_echo(k, d), flush=True)
            n += 1
        sub.undeclare()
    return 0
