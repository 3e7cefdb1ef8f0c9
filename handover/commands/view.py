"""``handover view``: the rig in the browser (Rerun's web viewer, served from this machine).

``handover view`` attaches to a running rig (the session flags of every tool: ``--rig``, ``--port-base``,
``--connect``, a ``--secure`` rig's client flags); ``handover view FILE.mcap`` replays a recording into
the same view; ``handover up --view [PORT]`` starts it with the rig. Prints the page's URL on stdout.
Needs the ``[view]`` extra (``pip install -e '.[view]'``). See :mod:`handover.view`.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.config import DEFAULTS
from shared.errors import ConfigError
from shared.service_io import stop_on_signals
from shared.session import add_session_arguments, config_from_args

if TYPE_CHECKING:
    from handover.view.draw import Drawer

STATS_EVERY_S = 1.0
"""``--stats FILE`` is rewritten this often (and at the end)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from handover.view.live import add_viewer_arguments

    add_session_arguments(p)
    p.add_argument(
        "file",
        type=Path,
        nargs="?",
        default=None,
        metavar="FILE.mcap",
        help="replay this recording instead of attaching to a running rig",
    )
    p.add_argument("--web-port", type=int, default=None, help="the page's port (default 9090)")
    p.add_argument("--grpc-port", type=int, default=None, help="the viewer's data port (default 9876)")
    add_viewer_arguments(p, "write what arrived, was dropped and was drawn per stream to FILE (JSON), every second")


def _import_view() -> tuple[Any, Any]:
    """The modules that need the [view] extra (rerun-sdk); ConfigError saying how to install it."""
    try:
        from handover.view import draw, server
    except ImportError as exc:
        raise ConfigError(f"handover view needs the [view] extra (pip install -e '.[view]'): {exc}") from None
    return draw, server


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0.0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration}")
    if args.file is not None:
        from handover.tools.mcap.reader import recovery_note

        if note := recovery_note(args.file):
            print(note, file=sys.stderr)
    draw, server = _import_view()
    served = server.serve(args.web_port or server.DEFAULT_WEB_PORT, args.grpc_port or server.DEFAULT_GRPC_PORT)
    from shared.model_error import nominal_rig_params
    from shared.rig import DEFAULT_PARAMS

    params = DEFAULT_PARAMS
    if args.file is not None:  # a recording's own rig (a relay's arms)
        from handover.tools.mcap.reader import read_run_config

        if (recorded := read_run_config(args.file)) is not None:
            params = nominal_rig_params(recorded)
    drawer = draw.Drawer(served.rec, DEFAULTS.period_s, params)
    drawer.setup()
    print(f"handover view: {served.url}", flush=True)
    with stop_on_signals() as done:
        if args.file is not None:
            return _replay(args, drawer, done)
        return _live(args, drawer, done)


def _replay(args: argparse.Namespace, drawer: Drawer, done: threading.Event) -> int:
    from handover.view.live import write_counts
    from handover.view.replay import replay

    drawn = replay(args.file, drawer)
    stats = {"source": str(args.file), "drawn_by_topic": drawn, "logged": dict(drawer.counts)}
    write_counts(args.stats, stats)
    print(
        f"handover view: replayed {sum(drawn.values())} messages of {args.file}; serving until Ctrl-C",
        file=sys.stderr,
        flush=True,
    )
    _wait(args.duration, done, lambda: None)
    return 0


def _live(args: argparse.Namespace, drawer: Drawer, done: threading.Event) -> int:
    import zenoh

    from handover.view.live import PROCESS, STREAMS, LiveFeed, stream_key, write_counts
    from shared.service_io import Presence

    key_exprs = [stream_key(s.row, args.rig) for s in STREAMS]
    with zenoh.open(config_from_args(args, key_exprs=key_exprs)) as session:
        with LiveFeed(session, args.rig, drawer.draw, drawer.flush) as feed:

            def stats() -> dict:
                counts = {"streams": feed.counts(), "logged": dict(drawer.counts)}
                return {"rig": args.rig, "pid": os.getpid(), "declared": feed.declared(), **counts}

            presence = Presence(session, PROCESS, args.rig, stats)
            try:
                _wait(args.duration, done, lambda: write_counts(args.stats, stats()))
            finally:
                presence.undeclare()
        write_counts(args.stats, stats())
    return 0


def _wait(duration_s: float | None, done: threading.Event, tick: Callable[[], None]) -> None:
    """Until ``done`` (a signal) or ``duration_s``, calling ``tick()`` every :data:`STATS_EVERY_S`."""
    t_end = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not done.is_set() and (t_end is None or time.monotonic() < t_end):
            done.wait(STATS_EVERY_S if t_end is None else max(0.0, min(STATS_EVERY_S, t_end - time.monotonic())))
            tick()
    except KeyboardInterrupt:
        pass
