"""Timing benchmarks of the rig's plumbing: bare 3 ms loop, raw Zenoh ping-pong, message codecs.

Parts (``--parts``, default all, in this order):

* ``loop``: the bare absolute-deadline 3 ms loop with the controller's scheduling
  (:func:`shared.rt.try_realtime`, :func:`shared.rt.freeze_gc`), for each ``--spin-us``
  value (0 = pure sleep; >0 = hybrid sleep then spin). Lateness = wake - deadline.
* ``pingpong``: two processes on loopback, the ping side paced by a DeadlineClock at
  3 ms, a JointState payload (both arms, as on ``period_state``) echoed by the pong process; round-trip percentiles, for
  the normal and the low-latency transport.
* ``messages``: encode + decode of every message type, hot (tight loop) and paced
  (one round trip every 3 ms, as in the services: "cold" caches).
* ``rig``: the controller service itself in ``handover up`` (real time), hand-over after
  hand-over until ``--duration-s`` of ticks: lateness, compute, deadline misses, and the
  period-state -> torque round trip through the controller as the plant measures it (from the
  put of period ``k``'s JointState on ``period_state`` to the arrival of both TorqueCommand(k)).
  With ``loop`` and ``pingpong`` in the same run, the issue's targets are printed as
  ratios: lateness p99 vs the bare loop, round trip p50 vs raw Zenoh ping-pong.

Each part is a function ``(args) -> dict`` registered in ``PARTS``; a new part (e.g.
the controller-vs-bare comparison) is one more function and one more row. Results
print as a table; ``--json FILE`` (or ``-``) writes them all.

    .venv/bin/python bench/bench_zenoh.py --duration-s 10
    .venv/bin/python bench/bench_zenoh.py --parts messages --json -
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from shared import keys  # noqa: E402
from shared import messages as m  # noqa: E402
from shared import rt  # noqa: E402
from shared.config import DEFAULTS  # noqa: E402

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
    print(f"\n## loop: bare 3 ms deadline loop, {res['scheduling']}, work {res['work_us']} us")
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
        pub = session.declare_publisher(PONG_KEY, express=True)
        sub = session.declare_subscriber(PING_KEY, lambda s: pub.put(s.payload))
        token = session.liveliness().declare_token(PONG_ALIVE_KEY)
        stop.wait()
        token.undeclare()
        sub.undeclare()
    return 0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pingpong_once(duration_s: float, lowlatency: bool) -> dict[str, Any]:
    import zenoh

    port = _free_port()
    proc = subprocess.Popen([sys.executable, __file__, "--pong-port", str(port)]
                            + (["--pong-lowlatency"] if lowlatency else []), cwd=ROOT)
    try:
        conf = _bench_config(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"], lowlatency)
        with zenoh.open(conf) as session:
            alive = threading.Event()
            ls = session.liveliness().declare_subscriber(PONG_ALIVE_KEY, lambda s: alive.set(), history=True)
            replies: queue.SimpleQueue = queue.SimpleQueue()
            sub = session.declare_subscriber(PONG_KEY, lambda s: replies.put(time.monotonic_ns()))
            pub = session.declare_publisher(PING_KEY, express=True)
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
    return {"n": n, "payload_bytes": len(payload), "lost": lost,
            "rtt_us": rt.percentiles(rtt_us).as_dict()}


def bench_pingpong(args: argparse.Namespace) -> dict[str, Any]:
    """Round trip of a JointState payload paced at 3 ms, tcp loopback, normal vs low-latency transport."""
    return {"variants": {("lowlatency" if ll else "tcp"): _pingpong_once(args.duration_s, ll)
                         for ll in (False, True)}}


def print_pingpong(res: dict[str, Any]) -> None:
    print("\n## pingpong: round trip, two processes, paced at 3 ms, callback + SimpleQueue")
    print(f"{'variant':14} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8}  lost  (rtt, us)")
    for name, v in res["variants"].items():
        r = v["rtt_us"]
        print(f"{name:14} {r['p50']:8.1f} {r['p99']:8.1f} {r['p99.9']:8.1f} {r['max']:8.1f}  {v['lost']:4d}"
              f"  ({v['n']} x {v['payload_bytes']} B)")


# -------------------------------------------------------------------------------- rig


def bench_rig(args: argparse.Namespace) -> dict[str, Any]:
    """The real controller service in the real rig (``handover up``, real time, stopped scenario),
    hand-over after hand-over until ``--duration-s`` of control ticks are in: lateness, compute,
    deadline misses, and the period-state -> torque round trip measured by the plant."""
    import tempfile

    from handover.up import UpConfig, run_up

    need = int(args.duration_s / DEFAULTS.period_s)
    lateness, compute, rtt, overhead = [], [], [], []
    runs, misses, completed, slipped = 0, 0, 0, 0
    with tempfile.TemporaryDirectory(prefix="bench-rig-") as tmp:
        while sum(a.size for a in lateness) < need:
            out = Path(tmp) / f"run{runs}"
            summary = run_up(UpConfig(replace(DEFAULTS, seed=runs), out_dir=out))
            runs += 1
            completed += bool(summary.get("completed"))
            misses += int(summary.get("deadline_misses", 0))
            slipped += int(summary.get("plant_slipped_steps") or 0)
            with np.load(out / "controller_record.npz") as f:
                run = f["timing_tick"] > 0  # period 0 is released while the plant waits for it (start-up)
                ticks_k = f["timing_tick"][run]
                lateness.append(f["timing_lateness_us"][run])
                compute.append(f["timing_compute_us"][run])
            with np.load(out / "plant_eval.npz") as f:
                rtt_k = f["rtt_us"]
            rtt.append(rtt_k[np.isfinite(rtt_k)])
            # the round trip without the controller's own compute of that period: transport + wake-ups
            inside = ticks_k < rtt_k.size
            o = rtt_k[ticks_k[inside]] - compute[-1][inside]
            overhead.append(o[np.isfinite(o)])
            print(f"  rig run {runs}: completed={summary.get('completed')} ticks={lateness[-1].size} "
                  f"misses={summary.get('deadline_misses')}", file=sys.stderr)
    lat = np.concatenate(lateness)
    ticks = int(lat.size)
    return {
        "runs": runs,
        "completed": completed,
        "ticks": ticks,
        "deadline_misses": misses,
        "misses_per_10k_ticks": 1e4 * misses / max(ticks, 1),
        "plant_slipped_steps": slipped,
        "plant_slipped_fraction": slipped / max(slipped + ticks * DEFAULTS.steps_per_period, 1),
        "lateness_us": rt.percentiles(lat).as_dict(),
        "compute_us": rt.percentiles(np.concatenate(compute)).as_dict(),
        "rtt_us": rt.percentiles(np.concatenate(rtt)).as_dict(),
        "rtt_minus_compute_us": rt.percentiles(np.concatenate(overhead)).as_dict(),
    }


def print_rig(res: dict[str, Any]) -> None:
    print(f"\n## rig: controller service in handover up (real time), {res['runs']} hand-overs "
          f"({res['completed']} completed), {res['ticks']} ticks")
    print(f"{'figure':22} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8}  (us)")
    for name in ("lateness_us", "compute_us", "rtt_us", "rtt_minus_compute_us"):
        r = res[name]
        print(f"{name:22} {r['p50']:8.1f} {r['p99']:8.1f} {r['p99.9']:8.1f} {r['max']:8.1f}")
    print(f"deadline misses: {res['deadline_misses']} ({res['misses_per_10k_ticks']:.2f} per 10,000 ticks)")
    print(f"plant steps slipped behind the wall clock: {res['plant_slipped_steps']} "
          f"({100 * res['plant_slipped_fraction']:.1f} % of its 1 ms steps)")


def compare(results: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets as ratios against the baselines measured in the same run."""
    rig, loop, ping = results.get("rig"), results.get("loop"), results.get("pingpong")
    if rig is None or loop is None or ping is None:
        return {}
    bare = loop["variants"]["spin_0us"]["lateness_us"]
    raw = ping["variants"]["lowlatency"]["rtt_us"]  # plant and controller talk over the low-latency transport
    return {
        "lateness_p99_ratio": rig["lateness_us"]["p99"] / bare["p99"],
        "lateness_p99_target": 1.25,
        "misses_per_10k_ticks": rig["misses_per_10k_ticks"],
        "misses_target": 1.0,
        "rtt_p50_ratio": rig["rtt_us"]["p50"] / raw["p50"],
        "rtt_p50_target": 1.3,
        "rtt_minus_compute_p50_ratio": rig["rtt_minus_compute_us"]["p50"] / raw["p50"],
    }


