"""``handover record FILE.mcap``: record a live rig to MCAP (JSON channels with JSON Schemas)."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

from shared.errors import ConfigError
from shared.service import stop_on_signals
from shared.session import add_session_arguments, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("file", type=Path, metavar="FILE.mcap", help="output recording")
    p.add_argument("key_expr", nargs="?", default="**", metavar="KEY_EXPR",
                   help="what to record, relative to handover/<rig>/ unless absolute (default: everything)")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--count", type=int, default=None, help="stop after N recorded messages")
    p.add_argument("--image-format", default="raw", choices=("raw", "png", "jpeg"),
                   help="camera frames as foxglove.RawImage (raw) or foxglove.CompressedImage (png, jpeg)")
    p.add_argument("--flush-interval", type=float, default=1.0,
                   help="flush the current chunk every S seconds: the most a crash can lose (default 1)")


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0.0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration}")
    if args.count is not None and args.count < 1:
        raise ConfigError(f"--count must be >= 1, got {args.count}")
    if args.file.suffix != ".mcap":
        raise ConfigError(f"{args.file}: the recording's name must end in .mcap")
    with stop_on_signals() as done:
        return _record(args, done)


def _record(args: argparse.Namespace, done: threading.Event) -> int:
    import zenoh

    from handover.commands.echo import absolute_key
    from handover.tools.record import McapRecorder
    from shared import keys
    from shared.errors import MessageError
    from shared.messages import decode_declared
    from shared.service import Presence

    key_expr = absolute_key(args.key_expr, args.rig)
    counters = {"recorded": 0, "rejected": 0}
    skipped_by_encoding: dict[str, int] = {}
    lock = threading.Lock()
    rec = McapRecorder(args.file, args.rig, image_format=args.image_format, flush_interval_s=args.flush_interval)

    def on_sample(sample: zenoh.Sample) -> None:
        t_ns = time.time_ns()
        try:
            topic = keys.topic_for_key(str(sample.key_expr), args.rig)
            msg = decode_declared(sample.payload.to_bytes(), str(sample.encoding))
        except (ConfigError, MessageError):
            with lock:
                counters["rejected"] += 1
                enc = str(sample.encoding)
                skipped_by_encoding[enc] = skipped_by_encoding.get(enc, 0) + 1
            return
        with lock:
            if done.is_set():
                return
            rec.write(topic, msg, t_ns)
            counters["recorded"] += 1
            if args.count is not None and counters["recorded"] >= args.count:
                done.set()

    t_start = time.monotonic()
    try:
        with zenoh.open(config_from_args(args, key_exprs=[key_expr])) as session:
            presence = Presence(session, "recorder", args.rig,
                                lambda: {"file": str(args.file), **counters, "topics": dict(rec.counts)})
            sub = session.declare_subscriber(key_expr, on_sample)
            try:
                while not done.is_set():
                    left = None if args.duration is None else args.duration - (time.monotonic() - t_start)
                    if left is not None and left <= 0.0:
                        break
                    done.wait(1.0 if left is None else min(1.0, left))
                    print(f"  {time.monotonic() - t_start:6.1f} s  {counters['recorded']} messages, "
                          f"{len(rec.counts)} topics", file=sys.stderr)
            except KeyboardInterrupt:
                pass
            done.set()
            sub.undeclare()
            presence.undeclare()
    finally:
        with lock:
            rec.close()
    print(f"recorded {counters['recorded']} messages on {len(rec.counts)} topics to {args.file} "
          f"({counters['rejected']} undecodable payloads skipped)")
    for enc, n in sorted(skipped_by_encoding.items()):
        print(f"  skipped {n} with encoding {enc!r}")
    for topic, n in sorted(rec.counts.items()):
        print(f"  {topic}: {n}")
    return 0
