"""Observers against the rig: ``handover up`` alone, then with observers attached, side by side.

The observers, each a process of its own on the run's ports and rig (started before the rig; they
dial the services until they are up, like any tool): ``handover record`` (everything, camera frames
included), ``handover hz '**'``, a stock zenoh-python ``z_sub`` on ``handover/**`` (its callback raises
on every binary payload) and a subscriber whose callback sleeps 50 ms on every key of the rig
(tests/helpers_observers.py). ``--mode client`` attaches the last two as Zenoh clients of the plant (which
then brokers for them) instead of peers. The host's speed is printed beside the figures: the real-time
factor of ``handover simulate`` (the in-process loop, no Zenoh). Run by hand, one live run at a time:

    MUJOCO_GL=egl flock /tmp/handover-live.lock .venv/bin/python bench/bench_observers.py [--json FILE]

The target: with the observers, the hand-over completes with 0 safe states, the camera at
>= 57 fps and deadline misses within 1/1000 of the controller's ticks of the run without observers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
HANDOVER = [sys.executable, "-m", "handover.cli"]
OBSERVER_SCRIPT = ROOT / "tests" / "helpers_observers.py"
OBSERVERS = ("record", "hz", "stock", "slow")
HZ_WINDOW_S = 600.0
"""``handover hz``'s window: longer than any run (the process is stopped when the run ends)."""

ROWS: tuple[tuple[str, str], ...] = (
    ("end", "end"),
    ("completed", "completed"),
    ("safe_state_events", "safe states"),
    ("plant_watchdog_events", "plant watchdog events"),
    ("camera_fps", "camera fps"),
    ("controller_ticks", "controller ticks"),
    ("deadline_misses", "deadline misses"),
    ("lateness_us", "lateness us p50/p99/max"),
    ("compute_us", "compute us p50/p99/max"),
    ("tip_age_ms", "tip age ms p50/p99/max"),
    ("joint_to_torque_rtt_us", "joint->torque rtt us p50/p99/max"),
    ("plant_slipped_steps", "plant slipped steps"),
    ("max_internal_force_N", "max |f_int| N"),
    ("cpu_total", "cpu cores (rig + harness)"),
    ("host", "host verdict"),
)


def _cell(summary: dict[str, Any], field: str) -> str:
    if field == "cpu_total":
        cores = summary.get("cpu_cores") or {}
        return f"{cores.get('total', float('nan')):.2f}"
    v = summary.get(field)
    if isinstance(v, dict):
        return "/".join(_num(v.get(p)) for p in ("p50", "p99", "max"))
    return _num(v) if isinstance(v, float) else str(v)


def _ratio(alone: dict[str, Any], watched: dict[str, Any], field: str) -> str:
    """``field`` of the run with observers over the same field of the run without (a dict: its p99)."""
    if field == "cpu_total":
        a, w = ((s.get("cpu_cores") or {}).get("total") for s in (alone, watched))
    else:
        a, w = alone.get(field), watched.get(field)
        if isinstance(a, dict) and isinstance(w, dict):
            a, w = a.get("p99"), w.get("p99")
    if isinstance(a, bool) or isinstance(w, bool) or not isinstance(a, int | float) or not isinstance(w, int | float):
        return ""
    return f"{w / a:.2f}" if a else ("1.00" if w == a else "inf")


def _num(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x:.0f}" if abs(x) >= 10.0 else f"{x:.2f}"


def _per_k(summary: dict[str, Any]) -> str:
    ticks = summary.get("controller_ticks") or 0
    return f"{1000.0 * (summary.get('deadline_misses') or 0) / ticks:.2f}" if ticks else "-"


def host_speed() -> float:
    """``handover simulate``'s real-time factor on this host (the scenario's whole run, in process)."""
    out = subprocess.run([*HANDOVER, "simulate", "--json", "--quiet"], capture_output=True, text=True, check=False)
    return float(json.loads(out.stdout.strip().splitlines()[-1])["realtime_factor"])


