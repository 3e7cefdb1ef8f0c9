"""The standard Zenoh session options of every service and tool, defined once.

Flags (as in the zenoh-python examples): ``--mode``, ``--connect``, ``--listen``,
``--config FILE.json5``, ``--cfg KEY:JSON5``, ``--[no-]multicast-scouting``, plus
``--port-base`` (the embedded default topology), ``--[no-]lowlatency`` and ``--rig``
(the key prefix ``handover/<rig>/``; read it as ``args.rig``).

Layering, later wins: embedded default (or ``--config`` file instead of it), then
``--mode``/``--connect``/``--listen`` (each replaces the corresponding list), then
``--lowlatency``, then every ``--cfg`` in order, then the multicast scouting switch.

Embedded default topology, no router, loopback only, multicast scouting off: every service
listens on ``port_base + offset`` (plant +0, vision +1, controller +2, a standby controller +3:
:data:`STANDBY_PORT_OFFSET`) and connects to the others, retried in the background; a tool listens
on an ephemeral port and connects to all. Zenoh's QoS is on in every process, so that each link
has a queue per priority: off (which zenoh's low-latency transport requires, ``--lowlatency``, an
opt-in), zenoh 1.10 stops a link's droppable samples for good after its first congestion drop
(:data:`QOS_OFF_HAZARD`). Low latency is refused for a process whose keys carry camera frames
(:func:`check_frame_transport`: a low-latency link drops every message above one 64 KiB batch). The
reasons and the measurements: docs/configuration.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import random
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from shared import keys as _keys
from shared.errors import ConfigError
from shared.keys import DEFAULT_RIG_NAME
from shared.processes import PRIMARY_CONTROLLER, STANDBY_CONTROLLER

log = logging.getLogger("handover.session")

DEFAULT_PORT_BASE = 7447
"""Loopback port of the plant; vision and controller use the next two."""

LOOPBACK_HOST = "127.0.0.1"

SERVICE_PORT_OFFSET: dict[str, int] = {"plant": 0, "vision": 1, PRIMARY_CONTROLLER: 2}
"""Offset of each service's listening port from the port base."""

STANDBY_PORT_OFFSET = 3
"""Offset of the standby controller's listening port (``handover controller --as standby``, with
``handover up --standby``): it connects to the three services' ports; they do not dial it (most runs
have no standby), the link it opens serves both ways, and the others learn its port by gossip."""

QOS_OFF_HAZARD = (
    "zenoh's QoS is off (the low-latency transport needs it off): with zenoh 1.10 a link without QoS "
    "stops every droppable sample for good after its first congestion drop (one slow or stopped "
    "subscriber at its other end is enough), so a stream can go silent for the rest of the run "
    "(docs/configuration.md)"
)
"""Why a session with QoS off is warned about. Measured here (bench/bench_stalled_subscriber.py): a
subscriber stopped for 1.5 s never again receives a drop-congestion stream over a link without QoS, and
resumes at once over one with QoS (tests/test_session_qos.py keeps the second). Read in zenoh's
source (``io/zenoh-transport/src/common/pipeline.rs``): without QoS a dropped push marks the
congestion flag of ``Priority::DEFAULT``, while the transmit side clears the flag of the priority of
the queue it pulled from, index 0, so the flag stays set and every later droppable push is dropped
at once."""

SHARED_MEMORY_OFF = "transport/shared_memory/enabled:false"
"""A ``--cfg`` item: no shared memory. Zenoh passes large messages between processes of one host
through ``/dev/shm``, which network namespaces share, so a rig split across namespaces
(``handover up --hosts netns``) turns it off in every session to send every byte over its links."""

DROP_AT_ONCE_JSON5 = "{wait_before_drop: 0, max_wait_before_drop_fragments: 0}"
"""Embedded default: a droppable put finds its link's queue full and is dropped at once, never waits
(zenoh's default waits up to 1 ms, and 50 ms for a message of several fragments)."""

QUEUE_SIZE_JSON5 = (
    "{control: 16, real_time: 16, interactive_high: 16, interactive_low: 16, data_high: 16, data: 16, "
    "data_low: 16, background: 16}"
)
"""Embedded default: a link's transmit queue holds 16 batches per priority (zenoh's most; its default
is 2). An express put is a batch of its own, and the rig's publishers put several at once every
period (the plant its period's readings and both arms' grip statuses, a controller both arms'
torques), so with 2 batches and no wait (:data:`DROP_AT_ONCE_JSON5`) every put after the second is
dropped whenever the link's transmit thread has not run in between: on one CPU, always.
``bench/bench_burst.py``, 4 puts every 3 ms: 50 % arrive with 2 batches (0 whole periods, one CPU and
two), 100 % with 16. Batches are allocated when first needed (zenoh's ``lazy`` allocation)."""

