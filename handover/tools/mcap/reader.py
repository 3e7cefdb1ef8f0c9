"""Reading recordings back: messages as :class:`Recorded`, the run configuration and model error."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.records import Channel, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

from handover.tools.mcap.schemas import (
    COMPRESSED_IMAGE,
    JSON_ENCODING,
    MODEL_ERROR_METADATA,
    RAW_IMAGE,
    RUN_CONFIG_METADATA,
    image_json_to_frame,
    message_from_json,
)
from shared.config import DEFAULTS, RunConfig, override
from shared.errors import ConfigError, MessageError
from shared.messages import MESSAGE_TYPES, CameraFrame, Message


@dataclass(frozen=True)
class Recorded:
    """One recorded message: topic, schema name, channel's message type ("" if none), times (ns), JSON."""

    topic: str
    schema_name: str
    message_type: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    obj: dict[str, Any]

    def message(self) -> Message:
        """The rig message (re-validated); MessageError if the channel is not a rig message type."""
        if self.schema_name in (RAW_IMAGE, COMPRESSED_IMAGE):
            return image_json_to_frame(self.schema_name, self.obj)
        cls = MESSAGE_TYPES.get(self.message_type)
        if cls is None:
            raise MessageError(f"topic {self.topic}: channel is not a rig message ({self.schema_name})")
        return message_from_json(cls, self.obj)

    def frame(self) -> CameraFrame:
        """The camera frame of an image channel (compressed ones come back as rgb8); MessageError
        for any other channel."""
        if self.schema_name not in (RAW_IMAGE, COMPRESSED_IMAGE):
            raise MessageError(f"topic {self.topic}: not an image channel ({self.schema_name})")
        return image_json_to_frame(self.schema_name, self.obj)


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``handover`` metadata record of a recording (rig, source, image_format); {} if absent."""
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "handover":
                return dict(m.metadata)
    return {}


def read_model_error(path: str | Path) -> dict[str, Any] | None:
    """The drawn model error a recording carries (its ``model_error`` metadata record, the values
    decoded from JSON); None if it has none."""
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == MODEL_ERROR_METADATA:
                return {k: json.loads(v) for k, v in m.metadata.items()}
    return None


def read_run_config(path: str | Path) -> RunConfig | None:
    """The run configuration a recording carries (its ``run_config`` metadata record, see the module
    doc); None for a recording without one (made before recordings carried it, or by ``handover record``
    of a rig whose services never answered); ConfigError if the record is not a valid run configuration."""
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == RUN_CONFIG_METADATA:
                origin = f"{path}: metadata {RUN_CONFIG_METADATA!r}"
                try:
                    values = {k: json.loads(v) for k, v in m.metadata.items()}
                except ValueError as exc:
                    raise ConfigError(f"{origin}: not JSON values ({exc})") from None
                return override(DEFAULTS, values, origin)
    return None


def iter_recorded(
    path: str | Path, topics: list[str] | None = None, tolerate_truncation: bool = False
) -> Iterator[Recorded]:
    """Messages of a recording in log-time order (``topics``: only these).

    With ``tolerate_truncation`` the file is read sequentially (file order, no summary
    needed), which also reads a recording whose writer crashed, up to its last whole chunk.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such recording")
    with open(path, "rb") as f:
        if not tolerate_truncation:
            for schema, channel, m in make_reader(f).iter_messages(topics=topics):
                yield _recorded(schema.name if schema else "", channel, m)
            return
        schemas: dict[int, str] = {}
        channels: dict[int, Channel] = {}
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, McapMessage):
                    ch = channels[record.channel_id]
                    if topics is None or ch.topic in topics:
                        yield _recorded(schemas.get(ch.schema_id, ""), ch, record)
        except Exception:  # noqa: BLE001  the stream reader raises several types on a cut-off tail
            return


def _recorded(schema_name: str, channel: Any, m: McapMessage) -> Recorded:
    return Recorded(
        channel.topic,
        schema_name,
        channel.metadata.get("message_type", ""),
        m.log_time,
        m.publish_time,
        m.sequence,
        json.loads(m.data) if channel.message_encoding == JSON_ENCODING else {},
    )


def topic_counts(path: str | Path) -> dict[str, int]:
    """Message count per topic from the recording's statistics."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise ConfigError(f"{path}: no summary section (recording not closed?)")
    return {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
