"""``handover replay FILE.mcap``: republish a recording on Zenoh on the original keys."""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading
from pathlib import Path

from shared.service_io import stop_on_signals
from shared.session import add_session_arguments, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("file", type=Path, metavar="FILE.mcap", help="recording to replay")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast, 0 = no pacing)")
    p.add_argument("--loop", action="store_true", help="repeat until stopped")
    p.add_argument("--topic", action="append", default=None, help="replay only this topic (repeatable)")


def run(args: argparse.Namespace) -> int:
    from handover.tools.mcap.reader import recovery_note

    if note := recovery_note(args.file):
        print(note, file=sys.stderr)
    with stop_on_signals() as stop:
        return _replay(args, stop)


def _replay(args: argparse.Namespace, stop: threading.Event) -> int:
    import zenoh

    from handover.tools.replay import ReplayStats, replay
    from shared.service_io import Presence

    stats = ReplayStats()

    def progress(s: ReplayStats) -> None:
        print(f"  {s.total} messages published (loop {s.loops + 1})", file=sys.stderr)

    with zenoh.open(config_from_args(args)) as session:
        presence = Presence(session, "replay", args.rig, lambda: {"file": str(args.file), **stats.as_dict()})
        with contextlib.suppress(KeyboardInterrupt):
            replay(
                session,
                args.file,
                args.rig,
                rate=args.rate,
                loop=args.loop,
                topics=args.topic,
                stop=stop,
                stats=stats,
                progress=progress,
            )
        presence.undeclare()
    print(
        f"replayed {stats.total} messages on {len(stats.published)} keys in {stats.loops} loop(s); "
        f"skipped (not rig messages): {stats.skipped_topics or 'none'}; rejected {stats.rejected}"
    )
    return 0
