"""What every Zenoh service shares: presence (status queryable + liveliness token), inboxes that
decode and count rejects, waiting for peers, logging.

A service declares its status queryable first and its liveliness token last
(:class:`Presence`), so "alive" means "ready to answer"; a service that needs more
than that to do its job (vision: a first frame rendered) declares the token itself once
it can, so "alive" means "producing". Subscriber callbacks run
on Zenoh's threads (one per subscriber); an :class:`Inbox` decodes a sample with
its message class, keeps the latest good message with its arrival time and
optionally pushes it into a ``queue.SimpleQueue`` (measured faster than a
FifoChannel, see docs/baselines). A payload that fails to decode is counted per
key by a :class:`RejectCounter`, which logs at most one line per key per interval.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from importlib import metadata
from typing import Any, Generic, TypeVar

import numpy as np
import zenoh

from shared import keys
from shared.arms import Arm
from shared.errors import ConfigError, MessageError
from shared.messages import MESSAGE_TYPES, SCHEMA_VERSION, Message, check_key, encoding_of

M = TypeVar("M", bound=Message)

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
REJECT_LOG_INTERVAL_S = 5.0
"""At most one reject log line per key per this many seconds."""


def package_version() -> str:
    """Installed version of the ``handover`` package ("unknown" when run from a bare tree)."""
    try:
        return metadata.version("handover")
    except metadata.PackageNotFoundError:
        return "unknown"


def setup_logging(service: str, level: str | int = "INFO") -> logging.Logger:
    """Configure the root logger once (stderr, ``LOG_FORMAT``) and return the service's logger."""
    logging.basicConfig(level=level, format=LOG_FORMAT)
    return logging.getLogger(f"handover.{service}")


