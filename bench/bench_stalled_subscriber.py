"""A subscriber stopped for a while: does its stream come back? With zenoh's QoS on (the rig's
sessions) and off (what zenoh's low-latency transport needs).

A publisher in this process, on the plant's embedded-default session (or that session with QoS off),
puts 20 kB every 2 ms with drop congestion control, express, as the rig's drop rows do; a subscriber
in a child process, on a tool's embedded-default session, counts what arrives. Shared memory is off
on both (as between hosts, ``handover up --hosts netns``): every byte goes over the link's socket. Once it has
samples it is stopped (SIGSTOP) for ``--stop-s`` s, which fills the link's queue so that the publisher
drops, and continued. What it gets after the stop says whether the link recovered. Why
(shared/session.py ``QOS_OFF_HAZARD``): with QoS off, zenoh 1.10 never clears the congestion flag of
such a link, so every later droppable sample is dropped.

    python bench/bench_stalled_subscriber.py [--stop-s 1.5] [--after-s 3]

Prints one JSON object: per case, the samples received in the 2 s before the stop and from 0.5 s to
``--after-s`` s after it, and the host-speed figure of bench_speed beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shared import keys  # noqa: E402
from shared.session import SHARED_MEMORY_OFF, free_port_block, make_config  # noqa: E402

KEY = keys.key("ground_truth", "stall")
"""A drop row's key (the plant's ground truth) on a rig of this benchmark's own."""
PAYLOAD_BYTES = 20_000
PUT_EVERY_S = 0.002
SUBSCRIBER = """
import sys, time, zenoh
sys.path.insert(0, sys.argv[2])
from shared.session import SHARED_MEMORY_OFF, make_config
n = [0]
def count(_s):
    n[0] += 1
with zenoh.open(make_config(None, port_base=int(sys.argv[1]), cfg=[SHARED_MEMORY_OFF])) as s:
    sub = s.declare_subscriber(sys.argv[3], count)
    while True:
        time.sleep(0.1)
        print(time.monotonic(), n[0], flush=True)
"""


def stalled_subscriber(port_base: int, qos: bool, stop_s: float = 1.5, after_s: float = 3.0) -> dict[str, int]:
    """One case: ``{"before": samples in the 2 s before the stop, "after": samples from 0.5 s to
    ``after_s`` s after it}``, the publisher on the plant's session at ``port_base`` (QoS off: ``qos`` False)."""
    cfg = [SHARED_MEMORY_OFF] + ([] if qos else ["transport/unicast/qos/enabled:false"])
    conf = make_config("plant", port_base=port_base, cfg=cfg)
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.DROP, express=True)
        child = subprocess.Popen(
            [sys.executable, "-c", SUBSCRIBER, str(port_base), str(ROOT), KEY],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            return _drive(pub, child, stop_s, after_s)
        finally:
            child.kill()
            child.wait()


def _drive(pub: zenoh.Publisher, child: subprocess.Popen, stop_s: float, after_s: float) -> dict[str, int]:
    assert child.stdout is not None
    payload = bytes(PAYLOAD_BYTES)
    counts: list[tuple[float, int]] = []
    stopped_at = resumed_at = None
    t_end = time.monotonic() + 60.0  # a bound: a subscriber that never hears the publisher fails the case
    os.set_blocking(child.stdout.fileno(), False)
    torn = ""  # a line the child had not finished writing when it was read (a loaded host: seen in a busy run)
    while time.monotonic() < t_end:
        pub.put(payload)
        time.sleep(PUT_EVERY_S)
        for line in iter(child.stdout.readline, ""):
            line, torn = torn + line, ""
            if not line.endswith("\n"):
                torn = line
                continue
            t, n = line.split()
            counts.append((float(t), int(n)))
        now = time.monotonic()
        if stopped_at is None and counts and counts[-1][1] > 0 and now - _first_sample(counts) > 2.0:
            child.send_signal(signal.SIGSTOP)
            stopped_at = now
        elif stopped_at is not None and resumed_at is None and now - stopped_at >= stop_s:
            child.send_signal(signal.SIGCONT)
            resumed_at = now
        elif resumed_at is not None and now - resumed_at >= after_s:
            break
    if stopped_at is None or resumed_at is None:
        raise AssertionError(f"the subscriber never heard the publisher (counts {counts[-3:]})")
    return {
        "before": _count_at(counts, stopped_at) - _count_at(counts, stopped_at - 2.0),
        "after": counts[-1][1] - _count_at(counts, resumed_at + 0.5),
    }


def _first_sample(counts: list[tuple[float, int]]) -> float:
    return next(t for t, n in counts if n > 0)


def _count_at(counts: list[tuple[float, int]], t: float) -> int:
    """The subscriber's count at its last report at or before ``t``."""
    return max((n for tc, n in counts if tc <= t), default=0)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stop-s", type=float, default=1.5, help="how long the subscriber is stopped (s)")
    p.add_argument("--after-s", type=float, default=3.0, help="how long it is heard after (s)")
    args = p.parse_args()
    import bench_speed

    out = {"host_speed": bench_speed.host_speed()}
    for name, qos in (("qos_on", True), ("qos_off", False)):
        out[name] = stalled_subscriber(free_port_block(3), qos, args.stop_s, args.after_s)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
