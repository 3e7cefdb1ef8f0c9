"""The topologies of ``handover up``: loopback, secured behind a router, split across hosts.

:mod:`handover.live.up` runs one shared path (files, supervisor, harness, services, the hand-over, the
summary); what differs between topologies is said by a :class:`Topology`:

* :class:`Loopback` (the default): one host, the services as loopback peers (the embedded default
  session); no extra child, no prefix, the tools a loopback peer; no summary facts.
* :class:`Secure` (``--secure``): ``handover router`` (mutual TLS, the wiring table's ACL) started first;
  the services and the tools its TLS clients, one certificate each (the tools' session retried while the
  router lives); the summary gains ``security``.
* :class:`Netns` (``--hosts netns``): the namespaces and veths made before anything starts
  (:class:`handover.hosts.netns.SplitHosts`) and removed after everything stopped; ``links`` (the relays of
  :mod:`handover.hosts.link`) started first; each service on its namespace address, dialling relays, no shared
  memory, under ``ip netns exec ...`` and ``unshare --time ...``; the tools in the root namespace reach
  every service directly; the partition started on time; the summary gains ``hosts``.

The lifecycle, driven by :func:`handover.live.up.run_up` (every step always paired with its cleanup):
:func:`for_config` (checks and plans: nothing is made yet), :meth:`Topology.made` (a context that
makes what the run needs and always removes it), :meth:`Topology.start` (extra children, under the
run's supervisor, which stops them on every path), :meth:`Topology.open_session`,
:meth:`Topology.service_session_args` and :meth:`Topology.command_prefix` for each service,
:meth:`Topology.run_started` once all are alive, :meth:`Topology.close` (idempotent; on every path),
then :meth:`Topology.facts` from the statuses of :attr:`Topology.status_of`.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from handover.hosts import netns
from handover.hosts.router import refusals_in_log
from handover.live.supervisor import Supervisor
from shared import security
from shared.processes import PRIMARY_CONTROLLER
from shared.processes import STANDBY_CONTROLLER as STANDBY
from shared.session import (
    LOOPBACK_HOST,
    SHARED_MEMORY_OFF,
    STANDBY_PORT_OFFSET,
    default_endpoints,
    free_port_block,
    make_config,
)

if TYPE_CHECKING:
    from handover.live.harness import Harness
    from handover.live.up_config import UpConfig

CLI = [sys.executable, "-m", "handover.cli"]
"""How a child of ``handover up`` runs a ``handover`` command: this interpreter, this checkout."""
ALIVE_TIMEOUT_S = 60.0
"""How long the services (and a secured run's router) may take to come up (model building, EGL start-up)."""
ROUTER_ATTEMPT_MS = 500
"""A secured harness retries its connection to the router this often, checking the router still lives."""

Say = Callable[[str], None]
"""A progress line (:meth:`handover.progress.Progress.say`)."""


class Topology:
    """What one topology adds to the shared path of ``handover up`` (see the module doc); this base
    adds nothing, and each subclass overrides what it needs. ``port_base``: the plant's port."""

    kind = "loopback"
    status_of: tuple[str, ...] = ()
    """Processes besides the services whose status the summary reads (:meth:`facts`)."""
    standby = False
    """Whether the run has the standby controller (:func:`for_config` sets it from ``run.standby``)."""

    def __init__(self, port_base: int) -> None:
        self.port_base = port_base

    def made(self) -> contextlib.AbstractContextManager[object]:
        """A context that makes what the run needs before anything starts and removes it on exit, always."""
        return contextlib.nullcontext()

    def start(self, procs: Supervisor, work: Path, rig: str, say: Say) -> None:
        """Start the extra children under ``procs`` (which stops them on every path); files go to ``work``."""

    def open_session(self, procs: Supervisor, say: Say) -> zenoh.Session:
        """The tools' session (the harness, the status queries); ``procs`` checks the children meanwhile.
        With the standby, it dials the standby's port too."""
        connect = None
        if self.standby:
            connect = [*default_endpoints(None, self.port_base).connect, standby_endpoint(self.port_base)]
        return zenoh.open(make_config(None, port_base=self.port_base, connect=connect, await_peers=False))

    def service_session_args(self, service: str) -> list[str]:
        """Extra session flags of ``service`` on its command line: none for the core services (the
        embedded default); the standby listens on :data:`STANDBY_PORT_OFFSET` and dials the three core
        services."""
        if service != STANDBY:
            return []
        connect = default_endpoints(None, self.port_base).connect
        return [
            "--listen",
            standby_endpoint(self.port_base),
            *(a for e in connect for a in ("--connect", e)),
        ]

    def command_prefix(self, service: str) -> list[str]:
        """What ``service``'s command line runs under (e.g. ``ip netns exec ...``)."""
        return []

    def where(self) -> str:
        """Where the services run, for the progress line."""
        return f"ports {self.port_base}..{self.port_base + 2}"

    def notes(self, rig: str) -> list[str]:
        """Progress lines said after the services started."""
        return []

    def run_started(self, harness: Harness, procs: Supervisor) -> None:
        """Called once every service is alive, the hand-over about to run."""

    def close(self) -> None:
        """End what :meth:`run_started` began; idempotent, called on every path."""

    def facts(self, statuses: dict[str, dict]) -> dict[str, Any]:
        """The summary's fields of this topology, from the statuses of :attr:`status_of`."""
        return {}


class Loopback(Topology):
    """One host: the three services as loopback peers (the embedded default session)."""


class Secure(Topology):
    """Behind ``handover router`` (mutual TLS, the wiring table's ACL) on ``tls/localhost:<port_base>``:
    the router is started first, the harness and the services are its TLS clients, one certificate each."""

    kind = "secure"
    status_of = ("router",)

    def __init__(self, port_base: int, certs_dir: Path | None) -> None:
        super().__init__(port_base)
        self.certs_dir = certs_dir
        self.endpoint = security.router_endpoint(port_base)
        self.certs: security.CertPaths | None = None
        self.router_log: Path | None = None

    def start(self, procs: Supervisor, work: Path, rig: str, say: Say) -> None:
        self.certs = (
            security.CertPaths(self.certs_dir).check()
            if self.certs_dir is not None
            else security.make_certs(work / "certs", force=True)
        )
        procs.start("router", router_command(self.certs, self.port_base, rig))
        self.router_log = work / "router.log"

    def open_session(self, procs: Supervisor, say: Say) -> zenoh.Session:
        session = open_behind_router(
            security.client_config(self._certs(), "tool", self.endpoint, ROUTER_ATTEMPT_MS), procs
        )
        say(f"router up on {self.endpoint}")
        return session

    def service_session_args(self, service: str) -> list[str]:
        return security.client_args(self._certs(), service, self.endpoint)

    def where(self) -> str:
        return f"behind {self.endpoint}"

    def facts(self, statuses: dict[str, dict]) -> dict[str, Any]:
        """``security``: the router's read-back of its config (or the error of its status query: a dead
        router has no status) and ``refused``, the messages its ACL refused, counted in its log."""
        router = statuses.get("router", {"error": "router status not asked"})
        facts = router if "error" in router else security_facts(router)
        refused = None if self.router_log is None else refusals_in_log(self.router_log)
        return {"security": {**facts, "refused": refused, "refused_counted_in": str(self.router_log)}}

    def _certs(self) -> security.CertPaths:
        if self.certs is None:
            raise RuntimeError("the secured topology's certificates are made in start()")
        return self.certs


class Netns(Topology):
    """Each service in a network and a time namespace of its own, every inter-host path through the
    relays of ``handover link`` (:mod:`handover.hosts.netns`, :mod:`handover.hosts.link`); the harness stays in the
    root namespace and reaches every service directly. ``hosts``: the planned namespaces."""

    kind = "netns"

    def __init__(self, cfg: UpConfig, hosts: netns.Topology, port_base: int) -> None:
        super().__init__(port_base)
        self.cfg = cfg
        self.hosts = hosts
        self.trigger: PartitionTrigger | None = None
        self.stats_path: Path | None = None

    def made(self) -> contextlib.AbstractContextManager[object]:
        return netns.SplitHosts(self.hosts)

    @property
    def clock_offsets(self) -> bool:
        """Whether the services run in time namespaces (some host's offset is not 0)."""
        return any(h.clock_offset_s for h in self.hosts.hosts.values())

    def start(self, procs: Supervisor, work: Path, rig: str, say: Say) -> None:
        self.stats_path = work / "link_stats.json"
        spec = {"link": asdict(self.cfg.link), "relays": self.hosts.relays(), "stats": str(self.stats_path)}
        spec_path = work / "link_spec.json"
        spec_path.write_text(json.dumps(spec, indent=1))
        procs.start("links", [*CLI, "link", "--spec", str(spec_path)])

    def open_session(self, procs: Supervisor, say: Say) -> zenoh.Session:
        return zenoh.open(
            make_config(
                None,
                listen=["tcp/127.0.0.1:0"],
                connect=[*self.hosts.tool_connect(), *([self._standby_listen()] if self.standby else [])],
                cfg=[SHARED_MEMORY_OFF],
                await_peers=False,
            )
        )

    def service_session_args(self, service: str) -> list[str]:
        """The service's namespace address, the relays it dials (the plant none: an explicit empty list,
        not the embedded default's loopback peers), no shared memory. The standby runs on the
        controller's host: its own port there, the controller's relays and the controller directly."""
        if service == STANDBY:
            h = self.hosts.hosts[PRIMARY_CONTROLLER]
            listen = self._standby_listen()
            connect = [*self.hosts.service_connect(PRIMARY_CONTROLLER), h.listen()]
        else:
            listen, connect = self.hosts.hosts[service].listen(), self.hosts.service_connect(service)
        return ["--listen", listen, "--cfg", f"connect/endpoints:{json.dumps(connect)}", "--cfg", SHARED_MEMORY_OFF]

    def _standby_listen(self) -> str:
        return standby_endpoint(self.port_base, self.hosts.hosts[PRIMARY_CONTROLLER].ns_addr)

    def command_prefix(self, service: str) -> list[str]:
        """The service's host (the standby: the controller's)."""
        return self.hosts.command_prefix(PRIMARY_CONTROLLER if service == STANDBY else service, self.clock_offsets)

    def where(self) -> str:
        return f"hosts {netns.NAME_PREFIX}{self.hosts.run_id}-* on {self.hosts.subnet}, {super().where()}"

    def notes(self, rig: str) -> list[str]:
        return [f"tools from the root namespace: --rig {rig} {self.hosts.tool_flags()}"]

    def run_started(self, harness: Harness, procs: Supervisor) -> None:
        if self.cfg.partition_at_s is not None:
            self.trigger = PartitionTrigger(harness, self.cfg.partition_at_s, procs.children["links"].proc.pid)

    def close(self) -> None:
        if self.trigger is not None:
            self.trigger.close()

    def facts(self, statuses: dict[str, dict]) -> dict[str, Any]:
        return {"hosts": hosts_facts(self.hosts, self.cfg, self.trigger, self.stats_path)}


def for_config(cfg: UpConfig) -> Topology:
    """The topology of ``cfg``, planned but nothing made yet; for ``netns``, :class:`netns.NetnsUnavailable`
    (what is needed) before anything happens, and what killed split rigs left behind removed first."""
    topo = _planned(cfg)
    topo.standby = cfg.run.standby
    return topo


def _planned(cfg: UpConfig) -> Topology:
    """The topology of ``cfg`` (see :func:`for_config`); the port block holds the standby's port too."""
    n_ports = STANDBY_PORT_OFFSET + 1 if cfg.run.standby else STANDBY_PORT_OFFSET
    port_base = cfg.port_base
    if cfg.hosts == "netns":
        offsets = cfg.clock_offsets_s if cfg.clock_offsets_s is not None else netns.DEFAULT_OFFSETS_S
        reason = netns.unavailable_reason(clock_offsets=any(offsets.values()))
        if reason:
            raise netns.NetnsUnavailable(f"--hosts netns {reason}")
        netns.remove_stale()
        port_base = port_base if port_base is not None else free_port_block(n_ports)
        return Netns(cfg, netns.plan(port_base, cfg.netns_subnet, offsets), port_base)
    port_base = port_base if port_base is not None else free_port_block(n_ports)
    return Secure(port_base, cfg.certs_dir) if cfg.secure else Loopback(port_base)


def standby_endpoint(port_base: int, host: str = LOOPBACK_HOST) -> str:
    """Where the standby controller listens: ``tcp/<host>:<port_base + STANDBY_PORT_OFFSET>``."""
    return f"tcp/{host}:{port_base + STANDBY_PORT_OFFSET}"


def router_command(certs: security.CertPaths, port: int, rig: str) -> list[str]:
    """The command line of ``handover router`` for a secured run on ``tls/localhost:<port>``."""
    return [*CLI, "router", "--certs", str(certs.dir), "--port-base", str(port), "--rig", rig]


def open_behind_router(conf: zenoh.Config, procs: Supervisor) -> zenoh.Session:
    """Open a client session to the router that ``procs`` started, retrying while the router
    lives, for up to :data:`ALIVE_TIMEOUT_S`; :class:`~handover.live.supervisor.ChildExited` if the router
    dies first, RuntimeError if it is alive but never accepts."""
    t_end = time.monotonic() + ALIVE_TIMEOUT_S
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            procs.check()
            if time.monotonic() > t_end:
                raise RuntimeError(
                    f"the router did not accept the harness within {ALIVE_TIMEOUT_S:.0f} s: {exc}"
                ) from None


def security_facts(router_status: dict) -> dict:
    """The summary's ``security`` field from the router's status answer (:mod:`handover.hosts.router`)."""
    return {k: router_status.get(k) for k in ("mtls", "acl", "default_permission", "acl_rules", "router")}


class PartitionTrigger:
    """Starts the relays' partition (SIGUSR1 to ``handover link``, process ``pid``) once the plant's sim
    time as the harness reads it (:meth:`Harness.sim_time_now`) reaches ``at_s``; polls every
    :data:`POLL_S` on a thread of its own."""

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
            t = self.harness.sim_time_now()
            if t >= self.at_s:
                try:
                    os.kill(self.pid, signal.SIGUSR1)
                except ProcessLookupError:  # the relays died: the supervisor's check ends the run
                    return
                self.started_sim_s = round(t, 4)
                self.started_wall_s = round(time.monotonic() - self._t0, 3)
                return

    def close(self) -> None:
        """Stop polling; bounded (the stopping path never waits without end); idempotent."""
        self.stop.set()
        self.thread.join(10 * self.POLL_S + 1.0)

    def facts(self) -> dict:
        return {
            "at_sim_s": self.at_s,
            "started_at_sim_s": self.started_sim_s,
            "started_wall_s_after_alive": self.started_wall_s,
        }


def hosts_facts(
    hosts: netns.Topology, cfg: UpConfig, trigger: PartitionTrigger | None, stats_path: Path | None
) -> dict:
    """The summary's ``hosts`` field of a split rig: the topology (namespaces, addresses, endpoints, clock
    offsets), the link settings, the partition as it happened and each relay's measured figures."""
    try:
        if stats_path is None:
            raise OSError("the relays were never started")
        stats = json.loads(stats_path.read_text())
    except (OSError, ValueError) as exc:
        stats = {"error": f"no relay figures: {exc}"}
    link: dict[str, Any] = {"delay_ms": cfg.link.delay_ms, "jitter_ms": cfg.link.jitter_ms}
    if cfg.partition_at_s is not None:
        link["partition"] = {
            "for_s": cfg.link.partition_for_s,
            "mode": cfg.link.partition_mode,
            **(trigger.facts() if trigger is not None else {"at_sim_s": cfg.partition_at_s}),
        }
    return {
        "kind": "netns",
        **hosts.as_dict(),
        "shared_memory": False,
        "link": link,
        "relays": stats.get("relays", stats),
    }


__all__ = ["ALIVE_TIMEOUT_S", "CLI", "Loopback", "Netns", "PartitionTrigger", "Secure", "Topology", "for_config"]
