"""The wiring table: every Zenoh key expression of the rig, its message, publisher, subscribers and rate.

This module is the only place a key string is spelled. Services build keys with
:func:`key` (``key("joint_state", rig, arm="arm1")``) and subscribe to both arms
with :func:`key_all_arms`. The README shows :func:`wiring_markdown`.

All keys live under ``handover/<rig>/`` so that several rigs (or several test
runs) can share one Zenoh network without hearing each other. Per-arm keys carry
the arm name (``arm1``, ``arm2``, as in the paper's ``f1``, ``f2``).

Lockstep (deterministic runs): every :class:`~shared.messages.JointState` carries
the control period index ``k`` it belongs to and every
:class:`~shared.messages.TorqueCommand` carries the ``k`` it was computed for. In
lockstep the plant publishes the joint states opening period ``k`` and advances
the physics over period ``k`` only when the torque commands of both arms tagged
``k`` have arrived; in free-running mode the plant applies the latest command and
the controller runs on its own 3 ms deadline clock.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.errors import ConfigError

ROOT = "handover"
"""First chunk of every key expression."""

DEFAULT_RIG = "rig0"
"""Rig name used when none is configured."""

ARMS: tuple[str, ...] = ("arm1", "arm2")
"""Arm names, in the order of the paper's hand forces ``f1, f2``."""

SERVICES: tuple[str, ...] = ("plant", "vision", "controller")
"""The three processes of the rig; each declares ``<service>/alive`` and ``<service>/status``."""

TOOLS: tuple[str, ...] = ("harness", "recorder", "bench")
"""Processes outside the control loop (tests, recordings, benchmarks); they may read ``eval/``."""

from shared.paper import CONTROL_PERIOD_S  # noqa: E402  (paper §4.3: "every 3 msec")

PHYSICS_STEP_S = 0.001
"""The plant's physics step and encoder sample period (1 kHz; the rig model's timestep)."""
STEPS_PER_PERIOD = round(CONTROL_PERIOD_S / PHYSICS_STEP_S)
"""Physics steps (encoder samples) per control period: 3."""

TIMING_BATCH_TICKS = 30
"""Controller ticks per :class:`~shared.messages.ControllerTiming` batch (one message per 90 ms)."""


@dataclass(frozen=True)
class KeyRow:
    """One row of the wiring table.

    ``pattern`` holds ``{rig}`` and, for per-arm keys, ``{arm}``. ``rate_hz`` is the
    nominal publication rate, ``None`` for purely event-driven keys; ``rate_text``
    says how the rate comes about. ``kind`` is ``"pub"`` (put/subscribe),
    ``"queryable"`` (get/reply) or ``"liveliness"`` (token).
    """

    name: str
    pattern: str
    message: str
    publisher: str
    subscribers: tuple[str, ...]
    rate_hz: float | None
    rate_text: str
    kind: str = "pub"
    per_arm: bool = False
    per_service: bool = False

    @property
    def subscriber_text(self) -> str:
        return ", ".join(self.subscribers)


WIRING: tuple[KeyRow, ...] = (
    KeyRow(
        "joint_state", "handover/{rig}/plant/{arm}/joint_state", "JointState",
        "plant", ("controller",), 1.0 / PHYSICS_STEP_S,
        "1 kHz: every 1 ms physics step; carries period index k (3 samples per period, the first at t_k)",
        per_arm=True,
    ),
    KeyRow(
        "torque_cmd", "handover/{rig}/controller/{arm}/torque_cmd", "TorqueCommand",
        "controller", ("plant",), 1.0 / CONTROL_PERIOD_S,
        "333 Hz: once per 3 ms tick, tagged with period index k", per_arm=True,
    ),
    KeyRow(
        "grip_cmd", "handover/{rig}/controller/{arm}/grip_cmd", "GripCommand",
        "controller", ("plant",), None, "on event (grasp / release)", per_arm=True,
    ),
    KeyRow(
        "grip_status", "handover/{rig}/plant/{arm}/grip_status", "GripStatus",
        "plant", ("controller",), 10.0, "on change + 10 Hz heartbeat", per_arm=True,
    ),
    KeyRow(
        "scene_state", "handover/{rig}/plant/scene_state", "SceneState",
        "plant", ("vision",), 125.0,
        "125 Hz: every 8th physics step, so vision renders from a copy without delaying physics",
    ),
    KeyRow(
        "plant_status", "handover/{rig}/plant/fault", "PlantStatus",
        "plant", ("controller", "recorder"), 1.0, "on change + 1 Hz heartbeat",
    ),
    KeyRow(
        "camera_frame", "handover/{rig}/vision/camera/frame", "CameraFrame",
        "vision", ("recorder", "viewer"), 60.0, "60 Hz overhead camera, raw rgb8",
    ),
    KeyRow(
        "tip_estimate", "handover/{rig}/vision/tip_estimate", "TipEstimate",
        "vision", ("controller",), 60.0, "60 Hz, one per camera frame, stamped with capture sim time",
    ),
    KeyRow(
        "controller_timing", "handover/{rig}/controller/timing", "ControllerTiming",
        "controller", ("bench", "recorder"), 1.0 / (CONTROL_PERIOD_S * TIMING_BATCH_TICKS),
        f"11 Hz: per-tick records batched every {TIMING_BATCH_TICKS} ticks",
    ),
    KeyRow(
        "controller_state", "handover/{rig}/controller/state", "ControllerState",
        "controller", ("recorder", "harness"), 1.0 / (3 * CONTROL_PERIOD_S),
        "111 Hz: every 3rd tick (phase, rho, forces, estimates)",
    ),
    KeyRow(
        "ground_truth", "handover/{rig}/eval/ground_truth", "GroundTruth",
        "plant", ("harness", "recorder"), 1.0 / CONTROL_PERIOD_S,
        "333 Hz: once per control period; evaluation only, the controller never subscribes",
    ),
    KeyRow(
        "status", "handover/{rig}/{service}/status", "status dict (JSON)",
        "each service", ("harness", "handover CLI"), None,
        "queryable: answers get() with version, rig, rates, counters, phase/fault",
        kind="queryable", per_service=True,
    ),
    KeyRow(
        "alive", "handover/{rig}/{service}/alive", "liveliness token",
        "each service", ("harness", "handover CLI", "other services"), None,
        "declared last, once the service is ready; DELETE when it dies",
        kind="liveliness", per_service=True,
    ),
)
"""The whole system in one tuple: every key, its message, publisher, subscribers and rate."""

