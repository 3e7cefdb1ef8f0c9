"""Republish an MCAP recording on Zenoh, on the original keys, paced by the recorded log times.

Channels whose message type is a rig message (``channel.metadata["message_type"]`` in
:data:`shared.messages.MESSAGE_TYPES`, camera images included) are rebuilt as messages
and re-encoded with shared/messages.py, so every subscriber of the rig decodes them as
if the services sent them; other channels (``/summary``, the in-process run's
``/eval/ground_truth`` record) are not rig messages and are skipped (counted).
The key is ``handover/<rig>/<topic>`` with ``rig`` the replay's rig, so a recording can
be replayed onto another rig name.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from handover.tools.mcap.reader import iter_recorded
from handover.tools.mcap.schemas import COMPRESSED_IMAGE, RAW_IMAGE
from shared import keys
from shared.errors import ConfigError, MessageError
from shared.messages import MESSAGE_TYPES, encoding_of


@dataclass
class ReplayStats:
    """Counters of a replay: messages published per key, skipped topics, rejected records, loops done."""

    published: dict[str, int] = field(default_factory=dict)
    skipped_topics: dict[str, int] = field(default_factory=dict)
    rejected: int = 0
    loops: int = 0

    @property
    def total(self) -> int:
        return sum(self.published.values())

    def as_dict(self) -> dict[str, object]:
        return {
            "published": dict(self.published),
            "skipped_topics": dict(self.skipped_topics),
            "rejected": self.rejected,
            "loops": self.loops,
            "total": self.total,
        }


def _publisher(session: zenoh.Session, key_expr: str, type_name: str) -> zenoh.Publisher:
    """The publisher of recorded key ``key_expr``: the QoS and encoding the rig's own publisher of its
    wiring row declares (:func:`shared.service_io.declare_publisher`), the message's encoding otherwise."""
    from shared.service_io import declare_publisher

    row = keys.row_of(key_expr)
    if row is not None and row.kind == "pub":
        return declare_publisher(session, key_expr, row)
    return session.declare_publisher(key_expr, encoding=zenoh.Encoding(encoding_of(type_name)))


def replay(
    session: zenoh.Session,
    path: str | Path,
    rig: str,
    *,
    rate: float = 1.0,
    loop: bool = False,
    topics: list[str] | None = None,
    stop: threading.Event | None = None,
    stats: ReplayStats | None = None,
    progress: Callable[[ReplayStats], None] | None = None,
) -> ReplayStats:
    """Publish the recording at ``path`` on ``rig``; ``rate`` 2.0 = twice as fast, 0 = as fast as possible.

    Pacing sleeps to absolute monotonic deadlines ``t0 + (log_time - log_time0) / rate``.
    With ``loop`` the recording repeats until ``stop`` is set. Returns the counters.
    """
    if rate < 0.0:
        raise ConfigError(f"--rate must be >= 0, got {rate}")
    stop = stop or threading.Event()
    stats = stats or ReplayStats()
    pubs: dict[str, zenoh.Publisher] = {}
    try:
        while not stop.is_set():
            t0_ns = time.monotonic_ns()
            log0 = None
            n_this_loop = 0
            for rec in iter_recorded(path, topics):
                if stop.is_set():
                    break
                is_image = rec.schema_name in (RAW_IMAGE, COMPRESSED_IMAGE)
                if not is_image and rec.message_type not in MESSAGE_TYPES:
                    stats.skipped_topics[rec.topic] = stats.skipped_topics.get(rec.topic, 0) + 1
                    continue
                try:
                    msg = rec.message()
                    payload = msg.encode()
                except MessageError:
                    stats.rejected += 1
                    continue
                if log0 is None:
                    log0 = rec.log_time_ns
                if rate > 0.0:
                    due_ns = t0_ns + int((rec.log_time_ns - log0) / rate)
                    delay_s = (due_ns - time.monotonic_ns()) * 1e-9
                    if delay_s > 0.0 and stop.wait(delay_s):
                        break
                key_expr = keys.key_for_topic(rec.topic, rig)
                pub = pubs.get(key_expr)
                if pub is None:
                    pub = pubs[key_expr] = _publisher(session, key_expr, type(msg).__name__)
                pub.put(payload)
                stats.published[key_expr] = stats.published.get(key_expr, 0) + 1
                n_this_loop += 1
                if progress is not None and stats.total % 1000 == 0:
                    progress(stats)
            stats.loops += 1
            if not loop or n_this_loop == 0:
                break
    finally:
        for pub in pubs.values():
            pub.undeclare()
    return stats
