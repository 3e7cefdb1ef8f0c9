"""``handover up``: the three services as separate processes on loopback, and the evaluation harness.

The harness (this process, a Zenoh *tool*) picks a free block of loopback ports (or
takes ``--port-base``), declares its subscribers (ground truth, controller state and
timing, plant status) *before* it starts anything, then starts ``handover plant``,
``handover vision`` and ``handover controller`` with the embedded default topology
(peers, no router, multicast scouting off, a unique rig name) and waits for their
liveliness tokens. The plant is started with ``--await-harness``, so the run begins
only once the harness hears the ground truth.

The run ends at the controller's phase ``done`` (success if the pendulum never
fell), when the pendulum falls (``|theta| > THETA_FALLEN_RAD``, as in
:func:`handover.sim.run`), when a service dies or reports a fault, or at the
scenario's time budget. A service that exits, before or during the run (e.g. the
controller's start-up fault when an input never came), ends the run with ``end`` =
"<service> exited with code <n>: <reason>", the reason being the controller's
published fault or else the last error line of the service's log; the reason and the
log's tail also go to stderr. Every started process is stopped (SIGTERM, then SIGKILL)
on every path, Ctrl-C included.

Summary: the controller writes its per-tick outputs to a record file before it
publishes ``done`` (ControllerState carries neither ``u`` nor the joint
accelerations the summary needs); the harness joins each tick with the ground truth
of its period (``k = round(t / T)``) into a :class:`~handover.metrics.RunRecord` and
calls :func:`~handover.metrics.summarise`, exactly what ``handover simulate`` prints,
plus the timing figures of the controller's loop: ``deadline_misses`` (overruns),
``lateness_us`` and ``compute_us`` ({p50, p99, p999, max}, period 0 left out: it is
released while the plant waits for it), ``tip_age_ms`` ({p50, p99}), the plant's
``plant_step_lateness_us`` and ``plant_step_work_us`` ({p50, p99, max} over its 1 ms
steps) and ``plant_slipped_steps``.
In lockstep there are no deadlines: lateness is recorded as 0 and ``deadline_misses``
is 0; ``compute_us`` there includes the wait for the grip reply.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np
import zenoh

from handover.metrics import RunRecord, summarise
from shared import keys
from shared.errors import ConfigError
from shared.messages import ControllerState, ControllerTiming, GroundTruth, PlantStatus
from shared.rt import percentiles
from shared.scenario import scenario as named_scenario
from shared.service import AliveWatcher, Inbox, RejectCounter, query_status, setup_logging, stop_on_signals
from shared.session import config_from_args, free_port_block, make_config

log = logging.getLogger("handover.up")

ALIVE_TIMEOUT_S = 60.0
"""How long the services may take to declare their liveliness (model building, EGL start-up)."""
STOP_TIMEOUT_S = 10.0
"""SIGTERM grace before SIGKILL."""
WALL_BUDGET_FACTOR = 20.0
"""A run is abandoned after this many times the scenario's sim-time budget of wall time."""
SERVICES = keys.SERVICES
THETA_FALLEN_RAD = 0.5
"""As :data:`handover.sim.THETA_FALLEN_RAD` (not imported: the services import this module's
:func:`run_service` and should not pay for the simulation's imports)."""


def run_service(service: str, args: argparse.Namespace, cfg: Any,
                main: Callable[[zenoh.Config, Any, threading.Event], int]) -> int:
    """Entry of ``handover plant|vision|controller``: session config from ``args``, logging, and
    ``main(conf, cfg, stop)`` with ``stop`` set by SIGTERM/SIGINT. Raises ConfigError for bad flags."""
    if getattr(args, "seed", 0) < 0:
        raise ConfigError(f"--seed must be >= 0, got {args.seed}")
    conf = config_from_args(args, service)
    setup_logging(service)
    zenoh.init_log_from_env_or("error")  # zenoh's own errors (link failures) go to the service log
    with stop_on_signals(signal.SIGTERM, signal.SIGINT) as stop:
        return main(conf, cfg, stop)