def print_compare(res: dict[str, Any]) -> None:
    if not res:
        return
    print("\n## targets (ratios against the baselines of this run)")
    for name, target in (("lateness_p99_ratio", "lateness_p99_target"), ("misses_per_10k_ticks", "misses_target"),
                         ("rtt_p50_ratio", "rtt_p50_target")):
        verdict = "met" if res[name] <= res[target] else "NOT met"
        print(f"{name:28} {res[name]:8.2f}   target <= {res[target]:.2f}: {verdict}")
    print(f"{'rtt_minus_compute_p50_ratio':28} {res['rtt_minus_compute_p50_ratio']:8.2f}   "
          "(the round trip without the controller's compute, against the same raw ping-pong)")


# -------------------------------------------------------------------------------- messages


def sample_messages() -> dict[str, m.Message]:
    """One message of each type with the rig's sizes (320x240 rgb8 frame, 30-tick timing batch)."""
    rng = np.random.default_rng(0)
    h = dict(seq=1, t_sim_s=1.0)
    q = rng.normal(size=4)
    return {
        "JointState": m.JointState(**h, k=333, q=rng.normal(size=(2, 6)), qd=rng.normal(size=(2, 6))),
        "TorqueCommand": m.TorqueCommand(**h, arm="arm1", k=333, tau=rng.normal(size=6)),
        "GripCommand": m.GripCommand(**h, arm="arm1", close=True, request_id=1),
        "GripStatus": m.GripStatus(**h, arm="arm1", closed=True, accepted=True, reason="", request_id=1),
        "SceneState": m.SceneState(**h, qpos=rng.normal(size=23), qvel=rng.normal(size=20)),
        "CameraFrame": m.CameraFrame.from_image(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), **h,
                                                t_capture_s=1.0),
        "TipEstimate": m.TipEstimate(**h, p_W_tip_xy=rng.normal(size=2), t_capture_s=1.0, pixel=np.ones(2),
                                     found=True, quality=0.9),
        "ControllerTiming": m.ControllerTiming(**h, tick=np.arange(30), lateness_us=rng.random(30),
                                               compute_us=rng.random(30), joint_age_ms=rng.random(30),
                                               tip_age_ms=rng.random(30), overrun=np.zeros(30, bool)),
        "ControllerState": m.ControllerState(**h, k=1, phase="handover", rho=np.ones(2) / 2,
                                             f_W_hand=rng.normal(size=(2, 3)), theta_hat=np.zeros(2),
                                             p_W_base_hat=np.zeros(3), fault=""),
        "GroundTruth": m.GroundTruth(**h, p_W_base=np.zeros(3), quat_W_base=q / np.linalg.norm(q),
                                     theta=np.zeros(2), theta_dot=np.zeros(2), p_W_tip=np.zeros(3),
                                     f_W_hand=np.zeros((2, 3)), tau_W_hand=np.zeros((2, 3))),
        "PlantStatus": m.PlantStatus(**h, watchdog_engaged=False, lockstep=False, reason=""),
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

    return {"vec6_list_us": per_call_us(list_rt, 20000), "vec6_bytes_us": per_call_us(bytes_rt, 20000),
            "vec6_list_bytes": len(as_list), "vec6_bytes_bytes": len(as_bytes),
            "frame_bytes_us": per_call_us(frame_bytes_rt, 50), "frame_list_us": per_call_us(frame_list_rt, 2)}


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
        out["types"][name] = {"bytes": len(data), "encode_hot_us": best_enc, "decode_hot_us": best_dec,
                              "roundtrip_paced_us": p.as_dict()}
    return out


