"""Typed messages of the rig: one frozen dataclass per message, msgpack on the wire.

Every message carries a header: ``seq`` (sender's sequence number, from 0),
``t_sim_s`` (simulation time the content refers to, s), ``t_mono_ns`` (the
sender's ``time.monotonic_ns()`` when it was built, on the *sender's* clock: another host's,
or another time namespace's, so a receiver never subtracts it from its own clock; ages and
deadlines are taken on the receiver's clock from receive times, and where a sender's time is
needed it is one of the four timestamps of a round trip, :mod:`shared.clocksync`) and ``epoch`` (the sending
process's run, :data:`PROCESS_EPOCH` by default: a random 64-bit id chosen when the
process starts, so a receiver can tell a restarted sender, a new epoch, from a
late or replayed message of the run it knows, an old period index of the same epoch). On the wire a message is a
msgpack map with the field names as keys plus ``type`` (the class name) and
``schema`` (:data:`SCHEMA_VERSION`).

Encoding of arrays (measured with ``bench/bench_zenoh.py --messages`` and a
micro-benchmark; see the README): small float vectors (6-vectors, n x 6 joint readings, n x 3 force
matrices, timing batches) travel as msgpack lists of float64 in row-major
order, which decodes faster than raw bytes for small sizes (a numpy call costs
more than checking six floats in Python); camera frames travel as raw bytes
(a 320x240x3 frame as a list costs ~12 ms to pack, as bytes ~25 us).

``decode`` validates the type tag, schema version (an ``int`` equal to :data:`SCHEMA_VERSION`: not
``4.0``, not ``True``), presence and type of every field, ranges (the nanosecond clocks within
``[0,`` :data:`MONO_NS_MAX` ``]``), array lengths and finiteness, and raises
:class:`~shared.errors.MessageError` whose message names the message type and the field; a message
with an ``arm`` field is also checked against the key it came on (:func:`check_key`, which the
inboxes of :mod:`shared.service_io` call). Decoded arrays are read-only
numpy arrays. ``encode`` checks shapes (a programming error on the sender side
raises MessageError too) but leaves finiteness to the receiver, which is the one
that must refuse to act on a NaN.
"""

from __future__ import annotations

import functools
import math
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Self, TypeVar, dataclass_transform

import msgpack
import numpy as np

from shared.arms import ARM_KEYS, MAX_ARMS, Arm
from shared.errors import ConfigError, MessageError
from shared.keys import arm_of
from shared.processes import CONTROLLERS

SCHEMA_VERSION = 6
"""Wire schema version; bump on any incompatible field change (2: JointState carries both arms;
3: the header carries the sender's ``epoch``; 4: TorqueCommand carries ``t_recv_ns``; 5: the plant's
health message is ``PlantFault``, was ``PlantStatus``: the type name is on the wire; 6: TorqueCommand
carries its ``share``, and the plant's ``Authority`` and the operator's ``SwapRequest`` are new)."""

EPOCH_MAX = 2**64 - 1
MONO_NS_MAX = 2**63 - 1
"""Largest accepted ``t_mono_ns`` / ``t_recv_ns`` (ns of a monotonic clock): the int64 range of
``time.monotonic_ns()`` and of the records that store it (292 years of uptime)."""
PROCESS_EPOCH = secrets.randbits(64)
"""This process's epoch: a random 64-bit id chosen at start (import), the default ``epoch`` of every
message it builds. A sender restarted is a new epoch; a receiver binds to the epoch it starts with."""

_HEADER = ("seq", "t_sim_s", "t_mono_ns", "epoch")
_packb = msgpack.Packer(use_bin_type=True, autoreset=True).pack
_unpackb = msgpack.unpackb

Decoder = Callable[[Any, str], Any]
Encoder = Callable[[Any, str], Any]


# --------------------------------------------------------------------------------------------
# field codecs: each returns (encoder, decoder); both take (value, "Type.field") for messages
# --------------------------------------------------------------------------------------------


def _fail(where: str, what: str) -> MessageError:
    return MessageError(f"{where}: {what}")


