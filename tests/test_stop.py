"""The supervisor stops every child within its bound on a starved host (issue 16: ``taskset -c 0
handover up`` never returned; the plant, SCHED_FIFO 70, held the one CPU, vision had been SIGKILLed,
and ``up`` waited for it without end).

One run, on CPU 0 only, a supervising process (with a thread that keeps taking the GIL, as the
harness's decoding does, ended first as ``handover up`` undeclares its subscribers before it stops
anything) and two children that ignore SIGTERM and SIGQUIT, stopped in this order: ``fifo60`` (vision's
priority, sleeping in a loop) and ``fifo70`` (the plant's priority, spinning), so the first cannot run
while the second spins, not even to exit once SIGKILLed. Every child must be gone, and ``stop_all``
must have returned within :func:`handover.live.supervisor.stop_bound_s` (the supervisor's own contract:
the sum of its deadlines). The old supervisor waited for the killed ``fifo60`` until the spinner
ended itself (:data:`SPIN_FOR_S`). Needs SCHED_FIFO (root or CAP_SYS_NICE): skipped, saying so, without.

``python tests/test_stop.py [ROOT]`` runs the same once against the tree at ROOT (default this one)
and prints the figures (the before/after of issue 16).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.live

ROOT = Path(__file__).resolve().parents[1]
GRACE_S = 1.0
"""SIGTERM grace of this run (the supervisor's is 10 s): the children ignore it anyway."""
SPIN_FOR_S = 80.0
"""A spinning child ends itself after this long, whatever happens to the run (never left hogging CPU 0).
The run must end 10 s before that (a supervisor that only waits for the spinners fails), and the
set-up before the stop runs at the 5 % of CPU 0 the kernel leaves a normal process beside FIFO
spinners: at 40 s a CI run once ran out of time before its stop began."""

SPINNER = f"""
import os, signal, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
signal.signal(signal.SIGQUIT, signal.SIG_IGN)
fifo = int(sys.argv[1])
if fifo:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
    except OSError:
        pass
print("ready", os.sched_getscheduler(0) == getattr(os, "SCHED_FIFO", -1), flush=True)
t_end = time.monotonic() + {SPIN_FOR_S}
spin = sys.argv[2] == "spin"
while time.monotonic() < t_end:
    if not spin:
        time.sleep(0.01)
"""

SUPERVISING = """
import json, sys, threading, time
from pathlib import Path
root, out, grace = sys.argv[1], Path(sys.argv[2]), float(sys.argv[3])
sys.path.insert(0, root)
from handover import process
from handover.live import supervisor
process.STOP_TIMEOUT_S = grace
spinner = sys.argv[4]

decoding = threading.Event()
decoding.set()

def hog():  # what the harness's subscriber thread does: Python work that takes the GIL again and again
    while decoding.is_set():
        json.loads(json.dumps(list(range(2000))))

hog_thread = threading.Thread(target=hog, daemon=True)
hog_thread.start()
procs = supervisor.Supervisor(out.parent, stop_order=("fifo60", "fifo70"))
facts = {"pids": {}, "fifo": {}}
for name, fifo, how in (("fifo60", 60, "sleep"), ("fifo70", 70, "spin")):
    child = procs.start(name, [sys.executable, "-c", spinner, str(fifo), how])
    facts["pids"][name] = child.proc.pid
    out.write_text(json.dumps(facts))
    while "ready" not in child.log_path.read_text():
        time.sleep(0.01)
    facts["fifo"][name] = "True" in child.log_path.read_text()
t0 = time.monotonic()
decoding.clear()  # as handover up does: the harness's subscribers undeclared before it stops anything
hog_thread.join(10.0)
procs.stop_all()
facts["stop_s"] = round(time.monotonic() - t0, 3)
facts["codes"] = {n: c.proc.returncode for n, c in procs.children.items()}
facts["bound_s"] = supervisor.stop_bound_s(len(procs.children)) if hasattr(supervisor, "stop_bound_s") else None
out.write_text(json.dumps(facts))
"""


def _alive(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie has no ``State: R/S`` and counts as gone)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "State:\tZ" not in status


def starved_stop(root: Path, out: Path, timeout_s: float) -> dict:
    """Run the supervising process on CPU 0 against the tree at ``root``; its facts (pids, whether
    the FIFO child got SCHED_FIFO, ``stop_s``). Any child still alive afterwards is SIGKILLed."""
    cmd = [sys.executable, "-c", SUPERVISING, str(root), str(out), str(GRACE_S), SPINNER]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", "0", *cmd]
    facts: dict = {}
    try:
        subprocess.run(cmd, timeout=timeout_s, check=True, cwd=root)
    finally:
        if out.exists():
            facts = json.loads(out.read_text())
        facts["alive_after"] = [n for n, pid in facts.get("pids", {}).items() if _alive(pid)]
        for pid in facts.get("pids", {}).values():
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    return facts


def _fifo_refused() -> str:
    """Why SCHED_FIFO cannot be had here ("" when it can)."""
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, *before)
        return ""
    except (AttributeError, OSError) as exc:
        return f"SCHED_FIFO refused: {exc}"


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or bool(_fifo_refused()),
    reason=_fifo_refused() if sys.platform.startswith("linux") else "Linux scheduling and /proc",
)
def test_every_child_is_stopped_within_the_bound_on_one_starved_cpu(tmp_path):
    from handover import process
    from handover.live import supervisor

    bound_s = 2 * (GRACE_S + process.STACK_DUMP_S + 2 * process.KILL_WAIT_S) + supervisor.JOIN_S
    facts = starved_stop(ROOT, tmp_path / "facts.json", timeout_s=SPIN_FOR_S - 10.0)
    print(facts)
    assert facts["fifo"] == {"fifo60": True, "fifo70": True}, facts
    assert facts["alive_after"] == [], facts
    assert facts["codes"] == {"fifo60": -signal.SIGKILL, "fifo70": -signal.SIGKILL}, facts
    assert facts["stop_s"] <= bound_s, facts


if __name__ == "__main__":
    import tempfile

    tree = Path(sys.argv[1]).resolve() if len(sys.argv) > 1 else ROOT
    with tempfile.TemporaryDirectory() as d:
        try:
            print(json.dumps(starved_stop(tree, Path(d) / "facts.json", timeout_s=SPIN_FOR_S - 10.0)))
        except subprocess.TimeoutExpired as exc:
            print(f"the supervising process did not end within {exc.timeout:.0f} s")
