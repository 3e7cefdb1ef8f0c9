"""Live inspection of a running rig: which keys are live, what they carry, how regularly, who is alive.

Everything here takes an open ``zenoh.Session`` (the commands open it with the standard
session options) and returns plain data; the commands format it. Rates and jitter are
measured on arrival at this process (``time.monotonic_ns()`` in the subscriber callback),
so they include the transport and this process's scheduling, as a subscriber sees them.
"""

from __future__ import annotations

import builtins
import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import zenoh

from shared import keys
from shared.arms import Arm
from shared.errors import MessageError
from shared.messages import CameraFrame, Message, decode_declared, parse_encoding
from shared.processes import CORE_SERVICES
from shared.rt import percentiles
from shared.service_io import query_status

MAX_ARRIVALS = 200_000
"""Arrival times kept per key (a 1 kHz key fills this in 200 s)."""

GAP_FACTOR = 2.0
"""An inter-arrival period longer than this many nominal periods counts as a gap."""


def declared_type(encoding: str) -> str:
    """The message type a sample's declared encoding names (:func:`~shared.messages.encoding_of`;
    ``JointState``), or ``?(<encoding>)`` for an encoding that is no rig message's."""
    parsed = parse_encoding(encoding)
    return parsed[0] if parsed is not None else f"?({encoding})"


@dataclass
class KeyTraffic:
    """Arrivals on one key: count, bytes, monotonic arrival times (ns), message types and seq numbers."""

    key_expr: str
    count: int = 0
    bytes: int = 0
    types: set[str] = field(default_factory=set)
    arrivals_ns: list[int] = field(default_factory=list)
    seqs: list[int] = field(default_factory=list)

    def add(self, t_ns: int, payload: builtins.bytes, tag: str, seq: int | None) -> None:
        self.count += 1
        self.bytes += len(payload)
        self.types.add(tag)
        if len(self.arrivals_ns) < MAX_ARRIVALS:
            self.arrivals_ns.append(t_ns)
            if seq is not None:
                self.seqs.append(seq)


class TrafficMonitor:
    """A wildcard subscriber counting arrivals per concrete key (callback on Zenoh's thread)."""

    def __init__(self, session: zenoh.Session, key_expr: str, decode_seq: bool = True) -> None:
        self._lock = threading.Lock()
        self.traffic: dict[str, KeyTraffic] = {}
        self._decode_seq = decode_seq
        self._first = threading.Event()
        self.started_ns = time.monotonic_ns()
        self._sub = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        t_ns = time.monotonic_ns()
        payload = sample.payload.to_bytes()
        encoding = str(sample.encoding)
        tag, seq = declared_type(encoding), None
        if self._decode_seq and not tag.startswith("?"):  # a rig message by its encoding: msgpack with a seq
            try:
                d = msgpack.unpackb(payload)
                seq = d.get("seq") if isinstance(d, dict) and type(d.get("seq")) is int else None
            except Exception:  # noqa: BLE001 - msgpack raises several unrelated types on garbage: no seq, still counted
                pass
        k = str(sample.key_expr)
        with self._lock:
            tr = self.traffic.get(k)
            if tr is None:
                tr = self.traffic[k] = KeyTraffic(k)
            tr.add(t_ns, payload, tag, seq)
        self._first.set()

    def wait_first(self, timeout_s: float) -> bool:
        return self._first.wait(timeout_s)

    def snapshot(self) -> dict[str, KeyTraffic]:
        with self._lock:
            return {
                k: KeyTraffic(v.key_expr, v.count, v.bytes, set(v.types), list(v.arrivals_ns), list(v.seqs))
                for k, v in self.traffic.items()
            }

    def undeclare(self) -> None:
        self._sub.undeclare()


