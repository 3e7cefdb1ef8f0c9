"""Timing benchmarks of the rig's plumbing: bare 3 ms loop, raw Zenoh ping-pong, message codecs.

Parts (``--parts``, default all, in this order):

* ``loop``: the bare absolute-deadline 3 ms loop with the controller's scheduling, for each
  ``--spin-us`` value (0 = pure sleep; >0 = hybrid sleep then spin). Lateness = wake - deadline.
* ``pingpong``: a JointState payload echoed between two processes on loopback, paced at 3 ms;
  round-trip percentiles, normal and low-latency transport.
* ``messages``: encode + decode of every message type, hot and paced (one round trip every 3 ms).
* ``rig``: ``handover up`` (real time), hand-over after hand-over for ``--duration-s`` of ticks.
* ``observed``: one hand-over with ``handover record`` of every key and ``handover hz '**'``.
* ``speed``: ``handover simulate`` and ``handover up --lockstep`` wall time against sim time.
* ``cpus0`` (``--cpus LIST``): the whole rig under ``taskset -c LIST``.
* ``busy2`` (``--busy N``): ``handover up`` beside N busy loops and the observers of ``observed``.

It prints every target beside its figure, each against the baseline measured in the same run (the
targets: docs/benchmarks.md, "What bench_zenoh.py checks"). Every child a part starts is stopped on
every path. Results print as a table; ``--json FILE`` (or ``-``) writes them all.

    .venv/bin/python bench/bench_zenoh.py --duration-s 10
    .venv/bin/python bench/bench_zenoh.py --parts messages --json -
    .venv/bin/python bench/bench_zenoh.py --cpus 0 --busy 2      # only the parts cpus0 and busy2
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")  # the speed part renders the camera in process (as handover.cli)

from shared import keys, rt  # noqa: E402
from shared import messages as m  # noqa: E402
from shared.arms import Arm  # noqa: E402
from shared.config import DEFAULTS  # noqa: E402
from shared.processes import SERVICES  # noqa: E402

RT_PRIORITY = 80
"""SCHED_FIFO priority of the controller loop (baselines: 80, pinned)."""

WORK_US = 90.0
"""Simulated work per tick in the bare loop (baselines: ~90 us)."""

PINGPONG_RIG = "pingpong"
"""Rig name of the ping-pong baseline (its keys come from the wiring table like every other key)."""
PING_KEY = keys.key("bench_ping", PINGPONG_RIG)
PONG_KEY = keys.key("bench_pong", PINGPONG_RIG)
PONG_ALIVE_KEY = keys.alive_key("pong", PINGPONG_RIG)
"""Liveliness token of the pong process, declared once it echoes."""


def _fmt(p: rt.Percentiles) -> str:
    return f"{p.p50:8.1f} {p.p99:8.1f} {p.p999:8.1f} {p.max:8.1f}"


def _busy_us(us: float) -> None:
    end = time.perf_counter_ns() + int(us * 1e3)
    while time.perf_counter_ns() < end:
        pass


# ------------------------------------------------------------------------------------ loop


def bench_loop(args: argparse.Namespace) -> dict[str, Any]:
    """Bare deadline loop at 3 ms for each spin setting; lateness percentiles in us."""
    report = rt.try_realtime(RT_PRIORITY, args.cpu)
    rt.freeze_gc()
    out: dict[str, Any] = {"scheduling": report.summary(), "work_us": WORK_US, "variants": {}}
    try:
        n = max(1, int(args.duration_s / DEFAULTS.period_s))
        for spin_us in args.spin_us:
            log = rt.TimingLog(capacity=n)
            clock = rt.DeadlineClock(DEFAULTS.period_s, spin_us=spin_us)
            cpu0 = time.process_time()
            clock.start()
            for _ in range(n):
                lateness_ns = clock.wait()
                t_wake = time.monotonic_ns()
                _busy_us(WORK_US)
                log.record(clock.k, lateness_ns * 1e-3, (time.monotonic_ns() - t_wake) * 1e-3)
            cpu_s = time.process_time() - cpu0
            out["variants"][f"spin_{spin_us:g}us"] = {
                "ticks": n,
                "lateness_us": log.stats("lateness_us").as_dict(),
                "overruns": clock.overruns,
                "skipped": clock.skipped,
                "cpu_fraction": cpu_s / (n * DEFAULTS.period_s),
            }
    finally:
        rt.unfreeze_gc()
        rt.reset_scheduling(report.cpus if not report.affinity_granted else None)
    return out


def print_loop(res: dict[str, Any]) -> None:
    print(f"\n## loop: bare 3 ms deadline loop, {res['scheduling']}, work {res['work_us']} us  {res.get('host', '')}")
    print(f"{'variant':14} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8}  overruns  cpu   (lateness, us)")
    for name, v in res["variants"].items():
        p = rt.Percentiles(**{k if k != "p99.9" else "p999": val for k, val in v["lateness_us"].items()})
        print(f"{name:14} {_fmt(p)}  {v['overruns']:8d}  {v['cpu_fraction']:.1%}")


# -------------------------------------------------------------------------------- pingpong


def _bench_config(listen: list[str], connect: list[str], lowlatency: bool):
    from shared.session import make_config

    return make_config(None, listen=listen, connect=connect, lowlatency=lowlatency)


def pong_main(port: int, lowlatency: bool) -> int:
    """The echo process: listens on ``port``, republishes every ping on the pong key."""
    import zenoh

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    conf = _bench_config([f"tcp/127.0.0.1:{port}"], [], lowlatency)
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(PONG_KEY, express=True, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM)
        sub = session.declare_subscriber(PING_KEY, lambda s: pub.put(s.payload))
        token = session.liveliness().declare_token(PONG_ALIVE_KEY)
        stop.wait()
        token.undeclare()
        sub.undeclare()
    return 0


def _pingpong_once(duration_s: float, lowlatency: bool) -> dict[str, Any]:
    import zenoh

    from shared.session import free_port_block

    port = free_port_block(1)  # below the ephemeral range: see free_port_block
    proc = subprocess.Popen(
        [sys.executable, __file__, "--pong-port", str(port)] + (["--pong-lowlatency"] if lowlatency else []), cwd=ROOT
    )
    try:
        conf = _bench_config(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"], lowlatency)
        with zenoh.open(conf) as session:
            alive = threading.Event()
            ls = session.liveliness().declare_subscriber(PONG_ALIVE_KEY, lambda s: alive.set(), history=True)
            replies: queue.SimpleQueue = queue.SimpleQueue()
            sub = session.declare_subscriber(PONG_KEY, lambda s: replies.put(time.monotonic_ns()))
            pub = session.declare_publisher(PING_KEY, express=True, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM)
            if not alive.wait(30.0):
                raise RuntimeError("pong process did not come up")
            matched = threading.Event()
            ml = pub.declare_matching_listener(lambda st: st.matching and matched.set())
            if not (pub.matching_status.matching or matched.wait(30.0)):
                raise RuntimeError("pong subscriber never matched")
            payload = m.JointState(seq=0, t_sim_s=0.0, k=0, q=np.zeros((2, 6)), qd=np.zeros((2, 6))).encode()
            n = max(1, int(duration_s / DEFAULTS.period_s))
            rtt_us = np.empty(n)
            lost = 0
            warmup = 50
            clock = rt.DeadlineClock(DEFAULTS.period_s)
            clock.start()
            i = 0
            while i < n + warmup:
                clock.wait()
                t_send = time.monotonic_ns()
                pub.put(payload)
                try:
                    t_back = replies.get(timeout=0.5)
                except queue.Empty:
                    lost += 1
                    continue
                if i >= warmup:
                    rtt_us[i - warmup] = (t_back - t_send) * 1e-3
                i += 1
            ml.undeclare()
            sub.undeclare()
            ls.undeclare()
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return {"n": n, "payload_bytes": len(payload), "lost": lost, "rtt_us": rt.percentiles(rtt_us).as_dict()}


def bench_pingpong(args: argparse.Namespace) -> dict[str, Any]:
    """Round trip of a JointState payload paced at 3 ms, tcp loopback, normal vs low-latency transport."""
    return {"variants": {("lowlatency" if ll else "tcp"): _pingpong_once(args.duration_s, ll) for ll in (False, True)}}


def print_pingpong(res: dict[str, Any]) -> None:
    print(f"\n## pingpong: round trip, two processes, paced at 3 ms, callback + SimpleQueue  {res.get('host', '')}")
    print(f"{'variant':14} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8}  lost  (rtt, us)")
    for name, v in res["variants"].items():
        r = v["rtt_us"]
        print(
            f"{name:14} {r['p50']:8.1f} {r['p99']:8.1f} {r['p99.9']:8.1f} {r['max']:8.1f}  {v['lost']:4d}"
            f"  ({v['n']} x {v['payload_bytes']} B)"
        )


# -------------------------------------------------------------------------------- rig


def _rig_run(cfg, out: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """One ``handover up`` run and the per-tick arrays the benchmark reads from its records."""
    from handover.live.up import run_up
    from shared.records import ControllerRecord, PlantEvalRecord

    summary = run_up(cfg)
    timing = ControllerRecord.load(out / "controller_record.npz").timing
    run = timing.running  # period 0 is released while the plant waits for it (start-up)
    arrays = {
        "tick": timing.tick[run],
        "lateness_us": timing.lateness_us[run],
        "compute_us": timing.compute_us[run],
        "tip_age_ms": timing.tip_age_ms[run],
    }
    rtt_k = PlantEvalRecord.load(out / "plant_eval.npz").rtt_us
    arrays["rtt_us"] = rtt_k[np.isfinite(rtt_k)]
    # the round trip without the controller's own compute of that period: transport + wake-ups
    inside = arrays["tick"] < rtt_k.size
    o = rtt_k[arrays["tick"][inside]] - arrays["compute_us"][inside]
    arrays["rtt_minus_compute_us"] = o[np.isfinite(o)]
    return summary, arrays


def _rig_figures(runs: list[tuple[dict, dict[str, np.ndarray]]]) -> dict[str, Any]:
    """Pooled timing percentiles and per-run headroom figures of several ``handover up`` runs."""
    cat = {name: np.concatenate([a[name] for _, a in runs]) for name in runs[0][1]}
    ticks = int(cat["lateness_us"].size)
    misses = sum(int(s.get("deadline_misses", 0)) for s, _ in runs)
    slipped = sum(int(s.get("plant_slipped_steps") or 0) for s, _ in runs)
    cores = [s.get("cpu_cores") or {} for s, _ in runs]
    services = [sum(c.get(n) or 0.0 for n in SERVICES) for c in cores]
    tip_age = cat["tip_age_ms"][cat["tip_age_ms"] >= 0.0]
    return {
        "runs": len(runs),
        "completed": sum(bool(s.get("completed")) for s, _ in runs),
        "ticks": ticks,
        "deadline_misses": misses,
        "misses_per_10k_ticks": 1e4 * misses / max(ticks, 1),
        "safe_state_events": sum(int(s.get("safe_state_events") or 0) for s, _ in runs),
        "plant_slipped_steps": slipped,
        "plant_slipped_fraction": slipped / max(slipped + ticks * DEFAULTS.steps_per_period, 1),
        "lateness_us": rt.percentiles(cat["lateness_us"]).as_dict(),
        "compute_us": rt.percentiles(cat["compute_us"]).as_dict(),
        "rtt_us": rt.percentiles(cat["rtt_us"]).as_dict(),
        "rtt_minus_compute_us": rt.percentiles(cat["rtt_minus_compute_us"]).as_dict(),
        "tip_age_ms": rt.percentiles(tip_age).as_dict(),
        "services_cores": services,
        "cpu_cores": cores,
        "camera_fps": [s.get("camera_fps") for s, _ in runs],
        "tip_updates": [s.get("tip_updates") for s, _ in runs],
    }


def bench_rig(args: argparse.Namespace) -> dict[str, Any]:
    """The real rig (``handover up``, real time, stopped scenario), hand-over after hand-over until
    ``--duration-s`` of control ticks are in: lateness, compute, deadline misses, the joint-state ->
    torque round trip measured by the plant, tip-estimate age, CPU cores per process, camera rate."""
    import tempfile

    from handover.live.up import UpConfig

    need = int(args.duration_s / DEFAULTS.period_s)
    runs: list[tuple[dict, dict[str, np.ndarray]]] = []
    with tempfile.TemporaryDirectory(prefix="bench-rig-") as tmp:
        while sum(a["lateness_us"].size for _, a in runs) < need:
            out = Path(tmp) / f"run{len(runs)}"
            runs.append(_rig_run(UpConfig(replace(DEFAULTS, seed=len(runs)), out_dir=out), out))
            s = runs[-1][0]
            print(
                f"  rig run {len(runs)}: completed={s.get('completed')} ticks={runs[-1][1]['lateness_us'].size} "
                f"misses={s.get('deadline_misses')} cores={s.get('cpu_cores')} fps={s.get('camera_fps')}",
                file=sys.stderr,
            )
    return _rig_figures(runs)


OBSERVERS = (("record", ["record", "{out}/observed.mcap"]), ("hz", ["hz", "**", "--window", "3600"]))
"""What runs beside the observed rig: ``handover record`` of every key (camera frames included) and a
second subscriber on ``handover/<rig>/**`` (``handover hz``), both tools on the rig's ports."""


def _observed_run(tmp: Path) -> dict[str, Any]:
    """One real-time hand-over (this process its harness) with the :data:`OBSERVERS` alongside: the
    rig figures (:func:`_rig_figures`), ``recorded_bytes`` and the hand-over's ``summary``."""
    from handover.live.supervisor import Supervisor
    from handover.live.up import UpConfig
    from shared.session import free_port_block

    out, base, rig = tmp / "run", free_port_block(), f"observed{os.getpid()}"
    out.mkdir()
    with Supervisor(tmp) as tools:
        for name, argv in OBSERVERS:
            cmd = [
                sys.executable,
                "-m",
                "handover.cli",
                *[a.format(out=tmp) for a in argv],
                "--port-base",
                str(base),
                "--rig",
                rig,
            ]
            tools.start(name, cmd)
        run = _rig_run(UpConfig(DEFAULTS, port_base=base, rig=rig, out_dir=out), out)
        tools.check()  # both observers were still running at the end of the hand-over
    recorded = Path(tmp, "observed.mcap").stat().st_size if Path(tmp, "observed.mcap").exists() else 0
    return {**_rig_figures([run]), "recorded_bytes": recorded, "summary": run[0]}


def bench_observed(args: argparse.Namespace) -> dict[str, Any]:
    """One real-time hand-over with a recorder of every key and a second subscriber running alongside."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="bench-observed-") as tmp:
        res = _observed_run(Path(tmp))
    res.pop("summary")
    return res


def bench_speed(args: argparse.Namespace) -> dict[str, Any]:
    """Hand-over wall time against sim time: ``handover simulate`` (the loop alone) and ``handover up
    --lockstep`` (all services alive to the end); start-up excluded in both."""
    import tempfile

    from bench_speed import cpu_s

    from handover.live.up import UpConfig, run_up
    from handover.sim import SimConfig
    from handover.sim import run as run_sim

    loop_start_cpu_s: list[float] = []

    def at_first_tick(*_: object) -> None:  # called at tick 0 and at each phase change: the loop starts
        if not loop_start_cpu_s:
            loop_start_cpu_s.append(cpu_s())

    sim = run_sim(SimConfig(DEFAULTS), at_first_tick)
    loop_cpu_s = cpu_s() - loop_start_cpu_s[0]
    with tempfile.TemporaryDirectory(prefix="bench-speed-") as tmp:
        lock = run_up(UpConfig(replace(DEFAULTS, lockstep=True), out_dir=Path(tmp)))
    return {
        "sim_s": sim.summary["duration_s"],
        "simulate_wall_s": sim.loop_wall_s,
        "simulate_speed": sim.summary["duration_s"] / sim.loop_wall_s,
        "simulate_tip_updates": sim.summary["tip_updates"],
        "simulate_cpu_per_sim_s": loop_cpu_s / sim.summary["duration_s"],
        "lockstep_completed": bool(lock.get("completed")),
        "lockstep_wall_s": lock.get("handover_wall_s"),
        "lockstep_speed": lock["duration_s"] / lock["handover_wall_s"] if lock.get("handover_wall_s") else None,
        "lockstep_equals_simulate": abs(lock.get("max_internal_force_N", np.nan) - sim.summary["max_internal_force_N"])
        < 1e-9,
    }


def print_rig(res: dict[str, Any], title: str = "rig: handover up (real time)") -> None:
    print(
        f"\n## {title}, {res['runs']} hand-overs ({res['completed']} completed), {res['ticks']} ticks  "
        f"{res.get('host', '')}"
    )
    print(f"{'figure':22} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8}")
    for name in ("lateness_us", "compute_us", "rtt_us", "rtt_minus_compute_us", "tip_age_ms"):
        r = res[name]
        print(f"{name:22} {r['p50']:8.1f} {r['p99']:8.1f} {r['p99.9']:8.1f} {r['max']:8.1f}")
    print(
        f"deadline misses: {res['deadline_misses']} ({res['misses_per_10k_ticks']:.2f} per 10,000 ticks); "
        f"safe-state episodes: {res['safe_state_events']}"
    )
    print(
        f"plant steps slipped behind the wall clock: {res['plant_slipped_steps']} "
        f"({100 * res['plant_slipped_fraction']:.1f} % of its 1 ms steps)"
    )
    for i, (cores, fps, tips) in enumerate(zip(res["cpu_cores"], res["camera_fps"], res["tip_updates"])):
        print(f"run {i + 1}: cores {cores}, camera {fps} fps, {tips} tip updates")


def print_observed(res: dict[str, Any]) -> None:
    print_rig(res, "observed: handover up with `handover record` of every key and `handover hz '**'` alongside")
    print(f"recorded {res['recorded_bytes'] / 1e6:.1f} MB")


def print_speed(res: dict[str, Any]) -> None:
    print(f"\n## speed: {res['sim_s']:.2f} s of hand-over (start-up excluded)  {res.get('host', '')}")
    print(
        f"simulate: {res['simulate_wall_s']:.2f} s wall, {res['simulate_speed']:.2f}x real time, "
        f"{res['simulate_cpu_per_sim_s']:.3f} CPU s per sim s (the loop, every thread)"
    )
    wall = "-" if res["lockstep_wall_s"] is None else f"{res['lockstep_wall_s']:.2f}"
    speed = "-" if res["lockstep_speed"] is None else f"{res['lockstep_speed']:.2f}"
    print(
        f"up --lockstep: {wall} s wall, {speed}x real time, completed {res['lockstep_completed']}, "
        f"equals simulate {res['lockstep_equals_simulate']}"
    )


TIP_AGE_TARGET_MS = 20.0 + 1e3 / DEFAULTS.camera_rate_hz + 10.0
"""Tip-estimate age p99 target: the modelled latency (20 ms) + one camera period + 10 ms."""


def compare(results: dict[str, Any]) -> dict[str, Any]:
    """The targets of issues 4 and 12, each as (figure, target, rule), against the baselines measured in
    the same run (a target whose inputs were not measured in this run is left out)."""
    rig, loop, ping = results.get("rig"), results.get("loop"), results.get("pingpong")
    obs, speed = results.get("observed"), results.get("speed")
    rows: dict[str, tuple[float, float, str]] = {}
    bare_misses = None
    if loop is not None:
        v = loop["variants"]["spin_0us"]
        bare_misses = 1e4 * v["overruns"] / max(v["ticks"], 1)
    if rig is not None:
        if loop is not None:
            bare = loop["variants"]["spin_0us"]["lateness_us"]
            rows["lateness_p99_ratio_vs_bare_loop"] = (rig["lateness_us"]["p99"] / bare["p99"], 1.25, "<=")
            rows["misses_per_10k_minus_bare_loop"] = (rig["misses_per_10k_ticks"] - bare_misses, 1.0, "<=")
        if ping is not None:
            raw = ping["variants"]["lowlatency"]["rtt_us"]["p50"]  # plant and controller: the low-latency link
            rows["compute_p50_ratio_vs_raw_pingpong"] = (rig["compute_us"]["p50"] / raw, 0.8, "<=")
            rows["rtt_p50_ratio_vs_raw_pingpong"] = (rig["rtt_us"]["p50"] / raw, 2.0, "<=")
            rows["rtt_minus_compute_p50_ratio"] = (rig["rtt_minus_compute_us"]["p50"] / raw, float("nan"), "")
        rows["services_cores_max"] = (max(rig["services_cores"]), 1.0, "<=")
        rows["camera_fps_min"] = (min(f or 0.0 for f in rig["camera_fps"]), 57.0, ">=")
        rows["tip_age_p99_ms"] = (rig["tip_age_ms"]["p99"], TIP_AGE_TARGET_MS, "<=")
        if speed is not None:
            rows["tip_updates_share_of_simulate_min"] = (
                min(t or 0 for t in rig["tip_updates"]) / speed["simulate_tip_updates"],
                0.95,
                ">=",
            )
    if obs is not None:
        rows["observed_safe_state_events"] = (float(obs["safe_state_events"]), 0.0, "<=")
        if bare_misses is not None:
            rows["observed_misses_per_10k_minus_bare_loop"] = (obs["misses_per_10k_ticks"] - bare_misses, 1.0, "<=")
    if speed is not None:
        rows["lockstep_speed_x_realtime"] = (speed["lockstep_speed"] or 0.0, 3.0, ">=")
        rows["simulate_speed_x_realtime"] = (speed["simulate_speed"], 4.0, ">=")
    return {
        name: {"value": v, "target": t, "rule": r, "met": None if not r else bool(v <= t if r == "<=" else v >= t)}
        for name, (v, t, r) in rows.items()
    }


def print_compare(res: dict[str, Any]) -> None:
    if not res:
        return
    print("\n## targets (ratios against the baselines of this run)")
    for name, row in res.items():
        verdict = "" if row["met"] is None else ("met" if row["met"] else "NOT met")
        target = "" if not row["rule"] else f"target {row['rule']} {row['target']:.2f}"
        print(f"{name:42} {row['value']:9.2f}   {target:16} {verdict}")


# ------------------------------------------------------------------------ cpus0, busy2


UP_TIMEOUT_S = 240.0
"""How long a ``handover up`` child may run before it is stopped (a starved one may never return);
the hand-over itself is ~15 s of real time after a start-up of a few seconds."""

STRAGGLER_GRACE_S = 10.0
"""After ``handover up`` is stopped, how long its own children get to end before SIGKILL."""


def proc_table() -> dict[int, tuple[int, int]]:
    """pid -> (parent pid, start time in clock ticks) of every process now (``/proc/<pid>/stat``)."""
    table = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                table[int(d.name)] = parse_stat((d / "stat").read_text())
            except (OSError, ValueError, IndexError):
                continue  # it ended meanwhile
    return table


def parse_stat(text: str) -> tuple[int, int]:
    """(ppid, starttime) from the text of ``/proc/<pid>/stat`` (the command may hold spaces and ')')."""
    fields = text[text.rindex(")") + 2 :].split()
    return int(fields[1]), int(fields[19])


def descendants(table: dict[int, tuple[int, int]], root: int) -> set[tuple[int, int]]:
    """Every (pid, start time) below ``root`` in ``table`` (:func:`proc_table`), ``root`` excluded."""
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    out, todo = set(), list(children.get(root, []))
    while todo:
        pid = todo.pop()
        out.add((pid, table[pid][1]))
        todo.extend(children.get(pid, []))
    return out


def _alive(pid: int, start: int) -> bool:
    try:
        return parse_stat(Path(f"/proc/{pid}/stat").read_text())[1] == start
    except (OSError, ValueError, IndexError):
        return False


def stop_stragglers(seen: set[tuple[int, int]]) -> list[int]:
    """SIGTERM every process of ``seen`` still alive (the same pid and start time), SIGKILL after
    :data:`STRAGGLER_GRACE_S`; the pids that were still alive."""
    alive = [(p, s) for p, s in seen if _alive(p, s)]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid, start in alive:
            if _alive(pid, start):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, sig)
        t_end = time.monotonic() + STRAGGLER_GRACE_S
        while sig == signal.SIGTERM and any(_alive(p, s) for p, s in alive) and time.monotonic() < t_end:
            time.sleep(0.1)
    return [p for p, _ in alive]


def last_json_line(text: str) -> dict | None:
    """The last line of ``text`` that parses as a JSON object (``handover up --json``'s summary)."""
    for line in reversed(text.splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                continue
    return None


def up_child(prefix: list[str], tmp: Path, timeout_s: float) -> dict[str, Any]:
    """``prefix + handover up --json`` as a child (its own harness); its summary and how it ended.

    Watches the child's process tree while it runs and, once ``handover up`` returned or was stopped
    (after ``timeout_s``: SIGTERM, SIGKILL after the supervisor's grace), stops any process of that
    tree still alive. Returns ``summary`` (None if none was printed), ``returned`` (within the
    timeout), ``wall_s``, ``stragglers`` (pids left alive after ``handover up`` ended) and
    ``affinities`` (the CPU lists the tree's processes were allowed, sampled while it ran)."""
    from handover.live.supervisor import Supervisor

    out = tmp / "up"
    cmd = [*prefix, sys.executable, "-m", "handover.cli", "up", "--json", "--quiet", "--out", str(out)]
    seen: set[tuple[int, int]] = set()
    affinities: set[str] = set()
    t0 = time.monotonic()
    returned = False
    try:
        with Supervisor(tmp) as sup:
            child = sup.start("up", cmd)
            while time.monotonic() - t0 < timeout_s:
                new = descendants(proc_table(), child.proc.pid) - seen
                seen |= new
                affinities |= {_cpus_allowed(p) for p, _ in new} - {""}
                if not child.running():
                    returned = True
                    break
                time.sleep(0.5)
            wall_s = time.monotonic() - t0
            log_path = child.log_path
    finally:
        stragglers = stop_stragglers(seen)
    return {
        "summary": last_json_line(log_path.read_text(errors="replace")),
        "returned": returned,
        "wall_s": wall_s,
        "stragglers": stragglers,
        "affinities": sorted(affinities),
        "cmd": " ".join(cmd),
    }


def _cpus_allowed(pid: int) -> str:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("Cpus_allowed_list:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def up_figures(summary: dict | None) -> dict[str, Any]:
    """The issue-16 figures of one ``handover up`` summary (None where the summary lacks them)."""
    s = summary or {}
    ticks = s.get("controller_ticks")
    misses = s.get("deadline_misses")
    tip_age = s.get("tip_age_ms") or {}
    return {
        "completed": bool(s.get("completed")),
        "camera_fps": s.get("camera_fps"),
        "safe_state_events": s.get("safe_state_events"),
        "watchdog_events": s.get("plant_watchdog_events"),
        "deadline_misses": misses,
        "controller_ticks": ticks,
        "misses_per_1k_ticks": None if not ticks or misses is None else 1e3 * misses / ticks,
        "tip_age_p99_ms": tip_age.get("p99"),
        "plant_slipped_steps": s.get("plant_slipped_steps"),
        "cpu_cores": s.get("cpu_cores"),
        "end": s.get("end"),
        "max_internal_force_N": s.get("max_internal_force_N"),
    }


def bench_cpus0(args: argparse.Namespace) -> dict[str, Any]:
    """The whole rig, harness included, on the CPUs ``--cpus`` (``taskset -c 0 handover up --json``)."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="bench-cpus-") as tmp:
        run = up_child(["taskset", "-c", args.cpus], Path(tmp), args.up_timeout_s)
    return {"cpus": args.cpus, **{k: v for k, v in run.items() if k != "summary"}, **up_figures(run["summary"])}


def print_up(res: dict[str, Any], title: str) -> None:
    print(f"\n## {title}  {res.get('host', '')}")
    for name in (
        "completed",
        "camera_fps",
        "safe_state_events",
        "watchdog_events",
        "deadline_misses",
        "controller_ticks",
        "misses_per_1k_ticks",
        "tip_age_p99_ms",
        "plant_slipped_steps",
        "max_internal_force_N",
        "cpu_cores",
        "end",
    ):
        if name in res:
            v = res[name]
            print(f"{name:22} {v:.2f}" if isinstance(v, float) else f"{name:22} {v}")
    for name in ("returned", "wall_s", "stragglers", "affinities", "busy_loops", "recorded_bytes"):
        if name in res:
            print(f"{name:22} {res[name]:.1f}" if isinstance(res[name], float) else f"{name:22} {res[name]}")


def print_cpus0(res: dict[str, Any]) -> None:
    print_up(
        res,
        f"cpus0: the whole rig on CPU {res['cpus']} (taskset -c {res['cpus']} handover up --json, harness included)",
    )


BUSY_LOOP = ["sh", "-c", "exec yes > /dev/null"]
"""One normal-priority busy loop (the busy host of the headroom targets: ``yes > /dev/null``)."""


def bench_busy2(args: argparse.Namespace) -> dict[str, Any]:
    """``handover up`` (this process its harness) beside ``--busy`` busy loops and the observers of
    the observed part (``handover record`` of every key, ``handover hz '**'``)."""
    import tempfile

    from handover.live.supervisor import Supervisor

    with tempfile.TemporaryDirectory(prefix="bench-busy-") as tmp, Supervisor(Path(tmp)) as loops:
        for i in range(args.busy):
            loops.start(f"busy{i}", BUSY_LOOP)
        res = _observed_run(Path(tmp))
    return {"busy_loops": args.busy, **res, **up_figures(res.pop("summary"))}


def print_busy2(res: dict[str, Any]) -> None:
    print_up(
        res,
        f"busy2: handover up beside {res['busy_loops']} busy loops (yes > /dev/null), handover record "
        f"of every key and handover hz '**'",
    )


TARGETS_16: tuple[tuple[str, str, str, float | bool, str], ...] = (
    ("simulate >= 8x real time", "speed", "simulate_speed", 8.0, ">="),
    ("lockstep >= 3x real time", "speed", "lockstep_speed", 3.0, ">="),
    ("one CPU: completes", "cpus0", "completed", True, "=="),
    ("one CPU: returned (stopped its children)", "cpus0", "returned", True, "=="),
    ("one CPU: camera >= 57 fps", "cpus0", "camera_fps", 57.0, ">="),
    ("one CPU: 0 safe-state episodes", "cpus0", "safe_state_events", 0.0, "<="),
    ("one CPU: 0 watchdog events", "cpus0", "watchdog_events", 0.0, "<="),
    ("one CPU: deadline misses <= 1 per 1,000 ticks", "cpus0", "misses_per_1k_ticks", 1.0, "<="),
    ("one CPU: tip age p99 <= 47 ms", "cpus0", "tip_age_p99_ms", 47.0, "<="),
    ("two CPUs: services <= 0.5 core", "rig", "services_cores_max", 0.5, "<="),
    ("busy host: completes", "busy2", "completed", True, "=="),
    ("busy host: 0 safe-state episodes", "busy2", "safe_state_events", 0.0, "<="),
    ("busy host: camera >= 57 fps", "busy2", "camera_fps", 57.0, ">="),
)
"""The headroom targets: (label, part, figure of that part's results, target, rule)."""


def judge(value: Any, target: Any, rule: str) -> bool | None:
    """Whether ``value`` meets ``target`` by ``rule`` (``<=``, ``>=``, ``==``); None if not measured."""
    if value is None:
        return None
    return {"<=": lambda: value <= target, ">=": lambda: value >= target, "==": lambda: value == target}[rule]()


def targets_16(results: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each headroom target whose part ran, with its figure and verdict (see :data:`TARGETS_16`).

    A figure the part's run did not produce (e.g. ``camera_fps`` None: a status query timed out, or
    no lockstep time: it failed) is not met: the targets ask for every figure on every run."""
    rows = {}
    for label, part, name, target, rule in TARGETS_16:
        res = results.get(part)
        if res is None:
            continue
        value = max(res["services_cores"], default=None) if name == "services_cores_max" else res.get(name)
        met = judge(value, target, rule)
        rows[label] = {
            "part": part,
            "value": value,
            "target": target,
            "rule": rule,
            "met": bool(met),
            "missing": met is None,
        }
    return rows


def host_line(host: dict[str, Any]) -> str:
    """The host-speed figure printed beside every result (see :func:`bench_speed.host_speed`)."""
    sim = host.get("simulate_cpu_per_sim_s")
    return (
        f"[host: mj_step {host['mj_step_us']:.1f} us"
        + (f", simulate {sim:.3f} CPU s per sim s" if sim is not None else "")
        + "]"
    )


def print_targets_16(rows: dict[str, dict[str, Any]], host: str) -> None:
    if not rows:
        return
    print(f"\n## headroom targets  {host}")
    for label, r in rows.items():
        verdict = "NOT met (no figure)" if r["missing"] else ("met" if r["met"] else "NOT met")
        v = r["value"]
        shown = "-" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v))
        print(f"{label:46} {shown:>10}   target {r['rule']} {r['target']!s:6} {verdict:19} {host}")


# -------------------------------------------------------------------------------- messages


def sample_messages() -> dict[str, m.Message]:
    """One message of each type with the rig's sizes (320x240 rgb8 frame, 30-tick timing batch)."""
    rng = np.random.default_rng(0)
    h = dict(seq=1, t_sim_s=1.0)
    q = rng.normal(size=4)
    return {
        "JointState": m.JointState(**h, k=333, q=rng.normal(size=(2, 6)), qd=rng.normal(size=(2, 6))),
        "TorqueCommand": m.TorqueCommand(**h, arm=Arm.ARM1, k=333, tau=rng.normal(size=6)),
        "GripCommand": m.GripCommand(**h, arm=Arm.ARM1, close=True, request_id=1),
        "GripStatus": m.GripStatus(**h, arm=Arm.ARM1, closed=True, accepted=True, reason="", request_id=1),
        "SceneState": m.SceneState(**h, qpos=rng.normal(size=23), qvel=rng.normal(size=20)),
        "CameraFrame": m.CameraFrame.from_image(
            rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), **h, t_capture_s=1.0
        ),
        "TipEstimate": m.TipEstimate(
            **h, p_W_tip_xy=rng.normal(size=2), t_capture_s=1.0, pixel=np.ones(2), found=True, quality=0.9
        ),
        "ControllerTiming": m.ControllerTiming(
            **h,
            tick=np.arange(30),
            lateness_us=rng.random(30),
            compute_us=rng.random(30),
            joint_age_ms=rng.random(30),
            tip_age_ms=rng.random(30),
            overrun=np.zeros(30, bool),
        ),
        "ControllerState": m.ControllerState(
            **h,
            k=1,
            phase="handover",
            rho=np.ones(2) / 2,
            f_W_hand=rng.normal(size=(2, 3)),
            theta_hat=np.zeros(2),
            p_W_base_hat=np.zeros(3),
            fault="",
        ),
        "GroundTruth": m.GroundTruth(
            **h,
            p_W_base=np.zeros(3),
            quat_W_base=q / np.linalg.norm(q),
            theta=np.zeros(2),
            theta_dot=np.zeros(2),
            p_W_tip=np.zeros(3),
            f_W_hand=np.zeros((2, 3)),
            tau_W_hand=np.zeros((2, 3)),
        ),
        "PlantFault": m.PlantFault(**h, watchdog_engaged=False, lockstep=False, reason=""),
    }


def _array_codec_choice() -> dict[str, float]:
    """The measurement behind the array encoding: a 6-vector and a 320x240x3 frame as list vs bytes."""
    import math

    import msgpack

    v = np.random.default_rng(1).normal(size=6)
    frame = np.zeros((240, 320, 3), np.uint8)
    as_list = msgpack.packb(v.tolist())
    as_bytes = msgpack.packb(v.tobytes())

    def list_rt() -> None:
        lst = msgpack.unpackb(msgpack.packb(v.tolist()))
        math.isfinite(sum(lst))
        np.array(lst, dtype=np.float64)

    def bytes_rt() -> None:
        a = np.frombuffer(msgpack.unpackb(msgpack.packb(v.tobytes())), dtype="<f8")
        np.isfinite(a).all()

    def frame_bytes_rt() -> None:
        np.frombuffer(msgpack.unpackb(msgpack.packb(frame.tobytes())), np.uint8)

    def frame_list_rt() -> None:
        np.array(msgpack.unpackb(msgpack.packb(frame.ravel().tolist())), np.uint8)

    def per_call_us(f: Callable[[], None], n: int) -> float:
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter_ns()
            for _ in range(n):
                f()
            best = min(best, (time.perf_counter_ns() - t) / n * 1e-3)
        return best

    return {
        "vec6_list_us": per_call_us(list_rt, 20000),
        "vec6_bytes_us": per_call_us(bytes_rt, 20000),
        "vec6_list_bytes": len(as_list),
        "vec6_bytes_bytes": len(as_bytes),
        "frame_bytes_us": per_call_us(frame_bytes_rt, 50),
        "frame_list_us": per_call_us(frame_list_rt, 2),
    }


def bench_messages(args: argparse.Namespace) -> dict[str, Any]:
    """Encode + decode per message type: hot (best of 3 tight loops) and paced at 3 ms (p50/p99)."""
    out: dict[str, Any] = {"types": {}, "array_codec": _array_codec_choice()}
    paced_n = max(20, int(args.paced_s / DEFAULTS.period_s / len(sample_messages())))
    for name, msg in sample_messages().items():
        cls = type(msg)
        data = msg.encode()
        hot_n = 50 if name == "CameraFrame" else 5000
        best_enc = best_dec = float("inf")
        for _ in range(3):
            t = time.perf_counter_ns()
            for _ in range(hot_n):
                msg.encode()
            best_enc = min(best_enc, (time.perf_counter_ns() - t) / hot_n * 1e-3)
            t = time.perf_counter_ns()
            for _ in range(hot_n):
                cls.decode(data)
            best_dec = min(best_dec, (time.perf_counter_ns() - t) / hot_n * 1e-3)
        paced = np.empty(paced_n)
        clock = rt.DeadlineClock(DEFAULTS.period_s)
        clock.start()
        for i in range(paced_n):
            clock.wait()
            t = time.perf_counter_ns()
            cls.decode(msg.encode())
            paced[i] = (time.perf_counter_ns() - t) * 1e-3
        p = rt.percentiles(paced)
        out["types"][name] = {
            "bytes": len(data),
            "encode_hot_us": best_enc,
            "decode_hot_us": best_dec,
            "roundtrip_paced_us": p.as_dict(),
        }
    return out


def print_messages(res: dict[str, Any]) -> None:
    print(
        f"\n## messages: encode / decode cost (us); paced = encode+decode once per 3 ms (cold caches)  "
        f"{res.get('host', '')}"
    )
    print(f"{'type':18} {'bytes':>7} {'enc hot':>8} {'dec hot':>8} {'paced p50':>10} {'paced p99':>10}")
    for name, v in res["types"].items():
        p = v["roundtrip_paced_us"]
        print(
            f"{name:18} {v['bytes']:7d} {v['encode_hot_us']:8.1f} {v['decode_hot_us']:8.1f} "
            f"{p['p50']:10.1f} {p['p99']:10.1f}"
        )
    a = res["array_codec"]
    print(
        f"array codec choice (pack+unpack+check, us): 6-vector list {a['vec6_list_us']:.2f} vs bytes "
        f"{a['vec6_bytes_us']:.2f}; 320x240x3 frame bytes {a['frame_bytes_us']:.1f} vs list "
        f"{a['frame_list_us']:.0f}"
    )


PARTS: dict[str, tuple[Callable[[argparse.Namespace], dict[str, Any]], Callable[[dict[str, Any]], None]]] = {
    "loop": (bench_loop, print_loop),
    "pingpong": (bench_pingpong, print_pingpong),
    "messages": (bench_messages, print_messages),
    "rig": (bench_rig, print_rig),
    "observed": (bench_observed, print_observed),
    "speed": (bench_speed, print_speed),
    "cpus0": (bench_cpus0, print_cpus0),
    "busy2": (bench_busy2, print_busy2),
}
"""Part name -> (run(args) -> figures, print(figures)). Add a part by adding a row."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--parts",
        nargs="+",
        choices=list(PARTS),
        default=None,
        help="default: all, or only those of --cpus / --busy when either is given",
    )
    p.add_argument("--messages", action="store_true", help="shorthand for --parts messages")
    p.add_argument("--duration-s", type=float, default=10.0, help="duration of the loop and of each ping-pong run")
    p.add_argument("--paced-s", type=float, default=6.0, help="total duration of the paced codec runs")
    p.add_argument("--spin-us", type=float, nargs="+", default=[0.0, 200.0], help="loop variants (0: pure sleep)")
    p.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU (default: no pinning)")
    p.add_argument(
        "--cpus",
        default=None,
        metavar="LIST",
        help="run the cpus0 part with the whole rig on these CPUs (taskset -c LIST; part default 0)",
    )
    p.add_argument(
        "--busy",
        type=int,
        default=None,
        metavar="N",
        help="run the busy2 part with N busy loops beside the rig (part default 2)",
    )
    p.add_argument(
        "--up-timeout-s",
        type=float,
        default=UP_TIMEOUT_S,
        help=f"stop a handover up child after this long (default {UP_TIMEOUT_S:.0f} s)",
    )
    p.add_argument("--json", metavar="FILE", help="write all figures as JSON ('-' for stdout)")
    p.add_argument("--pong-port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--pong-lowlatency", action="store_true", help=argparse.SUPPRESS)
    return p


def select_parts(args: argparse.Namespace) -> list[str]:
    """The parts to run, in :data:`PARTS` order: ``--messages``; else ``--parts``, plus ``cpus0`` for
    ``--cpus`` and ``busy2`` for ``--busy``; else, with neither, all."""
    if args.messages:
        return ["messages"]
    asked = (
        set(args.parts or ())
        | ({"cpus0"} if args.cpus is not None else set())
        | ({"busy2"} if args.busy is not None else set())
    )
    return [p for p in PARTS if p in asked] if asked else list(PARTS)


def _exit_on_sigterm(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.pong_port is not None:
        return pong_main(args.pong_port, args.pong_lowlatency)
    signal.signal(signal.SIGTERM, _exit_on_sigterm)  # the parts' finally clauses stop their children
    parts = select_parts(args)
    args.cpus = "0" if args.cpus is None else args.cpus
    args.busy = 2 if args.busy is None else args.busy
    from bench_speed import host_speed, write_json

    host = host_speed()
    results: dict[str, Any] = {"machine": {"cpus": os.cpu_count(), "duration_s": args.duration_s}, "host": host}
    for name in parts:
        run, show = PARTS[name]
        results[name] = run(args)
        if name == "speed":
            host["simulate_cpu_per_sim_s"] = results[name]["simulate_cpu_per_sim_s"]
        results[name]["host"] = host_line(host)
        show(results[name])
    results["targets"] = compare(results)
    print_compare(results["targets"])
    results["targets_16"] = targets_16(results)
    print_targets_16(results["targets_16"], host_line(host))
    write_json(results, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