@dataclass(frozen=True)
class UpConfig:
    """One distributed run: scenario, switching, mode, ports, where to write the run."""

    scenario: str = "stopped"
    switching: str = "dbf"
    design: str = "paper"
    seed: int = 0
    lockstep: bool = False
    realtime: bool = True
    port_base: int | None = None
    """None: a free block of loopback ports."""
    rig: str | None = None
    """None: a unique rig name, so parallel runs never hear each other."""
    out_dir: Path | None = None

    def __post_init__(self) -> None:
        named_scenario(self.scenario)
        if self.seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {self.seed}")


class _Proc:
    """One started service; output to a log file; ``stop`` always ends it."""

    def __init__(self, name: str, cmd: list[str], log_path: Path) -> None:
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "wb")
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "egl")
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join([root, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        # own process group: a Ctrl-C in the terminal reaches the harness only, which stops us in order
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env, cwd=root,
                                     start_new_session=True, preexec_fn=_die_with_parent)

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s; killing it", self.name, STOP_TIMEOUT_S)
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def last_error(self) -> str:
        """The message of the service's last ERROR/CRITICAL log line ("" when there is none); Zenoh's
        own lines (link errors while peers come and go) are not the service's reason."""
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        for ln in reversed(lines):
            for level in (" ERROR handover.", " CRITICAL handover."):
                if level in ln:
                    return ln.split(level, 1)[1].split(": ", 1)[-1].strip()
        return ""

    def tail(self, n: int = 30) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the harness dies, even by SIGKILL (Linux prctl)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


def service_commands(cfg: UpConfig, port_base: int, rig: str, record_path: Path,
                     eval_path: Path) -> dict[str, list[str]]:
    """The command line of each service for this run."""
    base = [sys.executable, "-m", "handover.cli"]
    session = ["--port-base", str(port_base), "--rig", rig]
    mode = ["--lockstep"] if cfg.lockstep else []
    rt = ["--realtime" if cfg.realtime else "--no-realtime"]
    return {
        "plant": base + ["plant", *session, "--scenario", cfg.scenario, "--seed", str(cfg.seed), *mode, *rt,
                         "--await-harness", "--eval-record", str(eval_path)],
        "vision": base + ["vision", *session, "--seed", str(cfg.seed), *mode],
        "controller": base + ["controller", *session, "--scenario", cfg.scenario, "--switching", cfg.switching,
                              "--design", cfg.design, "--seed", str(cfg.seed), *mode, *rt,
                              "--record", str(record_path)],
    }


class _Harness:
    """Subscribers of the harness: ground truth by period, controller state, timing batches, plant status."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self.rejects = RejectCounter(log)
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.gt: dict[int, GroundTruth] = {}
        self.max_theta = 0.0
        self.timing_batches = 0
        self.plant_faults: list[str] = []
        self.controller_faults: list[str] = []
        self._lock = threading.Lock()
        self.gt_inbox = Inbox(GroundTruth, self.rejects, on_message=self._on_gt)
        self.state_inbox = Inbox(ControllerState, self.rejects, self.events)
        self.timing_inbox = Inbox(ControllerTiming, self.rejects, on_message=self._on_timing)
        self.plant_inbox = Inbox(PlantStatus, self.rejects, on_message=self._on_plant)
        self.subs = [
            self.gt_inbox.subscribe(session, keys.key("ground_truth", rig)),
            self.state_inbox.subscribe(session, keys.key("controller_state", rig)),
            self.timing_inbox.subscribe(session, keys.key("controller_timing", rig)),
            self.plant_inbox.subscribe(session, keys.key("plant_status", rig)),
        ]

    def _on_gt(self, msg: GroundTruth) -> None:
        k = int(round(msg.t_sim_s / keys.CONTROL_PERIOD_S))
        with self._lock:
            self.gt[k] = msg
        theta = float(np.abs(msg.theta).max())
        if theta > self.max_theta:
            self.max_theta = theta
            if theta > THETA_FALLEN_RAD:
                self.events.put(("fallen", msg.t_sim_s))

    def _on_timing(self, msg: ControllerTiming) -> None:
        self.timing_batches += 1

    def _on_plant(self, msg: PlantStatus) -> None:
        if msg.watchdog_engaged:
            self.plant_faults.append(msg.reason)
            self.events.put(("plant_fault", msg.reason))

    def has_gt(self, k: int) -> bool:
        with self._lock:
            return k in self.gt

    def gt_for(self, k: int) -> GroundTruth | None:
        """Ground truth of period ``k`` (real time: the nearest earlier period that was received)."""
        with self._lock:
            for j in range(k, max(-1, k - 50), -1):
                if j in self.gt:
                    return self.gt[j]
        return None

    def undeclare(self) -> None:
        for s in self.subs:
            s.undeclare()


class ServiceExited(RuntimeError):
    """A service process ended before the run did; ``reason`` is the one-line why."""

    def __init__(self, name: str, code: int, reason: str, tail: str) -> None:
        self.reason = f"{name} exited with code {code}: {reason}"
        super().__init__(f"{self.reason}\n{tail}")


def _stats(values: np.ndarray, names: tuple[str, ...]) -> dict[str, float | None]:
    p = percentiles(values)
    d = {"p50": p.p50, "p99": p.p99, "p999": p.p999, "max": p.max}
    return {n: (None if not np.isfinite(d[n]) else round(float(d[n]), 3)) for n in names}


def _ground_truth(msg: GroundTruth):
    """The plant's GroundTruth dataclass from the message (what RunRecord reads)."""
    from services.plant.plant import GroundTruth as PlantGroundTruth

    return PlantGroundTruth(t_s=msg.t_sim_s, p_W_base=msg.p_W_base, quat_W_base=msg.quat_W_base,
                            theta_rad=msg.theta, theta_dot_radps=msg.theta_dot, p_W_tip=msg.p_W_tip,
                            f_W_hand_on_base_N=msg.f_W_hand, tau_W_hand_on_base_Nm=msg.tau_W_hand)


def build_summary(record_path: Path, eval_path: Path | None, harness: _Harness, fallen: bool) -> tuple[dict, dict]:
    """Join the controller's record with the ground truth into the simulate summary (+ timing)."""
    with np.load(record_path) as f:
        rec = {name: f[name] for name in f.files}
    qacc = None
    rtt_us = np.zeros(0)
    step_lateness_us = step_work_us = np.zeros(0)
    if eval_path is not None and eval_path.exists():
        with np.load(eval_path) as f:
            qacc = f["qacc_meas"]
            rtt_us = f["rtt_us"][np.isfinite(f["rtt_us"])] if "rtt_us" in f.files else rtt_us
            if "step_work_us" in f.files:
                step_lateness_us, step_work_us = f["step_lateness_us"], f["step_work_us"]
    meta = json.loads(str(rec["meta_json"]))
    out_names = [n[4:] for n in rec if n.startswith("out_")]
    n = int(rec["t_s"].size)
    run = RunRecord(max(n, 1))
    missing_gt = 0
    for i in range(n):
        k = int(rec["k"][i])
        gt = harness.gt_for(k)
        if gt is None:
            missing_gt += 1
            continue
        out = SimpleNamespace(phase=str(rec["phase"][i]), **{name: rec["out_" + name][i] for name in out_names})
        qa = qacc[k] if qacc is not None and k < qacc.shape[0] else None
        run.append(float(rec["t_s"][i]), out, _ground_truth(gt), rec["holding"][i], qa)
    arrays = run.arrays()
    last_phase = str(rec["phase"][-1]) if n else ""
    holding_end = tuple(bool(x) for x in rec["holding"][-1]) if n else (True, False)
    completed = (not fallen) and last_phase == "done" and holding_end == (False, True)
    summary = summarise(arrays, meta["phase_times"], completed) if run.n else {"completed": False}
    running = rec["timing_tick"] > 0  # period 0 is released while the plant waits for it: start-up, not loop
    lateness = rec["timing_lateness_us"][running]
    compute = rec["timing_compute_us"][running]
    tip_age = rec["timing_tip_age_ms"][running]
    summary.update({
        "scenario": meta["scenario"], "switching": meta["switching"], "design": meta["design"],
        "seed": meta["seed"], "fallen": fallen, "tip_updates": meta["tip_updates"],
        "mode": meta["mode"],
        "controller_ticks": int(rec["timing_tick"].size),
        "deadline_misses": int(meta["overruns"]),
        "skipped_periods": int(meta["skipped"]),
        "lateness_us": _stats(lateness, ("p50", "p99", "p999", "max")),
        "compute_us": _stats(compute, ("p50", "p99", "p999", "max")),
        "tip_age_ms": _stats(tip_age[tip_age >= 0.0], ("p50", "p99")),
        "joint_to_torque_rtt_us": _stats(rtt_us, ("p50", "p99", "p999", "max")),
        "plant_step_lateness_us": _stats(step_lateness_us, ("p50", "p99", "max")),
        "plant_step_work_us": _stats(step_work_us, ("p50", "p99", "max")),
        "scheduling": meta["realtime"],
        "fault": meta["fault"],
        "safe_state_events": meta["safe_state_events"],
        "last_fault": meta["last_fault"],
        "missing_ground_truth": missing_gt,
        "joint_acc_from_plant": qacc is not None,
        "timing_batches_received": harness.timing_batches,
    })
    return summary, arrays


def run_up(cfg: UpConfig, stop: threading.Event | None = None) -> dict:
    """Start the services, run the hand-over, stop everything; return the summary (see module doc)."""
    stop = stop or threading.Event()
    port_base = cfg.port_base if cfg.port_base is not None else free_port_block()
    rig = cfg.rig or f"up{os.getpid()}x{time.monotonic_ns() % 10**9}"
    sc = named_scenario(cfg.scenario)
    tmp = tempfile.TemporaryDirectory(prefix="handover-up-")
    work = Path(cfg.out_dir) if cfg.out_dir is not None else Path(tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    record_path = work / "controller_record.npz"
    eval_path = work / "plant_eval.npz"
    for p in (record_path, eval_path):
        if p.exists():
            p.unlink()
    procs: dict[str, _Proc] = {}
    summary: dict = {}
    try:
        with zenoh.open(make_config(None, port_base=port_base)) as session:
            harness = _Harness(session, rig)
            watcher = AliveWatcher(session, rig)
            try:
                for name, cmd in service_commands(cfg, port_base, rig, record_path, eval_path).items():
                    procs[name] = _Proc(name, cmd, work / f"{name}.log")
                t_start = time.monotonic()
                try:
                    while not watcher.wait_alive(SERVICES, 0.2):
                        _check_procs(procs, harness)
                        if stop.is_set():
                            raise KeyboardInterrupt
                        if time.monotonic() - t_start > ALIVE_TIMEOUT_S:
                            raise RuntimeError(f"services not alive within {ALIVE_TIMEOUT_S:.0f} s: "
                                               f"missing {sorted(set(SERVICES) - watcher.alive())}")
                    log.info("all services alive after %.2f s (rig %s, ports %d..%d)", time.monotonic() - t_start,
                             rig, port_base, port_base + 2)
                    fallen, reason = _wait_end(cfg, harness, procs, watcher, stop, sc.max_duration_s)
                except ServiceExited as exc:  # the run ends with the why, in the summary and on stderr
                    log.error("%s", exc)
                    fallen, reason = False, exc.reason
                statuses = {}
                for name in SERVICES:
                    try:
                        statuses[name] = query_status(session, name, rig, timeout_s=2.0)
                    except Exception as exc:  # a dead service has no status; say so in the summary
                        statuses[name] = {"error": str(exc)}
                _stop_all(procs)  # the plant writes its evaluation record, the controller its record on exit
                if record_path.exists():
                    summary, arrays = build_summary(record_path, eval_path, harness, fallen)
                else:
                    summary, arrays = {"completed": False}, None
                summary["end"] = reason
                summary["rejected"] = {n: s.get("rejected_total") for n, s in statuses.items()}
                summary["plant_watchdog_events"] = statuses.get("plant", {}).get("watchdog_events")
                summary["plant_slipped_steps"] = statuses.get("plant", {}).get("slipped_steps")
                if cfg.out_dir is not None and arrays is not None:
                    from handover.sim import write_run

                    with np.load(record_path) as f:
                        timing = {name[len("timing_"):]: f[name] for name in f.files if name.startswith("timing_")}
                    write_run(Path(cfg.out_dir), arrays, summary, timing)
            finally:
                watcher.undeclare()
                harness.undeclare()
    finally:
        _stop_all(procs)
        tmp.cleanup()
    return summary


def _check_procs(procs: dict[str, _Proc], harness: _Harness) -> None:
    """Raise :class:`ServiceExited` for the first service that is no longer running."""
    for p in procs.values():
        if not p.running():
            state = harness.state_inbox.latest()[0]
            # the controller publishes its fault before it exits; the log says it too, and is complete now
            published = state.fault if p.name == "controller" and state is not None else ""
            reason = published or p.last_error() or "no error logged (see the log's tail)"
            raise ServiceExited(p.name, p.proc.returncode, reason, p.tail())


def _stop_all(procs: dict[str, _Proc], only: str | None = None) -> None:
    # the controller first (the plant's watchdog or lockstep then holds), vision, the plant last
    for name in ("controller", "vision", "plant"):
        if name in procs and (only is None or only == name):
            code = procs[name].stop()
            if code not in (0, None):
                log.warning("%s exited with code %s", name, code)


def _wait_end(cfg: UpConfig, harness: _Harness, procs: dict[str, _Proc], watcher: AliveWatcher,
              stop: threading.Event, max_sim_s: float) -> tuple[bool, str]:
    """Block until done / fallen / fault / timeout; returns (fallen, reason)."""
    wall_limit = time.monotonic() + max(60.0, WALL_BUDGET_FACTOR * max_sim_s) if cfg.lockstep else \
        time.monotonic() + max_sim_s * 1.5 + 30.0
    done_k = None
    while True:
        if stop.is_set():
            raise KeyboardInterrupt
        if done_k is not None and harness.has_gt(done_k):
            return False, "done"
        if time.monotonic() > wall_limit:
            return False, "wall-clock budget exceeded"
        try:
            ev = harness.events.get(timeout=0.2)
        except queue.Empty:
            _check_procs(procs, harness)
            continue
        if isinstance(ev, ControllerState):
            if ev.fault:
                harness.controller_faults.append(ev.fault)
            if ev.phase == "done" and done_k is None:
                done_k = ev.k
            if ev.t_sim_s > max_sim_s:
                return False, "scenario time budget exceeded"
        elif ev[0] == "fallen":
            return True, f"pendulum fell at t={ev[1]:.3f} s"
        elif ev[0] == "plant_fault":
            log.warning("plant watchdog engaged: %s", ev[1])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="stopped", help="stopped | moving (base at 3 cm/s)")
    p.add_argument("--switching", default="dbf", help="dbf (the paper) | hard | reliable")
    p.add_argument("--design", default="paper", help="paper | redesign")
    p.add_argument("--seed", type=int, default=0, help="seed of every noise source (default 0)")
    p.add_argument("--lockstep", action="store_true", help="deterministic: same result as `handover simulate`")
    p.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=True,
                   help="services ask for SCHED_FIFO and freeze the gc (default on)")
    p.add_argument("--out", type=Path, default=None, help="write run.npz, summary.json and the service logs to DIR")
    p.add_argument("--json", action="store_true", help="print the summary as JSON only")
    p.add_argument("--port-base", type=int, default=None, help="loopback port of the plant (default: a free block)")
    p.add_argument("--rig", default=None, help="rig name (default: unique per run)")


def run(args: argparse.Namespace) -> int:
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out} exists and is not a directory")
    if args.port_base is not None and not 1024 <= args.port_base <= 65533:
        raise ConfigError(f"--port-base {args.port_base} out of range 1024..65533")
    from services.controller.controller import ControllerConfig

    ControllerConfig(switching=args.switching, design=args.design)  # validates both names
    cfg = UpConfig(scenario=args.scenario, switching=args.switching, design=args.design, seed=args.seed,
                   lockstep=args.lockstep, realtime=args.realtime, port_base=args.port_base, rig=args.rig,
                   out_dir=args.out)
    logging.basicConfig(level=logging.WARNING if args.json else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    with stop_on_signals() as stop:
        try:
            summary = run_up(cfg, stop)
        except RuntimeError as exc:
            print(f"handover up: {exc}", file=sys.stderr)
            return 1
    print(json.dumps(summary) if args.json else json.dumps(summary, indent=2))
    return 0 if summary.get("completed") else 1