@dataclass(frozen=True)
class RateStats:
    """Rate and regularity of one key over a window.

    ``rate_hz`` = (n - 1) / (last - first arrival); ``period_*_ms`` are percentiles of the
    inter-arrival periods; ``jitter_*_ms`` of ``|period - median period|``; ``gaps`` counts
    periods longer than ``GAP_FACTOR`` expected periods (the longer of the wiring table's
    period and the measured median);
    ``seq_lost`` sums the holes in the sender's sequence numbers.
    """

    key_expr: str
    n: int
    rate_hz: float
    nominal_hz: float | None
    period_p50_ms: float
    period_max_ms: float
    jitter_p50_ms: float
    jitter_p99_ms: float
    jitter_max_ms: float
    gaps: int
    longest_gap_ms: float
    seq_lost: int

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def rate_stats(
    key_expr: str,
    arrivals_ns: Sequence[int] | np.ndarray,
    seqs: Sequence[int] | np.ndarray = (),
    nominal_hz: float | None = None,
) -> RateStats:
    """:class:`RateStats` of arrival times ``arrivals_ns`` (monotonic ns, increasing)."""
    t = np.asarray(arrivals_ns, dtype=np.float64) * 1e-9
    nan = float("nan")
    if t.size < 2:
        return RateStats(key_expr, int(t.size), nan, nominal_hz, nan, nan, nan, nan, nan, 0, nan, 0)
    period_s = np.diff(t)
    rate = (t.size - 1) / (t[-1] - t[0]) if t[-1] > t[0] else nan
    med = float(np.median(period_s))
    jit = percentiles(np.abs(period_s - med))
    # the expected period: the wiring table's, unless the stream runs slower (a replay, a slow rig)
    ref = max(med, 1.0 / nominal_hz) if nominal_hz else med
    gaps = period_s > GAP_FACTOR * ref
    s = np.asarray(seqs, dtype=np.int64)
    d = np.diff(s) if s.size >= 2 else np.zeros(0, dtype=np.int64)
    lost = int((d[d > 1] - 1).sum())
    return RateStats(
        key_expr,
        int(t.size),
        float(rate),
        nominal_hz,
        med * 1e3,
        float(period_s.max()) * 1e3,
        jit.p50 * 1e3,
        jit.p99 * 1e3,
        jit.max * 1e3,
        int(gaps.sum()),
        float(period_s[gaps].max()) * 1e3 if gaps.any() else 0.0,
        lost,
    )


def alive_tokens(session: zenoh.Session, rig: str, timeout_s: float = 1.0) -> list[str]:
    """Services of ``rig`` holding a liveliness token now (sorted)."""
    out = set()
    for reply in session.liveliness().get(keys.alive_key_all(rig), timeout=timeout_s):
        if reply.ok is not None:
            out.add(keys.service_of(str(reply.ok.key_expr)))
    return sorted(out)


def connected_peers(session: zenoh.Session, timeout_s: float = 1.0) -> list[dict[str, Any]]:
    """Zenoh peers this session has a transport to, from its admin space
    (``@/<own zid>/session/transport/unicast/**``): ``zid``, ``whatami``, ``qos`` and the
    ``links`` (``src -> dst`` locators). The full admin space of other sessions needs
    ``adminspace/enabled`` there, which the rig's embedded default leaves off."""
    own = str(session.info.zid())
    peers: dict[str, dict[str, Any]] = {}
    try:
        replies = list(session.get(keys.admin_transports(own), timeout=timeout_s))
    except zenoh.ZError:
        return []
    for reply in replies:
        if reply.ok is None:
            continue
        transport = keys.transport_of(str(reply.ok.key_expr))
        try:
            info = json.loads(reply.ok.payload.to_string())
        except ValueError:
            continue
        if transport is None or not isinstance(info, dict):
            continue
        zid, is_link = transport
        peer = peers.setdefault(zid, {"zid": zid, "whatami": "?", "qos": None, "links": []})
        if is_link:
            peer["links"].append(f"{info.get('src')} -> {info.get('dst')}")
        else:
            peer.update(whatami=info.get("whatami", "?"), qos=info.get("is_qos"))
    return sorted(peers.values(), key=lambda p: p["zid"])


@dataclass(frozen=True)
class LiveKey:
    """One live key as ``handover keys`` shows it."""

    key_expr: str
    message_type: str
    publisher: str
    rate_hz: float
    nominal_hz: float | None
    count: int
    bytes_per_s: float

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def survey_keys(
    session: zenoh.Session, rig: str, window_s: float, wait: Callable[[float], None] = time.sleep
) -> dict[str, Any]:
    """Listen to ``handover/<rig>/**`` for ``window_s`` and combine with liveliness and admin space.

    Returns ``{"rig", "window_s", "alive": [...], "peers": [...], "keys": [LiveKey...],
    "queryables": [status keys of alive services]}``.
    """
    mon = TrafficMonitor(session, keys.everything(rig))
    try:
        wait(window_s)
        elapsed_s = (time.monotonic_ns() - mon.started_ns) * 1e-9
        snap = mon.snapshot()
    finally:
        mon.undeclare()
    alive = alive_tokens(session, rig)
    live = []
    for k in sorted(snap):
        tr = snap[k]
        r = keys.row_of(k, rig)
        stats = rate_stats(k, tr.arrivals_ns)
        live.append(
            LiveKey(
                k,
                ",".join(sorted(tr.types)),
                _publisher(k, r),
                stats.rate_hz,
                r.rate_hz() if r else None,
                tr.count,
                tr.bytes / max(elapsed_s, 1e-9),
            )
        )
    return {
        "rig": rig,
        "window_s": window_s,
        "alive": alive,
        "peers": connected_peers(session),
        "queryables": [keys.status_key(s, rig) for s in alive],
        "keys": live,
    }


