"""How long a killed process's death takes to reach a Zenoh peer: ``kill -9`` to its liveliness token's DELETE.

The plant fails a crashed controller over as soon as it hears the DELETE of the controller's token
(services/plant/arbiter.py); this figure is the part of a crash's takeover that the rig cannot shorten.
A child peer declares a token and connects to this process on loopback (scouting off); this process
subscribes to the token, kills the child with SIGKILL and times the DELETE, ``--kills`` times. Beside
``--busy N`` busy loops (``yes > /dev/null``) it shows what a loaded host does to it. It prints the
median and max in ms with the host's ``handover simulate`` speed figure of the same run when ``--speed``
is given (docs/benchmarks.md).

    .venv/bin/python bench/bench_kill_latency.py --kills 10
    .venv/bin/python bench/bench_kill_latency.py --kills 10 --busy 2
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import subprocess
import sys
import threading
import time

import zenoh

from shared.session import free_port_block

CHILD = """
import sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", "[]")
c.insert_json5("connect/endpoints", '["tcp/127.0.0.1:%d"]' % int(sys.argv[1]))
session = zenoh.open(c)
token = session.liveliness().declare_token("bench/kill/alive")
print("ready", flush=True)
time.sleep(600)
"""


def measure(kills: int) -> list[float]:
    """The DELETE latencies (ms) of ``kills`` children killed one after the other."""
    port = free_port_block(1)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    put, deleted = threading.Event(), threading.Event()
    t_deleted = [0.0]

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            t_deleted[0] = time.monotonic()
            deleted.set()
        else:
            put.set()

    latencies = []
    with zenoh.open(conf) as session:
        sub = session.liveliness().declare_subscriber("bench/kill/alive", on_token, history=True)
        for _ in range(kills):
            put.clear()
            deleted.clear()
            child = subprocess.Popen([sys.executable, "-c", CHILD, str(port)], stdout=subprocess.PIPE, text=True)
            try:
                if not put.wait(20.0):
                    raise RuntimeError("the child's token never arrived")
                time.sleep(0.2)
                t_kill = time.monotonic()
                child.send_signal(signal.SIGKILL)
                if not deleted.wait(5.0):
                    raise RuntimeError("no DELETE within 5 s of the kill")
                latencies.append((t_deleted[0] - t_kill) * 1e3)
            finally:
                child.kill()
                child.wait()
        sub.undeclare()
    return latencies


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=10, help="how many children to kill (default 10)")
    p.add_argument("--busy", type=int, default=0, help="busy loops (yes > /dev/null) beside the measurement")
    p.add_argument("--speed", action="store_true", help="also time handover simulate (the host-speed figure)")
    args = p.parse_args()
    if args.kills < 1 or args.busy < 0:
        p.error("--kills must be >= 1 and --busy >= 0")
    busy = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(args.busy)]
    try:
        ms = measure(args.kills)
    finally:
        for b in busy:
            b.kill()
            b.wait()
    out: dict = {"kills": args.kills, "busy": args.busy, "median_ms": statistics.median(ms), "max_ms": max(ms)}
    out["ms"] = [round(x, 2) for x in ms]
    if args.speed:
        got = subprocess.run(
            [sys.executable, "-m", "handover.cli", "simulate", "--json"], capture_output=True, text=True, check=True
        )
        out["simulate_x_real_time"] = round(json.loads(got.stdout)["realtime_factor"], 2)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
