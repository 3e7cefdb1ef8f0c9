"""The recordings' JSON Schemas, generated from the message dataclasses, and the JSON codecs of
messages and camera images (``foxglove.RawImage`` / ``foxglove.CompressedImage``); the metadata names."""

from __future__ import annotations

import base64
from dataclasses import fields
from typing import Any

import cv2
import numpy as np

from shared.arms import ARM_KEYS, MAX_ARMS, Arm
from shared.errors import ConfigError, MessageError
from shared.messages import CameraFrame, Message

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

JSON_ENCODING = "json"
JSONSCHEMA_ENCODING = "jsonschema"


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
    if kind == "_arm_rows_codec":  # one row per arm: (n,) or (n, width), n from 2 to MAX_ARMS
        width = v["width"]
        row: dict[str, Any] = (
            {"type": "number"}
            if width == 0
            else {"type": "array", "items": {"type": "number"}, "minItems": width, "maxItems": width}
        )
        return {"type": "array", "items": row, "minItems": 2, "maxItems": MAX_ARMS}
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


def image_schema(name: str) -> dict[str, Any]:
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


def jsonable(v: Any) -> Any:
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
    return {name: jsonable(getattr(msg, name)) for name, *_ in msg._codecs}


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
