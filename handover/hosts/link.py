"""A userspace link emulator: TCP relays with one-way delay, jitter and a partition.

The kernel here has no netem, so the inter-host paths of the split rig (:mod:`handover.hosts.netns`)
run through these relays. A :class:`Relay` listens on one address; each connection it accepts is
joined to a new connection to its target, and each direction goes through a :class:`Pipe`:

* **one-way delay** ``delay_ms``: a chunk read at ``t`` is written at ``t + delay``;
* **jitter** ``jitter_ms``: each chunk's delay drawn uniformly from ``delay ± jitter`` (clipped at
  0), never written before the chunk read before it (TCP keeps byte order: jitter bunches, never
  reorders);
* **partition** (:class:`Partition`): ``hold`` (default) writes nothing whose release falls in the
  window and all of it, in order, at its end; ``drop`` resets every connection at its start and
  refuses new ones until its end.

Chunks are what one ``recv`` returns (up to :data:`CHUNK_BYTES`), ``TCP_NODELAY`` on both sides;
each direction records every chunk's measured delay (:meth:`Relay.stats`). ``handover link --spec
FILE`` (:func:`serve`) runs a set of relays as a process of its own at SCHED_FIFO 75; SIGUSR1 starts
the spec's partition, SIGTERM stops the relays and writes the figures to the spec's ``stats`` file.
Only sockets, threads and the clock: tested on loopback without root. Why each rule: docs/hosts.md.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import random
import signal
import socket
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from shared.errors import ConfigError

log = logging.getLogger("handover.hosts.link")

CLOSE_JOIN_S = 2.0
"""How long :meth:`Relay.close` waits, in all, for its pipes' threads to end."""
CHUNK_BYTES = 65536
"""Largest read of one chunk."""
CONNECT_TIMEOUT_S = 2.0
"""How long a relay waits for its target to accept a connection before it closes the client's."""
PARTITION_MODES = ("hold", "drop")
RT_PRIORITY = 75
"""SCHED_FIFO priority of the relay process's threads (below the services' 80, as the router's)."""


