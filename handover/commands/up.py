"""``handover up``: plant, vision and controller as separate processes on loopback, run to ``done``.

See :mod:`handover.live.up` for the orchestration and the summary.
"""

from __future__ import annotations

from handover.live.up import add_arguments, run

__all__ = ["add_arguments", "run"]