MODES = ("peer", "client", "router")
CONNECT_RETRY_JSON5 = "{period_init_ms: 100, period_max_ms: 500, period_increase_factor: 2}"
"""Embedded default: retry a connection to a process that is not up yet every 0.1 s, backing off
to 0.5 s (zenoh's default is 1 s to 4 s, so a harness started before the services heard them up
to ~2 s after they were up; a refused loopback connect costs microseconds)."""


@dataclass(frozen=True)
class Endpoints:
    """Listen and connect endpoint lists of one process in the embedded default topology."""

    listen: tuple[str, ...]
    connect: tuple[str, ...]


def service_endpoint(service: str, port_base: int = DEFAULT_PORT_BASE, host: str = LOOPBACK_HOST) -> str:
    """The well-known ``tcp/<host>:<port>`` endpoint ``service`` listens on (the standby's:
    :data:`STANDBY_PORT_OFFSET`)."""
    offset = STANDBY_PORT_OFFSET if service == STANDBY_CONTROLLER else SERVICE_PORT_OFFSET.get(service)
    if offset is None:
        raise ConfigError(f"unknown service {service!r}; known: {', '.join(SERVICE_PORT_OFFSET)}, standby")
    return f"tcp/{host}:{port_base + offset}"


def default_endpoints(service: str | None, port_base: int = DEFAULT_PORT_BASE, host: str = LOOPBACK_HOST) -> Endpoints:
    """Embedded default endpoints for ``service`` (None: a tool on an ephemeral port)."""
    if not 1 <= port_base <= 65535 - max(SERVICE_PORT_OFFSET.values()):
        raise ConfigError(f"--port-base {port_base} out of range")
    others = tuple(service_endpoint(s, port_base, host) for s in SERVICE_PORT_OFFSET if s != service)
    if service is None:
        return Endpoints(listen=(f"tcp/{host}:0",), connect=others)
    return Endpoints(listen=(service_endpoint(service, port_base, host),), connect=others)


