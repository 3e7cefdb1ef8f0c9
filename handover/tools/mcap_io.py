"""MCAP recordings of the rig: JSON channels with JSON Schemas, readable by Foxglove, PlotJuggler and
the ``mcap`` CLI.

Layout of a recording:

* one channel per key, topic = the key without its ``handover/<rig>`` prefix
  (:func:`shared.keys.topic_for_key`); channel metadata holds the
  original ``key_expr`` and the ``message_type`` (a name of
  :data:`shared.messages.MESSAGE_TYPES`, empty for channels that are not rig messages);
* one JSON Schema per message type, generated from the message dataclass and its field
  codecs (array lengths, string choices, integer minima), schema name ``handover.<Type>``;
* camera frames as ``foxglove.RawImage`` (``data`` base64, rgb8/bgr8/mono8) or
  ``foxglove.CompressedImage`` (png/jpeg via ``cv2.imencode``), so Foxglove shows them,
  with the rig header (``seq``, ``t_sim_s``, ``t_capture_s``, ``t_mono_ns``) as extra fields;
* a metadata record ``handover`` with the rig name and the source (``record`` or ``simulate``);
* a metadata record ``run_config``: the run configuration the recorded run ran with, one entry per
  :class:`~shared.config.RunConfig` field, the value as JSON text (``period_s`` -> ``"0.003"``,
  ``initial_theta_rad`` -> ``"[0.02, 0.0]"``); :func:`read_run_config` loads it back (through
  :func:`shared.config.override`, so it is validated like a run configuration file). ``handover
  simulate --out`` and ``handover up --out`` always write it; ``handover record`` writes what the
  rig's services say in their status (or ``--run-config FILE``). The reports take the period and
  every other setting from it (:mod:`handover.tools.reports`). A recording made before it existed
  has none (:func:`read_run_config` gives None);
* a metadata record ``model_error``, written with ``run_config``: the run's drawn model error
  (:func:`shared.model_error.summary_of_run`: preset, scale, half-widths, drawn values; JSON text per key).

``log_time`` is the receive time (``time.time_ns()``) for live recordings and the sim time
for recordings of ``handover simulate``; ``publish_time`` is the message's sim time.

The writer is chunked (zstd) and flushes the current chunk every ``flush_interval_s``
(and whenever a chunk is full), so a crash loses at most the messages of the last
interval; a file cut short that way is still readable message by message
(:func:`iter_recorded` with ``tolerate_truncation``).
"""

from __future__ import annotations

import base64
import json
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from shared import keys, model_error
from shared.arms import ARM_KEYS, Arm
from shared.config import DEFAULTS, RunConfig, override
from shared.errors import ConfigError, MessageError
from shared.messages import MESSAGE_TYPES, CameraFrame, Message, SceneState

SCHEMA_PREFIX = "handover."
"""Schema names of rig messages are ``handover.<MessageType>``."""

RAW_IMAGE = "foxglove.RawImage"
COMPRESSED_IMAGE = "foxglove.CompressedImage"
IMAGE_FORMATS = ("raw", "png", "jpeg")
"""``--image-format`` choices: raw pixels (lossless, large), png (lossless), jpeg (lossy, small)."""

DEFAULT_FLUSH_INTERVAL_S = 1.0
"""Longest time between chunk flushes of a live recording (the most a crash can lose)."""

DEFAULT_CHUNK_BYTES = 1 << 20

RUN_CONFIG_METADATA = "run_config"
"""Name of the metadata record that holds the recorded run's configuration (see the module doc)."""
MODEL_ERROR_METADATA = "model_error"
"""Name of the metadata record that holds the recorded run's drawn model error (they follow from the
run configuration and its seed, :func:`shared.model_error.summary_of_run`; written out for the reader)."""

_JSON = "json"
_JSONSCHEMA = "jsonschema"


# ---------------------------------------------------------------------------------------------
# JSON schemas generated from the message dataclasses
# ---------------------------------------------------------------------------------------------


def _closure(fn: Any) -> dict[str, Any]:
    cells = fn.__closure__ or ()
    return {name: cell.cell_contents for name, cell in zip(fn.__code__.co_freevars, cells)}


