"""A multi-host rig on one machine: one network namespace (and time namespace) per service.

``handover up --hosts netns`` runs plant, vision and controller each in a network namespace of
its own, ``ho-<id>-<service>`` (``<id>`` = ``<pid>n<counter>`` of the ``up`` process), joined to the
root namespace by its own veth pair on its own /30 of one free /24 of ``subnet``
(:data:`DEFAULT_SUBNET`):

    host i (plant 0, vision 1, controller 2):  root side  a.b.c.(4i+1)/30   namespace side  a.b.c.(4i+2)/30

A namespace has its loopback and its /30 and no other route, so every inter-host byte goes through
the relays of :mod:`handover.hosts.link` in the root namespace; each service dials the relays of the
services before it (:meth:`Topology.service_connect`), the harness connects directly (not delayed),
a tool from anywhere (:meth:`Topology.tool_flags`). Every session has shared memory and multicast
scouting off, and each service runs in a time namespace with its own CLOCK_MONOTONIC offset
(:data:`DEFAULT_OFFSETS_S`).

:class:`SplitHosts` creates all this (root, ``ip`` and ``unshare``: :func:`unavailable_reason` says
what is missing) and always removes what it made (a context manager); :func:`remove_stale` removes
what a killed run left behind. The design and its reasons: docs/hosts.md.
"""

from __future__ import annotations

import ipaddress
import itertools
import json
import logging
import os
import random
import re
import shutil
import subprocess
from dataclasses import dataclass, field

from shared.processes import PRIMARY_CONTROLLER
from shared.session import SERVICE_PORT_OFFSET, SHARED_MEMORY_OFF

log = logging.getLogger("handover.hosts.netns")

DEFAULT_SUBNET = "10.231.0.0/16"
"""The /16 a split rig takes its /24 from; ``--netns-subnet`` changes it."""
DEFAULT_OFFSETS_S: dict[str, int] = {"plant": 0, "vision": 50, PRIMARY_CONTROLLER: 100}
"""CLOCK_MONOTONIC offset (s) of each host's time namespace: three clocks that disagree by far more
than any latency, so a cross-host clock comparison cannot pass unnoticed."""
NAME_PREFIX = "ho-"
_NS_RE = re.compile(r"^ho-(\d+)n(\d+)-(plant|vision|controller)$")
_VETH_RE = re.compile(r"^h(\d+)n(\d+)[pvc]$")
IP_TIMEOUT_S = 10.0
_counter = itertools.count()


class NetnsUnavailable(RuntimeError):
    """The split rig cannot be made here; the message says what is needed."""


def unavailable_reason(clock_offsets: bool = True) -> str:
    """Why a split rig cannot be made on this machine ("" when it can): root, ``ip``, and with
    ``clock_offsets`` ``unshare`` and time namespaces."""
    if os.geteuid() != 0:
        return "needs root (network namespaces and veth links: CAP_NET_ADMIN, CAP_SYS_ADMIN)"
    if shutil.which("ip") is None:
        return "needs iproute2's 'ip' on PATH (apt-get install iproute2)"
    if clock_offsets:
        if shutil.which("unshare") is None:
            return "needs util-linux's 'unshare' on PATH for the clock offsets (or --clock-offsets 0,0,0)"
        if not os.path.exists("/proc/self/ns/time"):
            return "needs time namespaces (Linux 5.6+) for the clock offsets (or --clock-offsets 0,0,0)"
    return ""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    cmd = ["ip", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=IP_TIMEOUT_S)
    if check and done.returncode != 0:
        raise NetnsUnavailable(f"'{' '.join(cmd)}' failed: {done.stderr.strip() or done.returncode}")
    return done


@dataclass(frozen=True)
class Host:
    """One service's host: its namespace, the veth's two addresses, its clock offset."""

    service: str
    namespace: str
    veth_root: str
    root_addr: str
    ns_addr: str
    port: int
    clock_offset_s: int

    def listen(self) -> str:
        """The endpoint the service listens on, in its namespace."""
        return f"tcp/{self.ns_addr}:{self.port}"


