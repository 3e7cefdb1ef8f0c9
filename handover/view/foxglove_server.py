"""``handover foxglove``: the live rig served to Foxglove (and PlotJuggler) over the Foxglove WebSocket
protocol (``foxglove.websocket.v1``), with foxglove-sdk's server (the optional extra ``[foxglove]``).

It reads the rig as ``handover view`` does (:class:`handover.view.live.LiveFeed`: its own process at
normal priority, decimated, dropping what it cannot send, so it cannot delay the rig) and gives each
message to :class:`FoxgloveBridge`, which logs it on the server's channels:

* ``/foxglove/scene`` (``foxglove.SceneUpdate``, once a second) and ``/foxglove/tf``
  (``foxglove.FrameTransforms``, every scene state the feed keeps, 30 Hz): the arms, the base and the
  pendulum, as in the recordings (:mod:`handover.tools.foxglove`, protobuf);
* the camera as ``foxglove.CompressedImage`` (JPEG, JSON) on its key's topic, 10 Hz;
* every other rig message the feed reads, as JSON with its JSON Schema on its key's topic (as in a
  recording, :mod:`handover.tools.mcap.schemas`): controller state, tip estimates, ground truth,
  timing, the plant's faults, the grippers;
* :data:`PLOTS` (``/handover/plots``): rho1, rho2, the commanded and the measured internal force, the
  paper's 4 N bound, the tilt estimate (deg), the loop's lateness, compute and tip age (the largest
  of each timing batch), one flat JSON object per message, ``t_sim_s`` beside, the same series as
  ``handover view`` plots;
* :data:`EVENTS` (``/handover/events``, ``foxglove.Log``): the events of
  :class:`handover.view.events.RigEvents`.

A slow client cannot hold anything up: the server queues at most :data:`CLIENT_BACKLOG` messages per
client and drops beyond that for one that does not read (foxglove-sdk's ``message_backlog_size``).
The layout ``docs/foxglove_layout.json`` opens these panels.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from handover.tools.foxglove import PROTOBUF, SCENE_TOPIC, TF_TOPIC, FoxgloveScene, file_descriptor_set
from handover.tools.mcap.schemas import (
    COMPRESSED_IMAGE,
    SCHEMA_PREFIX,
    frame_to_image_json,
    image_schema,
    message_schema,
    message_to_json,
)
from handover.view.events import RigEvents, internal_force_N
from shared import keys
from shared.arms import ARMS
from shared.messages import (
    MESSAGE_TYPES,
    CameraFrame,
    ControllerState,
    ControllerTiming,
    GroundTruth,
    Message,
    SceneState,
)
from shared.paper import INTERNAL_FORCE_BOUND_N

DEFAULT_PORT = 8765
"""Foxglove's own default port for a WebSocket connection."""
PLOTS = "/handover/plots"
EVENTS = "/handover/events"
CLIENT_BACKLOG = 256
"""Messages queued per client that has not read them (foxglove-sdk drops beyond them)."""
IMAGE_FORMAT = "jpeg"
IMAGE_SCHEMA = COMPRESSED_IMAGE
"""The schema of :data:`IMAGE_FORMAT`'s images (:func:`~handover.tools.mcap.schemas.frame_to_image_json`)."""
URL_PREFIX = "handover foxglove: "
"""The line the command prints once it serves, followed by the ``ws://`` URL."""
LOG_LEVEL = {"INFO": 2, "WARN": 3}
"""``foxglove.Log`` levels."""
LOG_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "level": {"type": "integer"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer"},
    },
}
PLOTS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_PREFIX + "Plots",
    "description": "The series handover view plots, one flat object per rig message (absent: not in it): "
    "rho1, rho2, f_int_commanded_N, f_int_N (measured while both hold), paper_bound_N, theta_x_deg, "
    "theta_y_deg, lateness_us, compute_us, tip_age_ms (the largest of a timing batch); t_sim_s.",
    "type": "object",
    "properties": {"t_sim_s": {"type": "number"}},
    "additionalProperties": {"type": "number"},
}


