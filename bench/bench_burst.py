"""Back-to-back droppable puts on one link: how many reach the other end? The rig's publishers put
several control-path samples at once every period (the controller both arms' torques, the plant both
arms' joint states and grip statuses), express, drop congestion control, REAL_TIME priority.

A publisher in this process, on the controller's embedded-default session, raised to SCHED_FIFO with
its Zenoh threads as the services are, puts ``--burst`` samples of 200 bytes (a TorqueCommand's
size) back to back every 3 ms for ``--periods`` periods; a subscriber in a child process, on the
plant's session, counts what arrives. Express makes each put a batch of its own, and a link's queue
holds ``transport/link/tx/queue/size`` batches per priority (zenoh's default 2): when the transmit
thread has not run between the puts (one CPU, or a busy one), the third put finds no batch. With
zenoh's default wait (1 ms) it waits for one; with no wait it is dropped.

    taskset -c 0 python bench/bench_burst.py [--burst 4] [--periods 2000]

Prints one JSON object: per case (queue size, wait before drop), the share of samples and of whole
periods (every sample of the burst) that arrived, beside the host-speed figure of bench_speed.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shared import keys  # noqa: E402
from shared.arms import Arm  # noqa: E402
from shared.rt import enter_realtime, reset_scheduling  # noqa: E402
from shared.session import free_port_block, make_config  # noqa: E402

KEY = keys.key("torque_cmd", "burst", Arm.ARM1, controller="controller")
"""A control-path row's key (the controller's torque command) on a rig of this benchmark's own."""
PAYLOAD_BYTES = 200
PERIOD_S = 0.003
SUBSCRIBER = """
import sys, time, zenoh
sys.path.insert(0, sys.argv[2])
from shared.session import make_config
got = set()
def count(s):
    b = s.payload.to_bytes()
    got.add(int.from_bytes(b[:8], "little"))
with zenoh.open(make_config("plant", port_base=int(sys.argv[1]), cfg=sys.argv[4:])) as s:
    sub = s.declare_subscriber(sys.argv[3], count)
    print("ready", flush=True)
    sys.stdin.readline()  # the publisher is done
    time.sleep(0.5)
    print(" ".join(map(str, sorted(got))), flush=True)
"""
CASES = {
    "queue_2_wait_0": ["transport/link/tx/queue/size/real_time:2"],
    "queue_2_wait_1ms": [
        "transport/link/tx/queue/size/real_time:2",
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop:1000",
    ],
    "queue_16_wait_0": ["transport/link/tx/queue/size/real_time:16"],
}
"""Each case's ``--cfg`` items on both sessions, over the embedded defaults (no wait before a drop)."""


def burst_case(port_base: int, cfg: list[str], burst: int, periods: int, realtime: bool = True) -> dict[str, float]:
    """One case: the share of samples and of whole bursts that reached the subscriber (``realtime``:
    the publisher's threads under SCHED_FIFO while it puts, as a service's are)."""
    child = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, str(port_base), str(ROOT), KEY, *cfg],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdin is not None and child.stdout is not None
    try:
        with zenoh.open(make_config("controller", port_base=port_base, cfg=cfg)) as session:
            pub = session.declare_publisher(
                KEY, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME, express=True
            )
            if child.stdout.readline().strip() != "ready":
                raise AssertionError("the subscriber did not start")
            _wait_matched(pub)
            report = enter_realtime(70, logging.getLogger("bench_burst")) if realtime else None
            try:
                t_next = time.monotonic()
                for k in range(periods):
                    for j in range(burst):
                        seq = k * burst + j
                        pub.put(seq.to_bytes(8, "little") + bytes(PAYLOAD_BYTES - 8))
                    t_next += PERIOD_S
                    time.sleep(max(0.0, t_next - time.monotonic()))
            finally:
                if report is not None and report.fifo_granted:
                    reset_scheduling()
            child.stdin.write("done\n")
            child.stdin.flush()
            got = {int(s) for s in child.stdout.readline().split()}
    finally:
        child.kill()
        child.wait()
    whole = sum(all(k * burst + j in got for j in range(burst)) for k in range(periods))
    return {"samples": round(len(got) / (burst * periods), 4), "whole_periods": round(whole / periods, 4)}


def _wait_matched(pub: zenoh.Publisher, timeout_s: float = 10.0) -> None:
    """Until the publisher's matching status shows the subscriber (its route is in place)."""
    t_end = time.monotonic() + timeout_s
    while not pub.matching_status.matching:
        if time.monotonic() > t_end:
            raise AssertionError("the subscriber never matched")
        time.sleep(0.01)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--burst", type=int, default=4, help="samples put back to back every period")
    p.add_argument("--periods", type=int, default=2000, help="periods of 3 ms")
    args = p.parse_args()
    if args.burst < 1 or args.periods < 1:
        p.error("--burst and --periods must be >= 1")
    import bench_speed

    out: dict[str, object] = {"host_speed": bench_speed.host_speed(), "cpus": sorted(os.sched_getaffinity(0))}
    for name, cfg in CASES.items():
        out[name] = burst_case(free_port_block(3), cfg, args.burst, args.periods)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