@dataclass(frozen=True)
class Topology:
    """The hosts of one split rig and how they reach each other (see the module doc); ``hosts`` in
    plant, vision, controller order."""

    run_id: str
    subnet: str
    hosts: dict[str, Host]

    def relay_endpoint(self, from_service: str, to_service: str) -> str:
        """Where ``from_service``'s host reaches ``to_service``: the relay on its own link's root side."""
        return f"tcp/{self.hosts[from_service].root_addr}:{self.hosts[to_service].port}"

    def service_connect(self, service: str) -> list[str]:
        """The relays ``service`` dials: those of the services before it (plant, vision, controller
        order). One dialler per pair: when both peers dial each other through a delayed link, their
        handshakes cross and zenoh can refuse both, again at every retry (seen at 5 ms one way: the
        plant and the controller never connected in 30 s, 59 attempts each)."""
        order = list(self.hosts)
        return [self.relay_endpoint(service, other) for other in order[: order.index(service)]]

    def peer_connect(self, service: str) -> list[str]:
        """Every other service, through ``service``'s host's relays (a tool in its namespace)."""
        return [self.relay_endpoint(service, other) for other in self.hosts if other != service]

    def tool_connect(self, namespace_of: str | None = None) -> list[str]:
        """The endpoints a tool connects to: from the root namespace (None) every service directly,
        from ``namespace_of``'s namespace its own service directly and the others through the relays."""
        if namespace_of is None:
            return [h.listen() for h in self.hosts.values()]
        return [self.hosts[namespace_of].listen(), *self.peer_connect(namespace_of)]

    def relays(self) -> list[dict]:
        """The relay specs of :func:`handover.hosts.link.serve`: one per ordered pair of hosts."""
        out = []
        for a, b in itertools.permutations(self.hosts, 2):
            ha, hb = self.hosts[a], self.hosts[b]
            out.append({"name": f"{a}->{b}", "listen": [ha.root_addr, hb.port], "target": [hb.ns_addr, hb.port]})
        return out

    def command_prefix(self, service: str, clock_offsets: bool = True) -> list[str]:
        """Run a command on ``service``'s host: its network namespace and (``clock_offsets``) a time
        namespace with its CLOCK_MONOTONIC offset."""
        h = self.hosts[service]
        prefix = ["ip", "netns", "exec", h.namespace]
        if clock_offsets:
            prefix += ["unshare", "--time", "--monotonic", str(h.clock_offset_s)]
        return prefix

    def tool_flags(self, namespace_of: str | None = None) -> str:
        """The session flags of a tool (``handover keys|echo|hz|record|status``) run from the root
        namespace (None) or, under ``ip netns exec``, from ``namespace_of``'s."""
        return " ".join([*(f"--connect {e}" for e in self.tool_connect(namespace_of)), f"--cfg {SHARED_MEMORY_OFF}"])

    def as_dict(self) -> dict:
        return {
            "run_id": self.run_id,
            "subnet": self.subnet,
            "tool_flags": {"root": self.tool_flags(), **{s: self.tool_flags(s) for s in self.hosts}},
            "hosts": {
                s: {
                    "namespace": h.namespace,
                    "address": h.ns_addr,
                    "root_side": h.root_addr,
                    "listen": h.listen(),
                    "connect": self.service_connect(s),
                    "clock_offset_s": h.clock_offset_s,
                }
                for s, h in self.hosts.items()
            },
        }


def _used_root_addresses() -> set[ipaddress.IPv4Address]:
    done = _ip("-j", "addr", "show")
    out = set()
    for link in json.loads(done.stdout or "[]"):
        for a in link.get("addr_info", []):
            if a.get("family") == "inet":
                out.add(ipaddress.IPv4Address(a["local"]))
    return out


