"""Test helpers for hermetic multi-process Zenoh tests: free ports, loopback peer configs,
managed subprocesses that are always stopped, and a small publisher process.

Usage in a test module::

    from helpers_zenoh import free_port_block, ProcessGroup, tool_config, unique_rig

    def test_x(tmp_path):
        base = free_port_block(3)
        with ProcessGroup(tmp_path) as procs, zenoh.open(tool_config(base)) as session:
            procs.start("plant", [sys.executable, "-m", "services.plant", "--port-base", str(base)])
            ...

Run as a script (``python tests/helpers_zenoh.py publish ...``) this module is the
publisher process of tests/test_session.py: it plays one service on the embedded
default topology, declares its presence, waits until a subscriber matches, publishes
``--garbage`` undecodable payloads, ``--n`` JointState messages (seq 0..n-1) and an end
marker (seq n), and then serves
its status until SIGTERM.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import zenoh

from shared import keys
from shared.messages import JointState
from shared.service_io import Presence
from shared.session import add_session_arguments, config_from_args, free_port_block, make_config  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]

PROCESS_STOP_TIMEOUT_S = 10.0
"""SIGTERM grace before SIGKILL when a test stops a process."""


# free_port_block: the one in shared.session (``handover up`` picks its ports with it too).
def unique_rig(prefix: str = "t") -> str:
    """A rig name no other test run uses, so concurrent runs never hear each other."""
    return f"{prefix}{os.getpid()}x{time.monotonic_ns() % 10**9}"


def show_summary(got: dict, *fields: str) -> None:
    """Print ``fields`` of a run's summary ``got`` (pytest shows them with a failure, or with ``-s``)."""
    print({k: got.get(k) for k in fields})


def tool_config(port_base: int) -> zenoh.Config:
    """Loopback peer config of a test harness for the services at ``port_base`` (scouting off)."""
    return make_config(None, port_base=port_base)


def peer_config(listen: Sequence[str], connect: Sequence[str]) -> zenoh.Config:
    """Loopback peer config with explicit endpoints, multicast scouting off."""
    return make_config(None, listen=list(listen), connect=list(connect))


def session_args(port_base: int, rig: str) -> list[str]:
    """Command-line flags that put a service on the test's ports and rig."""
    return ["--port-base", str(port_base), "--rig", rig]


class ManagedProcess:
    """A subprocess whose stdout+stderr go to a log file; ``stop`` always ends it."""

    def __init__(self, name: str, cmd: Sequence[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.cmd = list(cmd)
        self.log_path = log_path
        self._log = open(log_path, "wb")
        full_env = {**os.environ, **(env or {})}
        full_env["PYTHONPATH"] = os.pathsep.join([str(ROOT), full_env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT, env=full_env, cwd=ROOT)

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = PROCESS_STOP_TIMEOUT_S) -> int:
        """SIGTERM, wait up to ``timeout_s``, then SIGKILL; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")


class ProcessGroup:
    """Context manager owning test subprocesses: every started process is stopped on exit,
    also when the test fails; on failure the logs are printed (pytest shows them)."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = Path(log_dir)
        self.procs: dict[str, ManagedProcess] = {}

    def start(self, name: str, cmd: Sequence[str], env: dict[str, str] | None = None) -> ManagedProcess:
        p = ManagedProcess(name, cmd, self.log_dir / f"{name}.log", env)
        self.procs[name] = p
        return p

    def stop(self, name: str) -> int:
        return self.procs[name].stop()

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        for p in self.procs.values():
            p.stop()
        if exc_type is not None:
            for p in self.procs.values():
                sys.stderr.write(f"--- log of {p.name} ({' '.join(p.cmd)}) ---\n{p.log()}\n")


# ---------------------------------------------------------------------------------------------
# publisher process of the two-process test
# ---------------------------------------------------------------------------------------------


def publish_main(conf: zenoh.Config, service: str, rig: str, n: int, garbage: int) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    published = {"good": 0, "garbage": 0}
    with zenoh.open(conf) as session:
        key_expr = keys.key("joint_state", rig)
        pub = session.declare_publisher(key_expr, congestion_control=zenoh.CongestionControl.BLOCK)
        matched = threading.Event()
        listener = pub.declare_matching_listener(lambda status: status.matching and matched.set())
        presence = Presence(
            session, service, rig, lambda: {"published": published["good"], "garbage": published["garbage"]}
        )
        if pub.matching_status.matching:
            matched.set()
        matched.wait()
        # garbage first: a subscriber that has seen the last good message has counted all rejects
        for i in range(garbage):
            pub.put(b"\xc1not msgpack" if i % 2 == 0 else b"\x92\x01\x02")
            published["garbage"] += 1
        q = np.linspace(-1.0, 1.0, 12).reshape(2, 6)
        # n messages, then one end marker with seq == n: once the marker is in, all n are too
        for i in range(n + 1):
            msg = JointState(seq=i, t_sim_s=i * 1e-3, k=i // 3, q=q + i, qd=-q)
            pub.put(msg.encode())
            published["good"] += 1
        stop.wait()
        listener.undeclare()
        presence.undeclare()
    return 0


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="helpers_zenoh")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("publish")
    add_session_arguments(p)
    p.add_argument("--service", default="plant")
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--garbage", type=int, default=0)
    args = parser.parse_args(argv)
    return publish_main(config_from_args(args, args.service), args.service, args.rig, args.n, args.garbage)


if __name__ == "__main__":
    sys.exit(_cli(sys.argv[1:]))
