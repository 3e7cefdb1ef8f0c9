"""Faults injected into a running rig at a stated sim time: ``handover up --fault SPEC``.

A hardware-in-the-loop rig is where people find out what a stalled camera or a crashed
controller does before the hardware meets it, so those faults can be asked for on the
command line and each run reports what was done when. A spec is ``ACTION:SERVICE@T[+D]``:

* ``pause:vision@6+0.15``: SIGSTOP the service at sim time 6 s, SIGCONT it 0.15 s (wall) later
  (a stalled process: its sockets stay open, nothing is sent or read);
* ``kill:controller@6``: SIGKILL (a crash; ``handover up`` then ends the run with the exit, unless
  the run has the standby, ``--standby``: then a controller's exit ends it only when no other
  controller runs, and the plant's failover hands authority to the one left);
* ``restart:plant@6``: SIGKILL and start the same command again (a new epoch of that service);
* ``kill:leader@6``: the same on whichever controller leads when the fault lands (:data:`LEADER`).

The service is one of :data:`shared.processes.SERVICES`; ``standby`` only with ``--standby``
(:func:`check_faults`). Sim time is the newest ground truth's (the plant's clock of the physics), so
a fault lands in the same phase of the hand-over however fast the host is. :class:`FaultInjector` runs the schedule
on a thread of its own and, on leaving, resumes anything it paused (a stopped child could not
obey the SIGTERM that stops it).
"""

from __future__ import annotations

import logging
import re
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from shared.errors import ConfigError
from shared.processes import PRIMARY_CONTROLLER, SERVICES, rig_services
from shared.rt import try_realtime

if TYPE_CHECKING:
    from handover.live.supervisor import Supervisor

log = logging.getLogger("handover.live.faults")

ACTIONS = ("pause", "kill", "restart")
LEADER = "leader"
"""A fault's target that is whichever controller leads when it lands (the plant's newest Authority as the
harness heard it): ``kill:leader@6``. With ``--standby`` a stalled leader may have failed over before,
so ``kill:controller@6`` could hit a process that no longer leads."""
INJECTOR_PRIORITY = 50
"""SCHED_FIFO of the injector's thread when granted (below the services' 60-80): on a saturated host a
SCHED_OTHER injector was starved by the rig's real-time threads and a kill meant for 6.0 s landed at
7.9 s of sim time, 1.4 s late."""
POLL_S = 0.002
"""How often the injector looks at the sim time (the plant's physics step is 1 ms)."""

_SPEC = re.compile(r"^(?P<action>[a-z]+):(?P<service>[a-z]+)@(?P<at>[0-9.]+)(?:\+(?P<for>[0-9.]+))?$")


@dataclass(frozen=True)
class Fault:
    """One fault: ``action`` on ``service`` at sim time ``at_s``; ``for_s`` the pause's length (s)."""

    action: str
    service: str
    at_s: float
    for_s: float = 0.0

    @property
    def spec(self) -> str:
        return f"{self.action}:{self.service}@{self.at_s:g}" + (f"+{self.for_s:g}" if self.action == "pause" else "")

    @classmethod
    def parse(cls, spec: str) -> Fault:
        """``ACTION:SERVICE@T[+D]`` (see the module doc); ConfigError saying what to fix otherwise."""
        m = _SPEC.match(spec.strip())
        if m is None:
            raise ConfigError(f"--fault {spec!r}: expected ACTION:SERVICE@T[+D], e.g. pause:vision@6+0.15")
        action, service = m["action"], m["service"]
        if action not in ACTIONS:
            raise ConfigError(f"--fault {spec!r}: unknown action {action!r}; known: {', '.join(ACTIONS)}")
        if service not in (*SERVICES, LEADER):
            raise ConfigError(f"--fault {spec!r}: unknown service {service!r}; known: {', '.join(SERVICES)}, {LEADER}")
        try:
            at_s, for_s = float(m["at"]), float(m["for"] or 0.0)
        except ValueError:
            raise ConfigError(f"--fault {spec!r}: T and D must be numbers of seconds") from None
        if action == "pause" and not for_s > 0.0:
            raise ConfigError(f"--fault {spec!r}: a pause needs its length, e.g. pause:{service}@{at_s:g}+0.15")
        if action != "pause" and m["for"] is not None:
            raise ConfigError(f"--fault {spec!r}: only a pause has a length (+D)")
        return cls(action, service, at_s, for_s)


def check_faults(faults: tuple[Fault, ...], standby: bool) -> tuple[Fault, ...]:
    """``faults`` when each names a service the run starts (:func:`shared.processes.rig_services`);
    ConfigError for one on ``standby`` without ``--standby``."""
    started = rig_services(standby)
    for f in faults:
        if f.service not in (*started, LEADER):
            raise ConfigError(f"--fault {f.spec!r}: {f.service} runs only with --standby")
    return faults


class FaultInjector:
    """Runs ``faults`` against the children of ``procs`` (a :class:`~handover.live.supervisor.Supervisor`)
    when ``sim_time()`` reaches each one's time; ``done`` lists what was done, for the summary."""

    def __init__(
        self,
        faults: tuple[Fault, ...],
        procs: Supervisor,
        sim_time: Callable[[], float],
        leader: Callable[[], str] = lambda: PRIMARY_CONTROLLER,
    ) -> None:
        self.pending = sorted(faults, key=lambda f: f.at_s)
        self.procs = procs
        self.leader = leader
        """Who :data:`LEADER` names when a fault lands."""
        self.sim_time = sim_time
        self.done: list[dict] = []
        self._paused: dict[str, threading.Timer] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="faults", daemon=True)

    def __enter__(self) -> FaultInjector:
        if self.pending:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        for name, timer in list(self._paused.items()):
            timer.cancel()
            self._resume(name)

    def _run(self) -> None:
        try_realtime(INJECTOR_PRIORITY)  # this thread only; refused: it polls at normal priority
        while self.pending and not self._stop.wait(POLL_S):
            t = self.sim_time()
            while self.pending and t >= self.pending[0].at_s:
                self._inject(self.pending.pop(0), t)

    def _inject(self, f: Fault, t_sim_s: float) -> None:
        asked = f.spec
        if f.service == LEADER:
            f = Fault(f.action, self.leader(), f.at_s, f.for_s)
        child = self.procs.children.get(f.service)
        if child is None or not child.running():
            log.warning("fault %s: %s is not running; skipped", f.spec, f.service)
            self.done.append({"fault": asked, "service": f.service, "t_sim_s": round(t_sim_s, 4), "done": False})
            return
        log.warning("fault %s at t=%.3f s", f.spec, t_sim_s)
        if f.action == "pause":
            child.proc.send_signal(signal.SIGSTOP)
            timer = threading.Timer(f.for_s, self._resume, (f.service,))
            self._paused[f.service] = timer
            timer.start()
        elif f.action == "kill":
            child.proc.kill()
        else:
            self.procs.restart(f.service)
        done = {"fault": asked, "service": f.service, "t_sim_s": round(t_sim_s, 4), "done": True}
        self.done.append({**done, "t_wall": round(time.time(), 3)})

    def _resume(self, name: str) -> None:
        self._paused.pop(name, None)
        child = self.procs.children.get(name)
        if child is not None and child.running():
            child.proc.send_signal(signal.SIGCONT)