def _field_schema(dec: Any) -> dict[str, Any]:
    """JSON Schema of one field from its decoder (the codec factories of shared/messages.py)."""
    kind = dec.__qualname__.split(".")[0]
    v = _closure(dec)
    if kind == "_int_codec":
        out: dict[str, Any] = {"type": "integer"}
        if v.get("minimum") is not None:
            out["minimum"] = v["minimum"]
        if v.get("maximum") is not None:
            out["maximum"] = v["maximum"]
        return out
    if kind == "_float_codec":
        out = {"type": "number"}
        if v.get("lo") is not None:
            out["minimum"] = v["lo"]
        if v.get("hi") is not None:
            out["maximum"] = v["hi"]
        return out
    if kind == "_bool_codec":
        return {"type": "boolean"}
    if kind == "_arm_codec":
        return {"type": "string", "enum": list(ARM_KEYS)}
    if kind == "_str_codec":
        out = {"type": "string", "maxLength": v["max_len"]}
        if v.get("choices"):
            out["enum"] = list(v["choices"])
        return out
    if kind == "_bytes_codec":
        return {"type": "string", "contentEncoding": "base64", "maxLength": 4 * v["max_len"] // 3 + 4}
    if kind == "_f64_codec":
        shape = v["shape"]
        if shape == (-1,):
            out = {"type": "array", "items": {"type": "number"}}
        else:
            out = {"type": "number"}
            for dim in reversed(shape):
                out = {"type": "array", "items": out, "minItems": dim, "maxItems": dim}
        if v.get("optional"):
            out = {"oneOf": [out, {"type": "null"}]}
        return out
    if kind == "_list_codec":
        elem = {int: "integer", bool: "boolean"}[v["elem"]]
        return {"type": "array", "items": {"type": elem}}
    raise MessageError(f"no JSON schema for a field decoded by {dec.__qualname__}")


def message_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of message class ``cls`` as JSON-encoded in a recording."""
    props = {name: _field_schema(dec) for name, _where, _enc, dec in cls._codecs}
    doc = " ".join((cls.__doc__ or cls.__name__).split())
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": SCHEMA_PREFIX + cls.__name__,
        "description": doc,
        "type": "object",
        "properties": props,
        "required": [name for name, *_ in cls._codecs],
    }


def _image_schema(name: str) -> dict[str, Any]:
    time_schema = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
    props: dict[str, Any] = {
        "timestamp": time_schema,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
    }
    if name == RAW_IMAGE:
        props.update(
            width={"type": "integer"}, height={"type": "integer"}, encoding={"type": "string"}, step={"type": "integer"}
        )
    else:
        props["format"] = {"type": "string"}
    props.update(
        seq={"type": "integer"},
        t_sim_s={"type": "number"},
        t_capture_s={"type": "number"},
        t_mono_ns={"type": "integer"},
    )
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": name,
        "type": "object",
        "properties": props,
    }


# ---------------------------------------------------------------------------------------------
# message <-> JSON
# ---------------------------------------------------------------------------------------------


def _jsonable(v: Any) -> Any:
    if isinstance(v, Arm):  # before the ints: an Arm is one, and is its key on the wire
        return v.key
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (bytes, bytearray)):
        return base64.b64encode(v).decode("ascii")
    if isinstance(v, (np.integer, np.floating, np.bool_)):
        return v.item()
    return v


def message_to_json(msg: Message) -> dict[str, Any]:
    """The fields of ``msg`` as a JSON-ready dict (arrays as nested lists, bytes base64)."""
    return {name: _jsonable(getattr(msg, name)) for name, *_ in msg._codecs}


def message_from_json(cls: type[Message], obj: dict[str, Any]) -> Message:
    """Rebuild a message of ``cls`` from :func:`message_to_json` output, validated by ``decode``."""
    kwargs = {}
    for f in fields(cls):
        if f.name not in obj:
            raise MessageError(f"{cls.__name__}.{f.name}: missing in the recorded JSON")
        v = obj[f.name]
        if f.type == "bytes":
            v = base64.b64decode(v)
        elif f.type == "Arm":
            v = _arm_from_json(v, f"{cls.__name__}.{f.name}")
        elif isinstance(v, list) and v and isinstance(v[0], list):
            v = np.array(v, dtype=np.float64)
        kwargs[f.name] = v
    # encode + decode: the same validation a live receiver applies
    return cls.decode(cls(**kwargs).encode())


def _arm_from_json(v: Any, where: str) -> Arm:
    if v not in ARM_KEYS:
        raise MessageError(f"{where}: expected one of {ARM_KEYS} in the recorded JSON, got {v!r}")
    return Arm.from_key(v)


def _stamp(t_s: float) -> dict[str, int]:
    ns = max(0, round(t_s * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def frame_to_image_json(frame: CameraFrame, image_format: str = "raw", frame_id: str = "camera") -> tuple[str, dict]:
    """A camera frame as ``(schema name, foxglove image JSON)``; ``image_format`` raw | png | jpeg."""
    header = {
        "seq": frame.seq,
        "t_sim_s": frame.t_sim_s,
        "t_capture_s": frame.t_capture_s,
        "t_mono_ns": frame.t_mono_ns,
        "timestamp": _stamp(frame.t_capture_s),
        "frame_id": frame_id,
    }
    if image_format == "raw":
        channels = {"rgb8": 3, "bgr8": 3, "mono8": 1}[frame.encoding]
        return RAW_IMAGE, {
            **header,
            "width": frame.width,
            "height": frame.height,
            "encoding": frame.encoding,
            "step": frame.width * channels,
            "data": base64.b64encode(frame.data).decode("ascii"),
        }
    if image_format not in IMAGE_FORMATS:
        raise ConfigError(f"image format {image_format!r}: expected one of {IMAGE_FORMATS}")
    img = frame.image()
    if frame.encoding == "rgb8":
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)  # cv2 encoders expect BGR
    ok, buf = cv2.imencode(".png" if image_format == "png" else ".jpg", img)
    if not ok:
        raise MessageError(f"cv2.imencode failed for a {frame.width}x{frame.height} {frame.encoding} frame")
    return COMPRESSED_IMAGE, {**header, "format": image_format, "data": base64.b64encode(buf.tobytes()).decode("ascii")}


def image_json_to_frame(schema_name: str, obj: dict[str, Any]) -> CameraFrame:
    """Inverse of :func:`frame_to_image_json` (compressed images come back as rgb8)."""
    seq, t_sim_s = int(obj.get("seq", 0)), float(obj.get("t_sim_s", 0.0))
    t_mono_ns, t_capture_s = int(obj.get("t_mono_ns", 0)), float(obj.get("t_capture_s", 0.0))
    data = base64.b64decode(obj["data"])
    if schema_name == RAW_IMAGE:
        return CameraFrame.decode(
            CameraFrame(
                seq=seq,
                t_sim_s=t_sim_s,
                t_mono_ns=t_mono_ns,
                t_capture_s=t_capture_s,
                width=int(obj["width"]),
                height=int(obj["height"]),
                encoding=obj["encoding"],
                data=data,
            ).encode()
        )
    if schema_name == COMPRESSED_IMAGE:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise MessageError(f"cannot decode a recorded {obj.get('format')!r} image")
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return CameraFrame.from_image(
            rgb, encoding="rgb8", seq=seq, t_sim_s=t_sim_s, t_mono_ns=t_mono_ns, t_capture_s=t_capture_s
        )
    raise MessageError(f"schema {schema_name!r} is not an image schema")


# ---------------------------------------------------------------------------------------------
# writer
# ---------------------------------------------------------------------------------------------


class McapRecorder:
    """Thread-safe MCAP writer of rig messages (subscriber callbacks may call it from any thread).

    ``write(topic, msg, log_time_ns)`` records a rig message, ``write_json(topic, schema_name,
    schema, obj, log_time_ns, publish_time_ns)`` any JSON object. Schemas and channels are
    registered on first use. ``run`` (or :meth:`write_run_config`, once, at any time before the
    close) stores the run configuration. ``close()`` (or the context manager) writes the summary section.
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
            sid = self._writer.register_schema(name, _JSONSCHEMA, json.dumps(schema).encode())
            self._schemas[name] = sid
        return sid

    def _channel_id(self, topic: str, schema_name: str, schema: dict[str, Any], message_type: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            meta = {"key_expr": keys.key_for_topic(topic, self.rig), "message_type": message_type}
            cid = self._writer.register_channel(topic, _JSON, self._schema_id(schema_name, schema), meta)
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

        if self._scene is None:
            self._scene = FoxgloveScene()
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
            self._writer.flush()
            self._last_flush_s = now

    def write(self, topic: str, msg: Message, log_time_ns: int) -> None:
        """Record rig message ``msg`` on ``topic`` (camera frames as foxglove images)."""
        publish_ns = max(0, round(msg.t_sim_s * 1e9))
        name = type(msg).__name__
        if isinstance(msg, CameraFrame):
            schema_name, obj = frame_to_image_json(msg, self.image_format)
            self.write_json(topic, schema_name, _image_schema(schema_name), obj, log_time_ns, publish_ns, name)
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


# ---------------------------------------------------------------------------------------------
# handover simulate -> MCAP
# ---------------------------------------------------------------------------------------------

SIM_GROUND_TRUTH_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_PREFIX + "SimGroundTruth",
    "description": "Per-tick truth of an in-process run (handover/metrics.py RunRecord): base position "
    "p_W_base (3,) m, pendulum angles theta (2,) rad, hand forces on the base f_W_hand "
    "(2, 3) N (row i: arm i+1), internal force f_int_xy (2,) N, holding (2,), "
    "and every further per-tick array of the record under its RunRecord name (u_N (2,) N, "
    "qdd_cmd (2, 6) rad/s^2, tau_cmd_Nm (2, 6) N m, ...).",
    "type": "object",
    "properties": {
        "t_sim_s": {"type": "number"},
        "k": {"type": "integer", "minimum": 0},
        "p_W_base": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
        "theta": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
        "f_W_hand": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "f_int_xy": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
        "holding": {"type": "array", "items": {"type": "boolean"}, "minItems": 2, "maxItems": 2},
    },
    "required": ["t_sim_s", "k", "p_W_base", "theta", "f_W_hand", "f_int_xy", "holding"],
    "additionalProperties": {"type": "array"},
}
SUMMARY_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_PREFIX + "RunSummary",
    "description": "The JSON summary of a run (handover/metrics.py summarise).",
    "type": "object",
}
_SIM_REQUIRED = (
    "t_s",
    "rho",
    "f_cmd_N",
    "f_meas_N",
    "theta_rad",
    "theta_hat_rad",
    "p_base_m",
    "p_base_hat_m",
    "holding",
    "phase",
)
"""Arrays of ``RunRecord.arrays()`` that write_sim_mcap maps to named fields; any other per-tick
array (``u_N``, ``qdd_cmd``, ``tau_cmd_Nm``, ...) goes into the ground-truth channel under its own name."""
SIM_TOPICS = {
    "state": keys.topic("controller_state"),
    "ground_truth": keys.topic("ground_truth"),
    "summary": "/summary",
    "timing": keys.topic("controller_timing"),
}
"""Channels of :func:`write_sim_mcap`: the wiring table's topics, and ``/summary`` (a recording-only
channel, no key of the rig)."""
SIM_SCENE_EVERY_TICKS = 3
"""With a per-tick ``qpos``, the Foxglove scene of every 3rd tick (111 Hz at 3 ms, the live scene's ~125 Hz)."""