_BY_NAME: dict[str, KeyRow] = {row.name: row for row in WIRING}

EVAL_PREFIX = "handover/{rig}/eval/"
"""Keys under this prefix are evaluation-only; services in the control loop must not read them."""


def row(name: str) -> KeyRow:
    """The wiring row called ``name``; raises ConfigError naming the known rows otherwise."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ConfigError(f"unknown key name {name!r}; known: {', '.join(_BY_NAME)}") from None


def _check_chunk(what: str, value: str) -> str:
    if not value or any(c in value for c in "/*$?#"):
        raise ConfigError(f"{what} {value!r} must be a non-empty key chunk without '/', '*', '$', '?', '#'")
    return value


def key(name: str, rig: str = DEFAULT_RIG, arm: str | None = None, service: str | None = None) -> str:
    """The key expression of row ``name`` for ``rig`` (and ``arm`` for per-arm rows, ``service`` for
    per-service rows). Raises ConfigError for a missing or unexpected arm/service."""
    r = row(name)
    _check_chunk("rig", rig)
    fields = {"rig": rig}
    if r.per_arm:
        if arm not in ARMS:
            raise ConfigError(f"key {name!r} is per arm: arm must be one of {ARMS}, got {arm!r}")
        fields["arm"] = arm
    elif arm is not None:
        raise ConfigError(f"key {name!r} is not per arm, got arm={arm!r}")
    if r.per_service:
        if service is None:
            raise ConfigError(f"key {name!r} is per service: give service=")
        fields["service"] = _check_chunk("service", service)
    elif service is not None:
        raise ConfigError(f"key {name!r} is not per service, got service={service!r}")
    return r.pattern.format(**fields)


def key_all_arms(name: str, rig: str = DEFAULT_RIG) -> str:
    """Wildcard key expression matching row ``name`` of both arms (``.../*/joint_state``)."""
    r = row(name)
    if not r.per_arm:
        raise ConfigError(f"key {name!r} is not per arm")
    return r.pattern.format(rig=_check_chunk("rig", rig), arm="*")


def alive_key(service: str, rig: str = DEFAULT_RIG) -> str:
    """Liveliness token key of ``service`` (``handover/<rig>/<service>/alive``)."""
    return key("alive", rig, service=service)


def alive_key_all(rig: str = DEFAULT_RIG) -> str:
    """Liveliness key expression matching every service of ``rig``."""
    return _BY_NAME["alive"].pattern.format(rig=_check_chunk("rig", rig), service="*")


def status_key(service: str, rig: str = DEFAULT_RIG) -> str:
    """Status queryable key of ``service`` (``handover/<rig>/<service>/status``)."""
    return key("status", rig, service=service)


def arm_from_key(key_expr: str) -> str:
    """The arm chunk of a per-arm key (``handover/rig0/plant/arm2/joint_state`` -> ``arm2``)."""
    parts = str(key_expr).split("/")
    if len(parts) < 5 or parts[3] not in ARMS:
        raise ConfigError(f"{key_expr!r} is not a per-arm key")
    return parts[3]


def is_eval_key(key_expr: str, rig: str = DEFAULT_RIG) -> bool:
    """True if ``key_expr`` is an evaluation-only key (ground truth)."""
    return str(key_expr).startswith(EVAL_PREFIX.format(rig=rig))


def subscriptions_of(service: str) -> tuple[KeyRow, ...]:
    """Rows that ``service`` subscribes to (used to check that no control-loop service reads eval keys)."""
    return tuple(r for r in WIRING if service in r.subscribers)


def wiring_markdown(rig: str = "<rig>") -> str:
    """The wiring table as a markdown table for the README (keys shown for ``rig``)."""
    lines = [
        "| key expression | message | publisher | subscribers | rate |",
        "|---|---|---|---|---|",
    ]
    for r in WIRING:
        pattern = r.pattern.replace("{rig}", rig).replace("{arm}", "<arm>").replace("{service}", "<service>")
        lines.append(f"| `{pattern}` | {r.message} | {r.publisher} | {r.subscriber_text} | {r.rate_text} |")
    return "\n".join(lines)
