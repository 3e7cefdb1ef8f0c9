"""``handover record FILE.mcap``: record a live rig to MCAP (JSON channels with JSON Schemas).

The recording carries the rig's run configuration (the ``run_config`` metadata record of
:mod:`handover.tools.mcap`), so ``handover report`` needs no setting given again: ``--run-config
FILE`` gives it, or else it is asked of the rig's services (their status holds the run configuration
they run with; controller, plant, vision in that order), at the start and each second until one
answers, and once more before the file is closed. A rig that never answers leaves the recording
without one, and the command says so (``handover report timing`` then needs ``--period-ms``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from shared.config import DEFAULTS, RunConfig, load, override
from shared.errors import ConfigError
from shared.processes import PRIMARY_CONTROLLER
from shared.service_io import stop_on_signals
from shared.session import add_session_arguments, config_from_args

if TYPE_CHECKING:
    import zenoh

    from handover.tools.mcap.recorder import McapRecorder


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("file", type=Path, metavar="FILE.mcap", help="output recording")
    p.add_argument(
        "key_expr",
        nargs="?",
        default="**",
        metavar="KEY_EXPR",
        help="what to record, relative to handover/<rig>/ unless absolute (default: everything)",
    )
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--count", type=int, default=None, help="stop after N recorded messages")
    p.add_argument(
        "--image-format",
        default="raw",
        choices=("raw", "png", "jpeg"),
        help="camera frames as foxglove.RawImage (raw) or foxglove.CompressedImage (png, jpeg)",
    )
    p.add_argument(
        "--flush-interval",
        type=float,
        default=1.0,
        help="flush the current chunk every S seconds: the most a crash can lose (default 1)",
    )
    p.add_argument(
        "--run-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="the run configuration to store in the recording (default: asked of the rig's services)",
    )


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0.0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration}")
    if args.count is not None and args.count < 1:
        raise ConfigError(f"--count must be >= 1, got {args.count}")
    if args.file.suffix != ".mcap":
        raise ConfigError(f"{args.file}: the recording's name must end in .mcap")
    run = load(args.run_config) if args.run_config is not None else None
    # SIGINT too, explicitly: a recorder started in the background of a script inherits SIGINT ignored
    # (no KeyboardInterrupt), and Ctrl-C or SIGINT must still finish the file
    with stop_on_signals(signal.SIGTERM, signal.SIGINT) as done:
        return _record(args, done, run)


def _record(args: argparse.Namespace, done: threading.Event, run: RunConfig | None) -> int:
    import zenoh

    from handover.commands.echo import absolute_key
    from handover.tools.mcap.recorder import McapRecorder
    from shared import keys
    from shared.errors import MessageError
    from shared.messages import decode_declared
    from shared.service_io import Presence

    key_expr = absolute_key(args.key_expr, args.rig)
    counters = {"recorded": 0, "rejected": 0}
    skipped_by_encoding: dict[str, int] = {}
    lock = threading.Lock()
    rec = McapRecorder(
        args.file, args.rig, image_format=args.image_format, flush_interval_s=args.flush_interval, run=run
    )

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
            presence = Presence(
                session, "recorder", args.rig, lambda: {"file": str(args.file), **counters, "topics": dict(rec.counts)}
            )
            sub = session.declare_subscriber(key_expr, on_sample)
            try:
                while not done.is_set():
                    _store_rig_run_config(session, args.rig, rec)
                    left = None if args.duration is None else args.duration - (time.monotonic() - t_start)
                    if left is not None and left <= 0.0:
                        break
                    done.wait(1.0 if left is None else min(1.0, left))
                    print(
                        f"  {time.monotonic() - t_start:6.1f} s  {counters['recorded']} messages, "
                        f"{len(rec.counts)} topics",
                        file=sys.stderr,
                    )
            except KeyboardInterrupt:
                pass
            done.set()
            sub.undeclare()
            _store_rig_run_config(session, args.rig, rec)
            presence.undeclare()
    finally:
        with lock:
            rec.close()
    _print_outcome(args, counters, skipped_by_encoding, rec)
    return 0


def _print_outcome(
    args: argparse.Namespace, counters: dict[str, int], skipped_by_encoding: dict[str, int], rec: McapRecorder
) -> None:
    """What was recorded (per topic), what was skipped, whether the run configuration was stored."""
    print(
        f"recorded {counters['recorded']} messages on {len(rec.counts)} topics to {args.file} "
        f"({counters['rejected']} undecodable payloads skipped)"
    )
    if rec.run is None:
        print(
            f"  no run configuration stored: no service of rig {args.rig} answered its status (give "
            "--run-config FILE; 'handover report timing' of this file needs --period-ms)"
        )
    for enc, n in sorted(skipped_by_encoding.items()):
        print(f"  skipped {n} with encoding {enc!r}")
    for topic, n in sorted(rec.counts.items()):
        print(f"  {topic}: {n}")


RUN_CONFIG_FROM = (PRIMARY_CONTROLLER, "plant", "vision")
"""The services whose status the recorder asks for the run configuration, in this order."""
RUN_CONFIG_QUERY_S = 5.0
"""How long the recorder waits for one service's status. Its reply comes over the same link as the
samples the recorder is still writing, behind them: beside two busy loops the recorder fell 3.6 s behind
the rig, and with 0.5 s no status ever arrived in a 9 s run (no run configuration stored). A service
that is not up answers nothing at once (no queryable matches), so the wait costs only a slow rig."""


def _store_rig_run_config(session: zenoh.Session, rig: str, rec: McapRecorder) -> None:
    """Store in ``rec`` the run configuration the first answering service of :data:`RUN_CONFIG_FROM`
    reports in its status (``run``); nothing when ``rec`` holds one already or none answers."""
    from shared.errors import MessageError
    from shared.service_io import query_status

    for name in RUN_CONFIG_FROM:
        if rec.run is not None:
            return
        try:
            values = query_status(session, name, rig, timeout_s=RUN_CONFIG_QUERY_S).get("run")
        except MessageError:
            continue
        if isinstance(values, dict):
            rec.write_run_config(override(DEFAULTS, values, f"the status of {name}"))