def write_sim_mcap(
    path: str | Path,
    arrays: dict[str, np.ndarray],
    summary: dict,
    run: RunConfig,
    rig: str = keys.DEFAULT_RIG_NAME,
    progress: Callable[[int, int], None] | None = None,
    timing: dict[str, np.ndarray] | None = None,
    standby_timing: dict[str, np.ndarray] | None = None,
    authority: Sequence[Message] = (),
    controller: str = keys.PRIMARY_CONTROLLER,
) -> dict[str, int]:
    """Write the per-tick record of a run (``RunRecord.arrays()``), its summary and its run
    configuration ``run`` (the ``run_config`` metadata record) as MCAP.

    Channels (:data:`SIM_TOPICS`): the controller state topic (ControllerState per tick: phase,
    rho, commanded hand forces, estimates), the ground-truth topic (SimGroundTruth per tick, see its schema; the
    array names not in ``_SIM_REQUIRED`` are passed through),
    ``/summary`` (one message at the last tick). ``log_time`` = sim time. ``t_mono_ns`` of the
    ControllerState messages is the sim time in ns (an in-process run has no sender clock).
    ``timing`` (a distributed run's per-tick controller figures: ``tick``, ``lateness_us``,
    ``compute_us``, ``joint_age_ms``, ``tip_age_ms``, ``overrun``) adds the controller timing topic
    in ControllerTiming batches, as the live controller publishes them, so ``handover report
    timing`` reads the file (a batch's time: its last tick x ``run.period_s``); ``standby_timing``
    the same on the standby's timing topic. ``authority``: the plant's
    :class:`~shared.messages.Authority` messages, each on the authority topic at its period's time.
    ``controller``: whose outputs ``arrays`` are (a run with the standby: the one that led at the end),
    the state channel being its topic. Returns the message count per topic.
    """
    from handover.metrics import internal_force

    missing = [name for name in _SIM_REQUIRED if name not in arrays]
    if missing:
        raise ConfigError(f"write_sim_mcap: arrays lack {missing}")
    t = np.asarray(arrays["t_s"], dtype=np.float64)
    n = t.size
    extra = [name for name, v in arrays.items() if name not in _SIM_REQUIRED and np.ndim(v) >= 1 and len(v) == n]
    f_int = internal_force(arrays["f_meas_N"], arrays["rho"])
    state_topic = keys.topic("controller_state", controller=controller)
    with McapRecorder(path, rig, source="simulate", flush_interval_s=1e9, run=run) as rec:
        for i in range(n):
            t_ns = round(t[i] * 1e9)
            rec.write(state_topic, _sim_state(arrays, i, t_ns), t_ns)
            gt, schema = _sim_ground_truth(arrays, i, f_int, extra), SIM_GROUND_TRUTH_SCHEMA
            rec.write_json(SIM_TOPICS["ground_truth"], schema["title"], schema, gt, t_ns)
            if "qpos" in arrays and i % SIM_SCENE_EVERY_TICKS == 0:
                rec.write_scene(float(t[i]), arrays["qpos"][i], t_ns)
            if progress is not None and i % 2000 == 0:
                progress(i, n)
        _write_live_channels(rec, run.period_s, timing, standby_timing, authority)
        end_ns = round(t[-1] * 1e9) if n else 0
        rec.write_json(
            SIM_TOPICS["summary"],
            SUMMARY_SCHEMA["title"],
            SUMMARY_SCHEMA,
            json.loads(json.dumps(summary, default=_jsonable)),
            end_ns,
        )
        return dict(rec.counts)


