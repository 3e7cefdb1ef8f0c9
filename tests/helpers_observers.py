"""Third-party observers of a live rig, each a process of its own (the bench and tests/test_observers.py).

    python tests/helpers_observers.py stock --port-base P --rig R   # zenoh-python's examples/z_sub.py
    python tests/helpers_observers.py slow --port-base P --rig R    # a callback that sleeps 50 ms

``stock`` does what zenoh-python's ``examples/z_sub.py`` does on ``handover/**``: it prints every sample
with ``sample.payload.to_string()``, which raises on the rig's binary msgpack, so zenoh logs a
traceback for every sample. ``slow`` subscribes to every key of the rig with a callback that sleeps
:data:`SLOW_CALLBACK_S` (a stuck script, a slow laptop): zenoh-python runs a Python callback on a
thread of its own fed by a bounded FIFO (256 samples), so once the FIFO is full the session's receive
task blocks and the links to it back up into the publishers' transmit queues. ``copy`` (every key
of the rig, each payload copied to bytes) keeps up: the benchmark's probe holds it beside ``slow``.
Each peers to the rig's three services like any tool (``--mode client`` makes one a client of the
service it connects to, which then brokers for it), prints ``ready`` on stdout once declared, and the
number of samples it handled on SIGTERM, then exits at once.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time

import zenoh

from shared import keys
from shared.session import add_session_arguments, config_from_args

SLOW_CALLBACK_S = 0.050
"""What the slow observer's callback sleeps on every sample (s)."""
KINDS = ("stock", "slow", "copy")


def main(conf: zenoh.Config, kind: str, rig: str) -> int:
    handled = [0]
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    key_expr = keys.ROOT + "/**" if kind == "stock" else keys.everything(rig)

    def stock(sample: zenoh.Sample) -> None:
        handled[0] += 1
        print(f">> [Subscriber] Received {sample.kind} ('{sample.key_expr}': '{sample.payload.to_string()}')")

    def slow(sample: zenoh.Sample) -> None:
        handled[0] += 1
        time.sleep(SLOW_CALLBACK_S)

    def copy(sample: zenoh.Sample) -> None:
        handled[0] += 1
        sample.payload.to_bytes()

    session = zenoh.open(conf)
    session.declare_subscriber(key_expr, {"stock": stock, "slow": slow, "copy": copy}[kind])
    print("ready", flush=True)
    while not done.wait(0.1):  # a timed wait: SIGTERM may land on one of zenoh's threads, not on this one
        pass
    print(f"handled {handled[0]}", flush=True)
    # no undeclare, no close: they would wait for the callback to drain its queue (256 samples, 12.8 s
    # for the slow one); the process ends here and its links close with it
    os._exit(0)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="a third-party observer of a live rig")
    parser.add_argument("kind", choices=KINDS)
    add_session_arguments(parser)
    args = parser.parse_args()
    sys.exit(main(config_from_args(args), args.kind, args.rig))