@dataclass(frozen=True)
class LinkSpec:
    """The emulated link of every relay of a run: one-way delay and jitter per direction (ms), and
    the partition that SIGUSR1 (or :meth:`Partition.start`) starts."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    partition_for_s: float = 0.0
    partition_mode: str = "hold"
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.delay_ms >= 0 and self.jitter_ms >= 0 and self.partition_for_s >= 0):
            raise ConfigError(f"link delay, jitter and partition must be >= 0: {self}")
        if self.partition_mode not in PARTITION_MODES:
            raise ConfigError(f"partition mode {self.partition_mode!r}: expected one of {PARTITION_MODES}")


class Partition:
    """One partition window on the monotonic clock, shared by every pipe of a set of relays."""

    def __init__(self, mode: str = "hold") -> None:
        if mode not in PARTITION_MODES:
            raise ConfigError(f"partition mode {mode!r}: expected one of {PARTITION_MODES}")
        self.mode = mode
        self.start_s = float("inf")
        self.end_s = float("-inf")
        self.started = 0
        self._on_drop: list = []

    def start(self, duration_s: float) -> None:
        """From now for ``duration_s``; in ``drop`` mode every registered connection is reset now."""
        now = time.monotonic()
        self.end_s = now + duration_s
        self.start_s = now
        self.started += 1
        if self.mode == "drop":
            for drop in list(self._on_drop):
                drop()

    def active(self, now_s: float) -> bool:
        return self.start_s <= now_s < self.end_s

    def hold_until(self, release_s: float) -> float:
        """When a chunk due at ``release_s`` may be written (hold mode): the window's end if it
        falls inside the window, else ``release_s``."""
        return self.end_s if self.start_s <= release_s < self.end_s else release_s


class Pipe:
    """One direction of a relayed connection: read ``src``, write ``dst`` at each chunk's release time.

    The reader stamps each chunk ``t_read`` and gives it the release time
    ``max(t_read + d, previous release)`` with ``d`` the delay drawn for it (see the module doc),
    the writer sleeps until then (and past a held partition) and writes it. An end of stream is
    passed on as a write shutdown after the last chunk; an error closes both sockets.
    """

    def __init__(
        self,
        name: str,
        src: socket.socket,
        dst: socket.socket,
        link: LinkSpec,
        partition: Partition,
        rng: random.Random,
        on_close: Callable[[], None],
    ) -> None:
        self.name = name
        self.src, self.dst = src, dst
        self.delay_s = link.delay_ms * 1e-3
        self.jitter_s = link.jitter_ms * 1e-3
        self.partition = partition
        self.rng = rng
        self.on_close = on_close
        self.chunks = 0
        self.bytes = 0
        self.delays_s = array("d")
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._last_release = 0.0
        self.threads = [
            threading.Thread(target=self._read, name=f"{name} read", daemon=True),
            threading.Thread(target=self._write, name=f"{name} write", daemon=True),
        ]

    def start(self) -> None:
        for t in self.threads:
            t.start()

    def _draw_delay(self) -> float:
        if self.jitter_s == 0.0:
            return self.delay_s
        return max(0.0, self.delay_s + self.rng.uniform(-self.jitter_s, self.jitter_s))

    def _read(self) -> None:
        try:
            while True:
                data = self.src.recv(CHUNK_BYTES)
                t_read = time.monotonic()
                if not data:
                    break
                release = max(t_read + self._draw_delay(), self._last_release)
                self._last_release = release
                self._queue.put((t_read, release, data))
        except OSError:
            pass
        self._queue.put(None)

    def _write(self) -> None:
        try:
            while (item := self._queue.get()) is not None:
                t_read, release, data = item
                while True:  # sleep to the release time; a partition started meanwhile holds it longer
                    due = self.partition.hold_until(release)
                    wait = due - time.monotonic()
                    if wait <= 0:
                        break
                    time.sleep(wait)
                self.dst.sendall(data)
                self.delays_s.append(time.monotonic() - t_read)
                self.chunks += 1
                self.bytes += len(data)
            self.dst.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        self.on_close()


@dataclass(frozen=True)
class RelaySpec:
    """One relay: it listens on ``listen`` and forwards each connection to ``target`` ((host, port) each)."""

    name: str
    listen: tuple[str, int]
    target: tuple[str, int]


class Relay:
    """A listening socket whose connections are each joined to a new one to the target through two pipes."""

    def __init__(self, spec: RelaySpec, link: LinkSpec, partition: Partition) -> None:
        self.spec = spec
        self.link = link
        self.partition = partition
        self.rng = random.Random(f"{link.seed}/{spec.name}")
        self.pipes: list[Pipe] = []
        self.connections = 0
        self.refused = 0
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self._closed = threading.Event()
        self.listener = socket.create_server(spec.listen, reuse_port=False)
        self.address = self.listener.getsockname()[:2]
        partition._on_drop.append(self.drop_all)
        self._accept_thread = threading.Thread(target=self._accept, name=f"{spec.name} accept", daemon=True)
        self._accept_thread.start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            if self.partition.mode == "drop" and self.partition.active(time.monotonic()):
                self.refused += 1
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.spec.target, timeout=CONNECT_TIMEOUT_S)
            except OSError:
                self.refused += 1
                client.close()
                continue
            upstream.settimeout(None)
            self._join(client, upstream)

    def _join(self, client: socket.socket, upstream: socket.socket) -> None:
        for s in (client, upstream):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        pair = (client, upstream)
        done = {"n": 0}

        def on_close() -> None:  # both directions ended: close the pair
            with self._lock:
                done["n"] += 1
                last = done["n"] == 2
            if last:
                for s in pair:
                    s.close()

        n = self.connections
        forward = Pipe(f"{self.spec.name}#{n} >", client, upstream, self.link, self.partition, self.rng, on_close)
        back = Pipe(f"{self.spec.name}#{n} <", upstream, client, self.link, self.partition, self.rng, on_close)
        with self._lock:
            self.connections += 1
            self.pipes += [forward, back]
            self._socks += [client, upstream]
        forward.start()
        back.start()

    def drop_all(self) -> None:
        """Reset every open connection (a ``drop`` partition)."""
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        """Stop accepting, reset every connection and wait for each pipe's threads to end (up to
        :data:`CLOSE_JOIN_S` in all), so that :meth:`stats` after it counts every chunk written: a
        writer counts a chunk after its write, which its reader at the far end may already have
        (a test read 19 of 20 chunks so beside two busy loops)."""
        self._closed.set()
        self.listener.close()
        self.drop_all()
        t_end = time.monotonic() + CLOSE_JOIN_S
        with self._lock:
            threads = [t for p in self.pipes for t in p.threads]
        for t in threads:
            t.join(max(0.0, t_end - time.monotonic()))

    def stats(self) -> dict:
        """Connections accepted and refused, and per direction (``forward``: towards the target)
        the sum over connections of chunks and bytes, with the delays of all of them."""
        out: dict = {"connections": self.connections, "refused": self.refused}
        for direction, sign in (("forward", ">"), ("back", "<")):
            out[direction] = pipe_stats([p for p in self.pipes if p.name.endswith(sign)])
        return out


def pipe_stats(pipes: list[Pipe]) -> dict:
    """Chunks and bytes written by ``pipes``, and the measured delay of their chunks (ms: p50, p99, max)."""
    import numpy as np

    from shared.rt import percentiles

    delays_ms = 1e3 * np.concatenate([np.frombuffer(p.delays_s, dtype="d") for p in pipes] or [np.zeros(0)])
    d = percentiles(delays_ms)
    return {
        "chunks": sum(p.chunks for p in pipes),
        "bytes": sum(p.bytes for p in pipes),
        "delay_ms": {"p50": round(d.p50, 3), "p99": round(d.p99, 3), "max": round(d.max, 3)}
        if delays_ms.size
        else None,
    }


def serve(spec_path: Path) -> int:
    """``handover link --spec FILE``: run the relays of a JSON spec until SIGTERM (see the module doc).

    The spec: ``{"link": LinkSpec fields, "relays": [{"name", "listen": [host, port], "target": [host,
    port]}], "stats": path}``."""
    from shared.rt import enter_realtime
    from shared.service_io import setup_logging, stop_on_signals

    spec = json.loads(Path(spec_path).read_text())
    link = LinkSpec(**spec["link"])
    setup_logging("link")
    enter_realtime(RT_PRIORITY, log)  # before the threads: they inherit the policy
    partition = Partition(link.partition_mode)
    relays = [
        Relay(RelaySpec(r["name"], tuple(r["listen"]), tuple(r["target"])), link, partition) for r in spec["relays"]
    ]
    log.info("%d relays up, link %s", len(relays), asdict(link))
    started = []

    def on_partition(*_: object) -> None:
        started.append(time.monotonic())
        partition.start(link.partition_for_s)
        log.info("partition (%s) of %.3f s started", link.partition_mode, link.partition_for_s)

    previous = signal.signal(signal.SIGUSR1, on_partition)
    try:
        with stop_on_signals(signal.SIGTERM, signal.SIGINT) as stop:
            while not stop.wait(0.5):
                pass
    finally:
        signal.signal(signal.SIGUSR1, previous)
        for r in relays:
            r.close()
        stats = {"relays": {r.spec.name: r.stats() for r in relays}, "partitions_started": len(started)}
        Path(spec["stats"]).write_text(json.dumps(stats))
    return 0
