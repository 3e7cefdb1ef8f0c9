"""``handover router``: the rig's Zenoh router with mutual TLS and the wiring table's ACL.

A zenoh-python session in ``mode: "router"`` (``zenohd`` is not installable here) listening on
``tls/localhost:<port>`` only (default port: ``--port-base``), demanding a client certificate
signed by the rig's CA, enforcing :func:`shared.security.acl_json` for ``--rig`` (default deny;
a put on a key reaches the rig only from the identity the wiring table names as its publisher,
a liveliness token or a status queryable and its replies only from the process whose key it is).
The services and tools connect to it in ``mode: "client"`` (:func:`shared.security.client_cfg_items`).

It answers ``handover/<rig>/router/status`` with its mode, endpoints and whether mTLS and the
ACL are on (read back from the config the session was opened with) and declares
``handover/<rig>/router/alive`` once listening; it runs until SIGTERM/SIGINT.

What the ACL refused is measured, not read back: Zenoh's interceptor chain logs one line
(:data:`REFUSAL_LINE`) for every message an interceptor drops, and the only interceptor of this
router is the ACL, so the router logs at :data:`LOG_FILTER` (those lines and errors, nothing per
message that passes) and :func:`refusals_in_log` counts them in its log file (``handover up
--secure`` puts the count in the summary's ``security.refused``).

Every message of the control loop (joint states one way, torques the other) now passes through
this process, so its Zenoh threads ask for SCHED_FIFO like the services' (:func:`shared.rt.enter_realtime`,
``RouterConfig.rt_priority``): at normal priority, on a busy 2-core machine, the relay waited
behind everything else and the joint-to-torque round trip grew a tail of tens of milliseconds.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import threading
from dataclasses import dataclass
from pathlib import Path

import zenoh

from shared import security
from shared.errors import ConfigError
from shared.rt import enter_realtime
from shared.service_io import Presence, setup_logging, stop_on_signals
from shared.session import add_session_arguments, config_summary, make_config

NAME = "router"
RT_PRIORITY = 75
"""Between the plant's (70) and the controller's (80): the router relays both ways."""
REFUSAL_LINE = "zenoh::net::routing::interceptor: Msg intercepted!"
"""What Zenoh (1.x, ``zenoh::net::routing::interceptor`` at trace level) logs for each message an
interceptor dropped: here, each message the ACL refused (a put, a declaration, a query or reply)."""
_ANSI_COLOUR = re.compile(rb"\x1b\[[0-9;]*m")
"""Zenoh's log colours its fields even into a file."""
LOG_FILTER = "error,zenoh::net::routing::interceptor=trace,zenoh::net::routing::interceptor::access_control=off"
"""The router's Zenoh log filter (``RUST_LOG`` overrides it): errors, and one :data:`REFUSAL_LINE` per
refused message; the ACL's own per-decision trace (several lines per message that passes) off."""


@dataclass(frozen=True)
class RouterConfig:
    """What the router serves: the rig whose keys its ACL names."""

    rig: str
    rt_priority: int | None = RT_PRIORITY
    """SCHED_FIFO priority of the router's threads; None: normal scheduling."""


def security_summary(conf: zenoh.Config) -> dict[str, object]:
    """``{"mtls", "acl", "default_permission", "acl_rules", "router"}`` read back from a router's ``conf``."""
    acl = json.loads(conf.get_json("access_control"))
    listen = json.loads(conf.get_json("listen/endpoints"))
    return {
        "mtls": bool(json.loads(conf.get_json("transport/link/tls/enable_mtls"))),
        "acl": bool(acl.get("enabled")),
        "default_permission": acl.get("default_permission"),
        "acl_rules": len(acl.get("rules") or []),
        "router": listen[0] if len(listen) == 1 else listen,
    }


def refusals_in_log(path: Path) -> int | None:
    """How many messages the router's ACL refused, counted in its log file ``path``
    (:data:`REFUSAL_LINE`); None when there is no such file."""
    wanted = REFUSAL_LINE.encode()
    try:
        with open(path, "rb") as f:
            return sum(wanted in _ANSI_COLOUR.sub(b"", line) for line in f)
    except FileNotFoundError:
        return None


def main(conf: zenoh.Config, cfg: RouterConfig, stop: threading.Event) -> int:
    """Serve as the router of ``cfg.rig`` until ``stop`` is set; 0."""
    log = setup_logging(NAME)
    facts = config_summary(conf) | security_summary(conf)
    with zenoh.open(conf) as session:
        if cfg.rt_priority is not None:
            enter_realtime(cfg.rt_priority, log)  # after open: the Zenoh threads exist now
        with Presence(session, NAME, cfg.rig, lambda: facts, log):
            log.info(
                "router of rig %s listening on %s (mTLS %s, ACL %s)",
                cfg.rig,
                facts["listen"],
                facts["mtls"],
                facts["acl"],
            )
            stop.wait()
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("--certs", required=True, metavar="DIR", help="directory made by 'handover certs DIR'")
    p.add_argument(
        "--rt-priority",
        type=int,
        default=RT_PRIORITY,
        metavar="N",
        help=f"SCHED_FIFO priority of the router's threads, 0: normal scheduling (default {RT_PRIORITY})",
    )


def router_config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The router's zenoh.Config: the standard session flags, then TLS and the ACL
    (:func:`shared.security.router_cfg_items`), then the user's ``--cfg`` items. Raises ConfigError."""
    if args.rt_priority < 0:
        raise ConfigError(f"--rt-priority {args.rt_priority}: give 1..99, or 0 for normal scheduling")
    if args.mode not in (None, "router"):
        raise ConfigError(f"--mode {args.mode}: the router runs in mode router (omit --mode)")
    if args.lowlatency:
        raise ConfigError("--lowlatency: the router carries camera frames, which low latency drops; omit it")
    listen = args.listen or [security.router_endpoint(args.port_base)]
    bad = [e for e in listen if not e.startswith("tls/")]
    if bad:
        raise ConfigError(f"--listen {', '.join(bad)}: the router listens on tls/ endpoints only")
    certs = security.CertPaths(args.certs)
    return make_config(
        None,
        port_base=args.port_base,
        mode="router",
        listen=listen,
        connect=args.connect,
        config_file=args.config,
        cfg=[*security.router_cfg_items(certs, args.rig), *args.cfg],
        multicast_scouting=args.multicast_scouting,
        await_peers=False,
    )


def run(args: argparse.Namespace) -> int:
    conf = router_config_from_args(args)
    zenoh.init_log_from_env_or(LOG_FILTER)
    with stop_on_signals(signal.SIGTERM, signal.SIGINT) as stop:
        return main(conf, RouterConfig(rig=args.rig, rt_priority=args.rt_priority or None), stop)
