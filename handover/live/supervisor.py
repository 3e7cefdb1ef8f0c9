"""Child processes that are started and always stopped: own process group, one log file each,
ended with their parent.

:class:`Supervisor` starts named commands (``start``), says whether one has died
(``check``), and stops them all in a given order (``stop_all``). Use it as a context manager so
every path, an exception or Ctrl-C included, stops what it started. Each child runs in its own
process group (a Ctrl-C in the terminal reaches the supervising process only, which stops the
children in order) and receives SIGTERM when the supervising process dies, even by SIGKILL (Linux
``PR_SET_PDEATHSIG``).

Stopping is bounded on any host, however starved (issue 16: on one CPU ``handover up`` never
returned). Every wait has a deadline: SIGTERM (and SIGCONT, for a child paused by a fault),
:data:`STOP_TIMEOUT_S` of grace, SIGQUIT (the services dump their stacks), :data:`STACK_DUMP_S`,
SIGKILL, then at most :data:`KILL_WAIT_S` for the exit; a child still there then is logged and the
next one stopped, and once all were, each one not yet gone gets :data:`KILL_WAIT_S` more
(:func:`stop_bound_s` is the longest ``stop_all`` takes). The stopping thread runs above the services
(:class:`shared.rt.AboveServices`, SCHED_FIFO :data:`~shared.rt.STOP_PRIORITY`; refused, it keeps its
deadlines) and waits in one blocking ``poll`` of the child's pidfd per deadline. A SIGKILLed child's
threads are lifted just below it (:func:`shared.rt.lift_process`): a killed process runs no user code
but must be scheduled to exit. Reproduced on one CPU with a SCHED_FIFO 70 spinner beside the rig
(``tests/test_stop.py``): vision (60), SIGKILLed, could not run to exit, and the old supervisor waited
for it without end.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import select
import signal
import subprocess
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from shared.rt import AboveServices, lift_process

log = logging.getLogger("handover.live.supervisor")

STOP_TIMEOUT_S = 10.0
"""SIGTERM grace before SIGKILL."""
STACK_DUMP_S = 1.0
"""After the grace, SIGQUIT (a service's stack dump) this long before the SIGKILL."""
KILL_WAIT_S = 2.0
"""After SIGKILL, the longest wait for the exit; a child still there is reported and left."""
JOIN_S = 5.0
"""The longest wait for a helper thread (the spawner) to end."""


def stop_bound_s(n_children: int) -> float:
    """The longest :meth:`Supervisor.stop_all` of ``n_children`` takes (s), every child needing its
    whole grace and a SIGKILL: the sum of each one's deadlines."""
    return n_children * (STOP_TIMEOUT_S + STACK_DUMP_S + 2 * KILL_WAIT_S) + JOIN_S


_ROOT = Path(__file__).resolve().parents[1]
"""The checkout: the children's working directory and first entry of their PYTHONPATH."""


class ChildProcess:
    """One started command; output to ``log_path``; :meth:`stop` always ends it."""

    def __init__(self, name: str, cmd: list[str], log_path: Path, append: bool = False) -> None:
        self.name = name
        self.cmd = cmd
        self.log_path = log_path
        self._log = open(log_path, "ab" if append else "wb")  # noqa: SIM115 - the child's output until stop()
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "egl")
        env["PYTHONPATH"] = os.pathsep.join([str(_ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        self._killed = False
        self.proc = subprocess.Popen(
            cmd,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=_ROOT,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> int | None:
        """SIGTERM, SIGQUIT after :data:`STOP_TIMEOUT_S`, SIGKILL :data:`STACK_DUMP_S` later; the exit
        code (negative: the signal), None if the child outlived :data:`KILL_WAIT_S` after its SIGKILL."""
        if self.proc.poll() is None and self._killed:  # stopped before: only its exit is waited for
            self.exited_within(KILL_WAIT_S)
        elif self.proc.poll() is None:
            self._signal(signal.SIGTERM)
            self._signal(signal.SIGCONT)  # a child paused by a fault acts on its SIGTERM only once continued
            if not self.exited_within(STOP_TIMEOUT_S):
                log.warning(
                    "%s did not stop within %.0f s; its stacks (SIGQUIT) are in %s; killing it",
                    self.name,
                    STOP_TIMEOUT_S,
                    self.log_path,
                )
                self._signal(signal.SIGQUIT)  # the services dump every thread's stack on it
                self.exited_within(STACK_DUMP_S)
                self._signal(signal.SIGKILL)
                lift_process(self.proc.pid)  # to exit it must run: above any service that would starve it
                self._killed = True
                if not self.exited_within(KILL_WAIT_S):
                    log.error(
                        "%s (pid %d) still there %.0f s after SIGKILL; left to the kernel",
                        self.name,
                        self.proc.pid,
                        KILL_WAIT_S,
                    )
        self._log.close()
        return self.proc.returncode

    def _signal(self, signum: int) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signum)

    def exited_within(self, timeout_s: float) -> bool:
        """Whether the child exited (and was reaped) within ``timeout_s``: one blocking ``poll`` on
        its pidfd, so a starved waiter needs the GIL once, not at every step of a sleep loop."""
        if self.proc.poll() is not None:
            return True
        try:
            fd = os.pidfd_open(self.proc.pid)
        except (AttributeError, OSError):  # no pidfd (not Linux >= 5.3): Popen's own sleep loop
            fd = None
        if fd is not None:
            try:
                p = select.poll()
                p.register(fd, select.POLLIN)
                p.poll(timeout_s * 1e3)
            finally:
                os.close(fd)
            return self.proc.poll() is not None
        try:
            self.proc.wait(timeout_s)
            return True
        except subprocess.TimeoutExpired:
            return False

    def last_error(self) -> str:
        """The message of the child's last ERROR/CRITICAL line of the project's loggers ("" when there is
        none); Zenoh's own lines (link errors while peers come and go) are not the child's reason."""
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        for ln in reversed(lines):
            for level in (" ERROR handover.", " CRITICAL handover."):
                if level in ln:
                    return ln.split(level, 1)[1].split(": ", 1)[-1].strip()
        return ""

    def tail(self, n: int = 30) -> str:
        """The last ``n`` lines of the log ("" if it cannot be read)."""
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies, even by SIGKILL (Linux prctl)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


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