def _sim_state(arrays: dict[str, np.ndarray], i: int, t_ns: int) -> Message:
    """Tick ``i`` of ``arrays`` as a ControllerState (``t_mono_ns``: the sim time, ``t_ns``)."""
    from shared.messages import ControllerState

    return ControllerState(
        seq=i,
        t_sim_s=float(arrays["t_s"][i]),
        t_mono_ns=t_ns,
        k=i,
        phase=str(arrays["phase"][i]),
        rho=arrays["rho"][i],
        f_W_hand=arrays["f_cmd_N"][i],
        theta_hat=arrays["theta_hat_rad"][i],
        p_W_base_hat=arrays["p_base_hat_m"][i],
        fault="",
    )


def _sim_ground_truth(arrays: dict[str, np.ndarray], i: int, f_int: np.ndarray, extra: list[str]) -> dict[str, Any]:
    """Tick ``i`` of ``arrays`` as a SimGroundTruth object, the ``extra`` arrays passed through."""
    gt = {
        "t_sim_s": float(arrays["t_s"][i]),
        "k": i,
        "p_W_base": arrays["p_base_m"][i].tolist(),
        "theta": arrays["theta_rad"][i].tolist(),
        "f_W_hand": arrays["f_meas_N"][i].tolist(),
        "f_int_xy": f_int[i].tolist(),
        "holding": [bool(x) for x in arrays["holding"][i]],
    }
    for name in extra:
        gt[name] = arrays[name][i].tolist()
    return gt


