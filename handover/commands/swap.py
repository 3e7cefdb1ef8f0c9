"""``handover swap [--to NAME] [--omega W]``: ask the plant for a planned swap of controllers by DBF.

A tool with the operator's session (:data:`shared.processes.OPERATOR`; on a secured rig its own
identity and certificate, ``--certs DIR``, so no other tool's certificate can move authority): it
subscribes to the plant's ``authority`` row, learns who leads from the first Authority (the plant sends
one at 10 Hz), puts one :class:`~shared.messages.SwapRequest` with a new ``request_id`` on
``operator/swap_request`` once the plant subscribes to it, and waits for the Authority that answers
it (the same ``request_id``, event ``swap``: begun, or ``swap_refused``: and why). It prints the
answer (one JSON object with ``--json``) and exits 0 when the swap began, 1 with the reason when it
was refused or no answer came within ``--timeout``. ``--to`` defaults to the controller that does
not lead now.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import secrets
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from shared.config import DEFAULTS
from shared.errors import ConfigError
from shared.processes import CONTROLLERS, OPERATOR
from shared.session import add_session_arguments, config_from_args

if TYPE_CHECKING:
    import zenoh

    from shared.messages import Authority

log = logging.getLogger("handover.swap")

OMEGA_RANGE = (1e-4, 10.0)
"""The Omega_12 a SwapRequest may carry (1/s), as its codec checks it."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument(
        "--to",
        choices=CONTROLLERS,
        default=None,
        help="the controller to hand authority to (default: the one not leading)",
    )
    omega_help = f"Omega_12 of the swap's Double Bracket Flow, 1/s (default {DEFAULTS.swap_omega:g}: the paper's)"
    p.add_argument("--omega", type=float, default=DEFAULTS.swap_omega, metavar="W", help=omega_help)
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="seconds to wait for the plant (default 5)")
    p.add_argument(
        "--certs",
        type=Path,
        default=None,
        metavar="DIR",
        help="a secured rig (handover up --secure): the certificates of 'handover certs DIR'; the request "
        "goes to the router on tls/localhost:<port base> as the operator identity",
    )
    p.add_argument("--json", action="store_true", help="print the plant's answer as one JSON object")


def check_args(args: argparse.Namespace) -> None:
    """ConfigError for an ``--omega`` outside :data:`OMEGA_RANGE` or a ``--timeout`` not > 0."""
    lo, hi = OMEGA_RANGE
    if not lo <= args.omega <= hi:
        raise ConfigError(f"--omega must be in [{lo:g}, {hi:g}] 1/s, got {args.omega:g}")
    if not args.timeout > 0.0:
        raise ConfigError(f"--timeout must be > 0 s, got {args.timeout:g}")


def session_config(args: argparse.Namespace) -> zenoh.Config:
    """The operator's session: behind the router with the operator's certificate (``--certs``), else
    the session flags (the open rig has no identities)."""
    from shared import keys, security

    if args.certs is None:
        return config_from_args(args, key_exprs=[keys.key("authority", args.rig)])
    certs = security.CertPaths(args.certs).check()
    return security.client_config(certs, OPERATOR, security.router_endpoint(args.port_base))


def other_controller(active: str) -> str:
    """The controller that is not ``active`` (the default ``--to``)."""
    return next(c for c in CONTROLLERS if c != active)


@dataclass(frozen=True)
class SwapAnswer:
    """The outcome of one request: ``ok`` (the swap began), ``reason`` (why not, or "" when it began),
    the request, and the plant's answer (None when none came)."""

    ok: bool
    reason: str
    request_id: int
    to: str
    omega: float
    authority: Authority | None

    def as_dict(self) -> dict:
        a = self.authority
        answer = None
        if a is not None:
            answer = {f: getattr(a, f) for f in ("k", "event", "reason", "active", "standby", "swap_k0", "swap_to")}
        return {
            "ok": self.ok,
            "reason": self.reason,
            "request_id": self.request_id,
            "to": self.to,
            "omega": self.omega,
            "authority": answer,
        }


def request_swap(session: zenoh.Session, rig: str, to: str | None, omega: float, timeout_s: float) -> SwapAnswer:
    """Put one SwapRequest to ``to`` (None: the controller not leading) and wait for the plant's
    answer, everything within ``timeout_s`` (see the module doc)."""
    from shared import keys
    from shared.messages import Authority, SwapRequest
    from shared.service_io import Inbox, RejectCounter, declare_publisher, has_subscribers

    t_end = time.monotonic() + timeout_s
    q: queue.SimpleQueue = queue.SimpleQueue()
    sub = session.declare_subscriber(keys.key("authority", rig), Inbox(Authority, RejectCounter(log), q))
    pub = declare_publisher(session, keys.key("swap_request", rig), keys.row("swap_request"))  # block: never lost
    request_id = secrets.randbelow(2**31)
    try:
        first = _next(q, t_end)
        if first is None:
            why = f"no Authority from the plant of rig {rig} within {timeout_s:g} s (is it running, with --standby?)"
            return SwapAnswer(False, why, request_id, to or "", omega, None)
        to = to or other_controller(first.active)
        while not has_subscribers(pub) and time.monotonic() < t_end:
            time.sleep(0.01)  # the plant's subscriber is matched once routes are up
        pub.put(SwapRequest(seq=0, t_sim_s=0.0, to=to, omega=omega, request_id=request_id).encode())
        while (a := _next(q, t_end)) is not None:
            if a.request_id == request_id and a.event in ("swap", "swap_refused"):
                return SwapAnswer(a.event == "swap", "" if a.event == "swap" else a.reason, request_id, to, omega, a)
        return SwapAnswer(
            False, f"no answer to request {request_id} within {timeout_s:g} s", request_id, to, omega, None
        )
    finally:
        pub.undeclare()
        sub.undeclare()


def _next(q: queue.SimpleQueue, t_end: float) -> Authority | None:
    """The next Authority on ``q`` before ``t_end`` (monotonic s); None when none came."""
    try:
        return q.get(timeout=max(0.0, t_end - time.monotonic()))
    except queue.Empty:
        return None


def run(args: argparse.Namespace) -> int:
    import zenoh

    check_args(args)
    with zenoh.open(session_config(args)) as session:
        answer = request_swap(session, args.rig, args.to, args.omega, args.timeout)
    if args.json:
        print(json.dumps(answer.as_dict()))
    elif answer.ok:
        a = answer.authority
        assert a is not None
        print(
            f"swap to {answer.to} begun at period {a.swap_k0} (omega {answer.omega:g} 1/s, request {answer.request_id})"
        )
    else:
        print(f"handover swap: swap to {answer.to or '?'} not begun: {answer.reason}", file=sys.stderr)
    return 0 if answer.ok else 1
