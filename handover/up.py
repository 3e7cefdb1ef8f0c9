"""``handover up``: the three services as separate processes on loopback, and the evaluation harness.

This process, a Zenoh *tool*, picks a free block of loopback ports (or takes
``--port-base``), declares the :class:`~handover.harness.Harness` subscribers (ground
truth, controller state and timing, plant status) *before* it starts anything, then
starts ``handover plant``, ``handover vision`` and ``handover controller`` under a
:class:`~handover.supervisor.Supervisor` with the embedded default topology (peers, no
router, multicast scouting off, a unique rig name) and waits for their liveliness
tokens. The plant is started with ``--await-harness``, so the run begins only once the
harness hears the ground truth.

The run ends at the controller's phase ``done`` (success if the pendulum never
fell), when the pendulum falls (``|theta| > THETA_FALLEN_RAD``, as in
:func:`handover.sim.run`) or the base leaves its envelope (:class:`~handover.harness.BaseEnvelope`:
``end`` = "base left its envelope at t=... s (z=... m ...)", ``fallen`` true), when a service
dies, or at the scenario's time budget
(:func:`handover.harness.wait_end`). A service that exits, before or during the run (e.g.
the controller's start-up fault when an input never came), ends the run with ``end`` =
"<service> exited with code <n>: <reason>", the reason being the controller's published
fault or else the last error line of the service's log (:class:`~handover.supervisor.ChildExited`);
the reason and the log's tail also go to stderr. Every started process is stopped on every path,
Ctrl-C included, within a bound on any host (:mod:`handover.supervisor`: a deadline on every wait,
the stopping thread above the services' priority), the harness's subscribers undeclared first so
that nothing of this process decodes meanwhile.

Summary: the controller writes its per-tick outputs to a record file before it
publishes ``done``; :func:`handover.harness.build_summary` joins it with the ground
truth (the fields are listed there), and this module adds the services' status
figures: ``end`` (why the run ended), ``rejected`` (per service),
``plant_watchdog_events`` and ``plant_slipped_steps``, ``camera_fps`` (frames vision rendered
per second of sim time, from the vision and plant statuses; each status query tried again for
:data:`STATUS_DEADLINE_S`, the services answering from a snapshot, so a busy one still answers;
a field no status gave is None with the why in ``unavailable``; ``camera_fps_source`` says whose
status the camera's rate came from), ``host`` (``"ok"``, or plainly
what the host could not keep up with, also on stderr: :func:`host_verdict`) and ``cpu_cores``: CPU seconds per
wall second of ``plant``, ``vision``, ``controller``, ``router`` (secured runs only),
``harness`` (this process) and their ``total``, from all services alive to the end of the
hand-over (:mod:`handover.cpu`), before anything is stopped.

Secured (``--secure``): the run's certificates are made in the work dir (or taken from
``--certs DIR``), ``handover router`` (:mod:`handover.router`: mutual TLS, the wiring table's
ACL) is started first, on ``tls/localhost:<port base>``, under the same supervisor (stopped
last); the harness opens its session as a TLS client with the ``tool`` certificate (which
waits for the router), then the services start as TLS clients with their own certificates
(:func:`shared.security.client_args`). The summary gains ``security``: the router's own
read-back of its config (``mtls``, ``acl``, ``default_permission``, ``acl_rules``, ``router``).
Without ``--secure`` nothing of this happens and the summary has no ``security`` field.

Split across hosts (``--hosts netns``, :mod:`handover.netns`): the three services run each in a
network namespace and a time namespace of its own, joined through the relays of
:mod:`handover.link` (``handover link``, a child like the services, stopped after them), which
emulate the link: ``--link-delay-ms`` and ``--link-jitter-ms`` one way on every inter-host path and
direction, and a partition of ``--partition-for`` s (``--partition-mode hold|drop``) started when the
harness first sees sim time ``--partition-at`` in the ground truth (the harness reaches the
services directly, so its view is not delayed). The namespaces and links are made before anything
starts and removed after everything stopped, on every path. The summary gains ``hosts``: the
topology (namespaces, addresses, endpoints, clock offsets), the link settings, the partition as
it happened (sim and wall time it started) and each relay's measured figures.

Progress (:class:`~handover.progress.Progress`, on stderr unless ``--quiet``): the services
started, all alive after X s, one line per controller phase change, the end.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import zenoh

from handover import cpu, netns
from handover.faults import Fault, FaultInjector
from handover.harness import BaseEnvelope, Harness, build_summary, wait_end
from handover.metrics import THETA_FALLEN_RAD
from handover.progress import Progress
from handover.link import LinkSpec
from handover.supervisor import ChildExited, Supervisor
from shared import keys, security
from shared.config import DEFAULTS, PHYSICS_STEP_S, RunConfig, add_run_arguments, run_config_from_args
from shared.errors import ConfigError
from shared.records import ControllerRecord, asdict_shallow
from shared.service import AliveWatcher, query_status, stop_on_signals
from shared.session import SHARED_MEMORY_OFF, free_port_block, make_config

__all__ = ["THETA_FALLEN_RAD", "UpConfig", "add_arguments", "run", "run_up", "service_commands"]

log = logging.getLogger("handover.up")

ALIVE_TIMEOUT_S = 60.0
"""How long the services may take to declare their liveliness (model building, EGL start-up)."""
SERVICES = keys.SERVICES
ROUTER_ATTEMPT_MS = 500
"""A secured harness retries its connection to the router this often, checking the router still lives."""
STOP_ORDER = ("controller", "vision", "plant")
"""The controller first (the plant's watchdog or lockstep then holds), vision, the plant last."""


@dataclass(frozen=True)
class UpConfig:
    """One distributed run: the run settings (handed to every service), ports, where to write the run."""

    run: RunConfig = DEFAULTS
    port_base: int | None = None
    """None: a free block of loopback ports."""
    rig: str | None = None
    """None: a unique rig name, so parallel runs never hear each other."""
    out_dir: Path | None = None
    secure: bool = False
    """Behind ``handover router``: mutual TLS and the ACL (see the module docstring)."""
    certs_dir: Path | None = None
    """``secure`` only: certificates made by ``handover certs``; None: made in the work dir."""
    faults: tuple[Fault, ...] = ()
    """Faults injected at stated sim times (:mod:`handover.faults`); the summary's ``faults`` says what was done."""
    hosts: str = "loopback"
    """``loopback``: one host; ``netns``: one network and time namespace per service (module doc)."""
    netns_subnet: str = netns.DEFAULT_SUBNET
    clock_offsets_s: dict[str, int] | None = None
    """``netns`` only: CLOCK_MONOTONIC offset per service (s); None: :data:`handover.netns.DEFAULT_OFFSETS_S`;
    all zero: no time namespaces."""
    link: LinkSpec = LinkSpec()
    """``netns`` only: the emulated link of every inter-host path."""
    partition_at_s: float | None = None
    """``netns`` only: sim time (s) at which the partition of ``link.partition_for_s`` starts; None: none."""


CLI = [sys.executable, "-m", "handover.cli"]


def service_commands(run_config_path: Path, port_base: int, rig: str, record_path: Path,
                     eval_path: Path, session_args: dict[str, list[str]] | None = None) -> dict[str, list[str]]:
    """The command line of each service for this run: every run setting comes from the one file
    ``run_config_path`` (:meth:`RunConfig.write`), so none is re-listed here. ``session_args``:
    extra session flags per service (the TLS client flags of a secured run)."""
    common = ["--port-base", str(port_base), "--rig", rig, "--run-config", str(run_config_path)]
    extra = session_args or {}
    return {
        "plant": CLI + ["plant", *common, "--await-harness", "--eval-record", str(eval_path),
                        *extra.get("plant", [])],
        "vision": CLI + ["vision", *common, *extra.get("vision", [])],
        "controller": CLI + ["controller", *common, "--record", str(record_path), *extra.get("controller", [])],
    }


def router_command(certs: security.CertPaths, port: int, rig: str) -> list[str]:
    """The command line of ``handover router`` for a secured run on ``tls/localhost:<port>``."""
    return CLI + ["router", "--certs", str(certs.dir), "--port-base", str(port), "--rig", rig]


def split_session_args(topo: netns.Topology) -> dict[str, list[str]]:
    """Each service's session flags on its host: its namespace address, the relays it dials (the plant
    none: an explicit empty list, not the embedded default's loopback peers), no shared memory."""
    return {s: ["--listen", h.listen(), "--cfg", f"connect/endpoints:{json.dumps(topo.service_connect(s))}",
                "--cfg", SHARED_MEMORY_OFF] for s, h in topo.hosts.items()}


class PartitionTrigger:
    """Starts the relays' partition (SIGUSR1 to ``handover link``) once the harness's ground truth
    reaches sim time ``at_s``; polls every :data:`POLL_S` on a thread of its own."""

    POLL_S = 0.001

    def __init__(self, harness: Harness, at_s: float, pid: int) -> None:
        self.at_s, self.pid = at_s, pid
        self.stop = threading.Event()
        self.harness = harness
        self.started_sim_s: float | None = None
        self.started_wall_s: float | None = None
        self._t0 = time.monotonic()
        self.thread = threading.Thread(target=self._run, name="partition trigger", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(self.POLL_S):
            gt = self.harness.gt_inbox.latest()[0]
            if gt is not None and gt.t_sim_s >= self.at_s:
                try:
                    os.kill(self.pid, signal.SIGUSR1)
                except ProcessLookupError:  # the relays died: the supervisor's check ends the run
                    return
                self.started_sim_s = round(gt.t_sim_s, 4)
                self.started_wall_s = round(time.monotonic() - self._t0, 3)
                return

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10 * self.POLL_S + 1.0)  # bounded: the stopping path never waits without end

    def facts(self) -> dict:
        return {"at_sim_s": self.at_s, "started_at_sim_s": self.started_sim_s,
                "started_wall_s_after_alive": self.started_wall_s}


def run_up(cfg: UpConfig, stop: threading.Event | None = None, progress: Progress | None = None) -> dict:
    """Start the services, run the hand-over, stop everything; return the summary (see module doc).
    ``progress`` None: no progress lines."""
    if cfg.hosts == "netns":
        offsets = cfg.clock_offsets_s if cfg.clock_offsets_s is not None else netns.DEFAULT_OFFSETS_S
        reason = netns.unavailable_reason(clock_offsets=any(offsets.values()))
        if reason:
            raise netns.NetnsUnavailable(f"--hosts netns {reason}")
        netns.remove_stale()
        port_base = cfg.port_base if cfg.port_base is not None else free_port_block()
        topo = netns.plan(port_base, cfg.netns_subnet, offsets)
        with netns.SplitHosts(topo):
            return _run_up(cfg, stop, progress, port_base, topo)
    return _run_up(cfg, stop, progress, cfg.port_base if cfg.port_base is not None else free_port_block())


def _run_up(cfg: UpConfig, stop: threading.Event | None, progress: Progress | None, port_base: int,
            topo: netns.Topology | None = None) -> dict:
    stop = stop or threading.Event()
    progress = progress or Progress("handover up", enabled=False)
    rig = cfg.rig or f"up{os.getpid()}x{time.monotonic_ns() % 10**9}"
    sc = cfg.run.scenario_spec
    tmp = tempfile.TemporaryDirectory(prefix="handover-up-")
    work = Path(cfg.out_dir) if cfg.out_dir is not None else Path(tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    record_path = work / "controller_record.npz"
    eval_path = work / "plant_eval.npz"
    for p in (record_path, eval_path):
        if p.exists():
            p.unlink()
    run_config_path = cfg.run.write(work / "run_config.json")
    procs = Supervisor(work, STOP_ORDER)
    summary: dict = {}
    trigger: PartitionTrigger | None = None
    session_args: dict[str, list[str]] | None = None
    prefixes: dict[str, list[str]] = {}
    link_stats_path = work / "link_stats.json"
    try:
        if topo is not None:
            spec = {"link": asdict(cfg.link), "relays": topo.relays(), "stats": str(link_stats_path)}
            spec_path = work / "link_spec.json"
            spec_path.write_text(json.dumps(spec, indent=1))
            procs.start("links", CLI + ["link", "--spec", str(spec_path)])
            session_args = split_session_args(topo)
            clock_offsets = any(h.clock_offset_s for h in topo.hosts.values())
            prefixes = {s: topo.command_prefix(s, clock_offsets) for s in SERVICES}
            opened = zenoh.open(make_config(None, listen=["tcp/127.0.0.1:0"], connect=topo.tool_connect(),
                                            cfg=[SHARED_MEMORY_OFF], await_peers=False))
        elif cfg.secure:
            certs = security.CertPaths(cfg.certs_dir).check() if cfg.certs_dir is not None \
                else security.make_certs(work / "certs", force=True)
            endpoint = security.router_endpoint(port_base)
            procs.start("router", router_command(certs, port_base, rig))
            session_args = {name: security.client_args(certs, name, endpoint) for name in SERVICES}
            opened = open_behind_router(security.client_config(certs, "tool", endpoint, ROUTER_ATTEMPT_MS), procs)
            progress.say(f"router up on {endpoint}")
        else:
            opened = zenoh.open(make_config(None, port_base=port_base, await_peers=False))
        with opened as session:
            harness = Harness(session, rig, cfg.run.period_s, BaseEnvelope.for_scenario(sc))
            watcher = AliveWatcher(session, rig)
            try:
                for name, cmd in service_commands(run_config_path, port_base, rig, record_path, eval_path,
                                                  session_args).items():
                    procs.start(name, prefixes.get(name, []) + cmd)
                where = f"behind {endpoint}" if cfg.secure else f"ports {port_base}..{port_base + 2}"
                if topo is not None:
                    where = f"hosts {netns.NAME_PREFIX}{topo.run_id}-* on {topo.subnet}, {where}"
                progress.say(f"started {', '.join(SERVICES)} (rig {rig}, {where})")
                if topo is not None:
                    progress.say(f"tools from the root namespace: --rig {rig} {topo.tool_flags()}")
                t_start = time.monotonic()
                injector = FaultInjector(cfg.faults, procs, lambda: harness.t_sim_s)  # started once all are alive

                def check() -> None:
                    procs.check(harness.published_fault)

                try:
                    while not watcher.wait_alive(SERVICES, 0.2):
                        check()
                        if stop.is_set():
                            raise KeyboardInterrupt
                        if time.monotonic() - t_start > ALIVE_TIMEOUT_S:
                            raise RuntimeError(f"services not alive within {ALIVE_TIMEOUT_S:.0f} s: "
                                               f"missing {sorted(set(SERVICES) - watcher.alive())}")
                    progress.say(f"all services alive after {time.monotonic() - t_start:.2f} s")
                    pids = {name: c.proc.pid for name, c in procs.children.items()} | {"harness": None}
                    cpu_start = cpu.sample(pids)
                    if topo is not None and cfg.partition_at_s is not None:
                        trigger = PartitionTrigger(harness, cfg.partition_at_s, procs.children["links"].proc.pid)
                    with injector:
                        fallen, reason = wait_end(harness, check, stop, sc.max_duration_s, cfg.run.lockstep,
                                                  lambda st, worst: progress.phase(st.t_sim_s, st.phase,
                                                                                   float(st.rho[0]), worst))
                    cpu_end = cpu.sample(pids)
                except ChildExited as exc:  # the run ends with the why, in the summary and on stderr
                    log.error("%s", exc)
                    fallen, reason = False, exc.reason
                    cpu_start = cpu_end = None
                if trigger is not None:
                    trigger.close()
                progress.say(f"run ended ({reason}); stopping the services")
                router = query_statuses(session, rig, ("router",))["router"] if cfg.secure else {}
                statuses = query_statuses(session, rig, SERVICES)
                watcher.undeclare()  # nothing of ours decodes (takes the GIL) while the children are stopped
                harness.undeclare()
                procs.stop_all()  # the plant writes its evaluation record, the controller its record on exit
                if record_path.exists():
                    summary, arrays = build_summary(record_path, eval_path, harness, fallen)
                else:  # no controller record (a killed controller): what the harness saw itself
                    summary, arrays = {"completed": False, "fallen": fallen or harness.max_theta > THETA_FALLEN_RAD,
                                       "max_abs_theta_rad": harness.max_theta}, None
                summary["end"] = reason
                summary.update(status_fields(statuses))
                summary["host"] = host_verdict(summary, cfg.run)
                summary["cpu_cores"] = cpu.cpu_cores(cpu_start, cpu_end) if cpu_start is not None else None
                # wall time of the hand-over itself (all services alive to its end): lockstep's speed
                summary["handover_wall_s"] = round(cpu_end.t_s - cpu_start.t_s, 3) if cpu_start is not None else None
                if cfg.secure:  # a dead router has no status: the error instead
                    summary["security"] = router if "error" in router else security_facts(router)
                if cfg.faults:
                    summary["faults"] = injector.done
                    summary["controller_fault"] = statuses.get("controller", {}).get("last_fault")
                if topo is not None:
                    summary["hosts"] = hosts_facts(topo, cfg, trigger, link_stats_path)
                if cfg.out_dir is not None and arrays is not None:
                    from handover.tools.record import write_run

                    timing = asdict_shallow(ControllerRecord.load(record_path).timing)
                    write_run(Path(cfg.out_dir), arrays, summary, timing)
            finally:
                watcher.undeclare()
                harness.undeclare()
    finally:
        procs.stop_all()
        tmp.cleanup()
    return summary


STATUS_DEADLINE_S = 6.0
"""The summary's status query of each service is tried again (2 s a try) for up to this long."""
STATUS_TRY_S = 2.0
HOST_CAMERA_FPS_MIN = 0.95
"""The host kept up when the camera rendered at least this share of its rate (57 of 60 fps) ..."""
HOST_SLIPPED_MAX = 0.001
"""... the plant slipped at most this share of its 1 ms steps behind the wall clock ..."""
HOST_MISSES_MAX = 0.001
"""... and the controller missed at most this share of its deadlines (1 per 1,000 ticks)."""


def query_statuses(session: zenoh.Session, rig: str, names: tuple[str, ...],
                   deadline_s: float = STATUS_DEADLINE_S) -> dict[str, dict]:
    """Each process's status answer, each tried again until ``deadline_s``; ``{"error": ...}`` for one
    that never answered (a dead process has no status: the summary says so)."""
    statuses = {}
    for name in names:
        t_end = time.monotonic() + deadline_s
        while True:
            try:
                statuses[name] = query_status(session, name, rig, timeout_s=STATUS_TRY_S)
                break
            except Exception as exc:
                if time.monotonic() + STATUS_TRY_S > t_end:
                    statuses[name] = {"error": f"{exc} (tried for {deadline_s:g} s)"}
                    break
    return statuses


STATUS_SOURCES = {"plant_watchdog_events": ("plant",), "plant_slipped_steps": ("plant",),
                  "camera_fps": ("vision", "plant", "controller")}
"""The summary's status fields and the services whose statuses each is read from."""


def status_fields(statuses: dict[str, dict]) -> dict:
    """The summary's fields read from the services' statuses; every field is there, and one that no
    status gave is None with the why in ``unavailable`` (field -> the failed queries' errors)."""
    plant = statuses.get("plant", {})
    fields = {"rejected": {n: s.get("rejected_total") for n, s in statuses.items()},
              "plant_watchdog_events": plant.get("watchdog_events"), "plant_slipped_steps": plant.get("slipped_steps"),
              "camera_fps": camera_fps(statuses), "camera_fps_source": camera_fps_source(statuses)}
    unavailable = {}
    for field, names in STATUS_SOURCES.items():
        if fields[field] is None:
            unavailable[field] = "; ".join(statuses[n]["error"] for n in names if "error" in statuses.get(n, {})) \
                or f"not in the status of {' and '.join(names)}"
    for name, s in statuses.items():
        if "error" in s:
            unavailable[f"rejected.{name}"] = s["error"]
    if fields["camera_fps_source"] == "controller":
        unavailable["camera_fps.vision"] = statuses["vision"].get("error", "no frames in vision's status")
    fields["unavailable"] = unavailable
    return fields


def host_verdict(summary: dict, run: RunConfig) -> str:
    """``"ok"`` when the host kept up with the rig, else what fell short, e.g. ``"camera 17 fps of 60,
    plant slipped 943 steps, 30 deadline misses"`` (the thresholds: :data:`HOST_CAMERA_FPS_MIN`,
    :data:`HOST_SLIPPED_MAX`, :data:`HOST_MISSES_MAX`); a figure the summary lacks is named as such.
    Lockstep has no deadlines: ``"lockstep: not judged"``."""
    if run.lockstep:
        return "lockstep: not judged"
    rate = 1.0 / run.camera_period_s
    fps, slipped = summary.get("camera_fps"), summary.get("plant_slipped_steps")
    misses, ticks = summary.get("deadline_misses"), summary.get("controller_ticks") or 0
    t_s = (ticks + (summary.get("skipped_periods") or 0)) * run.period_s  # the periods run, computed or not
    short = []
    if fps is None:
        short.append("camera fps unavailable")
    elif fps < HOST_CAMERA_FPS_MIN * rate:
        short.append(f"camera {fps:.0f} fps of {rate:.0f}")
    if slipped is None:
        short.append("plant slipped steps unavailable")
    elif slipped > HOST_SLIPPED_MAX * max(t_s / PHYSICS_STEP_S, 1.0):
        short.append(f"plant slipped {slipped} steps")
    if misses is None:
        short.append("deadline misses unavailable")
    elif misses > HOST_MISSES_MAX * max(ticks, 1):
        short.append(f"{misses} deadline misses")
    return ", ".join(short) or "ok"


def hosts_facts(topo: netns.Topology, cfg: UpConfig, trigger: PartitionTrigger | None, stats_path: Path) -> dict:
    """The summary's ``hosts`` field of a split rig (see the module doc)."""
    try:
        stats = json.loads(stats_path.read_text())
    except (OSError, ValueError) as exc:
        stats = {"error": f"no relay figures: {exc}"}
    link = {"delay_ms": cfg.link.delay_ms, "jitter_ms": cfg.link.jitter_ms}
    if cfg.partition_at_s is not None:
        link["partition"] = {"for_s": cfg.link.partition_for_s, "mode": cfg.link.partition_mode,
                             **(trigger.facts() if trigger is not None else {"at_sim_s": cfg.partition_at_s})}
    return {"kind": "netns", **topo.as_dict(), "shared_memory": False, "link": link,
            "relays": stats.get("relays", stats)}


def open_behind_router(conf: zenoh.Config, procs: Supervisor) -> zenoh.Session:
    """Open a client session to the router that ``procs`` started, retrying while the router
    lives, for up to :data:`ALIVE_TIMEOUT_S`; :class:`ChildExited` if the router dies first,
    RuntimeError if it is alive but never accepts."""
    t_end = time.monotonic() + ALIVE_TIMEOUT_S
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            procs.check()
            if time.monotonic() > t_end:
                raise RuntimeError(f"the router did not accept the harness within {ALIVE_TIMEOUT_S:.0f} s: "
                                   f"{exc}") from None


def security_facts(router_status: dict) -> dict:
    """The summary's ``security`` field from the router's status answer (:mod:`handover.router`)."""
    return {k: router_status.get(k) for k in ("mtls", "acl", "default_permission", "acl_rules", "router")}


def camera_fps(statuses: dict[str, dict]) -> float | None:
    """Frames vision rendered per second of sim time: vision's ``frames`` over the plant's ``t_sim_s``;
    when vision did not answer, the tip estimates (one a frame) the controller received over its
    sim time instead (:func:`camera_fps_source` says which); None when neither can be had."""
    frames, t_sim_s = _camera_figures(statuses)
    return round(frames / t_sim_s, 2) if frames is not None and t_sim_s else None


def camera_fps_source(statuses: dict[str, dict]) -> str:
    """Where :func:`camera_fps` came from: ``"vision"``, ``"controller"`` (its received tip
    estimates, vision having not answered) or ``""`` (nowhere)."""
    if statuses.get("vision", {}).get("frames") is not None:
        return "vision"
    return "controller" if _camera_figures(statuses)[0] is not None else ""


def _camera_figures(statuses: dict[str, dict]) -> tuple[int | None, float | None]:
    """(frames, sim time s) from the statuses, each from the best status that has it."""
    vision, plant, ctl = (statuses.get(n, {}) for n in ("vision", "plant", "controller"))
    frames = vision.get("frames")
    if frames is None:
        frames = ctl.get("received", {}).get("tip_estimate")
    t_sim_s = plant.get("t_sim_s")
    if not t_sim_s and "k" in ctl and "period_s" in ctl.get("run", {}):
        t_sim_s = ctl["k"] * ctl["run"]["period_s"]
    return frames, t_sim_s


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p)
    p.add_argument("--out", type=Path, default=None, help="write run.npz, summary.json and the service logs to DIR")
    p.add_argument("--json", action="store_true", help="print the summary as one line of JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--port-base", type=int, default=None, help="loopback port of the plant (default: a free block)")
    p.add_argument("--rig", default=None, help="rig name (default: unique per run)")
    p.add_argument("--secure", action="store_true",
                   help="run behind 'handover router': mutual TLS, one certificate per process, the wiring "
                        "table's ACL (only a key's publisher may put on it)")
    p.add_argument("--certs", type=Path, default=None, metavar="DIR",
                   help="with --secure: certificates made by 'handover certs DIR' (default: made in the work dir)")
    p.add_argument("--fault", action="append", default=[], metavar="ACTION:SERVICE@T[+D]",
                   help="inject a fault at sim time T s: pause:vision@6+0.15 (SIGSTOP for D s), kill:controller@6, "
                        "restart:plant@6 (repeatable; see handover/faults.py)")
    g = p.add_argument_group("split across hosts (--hosts netns: root and iproute2 needed)")
    g.add_argument("--hosts", choices=("loopback", "netns"), default="loopback",
                   help="loopback: one host; netns: each service in a network and time namespace of its own, "
                        "every inter-host path through a relay that emulates the link (default loopback)")
    g.add_argument("--netns-subnet", default=netns.DEFAULT_SUBNET, metavar="CIDR",
                   help=f"the split rig takes a free /24 of it (default {netns.DEFAULT_SUBNET})")
    g.add_argument("--clock-offsets", default=None, metavar="P,V,C",
                   help="CLOCK_MONOTONIC offsets (s) of the plant's, vision's and controller's hosts "
                        f"(default {','.join(str(v) for v in netns.DEFAULT_OFFSETS_S.values())}; 0,0,0: "
                        "no time namespaces)")
    g.add_argument("--link-delay-ms", type=float, default=0.0, metavar="MS",
                   help="one-way delay of every inter-host path, each direction (default 0)")
    g.add_argument("--link-jitter-ms", type=float, default=0.0, metavar="MS",
                   help="each chunk's delay is drawn from delay +- jitter, never reordering (default 0)")
    g.add_argument("--partition-at", type=float, default=None, metavar="S",
                   help="start a partition of every inter-host path at this sim time (s)")
    g.add_argument("--partition-for", type=float, default=0.2, metavar="S",
                   help="with --partition-at: its length (s, default 0.2)")
    g.add_argument("--partition-mode", choices=("hold", "drop"), default="hold",
                   help="hold: bytes wait for the partition's end (TCP over a short partition); drop: "
                        "connections reset, new ones refused until its end (default hold)")


def split_settings(args: argparse.Namespace, seed: int) -> dict:
    """The ``UpConfig`` fields of ``--hosts netns`` and its flags; ConfigError for a flag without it or a bad value."""
    link_flags = {"--clock-offsets": args.clock_offsets is not None, "--link-delay-ms": args.link_delay_ms != 0.0,
                  "--link-jitter-ms": args.link_jitter_ms != 0.0, "--partition-at": args.partition_at is not None,
                  "--netns-subnet": args.netns_subnet != netns.DEFAULT_SUBNET}
    if args.hosts != "netns":
        given = [f for f, on in link_flags.items() if on]
        if given:
            raise ConfigError(f"{', '.join(given)} need --hosts netns")
        return {}
    if args.secure:
        raise ConfigError("--secure with --hosts netns is not supported (the router would need a host of its own)")
    offsets = None
    if args.clock_offsets is not None:
        try:
            values = [int(v) for v in args.clock_offsets.split(",")]
        except ValueError:
            values = []
        if len(values) != 3 or min(values) < 0:
            raise ConfigError(f"--clock-offsets {args.clock_offsets!r}: give three whole seconds >= 0, P,V,C")
        offsets = dict(zip(netns.DEFAULT_OFFSETS_S, values))
    if args.partition_at is not None and (args.partition_at < 0 or args.partition_for <= 0):
        raise ConfigError("--partition-at must be >= 0 and --partition-for > 0")
    try:
        link = LinkSpec(delay_ms=args.link_delay_ms, jitter_ms=args.link_jitter_ms,
                        partition_for_s=args.partition_for if args.partition_at is not None else 0.0,
                        partition_mode=args.partition_mode, seed=seed)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return {"hosts": "netns", "netns_subnet": args.netns_subnet, "clock_offsets_s": offsets, "link": link,
            "partition_at_s": args.partition_at}


def run(args: argparse.Namespace) -> int:
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out} exists and is not a directory")
    if args.port_base is not None and not 1024 <= args.port_base <= 65533:
        raise ConfigError(f"--port-base {args.port_base} out of range 1024..65533")
    if args.certs is not None and not args.secure:
        raise ConfigError("--certs DIR needs --secure")
    if args.certs is not None:
        security.CertPaths(args.certs).check()
    run_config = run_config_from_args(args)
    cfg = UpConfig(run=run_config, port_base=args.port_base, rig=args.rig, out_dir=args.out,
                   secure=args.secure, certs_dir=args.certs, faults=tuple(Fault.parse(f) for f in args.fault),
                   **split_settings(args, run_config.seed))
    logging.basicConfig(level=logging.WARNING if args.json else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    with stop_on_signals() as stop:
        try:
            summary = run_up(cfg, stop, Progress("handover up", enabled=not args.quiet))
        except RuntimeError as exc:  # NetnsUnavailable included: it says what is needed
            print(f"handover up: {exc}", file=sys.stderr)
            return 1
    if "host" in summary:
        print(f"handover up: host: {summary['host']}", file=sys.stderr)
    print(json.dumps(summary) if args.json else json.dumps(summary, indent=2))
    return 0 if summary.get("completed") else 1