def print_messages(res: dict[str, Any]) -> None:
    print("\n## messages: encode / decode cost (us); paced = encode+decode once per 3 ms (cold caches)")
    print(f"{'type':18} {'bytes':>7} {'enc hot':>8} {'dec hot':>8} {'paced p50':>10} {'paced p99':>10}")
    for name, v in res["types"].items():
        p = v["roundtrip_paced_us"]
        print(f"{name:18} {v['bytes']:7d} {v['encode_hot_us']:8.1f} {v['decode_hot_us']:8.1f} "
              f"{p['p50']:10.1f} {p['p99']:10.1f}")
    a = res["array_codec"]
    print(f"array codec choice (pack+unpack+check, us): 6-vector list {a['vec6_list_us']:.2f} vs bytes "
          f"{a['vec6_bytes_us']:.2f}; 320x240x3 frame bytes {a['frame_bytes_us']:.1f} vs list "
          f"{a['frame_list_us']:.0f}")


PARTS: dict[str, tuple[Callable[[argparse.Namespace], dict[str, Any]], Callable[[dict[str, Any]], None]]] = {
    "loop": (bench_loop, print_loop),
    "pingpong": (bench_pingpong, print_pingpong),
    "messages": (bench_messages, print_messages),
    "rig": (bench_rig, print_rig),
}
"""Part name -> (run(args) -> figures, print(figures)). Add a part by adding a row."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--parts", nargs="+", choices=list(PARTS), default=list(PARTS))
    p.add_argument("--messages", action="store_true", help="shorthand for --parts messages")
    p.add_argument("--duration-s", type=float, default=10.0, help="duration of the loop and of each ping-pong run")
    p.add_argument("--paced-s", type=float, default=6.0, help="total duration of the paced codec runs")
    p.add_argument("--spin-us", type=float, nargs="+", default=[0.0, 200.0], help="loop variants (0: pure sleep)")
    p.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU (default: no pinning)")
    p.add_argument("--json", metavar="FILE", help="write all figures as JSON ('-' for stdout)")
    p.add_argument("--pong-port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--pong-lowlatency", action="store_true", help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.pong_port is not None:
        return pong_main(args.pong_port, args.pong_lowlatency)
    parts = ["messages"] if args.messages else args.parts
    results: dict[str, Any] = {"machine": {"cpus": os.cpu_count(), "duration_s": args.duration_s}}
    for name in parts:
        run, show = PARTS[name]
        results[name] = run(args)
        show(results[name])
    results["targets"] = compare(results)
    print_compare(results["targets"])
    if args.json == "-":
        json.dump(results, sys.stdout, indent=2)
        print()
    elif args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
