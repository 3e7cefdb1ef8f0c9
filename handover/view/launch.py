"""``handover up --view [PORT]`` and ``--foxglove [PORT]``: the view (and the Foxglove server,
``handover foxglove``) started beside the rig, each as one more child process.

The view is ``handover view`` attached to the run's rig (its port base and rig name, chosen here when
the command line left them open, then handed to ``handover up`` unchanged), started under
:class:`handover.process.ChildProcess` (own process group, ended with its parent, at normal
priority: it does not ask for a real-time class) before the services, so it sees the run from its
first message, and stopped after the run. Its URL is printed on stderr once it serves; its log and
its counts (:data:`STATS_NAME`) go to ``--out DIR``. A terminal
session keeps it up after the run, until Ctrl-C, for a look back along the timeline (``--view-hold S``:
that long, in a terminal or not). The Foxglove server is started and stopped the same way (its log
``foxglove.log`` and counts :data:`FOXGLOVE_STATS_NAME` beside the view's); it is not held after the run.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from handover.process import ChildProcess
from shared import security
from shared.errors import ConfigError
from shared.service_io import stop_on_signals
from shared.session import free_port_block

DEFAULT_WEB_PORT = 9090
"""The page's port of ``handover view`` and of ``handover up --view`` without a port."""
URL_WAIT_S = 60.0
"""How long the view may take to serve (importing the viewer, building the model)."""
URL_PREFIX = "handover view: "
STATS_NAME = "view_stats.json"
"""The view's counts (``handover view --stats``), in ``--out DIR`` (or a temporary directory)."""
FOXGLOVE_STATS_NAME = "foxglove_stats.json"
CLI = [sys.executable, "-m", "handover.cli"]


def free_port(host: str = "127.0.0.1") -> int:
    """A loopback TCP port free now (the view's gRPC port)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def view_command(args: argparse.Namespace, grpc_port: int, stats: Path) -> list[str]:
    """``handover view`` for the rig of ``args`` (``--rig`` and ``--port-base`` set; a secured run's
    ``tool`` identity from ``--certs``), its counts to ``stats``."""
    cmd = [
        *CLI,
        "view",
        "--rig",
        args.rig,
        "--port-base",
        str(args.port_base),
        "--web-port",
        str(args.view),
        "--grpc-port",
        str(grpc_port),
        "--stats",
        str(stats),
    ]
    if args.secure:
        cmd += security.client_args(
            security.CertPaths(args.certs).check(), "tool", security.router_endpoint(args.port_base)
        )
    return cmd


def foxglove_command(args: argparse.Namespace, stats: Path) -> list[str]:
    """``handover foxglove`` for the rig of ``args`` on port ``args.foxglove``, its counts to ``stats``."""
    rig = ["--rig", args.rig, "--port-base", str(args.port_base)]
    return [*CLI, "foxglove", *rig, "--port", str(args.foxglove), "--stats", str(stats)]


def wait_url(child: ChildProcess, prefix: str = URL_PREFIX, timeout_s: float = URL_WAIT_S) -> str:
    """The URL a child prints (a line ``prefix`` + URL) once it serves; RuntimeError with its log's tail
    if it dies or is late."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        for line in child.log_path.read_text(errors="replace").splitlines():
            if line.startswith(prefix) and "://" in line:
                return line[len(prefix) :].strip()
        if not child.running():
            break
        time.sleep(0.1)
    raise RuntimeError(f"the {child.name} did not serve within {timeout_s:.0f} s:\n{child.tail()}")


def hold_view(child: ChildProcess, url: str, hold_s: float | None) -> None:
    """Keep the view up after the run: ``hold_s`` seconds (None: until Ctrl-C in a terminal, not at
    all otherwise), ended early by Ctrl-C or SIGTERM."""
    if hold_s is None:
        hold_s = float("inf") if sys.stdin.isatty() and sys.stderr.isatty() else 0.0
    if hold_s <= 0.0 or not child.running():
        return
    print(
        f"handover up: the view stays up at {url}"
        + (" until Ctrl-C" if hold_s == float("inf") else f" for {hold_s:g} s"),
        file=sys.stderr,
        flush=True,
    )
    t_end = time.monotonic() + hold_s
    with stop_on_signals() as stop:
        try:
            while child.running() and not stop.wait(0.5) and time.monotonic() < t_end:
                pass
        except KeyboardInterrupt:
            pass


def run_with_view(args: argparse.Namespace, run_up: Callable[[argparse.Namespace], int]) -> int:
    """Start the view (``args.view``, a port, or None) and the Foxglove server (``args.foxglove``, a port,
    or None), run ``run_up(args)``, stop them (the view after Ctrl-C in a terminal)."""
    view, foxglove = args.view, args.foxglove
    for flag, port in (("--view", view), ("--foxglove", foxglove)):
        if port is None:
            continue
        if args.hosts != "loopback":
            raise ConfigError(f"{flag} with --hosts netns is not supported (attach it with the tool flags it prints)")
        if not 1024 <= port <= 65535:
            raise ConfigError(f"{flag} {port}: not a port (1024-65535)")
    if view is not None and args.secure and args.certs is None:
        raise ConfigError("--view with --secure needs --certs DIR (the view connects with its 'tool' certificate)")
    if foxglove is not None and args.secure:
        raise ConfigError("--foxglove with --secure is not supported (the server has no identity on a secured rig)")
    if view is not None and view == foxglove:
        raise ConfigError(f"--view and --foxglove need two ports, got {view} for both")
    args.port_base = args.port_base if args.port_base is not None else free_port_block()
    args.rig = args.rig or f"up{os.getpid()}v"
    log_dir = Path(args.out) if args.out is not None else Path(tempfile.mkdtemp(prefix="handover-view-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    children: list[tuple[ChildProcess, str]] = []
    try:
        if view is not None:
            cmd = view_command(args, free_port(), log_dir / STATS_NAME)
            children.append((ChildProcess("view", cmd, log_dir / "view.log"), URL_PREFIX))
        if foxglove is not None:
            from handover.view.foxglove_server import URL_PREFIX as FOXGLOVE_PREFIX

            cmd = foxglove_command(args, log_dir / FOXGLOVE_STATS_NAME)
            children.append((ChildProcess("foxglove", cmd, log_dir / "foxglove.log"), FOXGLOVE_PREFIX))
        urls = {}
        for child, prefix in children:
            try:
                urls[child.name] = wait_url(child, prefix)
            except RuntimeError as exc:
                print(f"handover up: {exc}", file=sys.stderr)
                return 1
            print(f"handover up: {child.name} at {urls[child.name]}", file=sys.stderr, flush=True)
        rc = run_up(args)
        if view is not None:
            hold_view(children[0][0], urls["view"], args.view_hold)
        return rc
    finally:
        for child, _ in children:
            child.stop()