def _publisher(key_expr: str, r: keys.KeyRow | None) -> str:
    """Who puts on ``key_expr``: its row's publisher, for a per-controller row the controller of the key
    (``standby/arm1/torque_cmd`` -> ``standby``); ``?`` for a key of no row."""
    if r is None:
        return "?"
    return keys.controller_of(key_expr) if r.per_controller else r.publisher


def summarise_message(msg: Message) -> dict[str, Any]:
    """A readable dict of ``msg``: arrays as lists (rounded), camera frames summarised, not dumped."""
    out: dict[str, Any] = {"type": type(msg).__name__}
    for name, *_ in msg._codecs:
        v = getattr(msg, name)
        if isinstance(msg, CameraFrame) and name == "data":
            img = msg.image()
            out["data"] = {
                "bytes": len(v),
                "mean": round(float(img.mean()), 2),
                "min": int(img.min()),
                "max": int(img.max()),
            }
        elif isinstance(v, np.ndarray):
            out[name] = np.round(v, 6).tolist() if v.dtype.kind == "f" else v.tolist()
        elif isinstance(v, Arm):  # its wire name, not the int it also is (json would print 0)
            out[name] = v.key
        else:
            out[name] = v
    return out


def decode_for_echo(payload: bytes, encoding: str) -> dict[str, Any]:
    """Decoded (by the publisher's declared ``encoding``) and summarised payload; one with an
    unknown encoding, or that does not match its encoding, as
    ``{"type": "?", "encoding": ..., "error": ..., "bytes": n}``."""
    try:
        return summarise_message(decode_declared(payload, encoding))
    except MessageError as exc:
        return {"type": "?", "encoding": str(encoding), "error": str(exc), "bytes": len(payload)}


def format_echo(key_expr: str, d: dict[str, Any]) -> str:
    """One readable block per message: the key and type line, then ``field: value`` lines."""
    lines = [f"--- {key_expr}  {d.get('type')}"]
    for name, v in d.items():
        if name != "type":
            lines.append(f"  {name}: {json.dumps(v) if not isinstance(v, str) else v}")
    return "\n".join(lines)


def status_all(session: zenoh.Session, rig: str, timeout_s: float = 2.0) -> dict[str, dict[str, Any]]:
    """Status answer of every core service (:data:`~shared.processes.CORE_SERVICES`) and of every other
    alive process, the standby (``handover up --standby``) and the tools (``{"error": ...}`` if none)."""
    names = list(CORE_SERVICES) + [s for s in alive_tokens(session, rig) if s not in CORE_SERVICES]
    out: dict[str, dict[str, Any]] = {}
    for s in names:
        try:
            out[s] = query_status(session, s, rig, timeout_s)
        except MessageError as exc:
            out[s] = {"error": str(exc)}
    return out


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def status_table(statuses: dict[str, dict[str, Any]]) -> str:
    """The statuses side by side: one row per (flattened) field, one column per service."""
    flat = {s: _flatten(v) for s, v in statuses.items()}
    fields_: list[str] = []
    for v in flat.values():
        fields_ += [k for k in v if k not in fields_]

    def cell(v: Any) -> str:
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:.4g}"
        text = v if isinstance(v, str) else json.dumps(v)
        return text if len(text) <= 40 else text[:37] + "..."

    cols = list(flat)
    rows = [["field", *cols]] + [[f] + [cell(flat[c].get(f)) for c in cols] for f in fields_]
    widths = [max(len(r[i]) for r in rows) for i in range(len(cols) + 1)]
    return "\n".join("  ".join(x.ljust(w) for x, w in zip(r, widths)).rstrip() for r in rows)
