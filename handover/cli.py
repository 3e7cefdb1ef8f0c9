"""The ``handover`` console command: one entry point, one subcommand per module.

Each subcommand lives in ``handover/commands/<name>.py`` and exposes
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only
when their subcommand runs, so ``handover --help`` stays fast and a heavy
import (MuJoCo, Zenoh) is paid only by the command that needs it.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from shared.errors import ConfigError, SimulationDiverged

# name -> (module under handover.commands, one-line help). Add a subcommand by adding a row.
COMMANDS: dict[str, tuple[str, str]] = {
    "design": ("design", "controller design report: paper's K vs. re-design, DBF switch times"),
    "simulate": ("simulate", "run the whole hand-over in one process (deterministic)"),
    "sweep": ("sweep", "run the in-process hand-over over a grid (model error x seeds x switching ...)"),
    "margin": ("margin", "latency margins: torque delay and tip age, predicted (linear loop) and measured"),
    "plant": ("plant", "plant service: the MuJoCo rig behind the Zenoh keys"),
    "vision": ("vision", "vision service: overhead camera and tip tracker"),
    "controller": ("controller", "controller service: the 3 ms hand-over controller"),
    "up": ("up", "start plant, vision and controller as processes and run the hand-over"),
    "link": ("link", "TCP relays with one-way delay, jitter and a partition (handover up --hosts netns)"),
    "certs": ("certs", "make the CA and per-identity TLS certificates for the router"),
    "router": ("router", "the rig's Zenoh router: mutual TLS and the wiring table's ACL"),
    "keys": ("keys", "every live key of a rig: publisher, message type, measured rate"),
    "echo": ("echo", "print the decoded messages on a key expression"),
    "hz": ("hz", "rate, period jitter and gaps of the keys matching a key expression"),
    "status": ("status", "every service's status queryable, side by side"),
    "swap": ("swap", "ask the plant for a planned swap of controllers by DBF (handover up --standby)"),
    "record": ("record", "record a live rig to MCAP (Foxglove, PlotJuggler, mcap CLI)"),
    "replay": ("replay", "republish an MCAP recording on Zenoh on the original keys"),
    "view": ("view", "the rig in the browser, live or from a recording (needs the [view] extra)"),
    "foxglove": ("foxglove", "serve the live rig to Foxglove over its WebSocket protocol (needs the [foxglove] extra)"),
    "report": ("report", "reports from a recording: timing jitter, Figures 4/5, camera video"),
}


def build_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    parser = argparse.ArgumentParser(
        prog="handover",
        description="Hand-over of an inverted pendulum between two arms by Double Bracket Flow "
        "switching of controllers: control library, MuJoCo rig and Zenoh services.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    return parser, sub


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Offscreen rendering (the camera) through EGL unless the caller chose a backend: MuJoCo picks its
    # GL backend when it is first imported, so this must come before any command module is loaded.
    os.environ.setdefault("MUJOCO_GL", "egl")
    # One BLAS thread unless the caller chose: the rig's matrices are 3x3 to 12x12, and every LAPACK call
    # (the relay's 3 x 3 flow calls scipy's expm each tick) woke OpenBLAS's worker threads, which then
    # spun: measured on the live relay, 0.76 of a core burnt beside the controller loop's 0.25; in one
    # process, `simulate --arms 3 --scenario relay` took 15.7-19.6 s of CPU against 11.0-12.3 s with one.
    # Read by numpy and scipy when first imported, so before any command module; the services, sweep
    # workers and `up`'s children inherit it.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    chosen = next((a for a in argv if not a.startswith("-")), None)
    parser, sub = build_parser()
    # Register every subcommand with its help; only the chosen one's module is imported.
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module = importlib.import_module(f"handover.commands.{module_name}")
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except ConfigError as exc:
        print(f"handover {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except SimulationDiverged as exc:
        print(f"handover {args.command}: error: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