def _int_codec(minimum: int | None = None, maximum: int | None = None) -> tuple[Encoder, Decoder]:
    def dec(v: Any, where: str) -> int:
        if type(v) is not int:
            raise _fail(where, f"expected int, got {type(v).__name__}")
        if minimum is not None and v < minimum:
            raise _fail(where, f"expected int >= {minimum}, got {v}")
        if maximum is not None and v > maximum:
            raise _fail(where, f"expected int <= {maximum}, got {v}")
        return v

    def enc(v: Any, where: str) -> int:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise _fail(where, f"expected int, got {type(v).__name__}")
        return int(v)

    return enc, dec


def _float_codec(lo: float | None = None, hi: float | None = None) -> tuple[Encoder, Decoder]:
    def dec(v: Any, where: str) -> float:
        t = type(v)
        if t is not float:
            if t is not int:
                raise _fail(where, f"expected float, got {t.__name__}")
            v = float(v)
        if not math.isfinite(v):
            raise _fail(where, f"non-finite value {v}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise _fail(where, f"value {v} outside [{lo}, {hi}]")
        return v

    def enc(v: Any, where: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise _fail(where, f"expected float, got {type(v).__name__}")
        return float(v)

    return enc, dec


def _bool_codec() -> tuple[Encoder, Decoder]:
    def dec(v: Any, where: str) -> bool:
        if type(v) is not bool:
            raise _fail(where, f"expected bool, got {type(v).__name__}")
        return v

    def enc(v: Any, where: str) -> bool:
        if not isinstance(v, (bool, np.bool_)):
            raise _fail(where, f"expected bool, got {type(v).__name__}")
        return bool(v)

    return enc, dec


def _str_codec(choices: tuple[str, ...] | None = None, max_len: int = 256) -> tuple[Encoder, Decoder]:
    def dec(v: Any, where: str) -> str:
        if type(v) is not str:
            raise _fail(where, f"expected str, got {type(v).__name__}")
        if len(v) > max_len:
            raise _fail(where, f"string longer than {max_len} characters")
        if choices is not None and v not in choices:
            raise _fail(where, f"expected one of {choices}, got {v!r}")
        return v

    def enc(v: Any, where: str) -> str:
        return dec(v, where)

    return enc, dec


def _arm_codec() -> tuple[Encoder, Decoder]:
    """An :class:`~shared.arms.Arm`, on the wire as its key (``"arm1"``)."""

    def dec(v: Any, where: str) -> Arm:
        if type(v) is not str:
            raise _fail(where, f"expected str, got {type(v).__name__}")
        if v not in ARM_KEYS:
            raise _fail(where, f"expected one of {ARM_KEYS}, got {v!r}")
        return Arm.from_key(v)

    def enc(v: Any, where: str) -> str:
        if not isinstance(v, Arm):
            raise _fail(where, f"expected an Arm, got {v!r}")
        return v.key

    return enc, dec


def _bytes_codec(max_len: int) -> tuple[Encoder, Decoder]:
    def dec(v: Any, where: str) -> bytes:
        if type(v) is not bytes:
            raise _fail(where, f"expected bytes, got {type(v).__name__}")
        if len(v) > max_len:
            raise _fail(where, f"{len(v)} bytes exceed the limit {max_len}")
        return v

    def enc(v: Any, where: str) -> bytes:
        if not isinstance(v, (bytes, bytearray, memoryview)):
            raise _fail(where, f"expected bytes, got {type(v).__name__}")
        return bytes(v)

    return enc, dec


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _f64_codec(shape: tuple[int, ...], optional: bool = False) -> tuple[Encoder, Decoder]:
    """Float64 array of ``shape`` (``-1`` as the only dimension: any length) as a flat list."""
    variable = shape == (-1,)
    n = None if variable else math.prod(shape)
    multi = len(shape) > 1

    def dec(v: Any, where: str) -> np.ndarray | None:
        if v is None and optional:
            return None
        if type(v) is not list:
            raise _fail(where, f"expected a list of float64 (shape {shape}), got {type(v).__name__}")
        if n is not None and len(v) != n:
            raise _fail(where, f"expected {n} values for shape {shape}, got {len(v)}")
        try:
            s = sum(v)
        except TypeError:
            raise _fail(where, "non-numeric element") from None
        if not math.isfinite(s):
            # the sum of large finite values can overflow: look element by element before refusing
            bad = [x for x in v if not math.isfinite(x)]
            if bad:
                raise _fail(where, f"non-finite element {bad[0]}")
        a = np.array(v, dtype=np.float64)
        if multi:
            a = a.reshape(shape)
        return _readonly(a)

    def enc(v: Any, where: str) -> list[float] | None:
        if v is None:
            if optional:
                return None
            raise _fail(where, "missing array")
        a = np.asarray(v, dtype=np.float64)
        if variable:
            if a.ndim != 1:
                raise _fail(where, f"expected a 1-D array, got shape {a.shape}")
        elif a.shape != shape:
            raise _fail(where, f"expected shape {shape}, got {a.shape}")
        return a.ravel().tolist()

    return enc, dec


def _arm_rows_codec(width: int) -> tuple[Encoder, Decoder]:
    """Float64 rows, one per arm (2 to :data:`~shared.arms.MAX_ARMS`), of ``width`` values each, as a
    flat list: shape (n, width), or (n,) for ``width`` 0 (one value per arm). The two-arm rig's bytes
    are those of a fixed (2, width) array; a receiver checks the rows against its own rig."""
    shape = "(n,)" if width == 0 else f"(n, {width})"
    per_row = max(width, 1)
    _, dec_any = _f64_codec((-1,))

    def dec(v: Any, where: str) -> np.ndarray:
        if type(v) is list and (len(v) % per_row or not 2 <= len(v) // per_row <= MAX_ARMS):
            raise _fail(where, f"expected 2 to {MAX_ARMS} arms of shape {shape}, got {len(v)} values")
        a = dec_any(v, where)
        if width:
            a = a.reshape(-1, width)
        return a

    def enc(v: Any, where: str) -> list[float]:
        a = np.asarray(v, dtype=np.float64)
        ok = a.ndim == 1 if width == 0 else (a.ndim == 2 and a.shape[1] == width)
        if not ok or not 2 <= a.shape[0] <= MAX_ARMS:
            raise _fail(where, f"expected shape {shape} with n from 2 to {MAX_ARMS}, got {a.shape}")
        return a.ravel().tolist()

    return enc, dec


def _same_arms(msg: Message, *names: str) -> None:
    """Cross-field check: the per-arm fields ``names`` of ``msg`` have one row per arm each, alike."""
    rows = {name: getattr(msg, name).shape[0] for name in names}
    if len(set(rows.values())) > 1:
        raise MessageError(f"{msg._tag}: per-arm fields of different arm counts {rows}")


def _list_codec(elem: type, dtype: type) -> tuple[Encoder, Decoder]:
    """1-D array of ints or bools (any length) as a msgpack list."""

    def dec(v: Any, where: str) -> np.ndarray:
        if type(v) is not list:
            raise _fail(where, f"expected a list of {elem.__name__}, got {type(v).__name__}")
        for x in v:
            if type(x) is not elem:
                raise _fail(where, f"expected {elem.__name__} elements, got {type(x).__name__}")
        return _readonly(np.array(v, dtype=dtype))

    def enc(v: Any, where: str) -> list:
        a = np.asarray(v)
        if a.ndim != 1:
            raise _fail(where, f"expected a 1-D array, got shape {a.shape}")
        return a.astype(dtype, copy=False).tolist()

    return enc, dec


_NO_DEFAULT = object()


def codec(kind: tuple[Encoder, Decoder], default: Any = _NO_DEFAULT) -> Any:
    """Dataclass field metadata carrying a field's (encoder, decoder), optionally with a default."""
    if default is _NO_DEFAULT:
        return field(metadata={"codec": kind})
    return field(default=default, metadata={"codec": kind})


_HEADER_CODECS = {
    "seq": _int_codec(minimum=0),
    "t_sim_s": _float_codec(),
    "t_mono_ns": _int_codec(minimum=0, maximum=MONO_NS_MAX),
    "epoch": _int_codec(minimum=0, maximum=EPOCH_MAX),
}

MESSAGE_TYPES: dict[str, type[Message]] = {}
"""Type tag -> message class, for :func:`decode_any`."""


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Message:
    """Header shared by every message: ``seq``, ``t_sim_s`` (s, sim time), ``t_mono_ns`` (sender clock),
    ``epoch`` (the sender's run, :data:`PROCESS_EPOCH` unless given)."""

    seq: int
    t_sim_s: float
    t_mono_ns: int = field(default_factory=time.monotonic_ns)
    epoch: int = PROCESS_EPOCH

    _codecs: ClassVar[tuple[tuple[str, str, Encoder, Decoder], ...]] = ()
    _tag: ClassVar[str] = ""
    _nkeys: ClassVar[int] = 0

    def _validate(self) -> None:
        """Cross-field checks of a decoded message (raise MessageError); none by default."""

    def encode(self) -> bytes:
        """The message as msgpack bytes (map with ``type``, ``schema``, header and fields)."""
        tag = self._tag
        out: dict[str, Any] = {"type": tag, "schema": SCHEMA_VERSION}
        for name, where, enc, _dec in self._codecs:
            out[name] = enc(getattr(self, name), where)
        return _packb(out)

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Self:
        """Parse and validate ``data``; raises MessageError naming the type and the offending field."""
        tag = cls._tag
        try:
            d = _unpackb(data)
        except Exception as exc:  # noqa: BLE001 - msgpack raises several unrelated types on garbage
            raise MessageError(f"{tag}: payload is not valid msgpack ({type(exc).__name__}: {exc})") from None
        if type(d) is not dict:
            raise MessageError(f"{tag}: payload is not a msgpack map (got {type(d).__name__})")
        got_tag = d.get("type")
        if got_tag != tag:
            raise MessageError(f"{tag}.type: expected message type {tag!r}, got {got_tag!r}")
        schema = d.get("schema")
        if type(schema) is not int or schema != SCHEMA_VERSION:  # 4.0 == 4 and True == 1 in Python
            raise MessageError(f"{tag}.schema: expected schema version {SCHEMA_VERSION}, got {schema!r}")
        kwargs = {}
        for name, where, _enc, dec in cls._codecs:
            try:
                v = d[name]
            except KeyError:
                raise MessageError(f"{where}: missing field") from None
            kwargs[name] = dec(v, where)
        if len(d) != cls._nkeys:
            extra = sorted(set(map(str, d)) - {c[0] for c in cls._codecs} - {"type", "schema"})
            raise MessageError(f"{tag}: unexpected field(s) {extra}")
        msg = cls(**kwargs)
        msg._validate()
        return msg


_M = TypeVar("_M", bound=Message)


@dataclass_transform(frozen_default=True, kw_only_default=True, eq_default=False, field_specifiers=(codec, field))
def message(cls: type[_M]) -> type[_M]:
    """Class decorator: make ``cls`` a frozen message dataclass and build its codec table.

    ``dataclass_transform`` tells type checkers what the decorator makes of the class: keyword-only,
    frozen dataclass fields, with :func:`codec` (like ``dataclasses.field``) marking each field and
    its default, so ``JointState(k=..., q=..., qd=...)`` is checked against the declared fields.
    """
    cls = dataclass(frozen=True, slots=True, kw_only=True, eq=False)(cls)
    table = []
    for f in fields(cls):
        if f.name in _HEADER_CODECS:
            enc, dec = _HEADER_CODECS[f.name]
        elif "codec" in f.metadata:
            enc, dec = f.metadata["codec"]
        else:
            raise TypeError(f"{cls.__name__}.{f.name} has no codec")
        table.append((f.name, f"{cls.__name__}.{f.name}", enc, dec))
    cls._codecs = tuple(table)
    cls._tag = cls.__name__
    cls._nkeys = len(table) + 2
    MESSAGE_TYPES[cls._tag] = cls
    return cls


MSGPACK_MIME = "application/msgpack"
"""The MIME type of every rig message on the wire (the Zenoh encoding's prefix)."""
ENCODING_NAMESPACE = "handover"


def encoding_of(type_name: str) -> str:
    """The Zenoh encoding every publisher of ``type_name`` declares:
    ``application/msgpack;handover.<Type>/<schema version>``, e.g.
    ``application/msgpack;handover.JointState/4``: the format, the message type and the schema
    version in the encoding's schema string, so a generic subscriber (``z_sub``, a bridge, a
    recorder that knows nothing of this rig) can tell what it receives. KeyError for a name that
    is no message type (a programming error)."""
    return f"{MSGPACK_MIME};{ENCODING_NAMESPACE}.{MESSAGE_TYPES[type_name]._tag}/{SCHEMA_VERSION}"


def parse_encoding(encoding: str) -> tuple[str, int] | None:
    """``(type name, schema version)`` of a rig encoding (:func:`encoding_of`), None for any other."""
    mime, sep, schema = str(encoding).partition(";")
    if mime != MSGPACK_MIME or not sep:
        return None
    name, slash, version = schema.partition("/")
    prefix = ENCODING_NAMESPACE + "."
    if not name.startswith(prefix) or not slash or not version.isdigit():
        return None
    return name[len(prefix) :], int(version)


def decode_declared(data: bytes, encoding: str) -> Message:
    """Decode ``data`` by the encoding its publisher declared; MessageError naming the encoding
    when it is not a rig encoding, names an unknown type or another schema version, or the payload
    does not match it."""
    parsed = parse_encoding(encoding)
    if parsed is None:
        raise MessageError(
            f"encoding {str(encoding)!r}: not a rig message encoding "
            f"({MSGPACK_MIME};{ENCODING_NAMESPACE}.<Type>/<schema>)"
        )
    name, version = parsed
    cls = MESSAGE_TYPES.get(name)
    if cls is None:
        raise MessageError(f"encoding {str(encoding)!r}: unknown message type {name!r}")
    if version != SCHEMA_VERSION:
        raise MessageError(f"encoding {str(encoding)!r}: schema version {version}, this build reads {SCHEMA_VERSION}")
    return cls.decode(data)


def decode_any(data: bytes) -> Message:
    """Decode a message of any registered type (recorders, debugging); MessageError if unknown."""
    try:
        d = _unpackb(data)
    except Exception as exc:  # noqa: BLE001 - as in Message.decode: msgpack's errors have no common base
        raise MessageError(f"payload is not valid msgpack ({type(exc).__name__}: {exc})") from None
    tag = d.get("type") if type(d) is dict else None
    cls = MESSAGE_TYPES.get(tag) if type(tag) is str else None
    if cls is None:
        raise MessageError(f"type: unknown message type {tag!r}")
    return cls.decode(data)


@functools.lru_cache(maxsize=64)  # a subscriber hears a handful of keys: parse each once, not per message
def _arm_of_key(key_expr: str) -> Arm | None:
    try:
        return arm_of(key_expr)
    except ConfigError:
        return None


def check_key(msg: Message, key_expr: str) -> None:
    """Refuse (MessageError) a message whose ``arm`` field contradicts the key it came on: the
    key's arm chunk (:func:`shared.keys.arm_of`) must be the message's ``arm``, and a message with an
    ``arm`` must come on a per-arm key. Messages without an ``arm`` field pass."""
    arm = getattr(msg, "arm", None)
    if arm is None:
        return
    on = _arm_of_key(str(key_expr))
    if on is None:
        raise MessageError(f"{msg._tag}.arm: {str(arm)!r} came on {str(key_expr)!r}, no per-arm key")
    if on != arm:
        raise MessageError(f"{msg._tag}.arm: {str(arm)!r} contradicts the key it came on ({key_expr}: {on})")


_ARM = _arm_codec()
_V6 = _f64_codec((6,))
_V2 = _f64_codec((2,))
_V3 = _f64_codec((3,))
_ROWS = _arm_rows_codec(0)
_ROWS3 = _arm_rows_codec(3)
_ROWS6 = _arm_rows_codec(6)

_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
MAX_FRAME_BYTES = 1920 * 1080 * 3
"""Largest accepted camera payload (bytes)."""


@message
class JointState(Message):
    """Encoder readings of the rig's arms at one physics step: ``q`` (n, 6) rad, ``qd`` (n, 6) rad/s,
    row ``i`` the arm ``Arm(i)`` (arm1, arm2, ...; n = 2 on the paper's rig, up to 4 in the relay).

    ``k`` is the control period index the sample belongs to (``floor(t_sim_s / 3 ms)``);
    in lockstep the plant waits at the start of period ``k`` for ``TorqueCommand(k)``.
    Both arms in one message because both are sampled at the same step: one put per step
    instead of two (a put costs the plant ~50 us with a live remote subscriber) and one decode
    per period for the controller.
    """

    k: int = codec(_int_codec(minimum=0))
    q: np.ndarray = codec(_ROWS6)
    qd: np.ndarray = codec(_ROWS6)

    def _validate(self) -> None:
        _same_arms(self, "q", "qd")


@message
class TorqueCommand(Message):
    """Joint torques ``tau`` (6,) N m for one arm, computed for control period ``k``.

    ``share``: the part of the authority the sending controller holds at period ``k`` (1: it alone
    commands; 0: a standby's heartbeat; in between: a swap under way). ``tau`` is what this controller
    applies, its own output already scaled by ``share``: the plant sums the commands of period ``k`` of
    the controllers it obeys (:class:`Authority`) and checks that their shares sum to 1.

    ``t_recv_ns``: when the controller received period ``k``'s readings, on the controller's
    monotonic clock (0: not given). With the header's ``t_mono_ns`` (built, same clock) these are
    T2 and T3 of an NTP-style round trip whose T1 (readings sent) and T4 (command received) the
    plant takes on its own clock (:class:`shared.clocksync.ClockOffset`): the plant gets the loop's
    round trip, the controller's residence and the clock offset without comparing two clocks.
    """

    arm: Arm = codec(_ARM)
    k: int = codec(_int_codec(minimum=0))
    tau: np.ndarray = codec(_V6)
    t_recv_ns: int = codec(_int_codec(minimum=0, maximum=MONO_NS_MAX), default=0)
    share: float = codec(_float_codec(0.0, 1.0), default=1.0)


@message
class GripCommand(Message):
    """Close (grasp the pendulum base) or open one arm's gripper; ``request_id`` is echoed in GripStatus."""

    arm: Arm = codec(_ARM)
    close: bool = codec(_bool_codec())
    request_id: int = codec(_int_codec(minimum=0))


@message
class GripStatus(Message):
    """Gripper state of one arm: ``closed``, whether the last request was ``accepted`` and why not.

    ``request_id`` is the last handled GripCommand's id, -1 before any.
    """

    arm: Arm = codec(_ARM)
    closed: bool = codec(_bool_codec())
    accepted: bool = codec(_bool_codec())
    reason: str = codec(_str_codec())
    request_id: int = codec(_int_codec(minimum=-1))


@message
class SceneState(Message):
    """Everything the camera needs to render: MuJoCo ``qpos`` (nq,) and optionally ``qvel`` (nv,)."""

    qpos: np.ndarray = codec(_f64_codec((-1,)))
    qvel: np.ndarray | None = codec(_f64_codec((-1,), optional=True))


@message
class CameraFrame(Message):
    """One overhead camera image: ``height x width`` pixels, ``encoding`` rgb8/bgr8/mono8, raw row-major bytes.

    ``t_capture_s`` is the sim time of the scene state that was rendered.
    """

    width: int = codec(_int_codec(minimum=1))
    height: int = codec(_int_codec(minimum=1))
    encoding: str = codec(_str_codec(tuple(_CHANNELS)))
    data: bytes = codec(_bytes_codec(MAX_FRAME_BYTES))
    t_capture_s: float = codec(_float_codec())

    def _validate(self) -> None:
        expected = self.width * self.height * _CHANNELS[self.encoding]
        if len(self.data) != expected:
            raise MessageError(
                f"CameraFrame.data: {len(self.data)} bytes, expected {expected} for "
                f"{self.width}x{self.height} {self.encoding}"
            )

    def image(self) -> np.ndarray:
        """The pixels as a read-only uint8 array (height, width, channels) (or (height, width) for mono8)."""
        c = _CHANNELS[self.encoding]
        shape = (self.height, self.width) if c == 1 else (self.height, self.width, c)
        return np.frombuffer(self.data, dtype=np.uint8).reshape(shape)

    @classmethod
    def from_image(cls, image: np.ndarray, *, encoding: str = "rgb8", **header: Any) -> CameraFrame:
        """Build a frame from a uint8 (height, width[, channels]) array; ``header`` gives seq, times."""
        img = np.ascontiguousarray(image, dtype=np.uint8)
        return cls(width=img.shape[1], height=img.shape[0], encoding=encoding, data=img.tobytes(), **header)


@message
class TipEstimate(Message):
    """Pendulum tip seen by the camera: ``p_W_tip_xy`` (2,) m in world, ``pixel`` (2,) (u, v) px.

    ``t_capture_s`` is the sim time of the rendered frame (the measurement time, not the
    publication time). ``found`` is False when no tip was detected, then the positions
    repeat the last estimate (zeros before the first) and must not be used. ``quality``
    in [0, 1].
    """

    p_W_tip_xy: np.ndarray = codec(_V2)
    t_capture_s: float = codec(_float_codec())
    pixel: np.ndarray = codec(_V2)
    found: bool = codec(_bool_codec())
    quality: float = codec(_float_codec(0.0, 1.0))


_FLOATS = _f64_codec((-1,))


@message
class ControllerTiming(Message):
    """A batch of per-tick timing records (one entry per tick, all arrays the same length n).

    All on the controller's own monotonic clock: ``tick`` (n,) tick indices; ``lateness_us``
    wake-up minus release (the period message's arrival); ``compute_us`` wake-up to publication;
    ``joint_age_ms`` / ``tip_age_ms`` time since the freshest period message / tip estimate
    *arrived*, at wake-up (-1 before the first one; the transport before arrival is the
    plant's one-way estimate, not part of it); ``overrun`` (n,) bool: the torques went out
    more than one period after the release (``lateness + compute > period``).
    """

    tick: np.ndarray = codec(_list_codec(int, np.int64))
    lateness_us: np.ndarray = codec(_FLOATS)
    compute_us: np.ndarray = codec(_FLOATS)
    joint_age_ms: np.ndarray = codec(_FLOATS)
    tip_age_ms: np.ndarray = codec(_FLOATS)
    overrun: np.ndarray = codec(_list_codec(bool, np.bool_))

    def _validate(self) -> None:
        n = len(self.tick)
        for name in ("lateness_us", "compute_us", "joint_age_ms", "tip_age_ms", "overrun"):
            if len(getattr(self, name)) != n:
                raise MessageError(f"ControllerTiming.{name}: length {len(getattr(self, name))}, tick has {n}")


ABORTED_PHASE = "aborted"
"""``ControllerState.phase`` once the controller has given the run up for good (a plant restart, an
unexpected grip change, a state it cannot recover from; the reason in ``fault``): it sends no more
torques, the plant's watchdog holds, and ``handover up`` ends the run."""


@message
class ControllerState(Message):
    """Controller telemetry: ``phase`` (the hand-over phase, or :data:`ABORTED_PHASE`), DBF weights ``rho`` (n,),
    hand forces ``f_W_hand`` (n, 3) N (row i: arm i+1, world frame; n arms), pendulum angle estimate
    ``theta_hat`` (2,) rad (about x, y), base position estimate ``p_W_base_hat`` (3,) m, ``fault`` ("" when
    none), tick ``k``."""

    k: int = codec(_int_codec(minimum=0))
    phase: str = codec(_str_codec(max_len=64))
    rho: np.ndarray = codec(_ROWS)
    f_W_hand: np.ndarray = codec(_ROWS3)
    theta_hat: np.ndarray = codec(_V2)
    p_W_base_hat: np.ndarray = codec(_V3)
    fault: str = codec(_str_codec())

    def _validate(self) -> None:
        _same_arms(self, "rho", "f_W_hand")


@message
class GroundTruth(Message):
    """Evaluation-only truth from the plant: base pose ``p_W_base`` (3,) m and ``quat_W_base`` (4,)
    (w, x, y, z), pendulum angles ``theta`` (2,) rad and rates ``theta_dot`` (2,) rad/s about the
    world x, y axes, tip ``p_W_tip`` (3,) m, hand wrench on the base ``f_W_hand`` (n, 3) N and
    ``tau_W_hand`` (n, 3) N m (row i: arm i+1; n arms)."""

    p_W_base: np.ndarray = codec(_V3)
    quat_W_base: np.ndarray = codec(_f64_codec((4,)))
    theta: np.ndarray = codec(_V2)
    theta_dot: np.ndarray = codec(_V2)
    p_W_tip: np.ndarray = codec(_V3)
    f_W_hand: np.ndarray = codec(_ROWS3)
    tau_W_hand: np.ndarray = codec(_ROWS3)

    def _validate(self) -> None:
        _same_arms(self, "f_W_hand", "tau_W_hand")
        norm = float(np.linalg.norm(self.quat_W_base))
        if abs(norm - 1.0) > 1e-3:
            raise MessageError(f"GroundTruth.quat_W_base: norm {norm:.6f}, expected a unit quaternion")


@message
class PlantFault(Message):
    """The plant's faults (row ``plant_fault``, key ``plant/fault``): ``watchdog_engaged`` (the
    watchdog's hold: torque commands stale, the arms held in place; also set when the physics
    diverged), ``lockstep`` mode, ``reason`` (why, "" when neither)."""

    watchdog_engaged: bool = codec(_bool_codec())
    lockstep: bool = codec(_bool_codec())
    reason: str = codec(_str_codec())


AUTHORITY_EVENTS = ("start", "swap", "swap_done", "swap_refused", "failover", "rejoin", "restart")
"""What changed authority (:attr:`Authority.event`): the start-up binding, a planned swap begun or
completed, a swap refused (the reason says why), a failover (the leader's commands stopped), a
demoted controller back as standby, a restarted controller process accepted as standby."""

_CONTROLLER_OR_NONE = _str_codec((*CONTROLLERS, ""))
_EPOCH = _int_codec(minimum=0, maximum=EPOCH_MAX)


@message
class Authority(Message):
    """The plant's word on who commands (row ``authority``, on change and at 10 Hz).

    ``active`` (epoch ``active_epoch``) leads: it alone commands with share 1 when no swap is under
    way, and only its grip commands are executed; ``standby`` (epoch ``standby_epoch``; "" and 0 while
    none is known) runs in shadow, sending share-0 commands as its heartbeat. A swap under way began
    at period ``swap_k0`` (-1: none) and moves the shares from ``active`` to ``swap_to`` by the 2x2
    Double Bracket Flow with ``Omega = [[0, omega], [-omega, 0]]`` (:class:`shared.authority.SwapSchedule`),
    which every controller and the plant compute alike from these three numbers. ``k``: the period
    from which this holds. ``event`` (:data:`AUTHORITY_EVENTS`) and ``reason`` describe the newest
    change, ``events`` counts them (a receiver tells a new event from a heartbeat by it), and
    ``request_id`` is the :class:`SwapRequest` it answers (-1: none).
    """

    k: int = codec(_int_codec(minimum=0))
    active: str = codec(_str_codec(CONTROLLERS))
    active_epoch: int = codec(_EPOCH)
    standby: str = codec(_CONTROLLER_OR_NONE)
    standby_epoch: int = codec(_EPOCH)
    swap_k0: int = codec(_int_codec(minimum=-1))
    swap_to: str = codec(_CONTROLLER_OR_NONE)
    omega: float = codec(_float_codec(0.0, 10.0))
    event: str = codec(_str_codec(AUTHORITY_EVENTS))
    reason: str = codec(_str_codec())
    events: int = codec(_int_codec(minimum=0))
    request_id: int = codec(_int_codec(minimum=-1))

    def _validate(self) -> None:
        if self.swap_k0 >= 0 and self.swap_to in ("", self.active):
            raise MessageError(
                f"Authority.swap_to: a swap from {self.active} needs another controller, got {self.swap_to!r}"
            )


@message
class SwapRequest(Message):
    """The operator's request (``handover swap``): move authority to controller ``to`` by the Double
    Bracket Flow with ``Omega_12 = omega`` (1/s). The plant answers on ``authority`` with the same
    ``request_id``: ``event`` ``swap`` (begun) or ``swap_refused`` (and why)."""

    to: str = codec(_str_codec(CONTROLLERS))
    omega: float = codec(_float_codec(1e-4, 10.0))
    request_id: int = codec(_int_codec(minimum=0))