def plan(
    port_base: int,
    subnet: str = DEFAULT_SUBNET,
    offsets_s: dict[str, int] | None = None,
    rng: random.Random | None = None,
) -> Topology:
    """A topology on a /24 of ``subnet`` that no root-namespace address uses (needs ``ip``)."""
    try:
        net = ipaddress.IPv4Network(subnet)
    except ValueError as exc:
        raise NetnsUnavailable(f"--netns-subnet {subnet!r}: {exc}") from None
    if net.prefixlen > 24:
        raise NetnsUnavailable(f"--netns-subnet {subnet}: give a /24 or larger (it holds one /24 per run)")
    offsets_s = DEFAULT_OFFSETS_S if offsets_s is None else offsets_s
    used = _used_root_addresses()
    blocks = list(net.subnets(new_prefix=24))
    (rng or random.Random(os.getpid() ^ id(blocks))).shuffle(blocks)
    block = next((b for b in blocks if not any(a in b for a in used)), None)
    if block is None:
        raise NetnsUnavailable(f"no free /24 left in {subnet}")
    run_id = f"{os.getpid()}n{next(_counter)}"
    hosts = {}
    for i, service in enumerate(SERVICE_PORT_OFFSET):
        base = int(block.network_address) + 4 * i
        hosts[service] = Host(
            service,
            f"{NAME_PREFIX}{run_id}-{service}",
            f"h{run_id}{service[0]}",
            str(ipaddress.IPv4Address(base + 1)),
            str(ipaddress.IPv4Address(base + 2)),
            port_base + SERVICE_PORT_OFFSET[service],
            int(offsets_s[service]),
        )
    return Topology(run_id, str(block), hosts)


@dataclass
class SplitHosts:
    """Creates the namespaces and links of ``topology`` on enter, removes them on exit (always)."""

    topology: Topology
    made: list[str] = field(default_factory=list)
    """Namespaces and root-side veths created so far (what :meth:`remove` deletes)."""

    def create(self) -> None:
        for h in self.topology.hosts.values():
            _ip("netns", "add", h.namespace)
            self.made.append(f"netns:{h.namespace}")
            _ip("link", "add", h.veth_root, "type", "veth", "peer", "name", "eth0", "netns", h.namespace)
            self.made.append(f"link:{h.veth_root}")
            _ip("addr", "add", f"{h.root_addr}/30", "dev", h.veth_root)
            _ip("link", "set", h.veth_root, "up")
            _ip("-n", h.namespace, "addr", "add", f"{h.ns_addr}/30", "dev", "eth0")
            _ip("-n", h.namespace, "link", "set", "eth0", "up")
            _ip("-n", h.namespace, "link", "set", "lo", "up")
        log.info(
            "split rig %s on %s: %s",
            self.topology.run_id,
            self.topology.subnet,
            ", ".join(f"{h.service} {h.ns_addr}" for h in self.topology.hosts.values()),
        )

    def remove(self) -> list[str]:
        """Delete what was made (latest first); returns what could not be deleted (logged)."""
        failed = []
        while self.made:
            kind, name = self.made.pop().split(":", 1)
            done = _ip("netns", "del", name, check=False) if kind == "netns" else _ip("link", "del", name, check=False)
            if done.returncode != 0 and not (kind == "link" and "Cannot find device" in done.stderr):
                failed.append(f"{kind} {name}: {done.stderr.strip()}")  # a veth goes with its namespace
        for f in failed:
            log.error("could not remove %s", f)
        return failed

    def __enter__(self) -> SplitHosts:
        reason = unavailable_reason(clock_offsets=False)
        if reason:
            raise NetnsUnavailable(f"--hosts netns {reason}")
        try:
            self.create()
        except BaseException:
            self.remove()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def existing() -> tuple[list[str], list[str]]:
    """Namespaces and root-side veths of split rigs (of any run, live or not)."""
    names = [ln.split()[0] for ln in _ip("netns", "list").stdout.splitlines() if ln.strip()]
    links = [link["ifname"] for link in json.loads(_ip("-j", "link", "show").stdout or "[]")]
    return [n for n in names if _NS_RE.match(n)], [link for link in links if _VETH_RE.match(link)]


def remove_stale() -> list[str]:
    """Remove the namespaces and veths of split rigs whose ``up`` process is gone; returns their names."""
    removed = []
    for n in existing()[0]:
        ns = _NS_RE.match(n)  # existing() keeps only matching names
        if ns and not _pid_alive(int(ns.group(1))) and _ip("netns", "del", n, check=False).returncode == 0:
            removed.append(n)
    for link in existing()[1]:
        veth = _VETH_RE.match(link)
        if veth and not _pid_alive(int(veth.group(1))) and _ip("link", "del", link, check=False).returncode == 0:
            removed.append(link)
    if removed:
        log.warning("removed what killed split rigs left behind: %s", ", ".join(removed))
    return removed