def _stamp(t_s: float) -> dict[str, int]:
    ns = max(0, round(t_s * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


class FoxgloveBridge:
    """Rig messages to foxglove-sdk channels (see the module docstring): :meth:`draw` is
    :class:`~handover.view.live.LiveFeed`'s ``draw``; channels are made on first use. ``counts``: the
    messages logged per topic."""

    def __init__(self, context: Any = None) -> None:
        import foxglove

        self._fg = foxglove
        self._context = context
        self._channels: dict[str, Any] = {}
        self.scene = FoxgloveScene()
        self.events = RigEvents()
        self.counts: dict[str, int] = {}

    def _channel(self, topic: str, schema_name: str, encoding: str, schema: bytes, message_encoding: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._fg
            ch = fg.Channel(
                topic,
                schema=fg.Schema(name=schema_name, encoding=encoding, data=schema),
                message_encoding=message_encoding,
                context=self._context,
            )
            self._channels[topic] = ch
            self.counts[topic] = 0
        return ch

    def _proto_channel(self, topic: str, desc: Any) -> Any:
        """The channel of protobuf message ``desc`` (a Descriptor) on ``topic``, made on first use."""
        return self._channel(topic, desc.full_name, PROTOBUF, file_descriptor_set(desc), PROTOBUF)

    def _json_channel(self, topic: str, name: str, schema: Callable[[], dict[str, Any]]) -> Any:
        """The JSON channel on ``topic`` with schema ``name``, ``schema()`` (built only when it is made)."""
        ch = self._channels.get(topic)
        return ch if ch is not None else self._channel(topic, name, "jsonschema", json.dumps(schema()).encode(), "json")

    @staticmethod
    def _row_schema(cls: type[Message]) -> tuple[str, Callable[[], dict[str, Any]]]:
        """The JSON schema name and builder of the channel that messages of ``cls`` are logged on."""
        if cls is CameraFrame:
            return IMAGE_SCHEMA, lambda: image_schema(IMAGE_SCHEMA)
        return SCHEMA_PREFIX + cls.__name__, lambda: message_schema(cls)

    def declare(self, rows: Iterable[str]) -> None:
        """Make now every channel that the messages of wiring rows ``rows`` will be logged on, and the
        plots' and the events', so that a client that connects before the rig runs is offered them all
        in the server's first advertisement rather than one by one during the run. Why: foxglove-sdk
        0.30 sends an advertisement before it records the channel for that client
        (``connected_client.rs``, ``advertise_channels``), so a client that subscribes at once to a
        channel made while it is connected can be told "unknown channel" and never gets its messages
        (seen: a test client without one camera frame in a whole run, the server logging "attempted
        to subscribe to unknown channel")."""
        for row in rows:
            cls = MESSAGE_TYPES[keys.row(row).message]
            if cls is SceneState:
                self._proto_channel(SCENE_TOPIC, SceneUpdate.DESCRIPTOR)
                self._proto_channel(TF_TOPIC, FrameTransforms.DESCRIPTOR)
                continue
            for arm in ARMS if keys.row(row).per_arm else (None,):
                self._json_channel(keys.topic(row, arm=arm), *self._row_schema(cls))
        self._json_channel(PLOTS, PLOTS_SCHEMA["title"], lambda: PLOTS_SCHEMA)
        self._json_channel(EVENTS, LOG_SCHEMA["title"], lambda: LOG_SCHEMA)

    def _log(self, topic: str, channel: Any, data: bytes) -> None:
        channel.log(data, log_time=time.time_ns())
        self.counts[topic] += 1

    def _json(self, topic: str, name: str, schema: Callable[[], dict[str, Any]], obj: dict[str, Any]) -> None:
        """Log JSON ``obj`` on ``topic``; its channel made on first use, with schema ``name``, ``schema()``."""
        self._log(topic, self._json_channel(topic, name, schema), json.dumps(obj, separators=(",", ":")).encode())

    def _plots(self, t_s: float, **values: float) -> None:
        self._json(PLOTS, PLOTS_SCHEMA["title"], lambda: PLOTS_SCHEMA, {"t_sim_s": t_s, **values})

    def draw(self, row: str, msg: Message) -> None:
        """Log one decoded rig message (``row``: the wiring row it came on)."""
        if isinstance(msg, SceneState):
            for topic, proto in self.scene.messages(msg.t_sim_s, msg.qpos):
                self._log(topic, self._proto_channel(topic, proto.DESCRIPTOR), proto.SerializeToString())
            return
        arm = getattr(msg, "arm", None) if keys.row(row).per_arm else None
        topic = keys.topic(row, arm=arm)
        obj = frame_to_image_json(msg, IMAGE_FORMAT)[1] if isinstance(msg, CameraFrame) else message_to_json(msg)
        self._json(topic, *self._row_schema(type(msg)), obj)
        if isinstance(msg, ControllerState):
            self._plots(
                msg.t_sim_s,
                rho1=float(msg.rho[0]),
                rho2=float(msg.rho[1]),
                f_int_commanded_N=internal_force_N(msg.f_W_hand, msg.rho),
                paper_bound_N=INTERNAL_FORCE_BOUND_N,
                theta_x_deg=float(np.degrees(msg.theta_hat[0])),
                theta_y_deg=float(np.degrees(msg.theta_hat[1])),
            )
        elif isinstance(msg, GroundTruth):
            f_int = self.events.internal_force(msg)
            if f_int is not None:
                self._plots(msg.t_sim_s, f_int_N=f_int)
        elif isinstance(msg, ControllerTiming) and len(msg.tick):
            self._plots(
                msg.t_sim_s,
                lateness_us=float(np.max(msg.lateness_us)),
                compute_us=float(np.max(msg.compute_us)),
                tip_age_ms=float(np.max(msg.tip_age_ms)),
            )
        for text, level in self.events.of(msg):
            entry = {"timestamp": _stamp(msg.t_sim_s), "level": LOG_LEVEL[level], "message": text, "name": "handover"}
            self._json(EVENTS, LOG_SCHEMA["title"], lambda: LOG_SCHEMA, {**entry, "file": "", "line": 0})


def serve(host: str, port: int, name: str) -> Any:
    """foxglove-sdk's WebSocket server on ``host:port`` (ConfigError-free: the caller checks the port)."""
    import foxglove

    return foxglove.start_server(name=name, host=host, port=port, message_backlog_size=CLIENT_BACKLOG)