class RejectCounter:
    """Counts rejected payloads per key and logs rate-limited (one line per key per ``interval_s``)."""

    def __init__(
        self,
        logger: logging.Logger,
        interval_s: float = REJECT_LOG_INTERVAL_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._logger = logger
        self._interval_s = interval_s
        self._clock = clock
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self.log_lines = 0
        """Number of log lines emitted so far (for tests of the rate limit)."""

    def reject(self, key_expr: str, exc: Exception) -> None:
        """Count one rejected payload on ``key_expr``; log if the key's interval has passed."""
        now = self._clock()
        with self._lock:
            self._counts[key_expr] = self._counts.get(key_expr, 0) + 1
            last = self._last_log.get(key_expr)
            if last is not None and now - last < self._interval_s:
                self._suppressed[key_expr] = self._suppressed.get(key_expr, 0) + 1
                return
            suppressed = self._suppressed.pop(key_expr, 0)
            self._last_log[key_expr] = now
            self.log_lines += 1
        self._logger.warning(
            "rejected message on %s (%d rejected in total, %d not logged): %s",
            key_expr,
            self._counts[key_expr],
            suppressed,
            exc,
        )

    def counts(self) -> dict[str, int]:
        """Rejected payloads per key so far (a copy)."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


class Inbox(Generic[M]):
    """A subscriber callback that decodes ``msg_cls``, keeps the latest good message and counts.

    ``latest()`` returns ``(message, t_recv_ns)`` (``(None, 0)`` before the first), read
    atomically. With ``queue`` given, every good message is also ``put`` there; with
    ``on_message`` given, it is called on the Zenoh thread after the update (keep it short).
    A decoded message with an ``arm`` field must name the arm of the key it came on
    (:func:`~shared.messages.check_key`). With ``check`` given, a decoded message is also checked
    against the rig (the receiver's own knowledge: its model's sizes, its period, the sender run
    it is bound to): ``check`` raises MessageError to refuse it, and the refusal is counted and
    logged like a payload that did not decode; a refused message is never kept, queued or passed on.
    With ``admit`` given, a message that passed is then put to the receiver's own rule of what it
    takes (the controller's period release: no period older than the last released one, no other
    plant run): ``admit`` returns False to drop it, which the receiver counts itself (not a reject);
    a message not admitted is never kept, queued or passed on either, so ``latest()`` is only ever a
    message the receiver took.
    """

    def __init__(
        self,
        msg_cls: type[M],
        rejects: RejectCounter,
        queue_: queue.SimpleQueue | None = None,
        on_message: Callable[[M], None] | None = None,
        check: Callable[[M], None] | None = None,
        admit: Callable[[M], bool] | None = None,
    ) -> None:
        self.msg_cls = msg_cls
        self.rejects = rejects
        self.queue = queue_
        self.on_message = on_message
        self.check = check
        self.admit = admit
        self.received = 0
        self._latest: tuple[M | None, int] = (None, 0)
        self._first = threading.Event()

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            msg = self.msg_cls.decode(sample.payload.to_bytes())
            check_key(msg, str(sample.key_expr))
            if self.check is not None:
                self.check(msg)
        except MessageError as exc:
            self.rejects.reject(str(sample.key_expr), exc)
            return
        if self.admit is not None and not self.admit(msg):
            return
        self._latest = (msg, time.monotonic_ns())
        self.received += 1
        if self.queue is not None:
            self.queue.put(msg)
        if self.on_message is not None:
            self.on_message(msg)
        if self.received == 1:
            self._first.set()

    def latest(self) -> tuple[M | None, int]:
        return self._latest

    def wait_first(self, timeout_s: float | None = None) -> bool:
        """Block until the first good message arrived (True) or ``timeout_s`` passed (False)."""
        return self._first.wait(timeout_s)

    def subscribe(self, session: zenoh.Session, key_expr: str) -> zenoh.Subscriber:
        """Declare a subscriber on ``key_expr`` feeding this inbox."""
        return session.declare_subscriber(key_expr, self)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return obj.item()
    raise TypeError(f"status value of type {type(obj).__name__} is not JSON serialisable")


STATUS_FRESH_WAIT_S = 0.2
"""How long a status query waits for a status computed after it came (s); past it, the query is
answered with the last snapshot and its age (a busy or starved service still answers at once)."""
FIRST_STATUS_WAIT_S = 5.0
"""How long a query waits for the very first snapshot (s); past it, an error reply says so."""


class Presence:
    """A service's presence: the status queryable, then the liveliness token (declared last).

    ``status_fn()`` returns the service's own dict (rates, counters, phase/fault); the
    reply adds ``service``, ``rig``, ``version``, ``schema``, ``pid`` and ``status_age_s`` (s since
    the answer was computed). Replies are JSON.
    With ``announce=False`` only the queryable is declared (the status answers, e.g. phase
    "starting"); :meth:`announce` declares the token when the service is ready.

    Answered from a snapshot: the query callback never computes the status itself (on a starved
    host the computation, under the GIL the service's busy loop holds, outlasted the querier's
    timeout: ``error reply Timeout``). A thread of its own computes a snapshot when a
    query asks for one; the query waits at most :data:`STATUS_FRESH_WAIT_S` for it and is answered
    with it, or with the last snapshot (``status_age_s`` says how old) when it is late. A query before
    any snapshot was computed waits for the first (at most :data:`FIRST_STATUS_WAIT_S`).
    """

    def __init__(
        self,
        session: zenoh.Session,
        service: str,
        rig: str,
        status_fn: Callable[[], dict[str, Any]],
        logger: logging.Logger | None = None,
        announce: bool = True,
    ) -> None:
        self.service = service
        self.rig = rig
        self._status_fn = status_fn
        self._logger = logger or logging.getLogger(f"handover.{service}")
        self._base = {
            "service": service,
            "rig": rig,
            "version": package_version(),
            "schema": SCHEMA_VERSION,
            "pid": os.getpid(),
        }
        self.status_key = keys.status_key(service, rig)
        self.queries = 0
        self.late_answers = 0
        """Queries answered with an older snapshot because the fresh one was late."""
        self._session = session
        self._snapshot: tuple[str, str, float] | None = None  # (JSON or "", error or "", monotonic s it began)
        self._computed = threading.Condition()
        self._wanted = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._snapshots, name=f"{service} status", daemon=True)
        self._thread.start()
        self._queryable = session.declare_queryable(self.status_key, self._answer)
        self._token: zenoh.LivelinessToken | None = None
        if announce:
            self.announce()

    def announce(self) -> None:
        """Declare the liveliness token (peers see the service alive); a no-op when already declared."""
        if self._token is None:
            self._token = self._session.liveliness().declare_token(keys.alive_key(self.service, self.rig))

    @property
    def announced(self) -> bool:
        return self._token is not None

    def status(self) -> dict[str, Any]:
        """The status dict a query receives."""
        return {**self._base, **self._status_fn()}

    def _snapshots(self) -> None:
        """The snapshot thread: compute the status whenever a query wants one, until undeclared."""
        while True:
            self._wanted.wait()
            self._wanted.clear()
            if self._closed:
                return
            t_s = time.monotonic()  # the snapshot is of no earlier than this
            try:
                snapshot = (json.dumps(self.status(), default=_json_default), "", t_s)
            except Exception as exc:  # a broken status callback must not end the thread silently
                self._logger.exception("status callback failed")
                snapshot = ("", json.dumps({"error": f"{type(exc).__name__}: {exc}"}), t_s)
            with self._computed:
                self._snapshot = snapshot
                self._computed.notify_all()

    def _answer(self, query: zenoh.Query) -> None:
        self.queries += 1
        t_query = time.monotonic()
        with self._computed:
            self._wanted.set()
            fresh = self._computed.wait_for(
                lambda: self._snapshot is not None and self._snapshot[2] >= t_query, STATUS_FRESH_WAIT_S
            )
            if self._snapshot is None:  # the first one: nothing older to answer with
                self._computed.wait_for(lambda: self._snapshot is not None, FIRST_STATUS_WAIT_S)
            snapshot = self._snapshot
        if snapshot is None:
            query.reply_err(json.dumps({"error": f"no status computed within {FIRST_STATUS_WAIT_S:g} s"}))
            return
        payload, error, t_s = snapshot
        if error:
            query.reply_err(error)
            return
        self.late_answers += not fresh
        age = f', "status_age_s": {time.monotonic() - t_s:.3f}}}'
        query.reply(
            self.status_key,
            payload[:-1] + age,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            express=keys.row("status").qos.express,  # its congestion control and priority are the query's (zenoh 1.10)
        )

    def undeclare(self) -> None:
        """Withdraw the token first (peers see the service gone), then the queryable; the snapshot
        thread ends."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self._queryable.undeclare()
        self._closed = True
        self._wanted.set()

    def __enter__(self) -> Presence:
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()


class AliveWatcher:
    """Tracks which services of a rig hold a liveliness token (history included)."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self._lock = threading.Condition()
        self._alive: set[str] = set()
        self.rig = rig
        self._sub: zenoh.Subscriber[None] | None = session.liveliness().declare_subscriber(
            keys.alive_key_all(rig), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        service = keys.service_of(str(sample.key_expr))
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(service)
            else:
                self._alive.discard(service)
            self._lock.notify_all()

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def wait_alive(self, services: Iterable[str], timeout_s: float) -> bool:
        """Block until every one of ``services`` is alive (True) or ``timeout_s`` passed (False)."""
        wanted = set(services)
        with self._lock:
            return self._lock.wait_for(lambda: wanted <= self._alive, timeout_s)

    def wait_gone(self, service: str, timeout_s: float) -> bool:
        """Block until ``service`` has no token (True) or ``timeout_s`` passed (False)."""
        with self._lock:
            return self._lock.wait_for(lambda: service not in self._alive, timeout_s)

    def undeclare(self) -> None:
        """Undeclare the liveliness subscriber (again: a no-op)."""
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None

    def __enter__(self) -> AliveWatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()


def query_status(session: zenoh.Session, service: str, rig: str, timeout_s: float = 2.0) -> dict[str, Any]:
    """Ask ``service``'s status queryable; raises MessageError if there is no (valid) answer."""
    for reply in session.get(keys.status_key(service, rig), timeout=timeout_s, **qos_options(keys.row("status"))):
        result = reply.result
        if isinstance(result, zenoh.ReplyError):
            raise MessageError(f"status of {service}: error reply {result.payload.to_string()}")
        try:
            return json.loads(result.payload.to_string())
        except ValueError as exc:
            raise MessageError(f"status of {service}: reply is not JSON ({exc})") from None
    raise MessageError(f"status of {service}: no reply within {timeout_s} s")


def row_encoding(row: keys.KeyRow) -> zenoh.Encoding:
    """The Zenoh encoding a publisher of ``row`` declares: its message type and schema version
    (:func:`~shared.messages.encoding_of`), or ``application/octet-stream`` for a raw row."""
    if row.kind == "raw":
        return zenoh.Encoding.APPLICATION_OCTET_STREAM
    if row.message not in MESSAGE_TYPES:
        raise ConfigError(f"wiring row {row.name!r}: message {row.message!r} is no message type of shared.messages")
    return zenoh.Encoding(encoding_of(row.message))


def declare_publisher(
    session: zenoh.Session, key_expr: str, row: keys.KeyRow, *, lockstep: bool = False
) -> zenoh.Publisher:
    """A reliable publisher on ``key_expr`` with the QoS of wiring row ``row`` (:class:`shared.keys.Qos`:
    congestion control, priority, express; every row's congestion control is block in ``lockstep``)
    and its encoding (:func:`row_encoding`, what a generic subscriber reads in ``sample.encoding``)."""
    return session.declare_publisher(key_expr, encoding=row_encoding(row), **qos_options(row, lockstep))


def qos_options(row: keys.KeyRow, lockstep: bool = False) -> dict[str, Any]:
    """The ``congestion_control``, ``priority`` and ``express`` arguments of a put or get on ``row``
    (:class:`shared.keys.Qos`; block for every row in ``lockstep``). A reply takes only ``express``: zenoh
    1.10 sends it with its query's congestion control and priority (and warns that its own are ignored)."""
    return {
        "congestion_control": getattr(zenoh.CongestionControl, row.qos.congestion(lockstep)),
        "priority": getattr(zenoh.Priority, row.qos.priority),
        "express": row.qos.express,
    }


def has_subscribers(publisher: zenoh.Publisher) -> bool:
    """Whether any subscriber matches ``publisher``'s key expression now (its matching status)."""
    # eclipse-zenoh's stub (1.x) types matching_status as bool; at run time it is a MatchingStatus
    return bool(publisher.matching_status.matching)  # type: ignore[attr-defined]


class Ports:
    """A process's publishers and subscribers, declared from its rows of the wiring table.

    ``publisher(name, arm=)`` and ``subscribe(name, inbox, arm=)`` refuse (ConfigError) a key
    whose row does not name ``process`` as its publisher or among its subscribers, so the table
    in :mod:`shared.keys` is what the code does, not a description of it. Every publisher declares
    its row's QoS (:class:`shared.keys.Qos`; block for every row with ``lockstep``) and encoding
    (:func:`row_encoding`: ``application/msgpack;handover.<Type>/<schema>``), so a generic subscriber
    can tell what each key carries. ``declared()`` lists
    what was declared (the services report it in their status, and a test holds it against the
    table). ``undeclare()`` withdraws everything.
    """

    def __init__(self, session: zenoh.Session, process: str, rig: str, *, lockstep: bool = False) -> None:
        self.session = session
        self.process = process
        self.rig = rig
        self.lockstep = lockstep
        self._pubs: list[tuple[str, str, zenoh.Publisher]] = []
        self._subs: list[tuple[str, str, zenoh.Subscriber]] = []

    def _row(self, name: str, role: str) -> keys.KeyRow:
        row = keys.row(name)
        ok = self.process in (row.publishers if role == "publisher" else row.subscribers)
        if not ok:
            raise ConfigError(
                f"{self.process} is not a {role} of {name!r} in the wiring table (shared/keys.py): "
                f"publishers {', '.join(row.publishers)}, subscribers {row.subscriber_text}"
            )
        return row

    def publisher(self, name: str, arm: Arm | None = None) -> zenoh.Publisher:
        """Declare the publisher of row ``name`` with the row's QoS and encoding (:func:`declare_publisher`;
        block in a ``lockstep`` run). A per-controller row's key is this process's own
        (``standby/arm1/torque_cmd`` for ``standby``)."""
        row = self._row(name, "publisher")
        key_expr = keys.key(name, self.rig, arm=arm, controller=self.process if row.per_controller else None)
        pub = declare_publisher(self.session, key_expr, row, lockstep=self.lockstep)
        self._pubs.append((name, key_expr, pub))
        return pub

    def subscribe(
        self,
        name: str,
        callback: Callable[[zenoh.Sample], None],
        arm: Arm | None = None,
        all_arms: bool = False,
        controller: str | None = None,
    ) -> zenoh.Subscriber:
        """Subscribe ``callback`` (e.g. an :class:`Inbox`) to row ``name`` (one arm, or both with
        ``all_arms``; of ``controller`` for a per-controller row, the primary when not given)."""
        self._row(name, "subscriber")
        key_expr = (
            keys.key_all_arms(name, self.rig, controller=controller)
            if all_arms
            else keys.key(name, self.rig, arm=arm, controller=controller)
        )
        sub = self.session.declare_subscriber(key_expr, callback)
        self._subs.append((name, key_expr, sub))
        return sub

    def watch_alive(self, service: str, callback: Callable[[zenoh.Sample], None]) -> zenoh.Subscriber:
        """Subscribe ``callback`` to ``service``'s liveliness token (row ``alive``): a PUT for a token
        there (also one declared before this call: ``history``), a DELETE when it is withdrawn."""
        self._row("alive", "subscriber")
        key_expr = keys.alive_key(service, self.rig)
        sub = self.session.liveliness().declare_subscriber(key_expr, callback, history=True)
        self._subs.append(("alive", key_expr, sub))
        return sub

    def declared(self) -> dict[str, list[str]]:
        """``{"publishes": [row names], "subscribes": [row names]}``, each sorted, without repeats."""
        return {"publishes": sorted({n for n, _, _ in self._pubs}), "subscribes": sorted({n for n, _, _ in self._subs})}

    def undeclare(self) -> None:
        for _, _, s in self._subs:
            s.undeclare()
        for _, _, p in self._pubs:
            p.undeclare()
        self._subs.clear()
        self._pubs.clear()


@contextlib.contextmanager
def stop_on_signals(*signums: int) -> Iterator[threading.Event]:
    """An event set by the given signals (default SIGTERM) while the block runs; the previous
    handlers come back afterwards. Outside the main thread (where Python refuses handlers) the
    event is only set by its owner."""
    stop = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for signum in signums or (signal.SIGTERM,):
            previous[signum] = signal.signal(signum, lambda *_: stop.set())
    try:
        yield stop
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
