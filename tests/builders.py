"""What test modules import besides the fixtures of tests/conftest.py: the paper's internal-force bound
as the tests state it, a torque command of one period, and one ``handover up`` run of the rig's
processes (the harness in the calling test's process), returning its summary."""

from __future__ import annotations

import io
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf import descriptor_pool, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from helpers_zenoh import show_summary, unique_rig
from mcap.reader import make_reader

from handover.live import up
from handover.live.faults import Fault
from handover.progress import Progress
from shared.arms import Arm
from shared.config import DEFAULTS, RunConfig
from shared.messages import PROCESS_EPOCH, TorqueCommand

INTERNAL_FORCE_BOUND_N = 4.0
"""The paper's bound on the internal force during the hand-over (section 4.3: "less than 4 [N]"), N.
Stated here, not imported from shared.paper, whose constant the code under test uses."""


def torque_command(arm: Arm, k: int, tau_Nm: float, epoch: int = PROCESS_EPOCH, **fields: Any) -> TorqueCommand:
    """Arm ``arm``'s command of period ``k`` (seq ``k``, sim time ``k`` default periods), ``tau_Nm`` on each of
    its 6 joints, from controller run ``epoch``; ``fields``: any other field (``share``, ``t_mono_ns``)."""
    return TorqueCommand(
        seq=k, t_sim_s=k * DEFAULTS.period_s, arm=arm, k=k, tau=np.full(6, tau_Nm), epoch=epoch, **fields
    )


def run_up(
    out_dir: Path,
    run: RunConfig = DEFAULTS,
    faults: Sequence[str] = (),
    progress: io.StringIO | None = None,
    shown: Sequence[str] = (),
    stop: threading.Event | None = None,
    **up_fields: Any,
) -> dict:
    """One ``handover up`` run of ``run`` (real processes; the harness in this process) with ``faults``
    (``ACTION:SERVICE@T`` specs), its files in ``out_dir``; its summary.

    The run gets a rig name of its own (:func:`helpers_zenoh.unique_rig`) and, unless ``up_fields`` give
    ``port_base``, the free block of ports ``handover up`` picks itself (one more with a standby);
    ``up_fields``: any other :class:`handover.live.up.UpConfig` field (``port_base``, ``hosts``, ``link``,
    ...). ``stop``: as the signal handler of ``handover up`` sets it. The progress lines go to ``progress``
    (None: nowhere); the summary's ``shown`` fields are printed, for pytest to show with a failure."""
    up_fields.setdefault("rig", unique_rig())
    got = up.run_up(
        up.UpConfig(run, out_dir=out_dir, faults=tuple(Fault.parse(f) for f in faults), **up_fields),
        stop,
        progress=Progress("handover up", stream=io.StringIO() if progress is None else progress),
    )
    if shown:
        show_summary(got, *shown)
    return got


def decode_with_file_schema(path: Path, topic: str) -> list:
    """The messages of ``topic`` decoded with the schema stored in the recording (not our classes)."""
    out = []
    with open(path, "rb") as f:
        for schema, channel, m in make_reader(f).iter_messages(topics=[topic]):
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            pool = descriptor_pool.DescriptorPool()
            for fd in FileDescriptorSet.FromString(schema.data).file:
                pool.Add(fd)
            cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            out.append((schema.name, cls.FromString(m.data)))
    return out
