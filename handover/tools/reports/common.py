"""What the reports share: the verdict levels, matplotlib's Agg backend, the messages of a type."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from handover.tools.mcap.reader import Recorded, iter_recorded
from shared import keys
from shared.errors import ConfigError
from shared.processes import CONTROLLERS

if TYPE_CHECKING:
    pass

Progress = Callable[[str], None]

OK, NO_DATA, WARN, ERROR = "OK", "NO DATA", "WARN", "ERROR"
LEVEL = {OK: 0, NO_DATA: 1, WARN: 2, ERROR: 3}
"""A check without data is never OK: the verdict of a report with one is at least NO DATA."""
MAX_LISTED_MISSES = 50


def pyplot() -> ModuleType:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def messages_of_type(path: Path, message_type: str) -> list[Recorded]:
    return [r for r in iter_recorded(path) if r.message_type == message_type]


def fmt(v: float, digits: int = 1) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def controller_of_topic(topic: str) -> str:
    """The controller whose per-controller topic this is (``/standby/timing`` -> ``standby``; the first
    controller for a topic of no per-controller row)."""
    try:
        return keys.controller_of(keys.key_for_topic(topic, "RIG"))
    except ConfigError:
        return CONTROLLERS[0]