def _write_live_channels(
    rec: McapRecorder,
    period_s: float,
    timing: dict[str, np.ndarray] | None,
    standby_timing: dict[str, np.ndarray] | None,
    authority: Sequence[Message],
) -> None:
    """A distributed run's channels of :func:`write_sim_mcap`: each controller's timing batches on
    its own topic, the Authority messages at their period's time."""
    if timing is not None:
        _write_timing_batches(rec, timing, period_s)
    if standby_timing is not None:
        _write_timing_batches(rec, standby_timing, period_s, keys.topic("controller_timing", controller="standby"))
    for a in authority:
        rec.write(keys.topic("authority"), a, round(getattr(a, "k", 0) * period_s * 1e9))


def _write_timing_batches(
    rec: McapRecorder, timing: dict[str, np.ndarray], period_s: float, topic: str = SIM_TOPICS["timing"]
) -> None:
    """A run's per-tick controller ``timing`` as ControllerTiming batches of :data:`shared.keys.TIMING_BATCH_TICKS`
    ticks, each at its last tick x ``period_s`` (s), on ``topic`` (the controller's timing topic)."""
    from shared.messages import ControllerTiming

    ticks = np.asarray(timing["tick"], dtype=np.int64)
    for b, i0 in enumerate(range(0, ticks.size, keys.TIMING_BATCH_TICKS)):
        sl = slice(i0, i0 + keys.TIMING_BATCH_TICKS)
        t_ns = round(float(ticks[sl][-1]) * period_s * 1e9)
        batch = ControllerTiming(
            seq=b,
            t_sim_s=t_ns * 1e-9,
            t_mono_ns=t_ns,
            tick=ticks[sl],
            lateness_us=np.asarray(timing["lateness_us"][sl], dtype=float),
            compute_us=np.asarray(timing["compute_us"][sl], dtype=float),
            joint_age_ms=np.asarray(timing["joint_age_ms"][sl], dtype=float),
            tip_age_ms=np.asarray(timing["tip_age_ms"][sl], dtype=float),
            overrun=np.asarray(timing["overrun"][sl], dtype=bool),
        )
        rec.write(topic, batch, t_ns)