def _start_observers(
    names: tuple[str, ...], port_base: int, rig: str, mode: str, work: Path
) -> dict[str, subprocess.Popen]:
    session = ["--port-base", str(port_base), "--rig", rig]
    cmds = {
        "record": [*HANDOVER, "record", str(work / "observer.mcap"), *session],
        "hz": [*HANDOVER, "hz", "**", "--window", str(HZ_WINDOW_S), "--json", *session],
        "stock": [sys.executable, str(OBSERVER_SCRIPT), "stock", *session, "--mode", mode],
        "slow": [sys.executable, str(OBSERVER_SCRIPT), "slow", *session, "--mode", mode],
    }
    if mode == "client":  # a client dials one endpoint: the plant's, which brokers for it
        from shared.session import service_endpoint

        for n in ("stock", "slow"):
            cmds[n] += ["--connect", service_endpoint("plant", port_base)]
    procs = {}
    for n in names:
        log = open(work / f"{n}.log", "w")  # noqa: SIM115 - closed with the process
        env = {**os.environ, "PYTHONPATH": str(ROOT)}  # the observer scripts import this checkout's shared/
        procs[n] = subprocess.Popen(cmds[n], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
    return procs


def _stop(procs: dict[str, subprocess.Popen]) -> dict[str, int | None]:
    for p in procs.values():
        if p.poll() is None:
            p.terminate()
    codes: dict[str, int | None] = {}
    for n, p in procs.items():
        try:
            codes[n] = p.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            p.kill()
            codes[n] = p.wait()
    return codes


def run_up(observers: tuple[str, ...], mode: str, extra: list[str], keep: Path | None = None) -> dict[str, Any]:
    """One ``handover up --json`` run with ``observers`` attached; its summary (and ``observers_exit``);
    ``keep``: the run's files and the observers' logs go there."""
    from shared.session import free_port_block

    port_base = free_port_block(4)
    rig = f"obs{os.getpid()}x{time.monotonic_ns() % 10**6}"
    with tempfile.TemporaryDirectory(prefix="bench-observers-") as tmp:
        work = Path(tmp) if keep is None else keep
        work.mkdir(parents=True, exist_ok=True)
        procs = _start_observers(observers, port_base, rig, mode, work)
        out_dir = [] if keep is None else ["--out", str(keep / "run")]
        try:
            out = subprocess.run(
                [*HANDOVER, "up", "--json", "--quiet", "--port-base", str(port_base), "--rig", rig, *out_dir, *extra],
                capture_output=True,
                text=True,
                check=False,
                cwd=ROOT,
            )
        finally:
            codes = _stop(procs)
        lines = out.stdout.strip().splitlines()
        if not lines:
            raise RuntimeError(f"handover up printed no summary (exit {out.returncode}): {out.stderr[-2000:]}")
        summary = json.loads(lines[-1])
        summary["observers_exit"] = codes
        return summary


PROBE_PUTS = 3000
PROBE_SMALL_B = 200
PROBE_FRAME_B = 230_000


def probe(congestion: str) -> dict[str, Any]:
    """The transmit queue alone, no rig: this process puts :data:`PROBE_PUTS` small samples on
    ``period_state`` (``REAL_TIME``, express) 1 ms apart and a frame-sized one on ``camera_frame``
    (``DATA_LOW``, batched) every third, all with ``congestion`` (DROP or BLOCK), to a ``copy`` and a
    ``slow`` observer (tests/helpers_observers.py, processes of their own); the small puts' duration
    in ms (p50/p99/max) and what each observer handled."""
    import numpy as np
    import zenoh

    from shared import keys
    from shared.session import free_port_block, make_config

    port_base = free_port_block(4)
    rig = f"probe{os.getpid()}x{time.monotonic_ns() % 10**6}"
    cc = getattr(zenoh.CongestionControl, congestion)
    with tempfile.TemporaryDirectory(prefix="bench-observers-probe-") as tmp:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        session_args = ["--port-base", str(port_base), "--rig", rig]
        procs = {
            kind: subprocess.Popen(
                [sys.executable, str(OBSERVER_SCRIPT), kind, *session_args],
                stdout=subprocess.PIPE,
                stderr=open(Path(tmp) / f"{kind}.log", "w"),  # noqa: SIM115 - closed with the process
                text=True,
                cwd=ROOT,
                env=env,
            )
            for kind in ("copy", "slow")
        }
        try:
            for proc in procs.values():
                assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
            with zenoh.open(make_config("plant", port_base=port_base)) as session:
                small = session.declare_publisher(
                    keys.key("period_state", rig),
                    congestion_control=cc,
                    priority=zenoh.Priority.REAL_TIME,
                    express=True,
                )
                frame = session.declare_publisher(
                    keys.key("camera_frame", rig),
                    congestion_control=cc,
                    priority=zenoh.Priority.DATA_LOW,
                    express=False,
                )
                time.sleep(1.5)  # the observers dial the plant's port every 0.1-0.5 s
                took = np.empty(PROBE_PUTS)
                for i in range(PROBE_PUTS):
                    t0 = time.perf_counter()
                    small.put(bytes(PROBE_SMALL_B))
                    took[i] = time.perf_counter() - t0
                    if i % 3 == 0:
                        frame.put(bytes(PROBE_FRAME_B))
                    time.sleep(0.001)
                time.sleep(1.0)
        finally:
            handled = {}
            for kind, proc in procs.items():
                proc.terminate()
                out, _ = proc.communicate(timeout=10.0)
                handled[kind] = int(out.split()[-1]) if out.strip() else None
    ms = took * 1e3
    return {
        "congestion": congestion,
        "small_put_ms": {"p50": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())},
        "published": PROBE_PUTS + (PROBE_PUTS + 2) // 3,
        "handled": handled,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", choices=("peer", "client"), default="peer", help="session mode of the z_sub observers")
    p.add_argument("--observers", default=",".join(OBSERVERS), help=f"comma list of {', '.join(OBSERVERS)}")
    p.add_argument("--json", type=Path, default=None, help="also write both summaries and the host speed here")
    p.add_argument("--keep", type=Path, default=None, help="keep each run's files and logs in DIR/alone, DIR/observers")
    p.add_argument("up_args", nargs="*", help="further `handover up` flags (after --)")
    p.add_argument("--probe", action="store_true", help="only the transmit-queue probe, DROP then BLOCK (no rig)")
    args = p.parse_args()
    if args.probe:
        for congestion in ("DROP", "BLOCK"):
            print(json.dumps(probe(congestion)))
        return 0
    observers = tuple(o for o in args.observers.split(",") if o)
    unknown = set(observers) - set(OBSERVERS)
    if unknown:
        p.error(f"unknown observers {sorted(unknown)}; known: {', '.join(OBSERVERS)}")
    rtf = host_speed()
    alone = run_up((), args.mode, args.up_args, None if args.keep is None else args.keep / "alone")
    watched = run_up(observers, args.mode, args.up_args, None if args.keep is None else args.keep / "observers")
    print(f"host: `handover simulate` at {rtf:.2f}x real time; observers ({args.mode}): {', '.join(observers)}")
    print(f"{'':34s} {'no observers':>22s} {'with observers':>22s} {'ratio':>6s}")
    for field, label in ROWS:
        ratio = _ratio(alone, watched, field)
        print(f"{label:34s} {_cell(alone, field):>22s} {_cell(watched, field):>22s} {ratio:>6s}")
    print(f"{'misses per 1k ticks':34s} {_per_k(alone):>22s} {_per_k(watched):>22s}")
    ticks = watched.get("controller_ticks") or 0
    extra_misses = (watched.get("deadline_misses") or 0) - (alone.get("deadline_misses") or 0)
    ok = (
        watched.get("completed") is True
        and watched.get("safe_state_events") == 0
        and (watched.get("camera_fps") or 0.0) >= 57.0
        and extra_misses <= ticks / 1000.0
    )
    print(
        "target (completed, 0 safe states, camera >= 57 fps, misses within 1/1000 of ticks): "
        + ("met" if ok else "NOT met")
    )
    if args.json is not None:
        args.json.write_text(json.dumps({"realtime_factor": rtf, "alone": alone, "observers": watched}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
