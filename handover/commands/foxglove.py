"""``handover foxglove``: a running rig served live to Foxglove over its WebSocket protocol.

Attaches to a rig with the session flags of every tool (``--rig``, ``--port-base``, ``--connect``) and
serves ``ws://HOST:PORT`` (``foxglove.websocket.v1``): open it in Foxglove ("Open connection", Foxglove
WebSocket) with the layout ``docs/foxglove_layout.json``. ``handover up --foxglove [PORT]`` starts it
with the rig. Needs the ``[foxglove]`` extra (``pip install -e '.[foxglove]'``). See
:mod:`handover.view.foxglove_server` for the channels.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

from shared.errors import ConfigError
from shared.service_io import stop_on_signals
from shared.session import add_session_arguments, config_from_args

PROCESS = "foxglove"
"""The server's name in the rig's presence (``handover status``); it reads the rig as a viewer."""
STATS_EVERY_S = 1.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    from handover.view.foxglove_server import DEFAULT_PORT
    from handover.view.live import add_viewer_arguments

    add_session_arguments(p)
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="the WebSocket port (default %(default)s)")
    p.add_argument("--host", default="127.0.0.1", help="the address to serve on (default %(default)s)")
    add_viewer_arguments(p, "write the counts per stream and channel to FILE (JSON), every second")


def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0.0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration}")
    if not 1024 <= args.port <= 65535:
        raise ConfigError(f"--port {args.port}: not a port (1024-65535)")
    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise ConfigError("handover foxglove needs the [foxglove] extra: pip install -e '.[foxglove]'") from None
    with stop_on_signals() as done:
        return _serve(args, done)


def _serve(args: argparse.Namespace, done: threading.Event) -> int:
    import zenoh

    from handover.view.foxglove_server import URL_PREFIX, FoxgloveBridge, serve
    from handover.view.live import STREAMS, LiveFeed, stream_key, write_counts
    from shared.service_io import Presence

    try:
        server = serve(args.host, args.port, f"handover {args.rig}")
    except Exception as exc:  # noqa: BLE001  foxglove-sdk raises its own error for a port in use
        raise ConfigError(f"--port {args.port}: cannot serve on {args.host}:{args.port} ({exc})") from None
    bridge = FoxgloveBridge()
    bridge.declare(s.row for s in STREAMS)  # before any client: every channel in its first advertisement
    print(f"{URL_PREFIX}ws://{args.host}:{server.port}", flush=True)
    key_exprs = [stream_key(s.row, args.rig) for s in STREAMS]
    try:
        with zenoh.open(config_from_args(args, key_exprs=key_exprs)) as session:
            with LiveFeed(session, args.rig, bridge.draw) as feed:

                def stats() -> dict:
                    return {
                        "rig": args.rig,
                        "pid": os.getpid(),
                        "streams": feed.counts(),
                        "logged": dict(bridge.counts),
                    }

                presence = Presence(session, PROCESS, args.rig, stats)
                t_end = None if args.duration is None else time.monotonic() + args.duration
                try:
                    while not done.is_set() and (t_end is None or time.monotonic() < t_end):
                        done.wait(STATS_EVERY_S)
                        write_counts(args.stats, stats())
                except KeyboardInterrupt:
                    pass
                finally:
                    presence.undeclare()
            write_counts(args.stats, stats())
    finally:
        server.stop()
    print(
        f"handover foxglove: logged {sum(bridge.counts.values())} messages on {len(bridge.counts)} channels",
        file=sys.stderr,
    )
    return 0
