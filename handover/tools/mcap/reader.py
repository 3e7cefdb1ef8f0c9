"""Reading recordings back: messages as :class:`Recorded`, the run configuration and model error.

Every reader first checks the file (:func:`check_recording`): a missing, empty or foreign file is a
one-line :class:`~shared.errors.ConfigError` that names the file and what is wrong. A recording whose
writer did not finish it (SIGKILL, power loss: no summary, no footer) is read sequentially instead of
through its index, up to its last whole record: everything its writer had flushed, which is all but at
most the recorder's flush interval (:data:`~.schemas.DEFAULT_FLUSH_INTERVAL_S`). :func:`recovery_note`
says how much of such a file was recovered and what was cut, for the commands to print.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.records import Channel, Metadata, Schema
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


MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The 8 bytes an MCAP file starts with and, once its writer finished it, ends with."""


def check_recording(path: str | Path) -> bool:
    """Whether the recording at ``path`` is whole (True) or was cut short (False: its writer died before
    the summary and footer, so it is read sequentially). ConfigError, naming the file, for one that is
    missing, empty or not an MCAP file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such recording")
    size = path.stat().st_size
    if size == 0:
        raise ConfigError(f"{path}: an empty file, not a recording (its writer died before writing anything)")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            raise ConfigError(f"{path}: not an MCAP recording (it starts with {head!r}, not the MCAP magic)")
        f.seek(max(0, size - len(MCAP_MAGIC)))
        if f.read() != MCAP_MAGIC:
            return False
        f.seek(0)
        try:
            return make_reader(f).get_summary() is not None
        except Exception:  # noqa: BLE001  a footer that does not lead to a readable summary: read sequentially
            return False


@dataclass(frozen=True)
class Recovery:
    """What a sequential read of a recording got: its messages, the bytes of whole records read, the
    file's size, the log time (ns) of its last message (None: none) and what stopped the read ("" at a
    clean end)."""

    messages: int
    whole_bytes: int
    file_bytes: int
    last_log_time_ns: int | None
    stopped_by: str


def recovery_note(path: str | Path) -> str:
    """ "" for a whole recording; for one cut short, one line of what was recovered and what was cut.
    ConfigError as :func:`check_recording`, and for a file cut before its first whole message."""
    if check_recording(path):
        return ""
    rec = _scan(Path(path))
    if rec.last_log_time_ns is None:
        raise ConfigError(
            f"{path}: cut short before its first whole chunk ({rec.file_bytes} bytes, no message to read; "
            f"{rec.stopped_by})"
        )
    cut = rec.file_bytes - rec.whole_bytes
    lost = f"the last {cut} bytes (a record being written) are lost" if cut else "no partial record after them"
    return (
        f"{path}: cut short (its writer did not finish it: no summary, no footer); recovered {rec.messages} "
        f"messages up to log time {rec.last_log_time_ns * 1e-9:.3f} s, {rec.whole_bytes} of {rec.file_bytes} "
        f"bytes; {lost}; what its writer had not flushed is not in the file"
    )


def _stream_records(path: Path, emit_chunks: bool = False) -> Iterator[tuple[Any, int]]:
    """The whole records of ``path`` in file order, each with the bytes read through its end; stops
    (without raising) at the first record that is cut off or unreadable, then yields ``(error, bytes)``
    with the error's text, or ``("", bytes)`` at the footer. ``emit_chunks``: chunks as they are, not
    decompressed (what a reader of the records outside them needs: the metadata)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=emit_chunks, record_size_limit=size)
        try:
            for record in reader.records:
                yield record, f.tell()
        except Exception as exc:  # noqa: BLE001  the stream reader raises several types on a cut-off tail
            yield f"{type(exc).__name__} {exc}".strip(), -1
            return
    yield "", size


def _scan(path: Path) -> Recovery:
    messages, whole, last = 0, 0, None
    stopped = ""
    for record, end in _stream_records(path):
        if isinstance(record, str):
            stopped = record
            break
        whole = end
        if isinstance(record, McapMessage):
            messages += 1
            last = record.log_time
    return Recovery(messages, whole, path.stat().st_size, last, stopped)


def _metadata(path: str | Path, name: str) -> dict[str, str] | None:
    """The metadata record ``name`` of a recording (None if absent), from its index or, cut short, by
    reading it through."""
    if check_recording(path):
        with open(path, "rb") as f:
            for m in make_reader(f).iter_metadata():
                if m.name == name:
                    return dict(m.metadata)
        return None
    for record, _ in _stream_records(Path(path), emit_chunks=True):
        if isinstance(record, Metadata) and record.name == name:
            return dict(record.metadata)
    return None


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``handover`` metadata record of a recording (rig, source, image_format); {} if absent."""
    return _metadata(path, "handover") or {}


def read_model_error(path: str | Path) -> dict[str, Any] | None:
    """The drawn model error a recording carries (its ``model_error`` metadata record, the values
    decoded from JSON); None if it has none."""
    meta = _metadata(path, MODEL_ERROR_METADATA)
    return None if meta is None else {k: json.loads(v) for k, v in meta.items()}


def read_run_config(path: str | Path) -> RunConfig | None:
    """The run configuration a recording carries (its ``run_config`` metadata record, see the module
    doc); None for a recording without one (made before recordings carried it, or by ``handover record``
    of a rig whose services never answered); ConfigError if the record is not a valid run configuration."""
    meta = _metadata(path, RUN_CONFIG_METADATA)
    if meta is None:
        return None
    origin = f"{path}: metadata {RUN_CONFIG_METADATA!r}"
    try:
        values = {k: json.loads(v) for k, v in meta.items()}
    except ValueError as exc:
        raise ConfigError(f"{origin}: not JSON values ({exc})") from None
    return override(DEFAULTS, values, origin)


def iter_recorded(path: str | Path, topics: list[str] | None = None) -> Iterator[Recorded]:
    """Messages of a recording (``topics``: only these): in log-time order from the index of a whole
    recording; in file order, up to the last whole record, from one cut short (:func:`check_recording`)."""
    path = Path(path)
    if check_recording(path):
        with open(path, "rb") as f:
            for schema, channel, m in make_reader(f).iter_messages(topics=topics):
                yield _recorded(schema.name if schema else "", channel, m)
        return
    schemas: dict[int, str] = {}
    channels: dict[int, Channel] = {}
    for record, _ in _stream_records(path):
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, McapMessage):
            ch = channels[record.channel_id]
            if topics is None or ch.topic in topics:
                yield _recorded(schemas.get(ch.schema_id, ""), ch, record)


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
    check_recording(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise ConfigError(f"{path}: no summary section (recording not closed?)")
    return {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
