"""An observer cannot disturb the rig: a subscriber on every key whose callback sleeps 50 ms.

The observer (tests/helpers_observers.py ``slow``) is a process of its own, attached before the rig
starts, a peer of the three services like any tool. It takes 20 samples a second where the rig puts
thousands, so its links back up into the services' transmit queues at once; every row of the
control path puts with congestion control drop (shared/keys.py, the row's ``Qos``), so its
publisher drops that link's samples instead of waiting for it. One real-time run of
``handover up``; the figures are the issue's target, each stated here: the hand-over completes, no
safe state, no plant watchdog, the camera at >= 57 of its 60 fps, at most 1 deadline miss per
1,000 controller ticks, and every service answers its status at the end. The same run without the
observer on this host: 61 fps, 0.2 misses per 1,000 ticks (docs/benchmarks.md, observers).
"""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path

import pytest
import zenoh
from helpers_zenoh import ProcessGroup, free_port_block, session_args, show_summary, tool_config, unique_rig

from handover.live import up
from shared import keys
from shared.arms import ARMS
from shared.config import RunConfig
from shared.service_io import Ports

pytestmark = pytest.mark.live

OBSERVER = Path(__file__).resolve().parent / "helpers_observers.py"
READY_TIMEOUT_S = 30.0
CAMERA_FPS_MIN = 57.0
"""The camera's rate with the observer attached (of 60 fps)."""
MISSES_PER_TICK_MAX = 1.0 / 1000.0
SLOW_SAMPLES_PER_S_MAX = 1.0 / 0.050
"""The observer's callback sleeps 50 ms: it can take at most 20 samples a second."""


REAL_TIME_QOS = {
    # row: (congestion control, priority) of its publisher in a real-time run
    "period_state": ("DROP", "REAL_TIME"),
    "torque_cmd": ("DROP", "REAL_TIME"),
    "grip_cmd": ("DROP", "REAL_TIME"),
    "grip_status": ("DROP", "REAL_TIME"),
    "scene_state": ("DROP", "INTERACTIVE_HIGH"),
    "plant_fault": ("DROP", "INTERACTIVE_HIGH"),
    "authority": ("DROP", "REAL_TIME"),  # ahead of the period state it governs, in the same queue
    "tip_estimate": ("DROP", "INTERACTIVE_HIGH"),
    "controller_state": ("DROP", "DATA"),
    "ground_truth": ("DROP", "DATA"),
    "joint_state": ("DROP", "DATA_LOW"),
    "camera_frame": ("DROP", "DATA_LOW"),
    "controller_timing": ("DROP", "DATA_LOW"),
    "swap_request": ("BLOCK", "INTERACTIVE_LOW"),  # an operator's one-off request waits, is never lost
}


@pytest.mark.parametrize("lockstep", [False, True], ids=["real time", "lockstep"])
def test_every_publisher_declares_its_rows_qos(lockstep):
    """What a service's ``Ports.publisher`` declares: drop on every row a service subscribes to (the
    control path never waits for a slow link), the 3 ms path first; block for every row in lockstep."""
    rows = [r for r in keys.WIRING if r.kind == "pub"]
    assert sorted(r.name for r in rows) == sorted(REAL_TIME_QOS)
    with zenoh.open(tool_config(free_port_block(3))) as session:
        rig = unique_rig("qos")
        for row in rows:
            ports = Ports(session, row.publisher, rig, lockstep=lockstep)
            pub = ports.publisher(row.name, ARMS[0] if row.per_arm else None)
            congestion, priority = REAL_TIME_QOS[row.name]
            assert str(pub.congestion_control) == str(
                getattr(zenoh.CongestionControl, "BLOCK" if lockstep else congestion)
            )
            assert str(pub.priority) == str(getattr(zenoh.Priority, priority)), row.name
            ports.undeclare()


def _wait_for_line(proc, pattern: str, timeout_s: float) -> re.Match[str]:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        found = re.search(pattern, proc.log())
        if found:
            return found
        assert proc.running(), f"{proc.name} exited:\n{proc.log()}"
        time.sleep(0.05)
    raise AssertionError(f"{proc.name}: no {pattern!r} within {timeout_s} s:\n{proc.log()}")


def test_a_subscriber_sleeping_50_ms_on_every_key_does_not_disturb_the_rig(tmp_path):
    port_base = free_port_block(4)
    rig = unique_rig("obs")
    with ProcessGroup(tmp_path) as procs:
        slow = procs.start("slow", [sys.executable, str(OBSERVER), "slow", *session_args(port_base, rig)])
        _wait_for_line(slow, r"^ready$", READY_TIMEOUT_S)
        t0 = time.monotonic()
        got = up.run_up(up.UpConfig(RunConfig(), port_base=port_base, rig=rig, out_dir=tmp_path / "run"))
        attached_s = time.monotonic() - t0
        procs.stop("slow")
        handled = int(_wait_for_line(slow, r"handled (\d+)", 1.0).group(1))
    show_summary(
        got,
        "end",
        "completed",
        "safe_state_events",
        "plant_watchdog_events",
        "camera_fps",
        "controller_ticks",
        "deadline_misses",
        "tip_age_ms",
        "unavailable",
        "host",
    )
    print({"slow_observer_handled": handled, "attached_s": round(attached_s, 1)})
    # the observer was there and was slow: it took samples, at most 20 a second (its stop included)
    assert 0 < handled <= SLOW_SAMPLES_PER_S_MAX * (attached_s + 1.0)
    assert got["completed"] is True, got["end"]
    assert got["safe_state_events"] == 0
    assert got["plant_watchdog_events"] == 0
    assert got["camera_fps"] >= CAMERA_FPS_MIN
    assert got["controller_ticks"] > 4000  # the whole run (about 14.5 s of 3 ms ticks)
    assert got["deadline_misses"] <= MISSES_PER_TICK_MAX * got["controller_ticks"]
    assert got["unavailable"] == {}, got["unavailable"]