def add_session_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the standard Zenoh session flags to ``parser`` (one argument group)."""
    g = parser.add_argument_group("zenoh session")
    g.add_argument("--mode", "-m", choices=MODES, help="zenoh session mode (default: peer)")
    g.add_argument(
        "--connect",
        "-e",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; replaces the default list)",
    )
    g.add_argument(
        "--listen",
        "-l",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; replaces the default list)",
    )
    g.add_argument(
        "--config", "-c", metavar="FILE", help="zenoh JSON5 config file, used instead of the embedded default"
    )
    g.add_argument(
        "--cfg",
        action="append",
        metavar="KEY:JSON5",
        default=[],
        help="insert one config value, e.g. 'transport/unicast/lowlatency:true' (repeatable)",
    )
    g.add_argument(
        "--multicast-scouting",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="multicast scouting (default: off; the embedded default uses explicit loopback endpoints)",
    )
    g.add_argument(
        "--lowlatency",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="low-latency unicast transport, QoS off, no fragmentation (default: off; with QoS off "
        "a stream can stop for good after one congestion drop, see docs/configuration.md)",
    )
    g.add_argument(
        "--rig",
        default=DEFAULT_RIG_NAME,
        help=f"rig name, the second key chunk handover/<rig>/... (default {DEFAULT_RIG_NAME})",
    )
    g.add_argument(
        "--port-base",
        type=int,
        default=DEFAULT_PORT_BASE,
        help=f"loopback port of the plant in the embedded default; vision +1, controller +2 "
        f"(default {DEFAULT_PORT_BASE})",
    )


def _insert(conf: zenoh.Config, key: str, value_json5: str, origin: str) -> None:
    try:
        conf.insert_json5(key, value_json5)
    except zenoh.ZError as exc:
        raise ConfigError(f"{origin}: cannot set {key!r} to {value_json5!r}: {str(exc).splitlines()[0]}") from None


def parse_cfg_item(item: str) -> tuple[str, str]:
    """Split ``KEY:JSON5`` at the first colon; ConfigError if either side is empty."""
    key, sep, value = item.partition(":")
    if not sep or not key.strip() or not value.strip():
        raise ConfigError(f"--cfg {item!r}: expected KEY:JSON5, e.g. 'scouting/multicast/enabled:false'")
    return key.strip(), value.strip()


def set_lowlatency(conf: zenoh.Config, enabled: bool, origin: str = "--lowlatency") -> None:
    """Switch the low-latency transport (it requires QoS off, so QoS follows the opposite value)."""
    _insert(conf, "transport/unicast/lowlatency", json.dumps(enabled), origin)
    _insert(conf, "transport/unicast/qos/enabled", json.dumps(not enabled), origin)


FRAME_MESSAGE = "CameraFrame"
"""The message the low-latency transport cannot carry (230 kB at 320x240 rgb8, above one 64 KiB batch)."""


def lowlatency_requested(conf: zenoh.Config) -> bool:
    """Whether ``conf`` asks for the low-latency unicast transport (whatever set it)."""
    return bool(json.loads(conf.get_json("transport/unicast/lowlatency")))


def frame_rows_of(process: str) -> list[str]:
    """The wiring rows carrying camera frames that ``process`` publishes or subscribes."""
    return [
        r.name
        for r in _keys.WIRING
        if r.message == FRAME_MESSAGE and (r.publisher == process or process in r.subscribers)
    ]


def check_frame_transport(conf: zenoh.Config, process: str | None, key_exprs: tuple[str, ...] | list[str] = ()) -> None:
    """Refuse (ConfigError) a low-latency ``conf`` for a process whose traffic includes camera frames:
    a service (or tool name) of the wiring table that publishes or subscribes a frame row, or a tool
    whose ``key_exprs`` intersect a frame key of any rig. Low-latency links do not fragment, so a
    frame is dropped silently: the subscriber would simply never see one."""
    if not lowlatency_requested(conf):
        return
    carried = frame_rows_of(process) if process is not None else []
    frame_keys = [r.pattern.format(rig="*") for r in _keys.WIRING if r.message == FRAME_MESSAGE]
    for k in key_exprs:
        carried += [f for f in frame_keys if zenoh.KeyExpr(str(k)).intersects(zenoh.KeyExpr(f))]
    if carried:
        raise ConfigError(
            f"{process or 'this tool'} asks for the low-latency transport (--lowlatency, or "
            f"transport/unicast/lowlatency in --config/--cfg), but its traffic includes camera frames "
            f"({', '.join(dict.fromkeys(carried))}): low-latency links do not fragment and silently drop every "
            f"message above one 64 KiB batch, and a 320x240 rgb8 frame is 230 kB. Use --no-lowlatency "
            f"(the default for every process but the plant and the controller)."
        )


def make_config(
    service: str | None = None,
    *,
    port_base: int = DEFAULT_PORT_BASE,
    mode: str | None = None,
    listen: list[str] | tuple[str, ...] | None = None,
    connect: list[str] | tuple[str, ...] | None = None,
    config_file: str | None = None,
    cfg: list[str] | tuple[str, ...] = (),
    multicast_scouting: bool = False,
    lowlatency: bool | None = None,
    await_peers: bool | None = None,
    key_exprs: tuple[str, ...] | list[str] = (),
) -> zenoh.Config:
    """Build a zenoh.Config by the layering in the module docstring. Raises ConfigError.

    ``await_peers`` (embedded default only): ``zenoh.open`` waits up to zenoh's scouting delay
    (500 ms) for the connections to the other processes. None: yes for a tool (it queries a live
    rig right away), no for a service (it waits on matching or liveliness anyway, and at start-up
    its peers are not up yet, so the wait is always the full 500 ms).

    ``key_exprs``: what a tool subscribes to; with the service's own rows, what
    :func:`check_frame_transport` holds against a low-latency request."""
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"--config {config_file}: no such file")
        try:
            conf = zenoh.Config.from_json5(path.read_text())
        except zenoh.ZError as exc:
            raise ConfigError(f"--config {config_file}: invalid JSON5 or zenoh config: {exc}") from None
    else:
        conf = zenoh.Config()
        ends = default_endpoints(service, port_base)
        _insert(conf, "mode", '"peer"', "embedded default")
        _insert(conf, "listen/endpoints", json.dumps(list(ends.listen)), "embedded default")
        _insert(conf, "connect/endpoints", json.dumps(list(ends.connect)), "embedded default")
        _insert(conf, "connect/retry", CONNECT_RETRY_JSON5, "embedded default")
        _insert(conf, "transport/link/tx/queue/congestion_control/drop", DROP_AT_ONCE_JSON5, "embedded default")
        _insert(conf, "transport/link/tx/queue/size", QUEUE_SIZE_JSON5, "embedded default")
        if lowlatency is None:
            lowlatency = False  # QoS on: see QOS_OFF_HAZARD
        if not (service is None if await_peers is None else await_peers):
            _insert(conf, "scouting/delay", "0", "embedded default")
    if mode is not None:
        if mode not in MODES:
            raise ConfigError(f"--mode {mode!r}: expected one of {MODES}")
        _insert(conf, "mode", json.dumps(mode), "--mode")
    if listen:
        _insert(conf, "listen/endpoints", json.dumps(list(listen)), "--listen")
    if connect:
        _insert(conf, "connect/endpoints", json.dumps(list(connect)), "--connect")
    if lowlatency is not None:
        set_lowlatency(conf, lowlatency)
    for item in cfg:
        key, value = parse_cfg_item(item)
        _insert(conf, key, value, f"--cfg {item!r}")
    _insert(conf, "scouting/multicast/enabled", json.dumps(bool(multicast_scouting)), "--multicast-scouting")
    check_frame_transport(conf, service, key_exprs)
    if not qos_enabled(conf):
        log.warning("%s: %s", service or "tool", QOS_OFF_HAZARD)
    return conf


def qos_enabled(conf: zenoh.Config) -> bool:
    """Whether ``conf`` keeps zenoh's QoS on (a queue per priority on each link; zenoh's default)."""
    return bool(json.loads(conf.get_json("transport/unicast/qos/enabled")))


def config_from_args(
    args: argparse.Namespace, service: str | None = None, key_exprs: tuple[str, ...] | list[str] = ()
) -> zenoh.Config:
    """The zenoh.Config for parsed ``args`` (from :func:`add_session_arguments`) of ``service`` (a
    tool: None, with the ``key_exprs`` it subscribes to)."""
    return make_config(
        service,
        port_base=args.port_base,
        mode=args.mode,
        listen=args.listen,
        connect=args.connect,
        config_file=args.config,
        cfg=args.cfg,
        multicast_scouting=args.multicast_scouting,
        lowlatency=args.lowlatency,
        key_exprs=key_exprs,
    )


def config_summary(conf: zenoh.Config) -> dict[str, object]:
    """The settings that matter for the rig, read back from ``conf`` (for status answers and logs)."""
    keys = {
        "mode": "mode",
        "listen": "listen/endpoints",
        "connect": "connect/endpoints",
        "multicast_scouting": "scouting/multicast/enabled",
        "lowlatency": "transport/unicast/lowlatency",
        "qos": "transport/unicast/qos/enabled",
    }
    return {name: json.loads(conf.get_json(path)) for name, path in keys.items()}


EPHEMERAL_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
"""Linux's range of ephemeral (outgoing source) ports."""
LOWEST_CHOSEN_PORT = 20000


def _ephemeral_low(default: int = 32768) -> int:
    """The lowest ephemeral port of this kernel (``default`` where the file is not there)."""
    try:
        return int(EPHEMERAL_RANGE_FILE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return default


def free_port_block(n: int = len(SERVICE_PORT_OFFSET), host: str = "127.0.0.1", attempts: int = 200) -> int:
    """A base port such that ``base .. base+n-1`` are free on ``host`` now, below the kernel's
    ephemeral range. A listening port inside that range can be taken before its service binds it:
    a peer that dials ``127.0.0.1:P`` while nothing listens there may get ``P`` itself as its
    source port (a TCP self-connection), and the service then fails with "Address already in use"
    (seen in CI: the plant dialled the controller's port first)."""
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    high = min(60000, _ephemeral_low())
    if high - n <= LOWEST_CHOSEN_PORT:
        raise ConfigError(f"no room for {n} ports between {LOWEST_CHOSEN_PORT} and the ephemeral range at {high}")
    for _ in range(attempts):
        base = rng.randrange(LOWEST_CHOSEN_PORT, high - n)
        socks = []
        try:
            for p in range(base, base + n):
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind((host, p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise ConfigError(f"no block of {n} free ports found on {host}")
