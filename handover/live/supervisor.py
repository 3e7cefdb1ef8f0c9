"""Child processes that are started and always stopped, in a given order.

:class:`Supervisor` starts named commands (``start``) as :class:`~handover.process.ChildProcess`
(own process group, one log file each, ended with their parent), says whether one has died
(``check``), and stops them all in a given order (``stop_all``). Use it as a context manager so every
path, an exception or Ctrl-C included, stops what it started: a Ctrl-C in the terminal reaches the
supervising process only, which stops the children in order.

Stopping is bounded on any host, however starved: each child's stop has deadlines
(:class:`~handover.process.ChildProcess`), a child still there after its SIGKILL is logged and the next
one stopped, and once all were, each one not yet gone gets :data:`~handover.process.KILL_WAIT_S` more
(:func:`stop_bound_s` is the longest ``stop_all`` takes). The stopping thread runs above the services
(:class:`shared.rt.AboveServices`, SCHED_FIFO :data:`~shared.rt.STOP_PRIORITY`; refused, it keeps its
deadlines). ``tests/test_stop.py`` reproduces the starved case on one CPU.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from handover import process
from handover.process import KILL_WAIT_S, ChildProcess
from shared.rt import AboveServices

log = logging.getLogger("handover.live.supervisor")

JOIN_S = 5.0
"""The longest wait for a helper thread (the spawner) to end."""


def stop_bound_s(n_children: int) -> float:
    """The longest :meth:`Supervisor.stop_all` of ``n_children`` takes (s), every child needing its
    whole grace and a SIGKILL: the sum of each one's deadlines."""
    return n_children * (process.STOP_TIMEOUT_S + process.STACK_DUMP_S + 2 * process.KILL_WAIT_S) + JOIN_S


_T = TypeVar("_T")


class _Spawner:
    """A thread that runs the calls given to :meth:`call` (starting children) until :meth:`close`."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="spawner", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (item := self._q.get()) is not None:
            fn, box, done = item
            try:
                box.append(fn())
            except BaseException as exc:  # noqa: BLE001 - handed back to the caller, who raises it
                box.append(exc)
            done.set()

    def call(self, fn: Callable[[], _T]) -> _T:
        box: list = []
        done = threading.Event()
        self._q.put((fn, box, done))
        done.wait()
        if isinstance(box[0], BaseException):
            raise box[0]
        return box[0]

    def close(self) -> None:
        self._q.put(None)
        self._thread.join(JOIN_S)


class ChildExited(RuntimeError):
    """A child ended before the run did; ``reason`` is the one-line why, the message adds the log's tail."""

    def __init__(self, name: str, code: int, reason: str, tail: str) -> None:
        how = (
            f"killed by {signal.Signals(-code).name}"
            if code < 0 and -code in signal.valid_signals()
            else f"exited with code {code}"
        )
        self.reason = f"{name} {how}: {reason}"
        super().__init__(f"{self.reason}\n{tail}")


class Supervisor:
    """The children of one run by name, logs in ``log_dir/<name>.log``, stopped in ``stop_order``.

    ``stop_order`` lists names to stop first, in that order; any other child is stopped after
    them, latest started first.
    """

    def __init__(self, log_dir: Path, stop_order: tuple[str, ...] = ()) -> None:
        self.log_dir = Path(log_dir)
        self.stop_order = stop_order
        self.children: dict[str, ChildProcess] = {}
        self._lock = threading.Lock()  # a restart (another thread) is never seen by check() as an exit
        self._spawner: _Spawner | None = None

    def start(self, name: str, cmd: list[str]) -> ChildProcess:
        """Start ``cmd`` as child ``name``; raises ValueError if that name is already running."""
        if name in self.children and self.children[name].running():
            raise ValueError(f"{name} is already running")
        child = ChildProcess(name, cmd, self.log_dir / f"{name}.log")
        self.children[name] = child
        return child

    def restart(self, name: str) -> ChildProcess:
        """SIGKILL child ``name`` and start its command again (a new run of that process; its log
        goes on in the same file). Callable from any thread: the new child is started by a thread
        that lives until :meth:`stop_all`, since Linux sends the death signal when the *thread* that
        started a child ends (a child started by a short-lived thread got SIGTERM with it)."""
        if self._spawner is None:
            self._spawner = _Spawner()
        with self._lock:
            old = self.children[name]
            old.proc.kill()
            old.stop()
            child = self._spawner.call(lambda: ChildProcess(name, old.cmd, old.log_path, append=True))
            self.children[name] = child
            return child

    def check(self, published: Callable[[str], str] | None = None, spare: Callable[[str], bool] | None = None) -> None:
        """Raise :class:`ChildExited` for the first child that has exited: the reason is what
        ``published(name)`` returns (e.g. a fault the child published before it exited), else its
        log's last error line. A child for which ``spare(name)`` is true is not counted (``handover up
        --standby``: a controller whose exit the other controller covers)."""
        with self._lock:
            exited = [c for c in self.children.values() if not c.running()]
        exited = [c for c in exited if spare is None or not spare(c.name)]
        for c in exited[:1]:
            reason = (
                (published(c.name) if published else "") or c.last_error() or "no error logged (see the log's tail)"
            )
            raise ChildExited(c.name, c.proc.returncode, reason, c.tail())

    def stop_all(self) -> None:
        """Stop every child (see the class doc for the order), within :func:`stop_bound_s`, above the
        services' priority (module doc); a non-zero exit code is logged."""
        rest = [n for n in reversed(self.children) if n not in self.stop_order]
        with AboveServices() as above:
            if not above.granted and any(c.running() for c in self.children.values()):
                log.info("stopping without a real-time priority (%s): deadlines only", above.refused)
            order = [n for n in self.stop_order if n in self.children] + rest
            for name in order:
                code = self.children[name].stop()
                if code not in (0, None):
                    log.warning("%s exited with code %s", name, code)
            for name in order:  # a killed child a busier one starved may exit now the others are gone
                child = self.children[name]
                if child.proc.returncode is None and child.exited_within(KILL_WAIT_S):
                    log.warning("%s exited with code %s once the others were stopped", name, child.proc.returncode)
            if self._spawner is not None:
                self._spawner.close()
                self._spawner = None

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