# ---------------------------------------------------------------------------------------------
# reader
# ---------------------------------------------------------------------------------------------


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
        json.loads(m.data) if channel.message_encoding == _JSON else {},
    )


def topic_counts(path: str | Path) -> dict[str, int]:
    """Message count per topic from the recording's statistics."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise ConfigError(f"{path}: no summary section (recording not closed?)")
    return {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}


def write_run(
    out_dir: Path,
    arrays: dict[str, np.ndarray],
    summary: dict,
    run: RunConfig,
    timing: dict | None = None,
    standby_timing: dict | None = None,
    authority: Sequence[Message] = (),
    controller: str = keys.PRIMARY_CONTROLLER,
) -> None:
    """``DIR/run.npz`` (per-tick arrays, see the README), ``DIR/run.mcap`` (the same as MCAP
    channels, for Foxglove, PlotJuggler and ``handover report``, with the run configuration ``run``;
    with a distributed run's controller ``timing`` too, and with the standby its ``standby_timing``,
    the plant's ``authority`` messages and the states on the topic of ``controller``, whose outputs
    ``arrays`` are) and ``DIR/summary.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # numpy's stub types **kwds beside its allow_pickle: bool, so a dict of arrays reads as a bool
    np.savez_compressed(out_dir / "run.npz", **arrays)  # type: ignore[arg-type]
    write_sim_mcap(
        out_dir / "run.mcap",
        arrays,
        summary,
        run,
        timing=timing,
        standby_timing=standby_timing,
        authority=authority,
        controller=controller,
    )
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
