"""A child process that is started and always stopped: own process group, one log file, ended with its
parent, stopped within bounded time on any host.

:class:`ChildProcess` is the one way the project's commands start another process
(:class:`handover.live.supervisor.Supervisor` starts the rig's services through it, ``handover up --view``
the view). Stopping: SIGTERM (and SIGCONT, for a child paused by a fault), :data:`STOP_TIMEOUT_S` of
grace, SIGQUIT (the services dump their stacks), :data:`STACK_DUMP_S`, SIGKILL, then at most
:data:`KILL_WAIT_S` for the exit; every wait is one blocking ``poll`` of the child's pidfd, so a starved
waiter needs the GIL once. A SIGKILLed child's threads are lifted (:func:`shared.rt.lift_process`): a
killed process must still be scheduled to exit. The child receives SIGTERM when its parent dies, even by
SIGKILL (Linux ``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import signal
import subprocess
from pathlib import Path

from shared.rt import lift_process

log = logging.getLogger("handover.process")

STOP_TIMEOUT_S = 10.0
"""SIGTERM grace before SIGKILL."""
STACK_DUMP_S = 1.0
"""After the grace, SIGQUIT (a service's stack dump) this long before the SIGKILL."""
KILL_WAIT_S = 2.0
"""After SIGKILL, the longest wait for the exit; a child still there is reported and left."""


_ROOT = Path(__file__).resolve().parents[1]
"""The checkout (the folder above the ``handover`` package): the children's working directory and first entry
of their PYTHONPATH."""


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
