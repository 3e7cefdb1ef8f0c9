"""The Zenoh side of ``handover view``: subscribe to a running rig at the rates the view draws, and
drop what it cannot draw.

Why it cannot disturb the rig: it is a process of its own at normal priority (the services run above
it, :mod:`shared.rt`); its Zenoh callbacks only look at the receive time and keep bytes (no decode, no
drawing): a sample of a decimated stream that comes sooner than its interval (:data:`STREAMS`) is
dropped on arrival, the rest wait in a small mailbox per stream that drops its oldest when full. One
drawing thread empties the mailboxes every :data:`DRAW_INTERVAL_S`, decodes and draws. It never
subscribes to the 1 kHz ``joint_state`` (the scene comes from ``scene_state``); vision renders and
publishes camera frames only while a subscriber matches their key, so the view's frame subscription
makes vision publish every frame and the view keeps one in :data:`STREAMS`' interval.

:class:`LiveFeed` is the whole of it; ``counts()`` says, per stream, what arrived, what was dropped on
arrival (decimation), dropped in the mailbox (the drawing fell behind), refused by the decoder, drawn.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from shared import keys
from shared.errors import MessageError
from shared.messages import Message, decode_declared
from shared.service_io import Ports

PROCESS = "viewer"
"""The view's name in the wiring table (a tool of :data:`shared.processes.TOOLS`): its subscriptions
are declared through :class:`shared.service_io.Ports`, which refuses a row that does not list it."""

DRAW_INTERVAL_S = 1.0 / 30.0
"""The drawing thread's period: the view's frame rate."""


@dataclass(frozen=True)
class Stream:
    """One subscription: wiring row ``row``, the shortest interval between kept samples
    (``min_interval_s``, 0: keep all) and its mailbox size (``mailbox``, 1: only the newest)."""

    row: str
    min_interval_s: float
    mailbox: int


STREAMS: tuple[Stream, ...] = (
    Stream("scene_state", 1.0 / 30.0, 1),  # 125 Hz published, 30 Hz drawn
    Stream("camera_frame", 1.0 / 10.0, 1),  # 60 Hz published, 10 Hz drawn
    Stream("tip_estimate", 0.0, 64),  # 60 Hz, small: all kept (the prediction needs consecutive ones)
    Stream("controller_state", 0.0, 256),  # 111 Hz, small: all kept (no phase change missed)
    Stream("controller_timing", 0.0, 64),  # 11 Hz batches of 30 ticks
    Stream("ground_truth", 0.0, 512),  # 333 Hz, small: the measured hand forces (internal force)
    Stream("plant_fault", 0.0, 16),
    Stream("grip_status", 0.0, 16),
)


def stream_key(row: str, rig: str) -> str:
    """The key expression the view subscribes to for wiring row ``row`` (both arms for a per-arm row)."""
    return keys.key_all_arms(row, rig) if keys.row(row).per_arm else keys.key(row, rig)


class _Mailbox:
    """Bounded FIFO of (payload, encoding) filled by a Zenoh callback; counts what it drops."""

    def __init__(self, stream: Stream, clock_s: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream
        self._clock_s = clock_s
        self.items: deque[tuple[bytes, str]] = deque(maxlen=stream.mailbox)
        self.last_kept_s = -1e9
        self.counts = {"received": 0, "decimated": 0, "overflowed": 0, "rejected": 0, "drawn": 0}

    def offer(self, sample: zenoh.Sample) -> None:
        now = self._clock_s()
        self.counts["received"] += 1
        if now - self.last_kept_s < self.stream.min_interval_s:
            self.counts["decimated"] += 1
            return
        self.last_kept_s = now
        if len(self.items) == self.items.maxlen:
            self.counts["overflowed"] += 1
        self.items.append((sample.payload.to_bytes(), str(sample.encoding)))

    def take(self) -> list[Message]:
        out = []
        while self.items:
            data, encoding = self.items.popleft()
            try:
                out.append(decode_declared(data, encoding))
            except MessageError:
                self.counts["rejected"] += 1
        return out


class LiveFeed:
    """Subscribes ``session`` to the :data:`STREAMS` of ``rig`` and hands the messages to ``draw``
    (``draw(row_name, message)``) from one thread of its own, every :data:`DRAW_INTERVAL_S`, then calls
    ``flush()`` (the drawer sends what it batched).

    Use as a context manager; :meth:`close` undeclares the subscribers first, then stops the thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        rig: str,
        draw: Callable[[str, Message], None],
        flush: Callable[[], None] = lambda: None,
    ) -> None:
        self._draw = draw
        self._flush = flush
        self._boxes = {s.row: _Mailbox(s) for s in STREAMS}
        self._ports = Ports(session, PROCESS, rig)
        for s in STREAMS:
            self._ports.subscribe(s.row, self._boxes[s.row].offer, all_arms=keys.row(s.row).per_arm)
        self._stop = threading.Event()
        self.draw_errors = 0
        self._thread = threading.Thread(target=self._run, name="view draw", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(DRAW_INTERVAL_S):
            self.draw_once()

    def draw_once(self) -> None:
        """Empty every mailbox into ``draw`` (the drawing thread's step)."""
        for row, box in self._boxes.items():
            for msg in box.take():
                self._draw(row, msg)
                box.counts["drawn"] += 1
        self._flush()

    def declared(self) -> dict[str, list[str]]:
        """The rows subscribed (``{"publishes": [], "subscribes": [row names]}``, as a service reports)."""
        return self._ports.declared()

    def counts(self) -> dict[str, dict[str, int]]:
        """Per stream: received, decimated, overflowed, rejected, drawn (see the module docstring)."""
        return {row: dict(box.counts) for row, box in self._boxes.items()}

    def close(self) -> None:
        self._ports.undeclare()
        self._stop.set()
        self._thread.join(5.0)

    def __enter__(self) -> LiveFeed:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_counts(path: Path | None, counts: dict) -> None:
    """A viewer's ``--stats FILE`` (its counts as JSON), replaced atomically (read at any time); None: no file."""
    if path is not None:
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(counts, indent=1) + "\n")
        tmp.replace(path)


def add_viewer_arguments(p: argparse.ArgumentParser, stats_help: str) -> None:
    """``--duration S`` and ``--stats FILE``, the flags every viewer of a live rig takes."""
    p.add_argument(
        "--duration", type=float, default=None, help="stop after S seconds (default: until Ctrl-C or SIGTERM)"
    )
    p.add_argument("--stats", type=Path, default=None, metavar="FILE", help=stats_help)
