"""Progress lines of ``handover up`` and ``handover simulate`` while they run, on stderr.

Start-up (``up``: services started, all alive after X s), one line per controller phase
change (sim time, ``rho_1``, the worst internal force so far:
:func:`handover.metrics.two_hand_internal_force_N`), and the end. :class:`Progress` with
``enabled=False`` (``--quiet``) writes nothing. The lines are formatted by the pure
:func:`phase_line`; nothing here runs on a Zenoh thread.
"""

from __future__ import annotations

import sys
from typing import TextIO


def phase_line(t_sim_s: float, phase: str, rho1: float, worst_f_int_N: float | None) -> str:
    """``t=  4.113 s  switch        rho1=1.000  worst |f_int|=1.63 N`` (``-`` before the two-hand phase)."""
    worst = "-" if worst_f_int_N is None else f"{worst_f_int_N:.2f} N"
    return f"t={t_sim_s:7.3f} s  {phase:<12s}  rho1={rho1:.3f}  worst |f_int|={worst}"


class Progress:
    """Writes ``<prefix>: <line>`` to ``stream`` (default stderr) and flushes; nothing when not ``enabled``."""

    def __init__(self, prefix: str, enabled: bool = True, stream: TextIO | None = None) -> None:
        self.prefix = prefix
        self.enabled = enabled
        self._stream = stream

    def say(self, line: str) -> None:
        if self.enabled:
            stream = self._stream or sys.stderr
            print(f"{self.prefix}: {line}", file=stream, flush=True)

    def phase(self, t_sim_s: float, phase: str, rho1: float, worst_f_int_N: float | None) -> None:
        """One phase change (see :func:`phase_line`)."""
        self.say(phase_line(t_sim_s, phase, rho1, worst_f_int_N))
