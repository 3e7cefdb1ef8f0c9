"""The thread-safe MCAP writer of a live rig's messages (``handover record``, the harness)."""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from handover.tools.mcap.schemas import (
    DEFAULT_CHUNK_BYTES,
    DEFAULT_FLUSH_INTERVAL_S,
    IMAGE_FORMATS,
    JSON_ENCODING,
    JSONSCHEMA_ENCODING,
    MODEL_ERROR_METADATA,
    RUN_CONFIG_METADATA,
    SCHEMA_PREFIX,
    frame_to_image_json,
    image_schema,
    message_schema,
    message_to_json,
)
from shared import keys, model_error
from shared.config import RunConfig
from shared.errors import ConfigError
from shared.messages import CameraFrame, Message, SceneState


class McapRecorder:
    """Thread-safe MCAP writer of rig messages (subscriber callbacks may call it from any thread).

    ``write(topic, msg, log_time_ns)`` records a rig message, ``write_json(topic, schema_name,
    schema, obj, log_time_ns, publish_time_ns)`` any JSON object. Schemas and channels are
    registered on first use. ``run`` (or :meth:`write_run_config`, once, at any time before the
    close) stores the run configuration. ``close()`` (or the context manager) writes the summary section.

    What a writer that dies loses (SIGKILL, power loss): the chunk in progress, which holds the
    messages since the last flush. A flush (the chunk written, the file synced to disk) follows the first
    message ``flush_interval_s`` after the one before, and a chunk that reaches ``chunk_bytes`` is
    written at once, so at most ``flush_interval_s`` of data (1 s by default) is lost; everything
    before it reads back (:func:`~.reader.iter_recorded`, :func:`~.reader.recovery_note`).
    """

    def __init__(
        self,
        path: str | Path,
        rig: str,
        *,
        source: str = "record",
        image_format: str = "raw",
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        clock_s: Callable[[], float] = time.monotonic,
        run: RunConfig | None = None,
    ) -> None:
        if image_format not in IMAGE_FORMATS:
            raise ConfigError(f"--image-format {image_format!r}: expected one of {IMAGE_FORMATS}")
        if flush_interval_s <= 0.0:
            raise ConfigError(f"flush interval must be > 0 s, got {flush_interval_s}")
        self.path = Path(path)
        self.rig = rig
        self.image_format = image_format
        self._flush_interval_s = flush_interval_s
        self._clock_s = clock_s
        self._lock = threading.Lock()
        self._file = open(self.path, "wb")  # noqa: SIM115 - the recording's file until close()
        self._writer = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="handover-record")
        self._writer.add_metadata("handover", {"rig": rig, "source": source, "image_format": image_format})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._last_flush_s = clock_s()
        self._scene: Any = None
        """The Foxglove scene builder, made on the first scene (:meth:`write_scene`)."""
        self.counts: dict[str, int] = {}
        """Messages written per topic."""
        self.closed = False
        self.run: RunConfig | None = None
        """The run configuration stored (None: none yet)."""
        if run is not None:
            self.write_run_config(run)

    def write_run_config(self, run: RunConfig) -> None:
        """Store ``run`` as the recording's ``run_config`` metadata record; ConfigError if one was already
        stored (a recording holds one run configuration)."""
        with self._lock:
            if self.run is not None:
                raise ConfigError(f"{self.path}: the run configuration is stored already")
            if self.closed:
                return
            self._writer.add_metadata(RUN_CONFIG_METADATA, {k: json.dumps(v) for k, v in run.as_dict().items()})
            drawn = model_error.summary_of_run(run)
            self._writer.add_metadata(MODEL_ERROR_METADATA, {k: json.dumps(v) for k, v in drawn.items()})
            self.run = run

    def _schema_id(self, name: str, schema: dict[str, Any]) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(name, JSONSCHEMA_ENCODING, json.dumps(schema).encode())
            self._schemas[name] = sid
        return sid

    def _channel_id(self, topic: str, schema_name: str, schema: dict[str, Any], message_type: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            meta = {"key_expr": keys.key_for_topic(topic, self.rig), "message_type": message_type}
            cid = self._writer.register_channel(topic, JSON_ENCODING, self._schema_id(schema_name, schema), meta)
            self._channels[topic] = cid
            self._sequence[topic] = 0
            self.counts[topic] = 0
        return cid

    def write_json(
        self,
        topic: str,
        schema_name: str,
        schema: dict[str, Any],
        obj: dict[str, Any],
        log_time_ns: int,
        publish_time_ns: int | None = None,
        message_type: str = "",
    ) -> None:
        """Record one JSON object on ``topic`` (schema registered on first use)."""
        data = json.dumps(obj, separators=(",", ":")).encode()
        with self._lock:
            if self.closed:
                return
            cid = self._channel_id(topic, schema_name, schema, message_type)
            self._add(topic, cid, data, log_time_ns, publish_time_ns)

    def write_encoded(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int,
    ) -> None:
        """Record one message already encoded (``message_encoding``, e.g. protobuf) on a recording-only
        ``topic`` (no key of the rig); schema and channel registered on first use."""
        with self._lock:
            if self.closed:
                return
            cid = self._channels.get(topic)
            if cid is None:
                sid = self._schemas.get(schema_name)
                if sid is None:
                    sid = self._schemas[schema_name] = self._writer.register_schema(
                        schema_name, schema_encoding, schema_data
                    )
                cid = self._channels[topic] = self._writer.register_channel(
                    topic, message_encoding, sid, {"message_type": ""}
                )
                self._sequence[topic] = 0
                self.counts[topic] = 0
            self._add(topic, cid, data, log_time_ns, publish_time_ns)

    def write_scene(self, t_s: float, qpos: np.ndarray, log_time_ns: int) -> None:
        """The Foxglove scene channels of MuJoCo state ``qpos`` at sim time ``t_s``
        (:mod:`handover.tools.foxglove`); a ``qpos`` that does not fit the rig writes nothing."""
        from handover.tools.foxglove import PROTOBUF, FoxgloveScene, file_descriptor_set

        if self._scene is None:  # the run's rig (the relay's arms), else the paper's
            from shared.model_error import nominal_rig_params

            self._scene = FoxgloveScene() if self.run is None else FoxgloveScene(nominal_rig_params(self.run))
        if np.shape(qpos) != (self._scene.poser.model.nq,):
            return
        for topic, msg in self._scene.messages(t_s, qpos):
            desc = msg.DESCRIPTOR
            self.write_encoded(
                topic,
                desc.full_name,
                PROTOBUF,
                file_descriptor_set(desc),
                PROTOBUF,
                msg.SerializeToString(),
                log_time_ns,
                round(t_s * 1e9),
            )

    def _add(self, topic: str, cid: int, data: bytes, log_time_ns: int, publish_time_ns: int | None) -> None:
        """Append one message to channel ``cid`` (the caller holds the lock); flush when due."""
        seq = self._sequence[topic]
        self._writer.add_message(
            cid,
            log_time=int(log_time_ns),
            data=data,
            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
            sequence=seq,
        )
        self._sequence[topic] = seq + 1
        self.counts[topic] += 1
        now = self._clock_s()
        if now - self._last_flush_s >= self._flush_interval_s:
            self._writer.flush()  # the chunk in progress written out and the file object flushed
            os.fsync(self._file.fileno())  # on the disk: a power loss loses no more than a SIGKILL
            self._last_flush_s = now

    def write(self, topic: str, msg: Message, log_time_ns: int) -> None:
        """Record rig message ``msg`` on ``topic`` (camera frames as foxglove images)."""
        publish_ns = max(0, round(msg.t_sim_s * 1e9))
        name = type(msg).__name__
        if isinstance(msg, CameraFrame):
            schema_name, obj = frame_to_image_json(msg, self.image_format)
            self.write_json(topic, schema_name, image_schema(schema_name), obj, log_time_ns, publish_ns, name)
        else:
            self.write_json(
                topic,
                SCHEMA_PREFIX + name,
                message_schema(type(msg)),
                message_to_json(msg),
                log_time_ns,
                publish_ns,
                name,
            )
        if isinstance(msg, SceneState):
            self.write_scene(msg.t_sim_s, msg.qpos, log_time_ns)

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
