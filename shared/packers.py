"""Fast wire encoders for messages sent every tick: the payload of :meth:`Message.encode
<shared.messages.Message.encode>`, byte for byte, without building and checking a frozen dataclass
per message (``tests/test_controller_parts.py`` compares the bytes).

The generic encode costs a TorqueCommand ~11 us and a ControllerState ~13 us (measured); packed from
a map kept for the purpose, ~1.7 and ~4 us. Only for messages whose fields the sender knows to be of
the right type: Python ints, floats and strings, and float64 arrays (passed as arrays or as flat lists
of floats, sent as flat lists, as the generic encode does).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import msgpack
import numpy as np

from shared.arms import ARMS, Arm
from shared.messages import PROCESS_EPOCH, SCHEMA_VERSION, Message, TorqueCommand


class MessagePacker:
    """Payloads of one message type ``msg_cls``, byte for byte what ``msg_cls(...).encode()`` gives;
    ``constant`` fields are set once."""

    def __init__(self, msg_cls: type[Message], **constant: object) -> None:
        self._pack = msgpack.Packer(use_bin_type=True, autoreset=True).pack
        self._map: dict = {"type": msg_cls._tag, "schema": SCHEMA_VERSION}
        self._map.update({c[0]: None for c in msg_cls._codecs})  # the wire order of the generic encode
        self._map.update(epoch=PROCESS_EPOCH, **constant)

    def pack(self, **fields: object) -> bytes:
        """The payload with ``fields`` (every field not constant; ``t_mono_ns`` is taken now)."""
        m = self._map
        m.update(fields)
        m["t_mono_ns"] = time.monotonic_ns()
        for name, v in fields.items():
            if type(v) is np.ndarray:
                m[name] = v.ravel().tolist()
        return self._pack(m)


class TorqueEncoder:
    """Every arm's :class:`~shared.messages.TorqueCommand` payload of one tick (:class:`MessagePacker`),
    for the rig's ``arms`` (the paper's two by default)."""

    def __init__(self, arms: Sequence[Arm] = ARMS) -> None:
        self._packers = [MessagePacker(TorqueCommand, arm=arm.key) for arm in arms]  # packed as on the wire

    def encode(self, seq: int, t_s: float, k: int, tau: np.ndarray, t_recv_ns: int, share: float = 1.0) -> list[bytes]:
        """The payloads of ``TorqueCommand(seq, t_s, arm, k, tau[i], t_recv_ns, share)`` for every arm, in
        row order; ``tau`` (n, 6) float64, already scaled by ``share``."""
        return [
            p.pack(seq=seq, t_sim_s=t_s, k=k, tau=row, t_recv_ns=t_recv_ns, share=float(share))
            for p, row in zip(self._packers, tau.tolist())
        ]
