"""``handover controller``: the 3 ms hand-over controller service, until SIGTERM/SIGINT."""

from __future__ import annotations

import argparse

from handover.up import run_service
from shared.session import add_session_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("--scenario", default="stopped", help="stopped | moving (base reference)")
    p.add_argument("--switching", default="dbf", help="dbf (the paper) | hard | reliable (baselines)")
    p.add_argument("--design", default="paper", help="paper (printed K) | redesign")
    p.add_argument("--seed", type=int, default=0, help="seed (recorded; the controller draws no noise)")
    p.add_argument("--lockstep", action="store_true",
                   help="compute period k when JointState(k) and the due tip estimates are in (deterministic)")
    p.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=True,
                   help="ask for SCHED_FIFO and freeze the gc (default on; degrades gracefully)")
    p.add_argument("--joint-stale-ms", type=float, default=50.0, help="safe state beyond this joint-state age")
    p.add_argument("--tip-stale-ms", type=float, default=200.0, help="safe state beyond this tip-estimate age")
    p.add_argument("--start-timeout", type=float, default=30.0, metavar="S",
                   help="start-up fault (exit 1) if an input of the first tick (joint states, grip status, the "
                        "plant's torque subscriber; real time: a found tip estimate) is missing after S s (default 30)")
    p.add_argument("--record", default=None, metavar="FILE.npz",
                   help="write the per-tick record here when the hand-over is done (and on exit)")


def run(args: argparse.Namespace) -> int:
    from services.controller.service import ControllerServiceConfig, main

    cfg = ControllerServiceConfig(rig=args.rig, scenario=args.scenario, switching=args.switching,
                                  design=args.design, seed=args.seed, lockstep=args.lockstep,
                                  realtime=args.realtime,
                                  joint_stale_ms=args.joint_stale_ms, tip_stale_ms=args.tip_stale_ms,
                                  record_path=args.record, start_timeout_s=args.start_timeout)
    return run_service("controller", args, cfg, main)
