"""``handover hz KEY_EXPR``: rate, period jitter (p50/p99/max) and gaps of each key matching KEY_EXPR."""

from __future__ import annotations

import argparse
import json
import time

from shared.errors import ConfigError
from shared.session import add_session_arguments, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("key_expr", metavar="KEY_EXPR", help="key expression (relative ones go under handover/<rig>/)")
    p.add_argument("--window", type=float, default=5.0, help="measurement window in s (default 5)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    import zenoh

    from handover.commands.echo import absolute_key
    from handover.tools.inspect import TrafficMonitor, rate_stats
    from shared import keys

    if not args.window > 0.0:
        raise ConfigError(f"--window must be > 0 s, got {args.window}")
    key_expr = absolute_key(args.key_expr, args.rig)
    with zenoh.open(config_from_args(args, key_exprs=[key_expr])) as session:
        mon = TrafficMonitor(session, key_expr)
        time.sleep(args.window)  # the measurement window itself, not a wait for something to happen
        snap = mon.snapshot()
        mon.undeclare()
    stats = []
    for k in sorted(snap):
        r = keys.row_of(k, args.rig)
        stats.append(rate_stats(k, snap[k].arrivals_ns, snap[k].seqs, r.rate_hz() if r else None))
    if args.json:
        print(
            json.dumps({"key_expr": key_expr, "window_s": args.window, "keys": [s.as_dict() for s in stats]}, indent=2)
        )
        return 0 if stats else 1
    if not stats:
        print(f"no messages on {key_expr} within {args.window:g} s")
        return 1
    for s in stats:
        nominal = f" (nominal {s.nominal_hz:.1f})" if s.nominal_hz else ""
        print(
            f"{s.key_expr}: {s.rate_hz:.2f} Hz{nominal} over {s.n} msgs; period p50 {s.period_p50_ms:.3f} ms "
            f"max {s.period_max_ms:.3f} ms; jitter p50 {s.jitter_p50_ms:.3f} / p99 {s.jitter_p99_ms:.3f} / "
            f"max {s.jitter_max_ms:.3f} ms; gaps {s.gaps} (longest {s.longest_gap_ms:.1f} ms); "
            f"seq lost {s.seq_lost}"
        )
    return 0
