"""``handover keys``: every live key of a rig with publisher, message type and measured rate."""

from __future__ import annotations

import argparse
import json
import math

from shared.errors import ConfigError
from shared.session import add_session_arguments, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("--window", type=float, default=2.0, help="listening window in s (default 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    import zenoh

    from handover.tools.inspect import survey_keys
    from shared import keys

    if not args.window > 0.0:
        raise ConfigError(f"--window must be > 0 s, got {args.window}")
    with zenoh.open(config_from_args(args, key_exprs=[keys.everything(args.rig)])) as session:
        survey = survey_keys(session, args.rig, args.window)
    if args.json:
        out = {**survey, "keys": [k.as_dict() for k in survey["keys"]]}
        print(json.dumps(out, indent=2, default=lambda v: None))
        return 0
    print(f"rig {survey['rig']}: alive {', '.join(survey['alive']) or '(none)'}; window {args.window:g} s")
    for peer in survey["peers"]:
        print(f"  connected to {peer['whatami']} {peer['zid']} via {', '.join(peer['links']) or '?'}")
    rows = [("key", "type", "publisher", "rate Hz", "nominal", "msgs", "kB/s")]
    for k in survey["keys"]:
        rate = "" if math.isnan(k.rate_hz) else f"{k.rate_hz:.1f}"
        nominal = "" if k.nominal_hz is None else f"{k.nominal_hz:.1f}"
        rows.append(
            (k.key_expr, k.message_type, k.publisher, rate, nominal, str(k.count), f"{k.bytes_per_s / 1e3:.1f}")
        )
    for q in survey["queryables"]:
        rows.append((q, "status (queryable)", keys.service_of(q), "", "", "", ""))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(x.ljust(w) for x, w in zip(r, widths)).rstrip())
    return 0
