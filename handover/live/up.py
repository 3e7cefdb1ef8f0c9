"""``handover up``: the three services as separate processes on loopback, and the evaluation harness.

This process, a Zenoh *tool*, picks a free block of loopback ports (or takes ``--port-base``),
declares the :class:`~handover.live.harness.Harness` subscribers *before* it starts anything, then
starts ``handover plant``, ``handover vision`` and ``handover controller`` under a
:class:`~handover.live.supervisor.Supervisor` and waits for their liveliness tokens; the plant is
started with ``--await-harness``, so the run begins only once the harness hears the ground truth.

The run ends at the controller's phase ``done``, a fall or the base leaving its envelope, a service's
exit (``end`` = "<service> exited with code <n>: <reason>"), or the scenario's time budget
(:func:`handover.live.harness.wait_end`). Every started process is stopped on every path, Ctrl-C
included, within a bound (:mod:`handover.live.supervisor`).

Summary: :func:`handover.live.harness.build_summary` joins the controller's record with the ground
truth, and this module adds the services' status figures (``end``, ``rejected``,
``plant_watchdog_events``, ``plant_slipped_steps``, ``camera_fps``, ``host``: :func:`host_verdict`,
``cpu_cores``: :mod:`handover.cpu`). What differs between the topologies (``--secure``, ``--hosts
netns``, ``--standby``: the extra children, the session flags, the summary's extra fields) is said by
a topology object of :mod:`handover.live.topology`; :func:`run_up` runs one shared path for all.
Each topology and the fields it adds: docs/architecture.md, "`handover up` by topology".
Progress (:class:`~handover.progress.Progress`, on stderr unless ``--quiet``): the services started,
all alive, one line per controller phase change, the end.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from handover import cpu
from handover.hosts import netns
from handover.hosts.link import LinkSpec
from handover.live import topology
from handover.live.faults import Fault, FaultInjector, check_faults
from handover.live.harness import BaseEnvelope, Harness, build_summary, standby_summary, wait_end
from handover.live.supervisor import ChildExited, Supervisor
from handover.live.topology import ALIVE_TIMEOUT_S, CLI
from handover.live.up_config import UpConfig
from handover.metrics import THETA_FALLEN_RAD
from handover.progress import Progress
from shared import security
from shared.config import PHYSICS_STEP_S, RunConfig, add_run_arguments, run_config_from_args
from shared.errors import ConfigError
from shared.messages import Authority
from shared.processes import CONTROLLERS, PRIMARY_CONTROLLER, STANDBY_CONTROLLER, rig_services
from shared.records import ControllerRecord, asdict_shallow
from shared.rt import ZENOH_THREAD_PREFIXES, threads_to_fifo
from shared.service_io import AliveWatcher, query_status, stop_on_signals

__all__ = ["THETA_FALLEN_RAD", "UpConfig", "add_arguments", "run", "run_up", "service_commands"]

log = logging.getLogger("handover.live.up")

STOP_ORDER = (*CONTROLLERS, "vision", "plant")
"""The controllers first (the plant's watchdog or lockstep then holds), vision, the plant last."""
HARNESS_PRIORITY = 50
"""SCHED_FIFO of the tools' session's Zenoh threads in a real-time run, when granted (below the
services' 60-80): at normal priority, on a saturated host, the harness's ground truth fell behind the
plant, and with it the sim time faults are timed by."""


def service_commands(
    run_config_path: Path,
    port_base: int,
    rig: str,
    record_path: Path,
    eval_path: Path,
    session_args: dict[str, list[str]] | None = None,
    standby_record_path: Path | None = None,
) -> dict[str, list[str]]:
    """The command line of each service for this run: every run setting comes from the one file
    ``run_config_path`` (:meth:`RunConfig.write`), so none is re-listed here. ``session_args``:
    extra session flags per service (the topology's, :meth:`handover.live.topology.Topology.service_session_args`).
    ``standby_record_path`` given (``--standby``): the standby too, ``handover controller --as standby``
    writing its own record there."""
    common = ["--port-base", str(port_base), "--rig", rig, "--run-config", str(run_config_path)]
    extra = session_args or {}
    cmds = {
        "plant": [*CLI, "plant", *common, "--await-harness", "--eval-record", str(eval_path), *extra.get("plant", [])],
        "vision": [*CLI, "vision", *common, *extra.get("vision", [])],
        PRIMARY_CONTROLLER: [
            *CLI,
            "controller",
            *common,
            "--record",
            str(record_path),
            *extra.get(PRIMARY_CONTROLLER, []),
        ],
    }
    if standby_record_path is not None:
        standby = ["--as", STANDBY_CONTROLLER, *common, "--record", str(standby_record_path)]
        cmds[STANDBY_CONTROLLER] = [*CLI, "controller", *standby, *extra.get(STANDBY_CONTROLLER, [])]
    return cmds


@dataclass(frozen=True)
class RunFiles:
    """Where one run's files go: ``work`` (the service logs too), the controller's record, the plant's
    evaluation record, the run configuration every service reads, the standby's record (``--standby``)."""

    work: Path
    record: Path
    eval: Path
    run_config: Path
    standby_record: Path

    @classmethod
    def prepare(cls, work: Path, run: RunConfig) -> RunFiles:
        """Make ``work``, remove an earlier run's records, write ``run``'s configuration."""
        work.mkdir(parents=True, exist_ok=True)
        files = cls(
            work,
            work / "controller_record.npz",
            work / "plant_eval.npz",
            work / "run_config.json",
            work / "standby_record.npz",
        )
        for p in (files.record, files.eval, files.standby_record):
            if p.exists():
                p.unlink()
        run.write(files.run_config)
        return files


@dataclass(frozen=True)
class RunEnd:
    """How the hand-over ended: ``fallen``, ``reason`` (the summary's ``end``), the CPU samples
    (start, end) from all services alive to the end of the hand-over (None when a service exited)."""

    fallen: bool
    reason: str
    cpu: tuple[cpu.CpuSample, cpu.CpuSample] | None = None


def run_up(cfg: UpConfig, stop: threading.Event | None = None, progress: Progress | None = None) -> dict:
    """Start the services, run the hand-over, stop everything; return the summary (see module doc).
    ``progress`` None: no progress lines. The topology (:mod:`handover.live.topology`) is made before
    anything starts and removed after everything stopped, on every path."""
    topo = topology.for_config(cfg)
    with topo.made():
        return _run_up(cfg, topo, stop or threading.Event(), progress or Progress("handover up", enabled=False))


def _run_up(cfg: UpConfig, topo: topology.Topology, stop: threading.Event, progress: Progress) -> dict:
    """The shared path of every topology: files, the supervisor (which stops every child on every
    path), the topology's children and the tools' session, then :func:`_run_in_session`."""
    rig = cfg.rig or f"up{os.getpid()}x{time.monotonic_ns() % 10**9}"
    tmp = tempfile.TemporaryDirectory(prefix="handover-up-")
    files = RunFiles.prepare(Path(cfg.out_dir) if cfg.out_dir is not None else Path(tmp.name), cfg.run)
    procs = Supervisor(files.work, STOP_ORDER)
    try:
        topo.start(procs, files.work, rig, progress.say)
        with topo.open_session(procs, progress.say) as session:
            if cfg.run.realtime and not cfg.run.lockstep:
                threads_to_fifo(HARNESS_PRIORITY, ZENOH_THREAD_PREFIXES)  # refused: stays as it is
            return _run_in_session(cfg, topo, session, procs, files, rig, stop, progress)
    finally:
        topo.close()
        procs.stop_all()
        tmp.cleanup()


def _run_in_session(
    cfg: UpConfig,
    topo: topology.Topology,
    session: zenoh.Session,
    procs: Supervisor,
    files: RunFiles,
    rig: str,
    stop: threading.Event,
    progress: Progress,
) -> dict:
    """Declare the harness, start the services, run the hand-over, stop the services, build the summary."""
    names = rig_services(cfg.run.standby)
    controllers = tuple(n for n in CONTROLLERS if n in names)
    harness = Harness(
        session,
        rig,
        cfg.run.period_s,
        BaseEnvelope.for_scenario(cfg.run.scenario_spec),
        controllers,
        realtime=cfg.run.realtime and not cfg.run.lockstep,
        track_tips=cfg.run.scenario == "relay",
    )
    watcher = AliveWatcher(session, rig)
    try:
        sessions = {name: topo.service_session_args(name) for name in names}
        standby_record = files.standby_record if cfg.run.standby else None
        for name, cmd in service_commands(
            files.run_config, topo.port_base, rig, files.record, files.eval, sessions, standby_record
        ).items():
            procs.start(name, topo.command_prefix(name) + cmd)
        progress.say(f"started {', '.join(names)} (rig {rig}, {topo.where()})")
        for note in topo.notes(rig):
            progress.say(note)
        injector = FaultInjector(cfg.faults, procs, harness.sim_time_now, harness.leader)  # once all are alive
        end = _run_handover(cfg, topo, harness, watcher, procs, injector, stop, progress)
        topo.close()
        progress.say(f"run ended ({end.reason}); stopping the services")
        # the rig's streams to the harness stop first, so that the status replies do not queue behind
        # them on the harness's link (a secured run: all of it through the router; under load the
        # replies timed out); what the harness received stays
        harness.undeclare()
        extra = query_statuses(session, rig, topo.status_of)
        statuses = query_statuses(session, rig, names)
        watcher.undeclare()  # nothing of ours decodes (takes the GIL) while the children are stopped
        if cfg.run.standby:  # the one that stands by first: stopping the leader first made a failover to it
            leader = harness.leader()
            procs.stop_order = (*(c for c in controllers if c != leader), leader, *STOP_ORDER[2:])
        procs.stop_all()  # the plant writes its evaluation record, the controller its record on exit
        summary, arrays = _summary(cfg, files, harness, end, statuses)
        if cfg.faults:
            summary["faults"] = injector.done
            for c in controllers:
                summary[f"{c}_fault"] = statuses.get(c, {}).get("last_fault")
        summary.update(topo.facts(extra))
        if cfg.out_dir is not None and arrays is not None:
            authority = harness.authority_changes if cfg.run.standby else []
            _write_run_files(cfg.out_dir, cfg.run, files, arrays, summary, authority)
        return summary
    finally:
        watcher.undeclare()
        harness.undeclare()


def _run_handover(
    cfg: UpConfig,
    topo: topology.Topology,
    harness: Harness,
    watcher: AliveWatcher,
    procs: Supervisor,
    injector: FaultInjector,
    stop: threading.Event,
    progress: Progress,
) -> RunEnd:
    """Wait for every service's liveliness, then run the hand-over to its end (:func:`handover.live.harness.wait_end`);
    a service that exits ends it with its reason (:class:`ChildExited`, also logged), but for a
    controller the other one covers once the run is under way (:func:`spare_controller`)."""
    t_start = time.monotonic()
    names = rig_services(cfg.run.standby)
    spare = spare_controller(procs) if cfg.run.standby else None

    def check() -> None:  # once all are alive: a controller the other covers may exit (--standby)
        procs.check(harness.published_fault, spare)

    try:
        while not watcher.wait_alive(names, 0.2):
            procs.check(harness.published_fault)
            if stop.is_set():
                raise KeyboardInterrupt
            if time.monotonic() - t_start > ALIVE_TIMEOUT_S:
                raise RuntimeError(
                    f"services not alive within {ALIVE_TIMEOUT_S:.0f} s: missing {sorted(set(names) - watcher.alive())}"
                )
        progress.say(f"all services alive after {time.monotonic() - t_start:.2f} s")
        pids = {name: c.proc.pid for name, c in procs.children.items()} | {"harness": None}
        cpu_start = cpu.sample(pids)
        topo.run_started(harness, procs)
        with injector:
            fallen, reason = wait_end(
                harness,
                check,
                stop,
                cfg.run.scenario_spec.max_duration_s,
                cfg.run.lockstep,
                lambda st, worst: progress.phase(st.t_sim_s, st.phase, float(st.rho[0]), worst),
            )
        return RunEnd(fallen, reason, (cpu_start, cpu.sample(pids)))
    except ChildExited as exc:  # the run ends with the why, in the summary and on stderr
        log.error("%s", exc)
        return RunEnd(False, exc.reason)


def spare_controller(procs: Supervisor) -> Callable[[str], bool]:
    """With a standby: whether child ``name``'s exit leaves the run going (:meth:`Supervisor.check`):
    a controller's, while another controller still runs (a failover gives it all authority; the
    plant's watchdog is the last line). The plant's, vision's or the last controller's exit ends it."""

    def spare(name: str) -> bool:
        others = [procs.children[c] for c in CONTROLLERS if c != name and c in procs.children]
        return name in CONTROLLERS and any(c.running() for c in others)

    return spare


def _summary(
    cfg: UpConfig, files: RunFiles, harness: Harness, end: RunEnd, statuses: dict[str, dict]
) -> tuple[dict, dict | None]:
    """The summary's fields every topology has, and the per-tick arrays (None without a controller
    record); with the standby, who commanded when (:func:`handover.live.harness.standby_summary`)."""
    controller, record = summary_record(files, harness)
    if record.exists():
        summary, arrays = build_summary(record, files.eval, harness, end.fallen, controller)
    else:  # no controller record (a killed controller): what the harness saw itself
        summary, arrays = (
            {
                "completed": False,
                "fallen": end.fallen or harness.max_theta > THETA_FALLEN_RAD,
                "max_abs_theta_rad": harness.max_theta,
            },
            None,
        )
    summary["end"] = end.reason
    if cfg.run.standby:
        summary.update(standby_summary(files.eval, harness, arrays, statuses.get("plant", {}), controller))
    summary.update(status_fields(statuses))
    summary["host"] = host_verdict(summary, cfg.run)
    summary["cpu_cores"] = cpu.cpu_cores(*end.cpu) if end.cpu is not None else None
    # wall time of the hand-over itself (all services alive to its end): lockstep's speed
    summary["handover_wall_s"] = round(end.cpu[1].t_s - end.cpu[0].t_s, 3) if end.cpu is not None else None
    return summary, arrays


def summary_record(files: RunFiles, harness: Harness) -> tuple[str, Path]:
    """Whose record the summary is built from: the controller that led at the end
    (:meth:`Harness.leader`) when its record is there, else the first controller's that is (a
    killed controller writes none), else the primary's (missing)."""
    paths = {PRIMARY_CONTROLLER: files.record, STANDBY_CONTROLLER: files.standby_record}
    order = [harness.leader(), *(c for c in harness.controllers if c != harness.leader())]
    for c in order:
        if c in paths and paths[c].exists():
            return c, paths[c]
    return harness.controllers[0], files.record


def _write_run_files(
    out_dir: Path, run: RunConfig, files: RunFiles, arrays: dict, summary: dict, authority: list[Authority]
) -> None:
    """``--out DIR``: run.npz, run.mcap (with the run configuration, the controllers' timing and, with
    the standby, the Authority changes the harness heard) and summary.json
    (:func:`handover.tools.mcap.writer.write_run`)."""
    from handover.tools.mcap.writer import write_run

    timings = {
        c: asdict_shallow(ControllerRecord.load(p).timing)
        for c, p in ((PRIMARY_CONTROLLER, files.record), (STANDBY_CONTROLLER, files.standby_record))
        if p.exists()
    }
    controller = summary.get("summary_from", PRIMARY_CONTROLLER)  # whose record the arrays are
    write_run(
        Path(out_dir),
        arrays,
        summary,
        run,
        timings.get(PRIMARY_CONTROLLER),
        timings.get(STANDBY_CONTROLLER),
        authority,
        controller,
    )


STATUS_DEADLINE_S = 6.0
"""The summary's status query of each service is tried again (2 s a try) for up to this long."""
STATUS_TRY_S = 2.0
HOST_CAMERA_FPS_MIN = 0.95
"""The host kept up when the camera rendered at least this share of its rate (57 of 60 fps) ..."""
HOST_SLIPPED_MAX = 0.001
"""... the plant slipped at most this share of its 1 ms steps behind the wall clock ..."""
HOST_MISSES_MAX = 0.001
"""... and the controller missed at most this share of its deadlines (1 per 1,000 ticks)."""


def query_statuses(
    session: zenoh.Session, rig: str, names: tuple[str, ...], deadline_s: float = STATUS_DEADLINE_S
) -> dict[str, dict]:
    """Each process's status answer, each tried again until ``deadline_s``; ``{"error": ...}`` for one
    that never answered (a dead process has no status: the summary says so)."""
    statuses = {}
    for name in names:
        t_end = time.monotonic() + deadline_s
        while True:
            try:
                statuses[name] = query_status(session, name, rig, timeout_s=STATUS_TRY_S)
                break
            except Exception as exc:  # noqa: BLE001 - any failure to answer is the status's verdict
                if time.monotonic() + STATUS_TRY_S > t_end:
                    statuses[name] = {"error": f"{exc} (tried for {deadline_s:g} s)"}
                    break
    return statuses


STATUS_SOURCES = {
    "plant_watchdog_events": ("plant",),
    "plant_slipped_steps": ("plant",),
    "camera_fps": ("vision", "plant", PRIMARY_CONTROLLER),
}
"""The summary's status fields and the services whose statuses each is read from."""


def status_fields(statuses: dict[str, dict]) -> dict:
    """The summary's fields read from the services' statuses; every field is there, and one that no
    status gave is None with the why in ``unavailable`` (field -> the failed queries' errors)."""
    plant = statuses.get("plant", {})
    fields = {
        "rejected": {n: s.get("rejected_total") for n, s in statuses.items()},
        "plant_watchdog_events": plant.get("watchdog_events"),
        "plant_slipped_steps": plant.get("slipped_steps"),
        "camera_fps": camera_fps(statuses),
        "camera_fps_source": camera_fps_source(statuses),
    }
    unavailable = {}
    for field, names in STATUS_SOURCES.items():
        if fields[field] is None:
            unavailable[field] = (
                "; ".join(statuses[n]["error"] for n in names if "error" in statuses.get(n, {}))
                or f"not in the status of {' and '.join(names)}"
            )
    for name, s in statuses.items():
        if "error" in s:
            unavailable[f"rejected.{name}"] = s["error"]
    if fields["camera_fps_source"] == PRIMARY_CONTROLLER:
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


def camera_fps(statuses: dict[str, dict]) -> float | None:
    """Frames vision rendered per second of sim time: vision's ``frames_running`` (of a scene after
    ``t_0``: not those of the scene of ``t_0`` it renders while the plant waits to start, ~100 when the
    relay's certificate takes the controller 4 s) over the plant's ``t_sim_s``; when vision did not
    answer, the tip estimates (one a frame, the waiting ones among them) the controller received over
    its sim time instead (:func:`camera_fps_source` says which); None when neither can be had."""
    frames, t_sim_s = _camera_figures(statuses)
    return round(frames / t_sim_s, 2) if frames is not None and t_sim_s else None


def camera_fps_source(statuses: dict[str, dict]) -> str:
    """Where :func:`camera_fps` came from: ``"vision"``, ``"controller"`` (its received tip
    estimates, vision having not answered) or ``""`` (nowhere)."""
    if statuses.get("vision", {}).get("frames_running") is not None:
        return "vision"
    return PRIMARY_CONTROLLER if _camera_figures(statuses)[0] is not None else ""


def _camera_figures(statuses: dict[str, dict]) -> tuple[int | None, float | None]:
    """(frames, sim time s) from the statuses, each from the best status that has it."""
    vision, plant, ctl = (statuses.get(n, {}) for n in ("vision", "plant", PRIMARY_CONTROLLER))
    frames = vision.get("frames_running")
    if frames is None:
        frames = ctl.get("received", {}).get("tip_estimate")
    t_sim_s = plant.get("t_sim_s")
    if not t_sim_s and "k" in ctl and "period_s" in ctl.get("run", {}):
        t_sim_s = ctl["k"] * ctl["run"]["period_s"]
    return frames, t_sim_s


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``handover up``: the run configuration's, the run's files and output, the
    topology (``--secure``, ``--hosts netns`` and its link), the faults."""
    add_run_arguments(p)
    p.add_argument("--out", type=Path, default=None, help="write run.npz, summary.json and the service logs to DIR")
    p.add_argument("--json", action="store_true", help="print the summary as one line of JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--port-base", type=int, default=None, help="loopback port of the plant (default: a free block)")
    p.add_argument("--rig", default=None, help="rig name (default: unique per run)")
    p.add_argument(
        "--secure",
        action="store_true",
        help="run behind 'handover router': mutual TLS, one certificate per process, the wiring "
        "table's ACL (only a key's publisher may put on it)",
    )
    p.add_argument(
        "--certs",
        type=Path,
        default=None,
        metavar="DIR",
        help="with --secure: certificates made by 'handover certs DIR' (default: made in the work dir)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="ACTION:SERVICE@T[+D]",
        help="inject a fault at sim time T s: pause:vision@6+0.15 (SIGSTOP for D s), kill:controller@6, "
        "restart:plant@6; with --standby also on standby, and a controller's kill or pause does not end "
        "the run (repeatable; see handover/live/faults.py)",
    )
    _add_hosts_arguments(p.add_argument_group("split across hosts (--hosts netns: root and iproute2 needed)"))


def _add_hosts_arguments(g: argparse._ArgumentGroup) -> None:
    """The flags of ``--hosts netns`` (:func:`split_settings` reads them)."""
    g.add_argument(
        "--hosts",
        choices=("loopback", "netns"),
        default="loopback",
        help="loopback: one host; netns: each service in a network and time namespace of its own, "
        "every inter-host path through a relay that emulates the link (default loopback)",
    )
    g.add_argument(
        "--netns-subnet",
        default=netns.DEFAULT_SUBNET,
        metavar="CIDR",
        help=f"the split rig takes a free /24 of it (default {netns.DEFAULT_SUBNET})",
    )
    g.add_argument(
        "--clock-offsets",
        default=None,
        metavar="P,V,C",
        help="CLOCK_MONOTONIC offsets (s) of the plant's, vision's and controller's hosts "
        f"(default {','.join(str(v) for v in netns.DEFAULT_OFFSETS_S.values())}; 0,0,0: "
        "no time namespaces)",
    )
    g.add_argument(
        "--link-delay-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="one-way delay of every inter-host path, each direction (default 0)",
    )
    g.add_argument(
        "--link-jitter-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="each chunk's delay is drawn from delay +- jitter, never reordering (default 0)",
    )
    g.add_argument(
        "--partition-at",
        type=float,
        default=None,
        metavar="S",
        help="start a partition of every inter-host path at this sim time (s)",
    )
    g.add_argument(
        "--partition-for", type=float, default=0.2, metavar="S", help="with --partition-at: its length (s, default 0.2)"
    )
    g.add_argument(
        "--partition-mode",
        choices=("hold", "drop"),
        default="hold",
        help="hold: bytes wait for the partition's end (TCP over a short partition); drop: "
        "connections reset, new ones refused until its end (default hold)",
    )


def split_settings(args: argparse.Namespace, seed: int) -> dict:
    """The ``UpConfig`` fields of ``--hosts netns`` and its flags; ConfigError for a flag without it or a bad value."""
    link_flags = {
        "--clock-offsets": args.clock_offsets is not None,
        "--link-delay-ms": args.link_delay_ms != 0.0,
        "--link-jitter-ms": args.link_jitter_ms != 0.0,
        "--partition-at": args.partition_at is not None,
        "--netns-subnet": args.netns_subnet != netns.DEFAULT_SUBNET,
    }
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
        link = LinkSpec(
            delay_ms=args.link_delay_ms,
            jitter_ms=args.link_jitter_ms,
            partition_for_s=args.partition_for if args.partition_at is not None else 0.0,
            partition_mode=args.partition_mode,
            seed=seed,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return {
        "hosts": "netns",
        "netns_subnet": args.netns_subnet,
        "clock_offsets_s": offsets,
        "link": link,
        "partition_at_s": args.partition_at,
    }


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
    cfg = UpConfig(
        run=run_config,
        port_base=args.port_base,
        rig=args.rig,
        out_dir=args.out,
        secure=args.secure,
        certs_dir=args.certs,
        faults=check_faults(tuple(Fault.parse(f) for f in args.fault), run_config.standby),
        **split_settings(args, run_config.seed),
    )
    logging.basicConfig(
        level=logging.WARNING if args.json else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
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
