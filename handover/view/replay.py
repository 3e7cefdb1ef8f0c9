"""A recording into the view: ``handover view FILE.mcap``.

Reads the recording with :func:`handover.tools.mcap.reader.iter_recorded` (log-time order) and draws every
rig message as the live view would, on the same ``sim_time`` timeline, as fast as it reads: the viewer's
timeline then plays it. Decimated as the live view is (:data:`handover.view.live.STREAMS`), on sim time:
a recording of ``handover record`` has every scene state and camera frame. A recording of ``handover
simulate --out`` has no scene states and no camera; its ground-truth channel's per-tick ``qpos`` (when
the run recorded it) moves the scene.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handover.tools.mcap.reader import iter_recorded
from handover.tools.mcap.schemas import COMPRESSED_IMAGE, RAW_IMAGE
from handover.tools.mcap.writer import SIM_TOPICS
from handover.view.draw import Drawer
from handover.view.live import STREAMS
from shared import keys
from shared.errors import MessageError

_INTERVAL_S = {keys.topic(s.row): s.min_interval_s for s in STREAMS if not keys.row(s.row).per_arm}
SIM_GROUND_TRUTH = "handover.SimGroundTruth"
FLUSH_EVERY = 1000
"""Messages drawn between two sends of the batched time series."""


def replay(path: Path, drawer: Drawer) -> dict[str, int]:
    """Draw every drawable message of the recording at ``path``; the count per topic drawn."""
    last_s: dict[str, float] = {}
    drawn: dict[str, int] = {}
    for rec in iter_recorded(path):
        t_s = rec.publish_time_ns * 1e-9
        if t_s - last_s.get(rec.topic, -1e9) < _INTERVAL_S.get(rec.topic, 0.0):
            continue
        if rec.schema_name == SIM_GROUND_TRUTH and rec.topic == SIM_TOPICS["ground_truth"]:
            t_sim = float(rec.obj["t_sim_s"])
            if all(rec.obj.get("holding", ())):  # the paper's internal force: while both hands hold
                drawer.internal_force(t_sim, float(np.linalg.norm(rec.obj["f_int_xy"])))
            if "qpos" not in rec.obj:
                continue
            drawer.scene(t_sim, np.asarray(rec.obj["qpos"], dtype=np.float64))
        elif rec.message_type or rec.schema_name in (RAW_IMAGE, COMPRESSED_IMAGE):
            try:
                msg = rec.message()
            except MessageError:
                continue
            drawer.draw(rec.topic, msg)
        else:
            continue
        last_s[rec.topic] = t_s
        drawn[rec.topic] = drawn.get(rec.topic, 0) + 1
        if sum(drawn.values()) % FLUSH_EVERY == 0:
            drawer.flush()
    drawer.flush()
    return drawn
