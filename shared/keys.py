"""The wiring table: every Zenoh key expression of the rig, its message, publisher, subscribers and rate.

This module is the only place a key string is spelled. Services build keys with
:func:`key` (``key("torque_cmd", rig, arm=Arm.ARM1)``) and subscribe to every arm
with :func:`key_all_arms`. The README shows :func:`wiring_markdown`.

All keys live under ``handover/<rig>/`` so that several rigs (or several test
runs) can share one Zenoh network without hearing each other. Per-arm keys carry
the arm's :attr:`~shared.arms.Arm.key` (``arm1``, ``arm2``, as in the paper's ``f1``, ``f2``; ``arm3``,
``arm4`` in the relay: a rig has its run's arms, :attr:`shared.config.RunConfig.rig_arms`).

Encoder readings: one :class:`~shared.messages.JointState` per physics step carries
every arm (rows in row order, :class:`shared.arms.Arm`). The plant puts every step's message on
``plant/joint_state`` (1 kHz, the full encoder stream, for recorders and tools) and
the *same bytes* of the first step of each control period (the reading of ``t_k``)
on ``plant/period_state`` too (333 Hz at 3 ms): the controller subscribes to that one
only. Why: measured before the split, the controller used 62-74 % of a core, of which
its 3 ms loop was only ~26 %; the rest was its Zenoh callbacks decoding 2,000 per-arm
messages a second, two thirds of which the loop never used (it is released by the
first reading of each period). A put costs the plant ~50 us with a live remote
subscriber and ~0.6 us with none, so the 1 kHz key costs little unless someone records it.

Lockstep (deterministic runs): every :class:`~shared.messages.JointState` carries
the control period index ``k`` it belongs to and every
:class:`~shared.messages.TorqueCommand` carries the ``k`` it was computed for. In
lockstep the plant publishes the joint state opening period ``k`` (on both keys) and
advances the physics over period ``k`` only when the torque commands of every arm
tagged ``k`` have arrived; in free-running mode the plant applies the latest command
and the controller runs on its own 3 ms deadline clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from shared.arms import ARM_KEYS, Arm
from shared.config import DEFAULTS, PHYSICS_STEP_S, RunConfig
from shared.errors import ConfigError
from shared.processes import CONTROLLERS, OPERATOR, PRIMARY_CONTROLLER

ROOT = "handover"
"""First chunk of every key expression."""

DEFAULT_RIG_NAME = "rig0"
"""Rig name (the key chunk after ``handover/``) used when none is configured."""

TIMING_BATCH_TICKS = 30
"""Controller ticks per :class:`~shared.messages.ControllerTiming` batch (one message per 90 ms)."""
STATE_EVERY_TICKS = 3
"""Controller ticks per :class:`~shared.messages.ControllerState` (111 Hz at 3 ms), and on every phase change."""
SCENE_EVERY_STEPS = 8
"""Physics steps per real-time :class:`~shared.messages.SceneState` (125 Hz at 1 ms)."""
GRIP_HEARTBEAT_HZ = 10.0
PLANT_FAULT_HEARTBEAT_HZ = 1.0
AUTHORITY_HEARTBEAT_HZ = 10.0
"""The plant re-publishes its :class:`~shared.messages.Authority` this often (and on every change), so a
controller that was stopped learns who leads within 0.1 s of continuing."""

_T = DEFAULTS.period_s


def _hz(x: float) -> str:
    return f"{x:.0f} Hz"


PRIORITIES = ("REAL_TIME", "INTERACTIVE_HIGH", "INTERACTIVE_LOW", "DATA_HIGH", "DATA", "DATA_LOW", "BACKGROUND")
"""Zenoh's priorities, highest first (the names of ``zenoh.Priority``)."""


@dataclass(frozen=True)
class Qos:
    """How a row's publisher puts (``declare_publisher(congestion_control=, priority=, express=)``).

    ``drop``: when the transmit queue of a link is full, the put is dropped for that link (after at
    most zenoh's ``wait_before_drop``, 1 ms; at once while the queue stays congested) instead of
    waiting for the subscriber at its other end (``BLOCK``: up to 5 s, then the link is closed).
    A slow subscriber (a recorder, a stuck script) fills the queue of its own link; with ``drop`` that
    costs its samples, with block it stalls the publisher and so every other subscriber. ``priority``
    (one of :data:`PRIORITIES`) picks the queue: each priority of a link has a queue and a congestion
    state of its own, so the control path never waits behind camera frames. ``express``: each put is
    sent at once, never held back to be batched with the next. A lockstep run puts every row with
    block (:meth:`congestion`): it is not real time, a wait costs only wall time and a lost
    message would stall the run.
    """

    drop: bool
    priority: str
    express: bool

    def __post_init__(self) -> None:
        if self.priority not in PRIORITIES:
            raise ConfigError(f"priority {self.priority!r}: one of {', '.join(PRIORITIES)}")

    def congestion(self, lockstep: bool = False) -> str:
        """``"DROP"`` or ``"BLOCK"``: the ``zenoh.CongestionControl`` of a put in real time or ``lockstep``."""
        return "DROP" if self.drop and not lockstep else "BLOCK"

    @property
    def text(self) -> str:
        """``drop, REAL_TIME, express`` (the README's column)."""
        return ", ".join(("drop" if self.drop else "block", self.priority, "express" if self.express else "batched"))


CONTROL_3MS = Qos(drop=True, priority="REAL_TIME", express=True)
"""The 3 ms path (period state, torque and grip commands, grip status): dropped for a congested link, first in
every queue."""
CONTROL = Qos(drop=True, priority="INTERACTIVE_HIGH", express=True)
"""The rest of the control path (tip estimates, the scene vision renders, faults, authority)."""
TOOLS = Qos(drop=True, priority="DATA", express=True)
"""Evaluation and tools (ground truth, controller state): after the control path, never waited for."""
BULK = Qos(drop=True, priority="DATA_LOW", express=False)
"""Streams only recorders and tools read (every physics step, camera frames, timing batches): last,
batched when the link is busy."""
OPERATOR_EVENT = Qos(drop=False, priority="INTERACTIVE_LOW", express=True)
"""An operator's one-off request: its own put waits rather than lose it (no service puts it)."""
QUERY = Qos(drop=False, priority="INTERACTIVE_LOW", express=True)
"""A status query and its answer: waited for, never dropped, on a queue above every data stream, so a
link whose data queues are full (a slow tool, a loaded host) still carries the answer at once."""
UNTYPED = Qos(drop=True, priority="DATA", express=True)
"""Rows of no publisher of this table's services (the benchmark's raw keys, queryables, tokens)."""


@dataclass(frozen=True)
class KeyRow:
    """One row of the wiring table.

    ``pattern`` holds ``{rig}`` and, for per-arm keys, ``{arm}``. ``rate`` gives the
    nominal publication rate of a run (:meth:`rate_hz`), ``None`` for purely
    event-driven keys; ``rate_text`` says how the rate comes about (at the defaults).
    ``kind`` is ``"pub"`` (put/subscribe of a typed message), ``"raw"`` (put/subscribe of
    untyped bytes: the benchmark's baseline), ``"queryable"`` (get/reply) or ``"liveliness"`` (token).
    ``qos`` is how its publisher puts (:class:`Qos`; every publisher declares it from here).
    ``subscribers`` lists every process that subscribes, the tools included: the services declare
    their subscriptions from this tuple (:class:`shared.service_io.Ports` refuses any other).
    ``per_controller`` rows hold ``{controller}``: each controller of :data:`~shared.processes.CONTROLLERS`
    publishes on its own key (``controller/arm1/torque_cmd``, ``standby/arm1/torque_cmd``), and
    ``publisher`` names the program (``controller``), :attr:`publishers` every process that puts.
    """

    name: str
    pattern: str
    message: str
    publisher: str
    subscribers: tuple[str, ...]
    rate: Callable[[RunConfig], float] | None
    rate_text: str
    kind: str = "pub"
    qos: Qos = UNTYPED
    per_arm: bool = False
    per_service: bool = False
    per_controller: bool = False

    @property
    def publishers(self) -> tuple[str, ...]:
        """Every process that puts on this row: each controller for a per-controller row, else the publisher."""
        return CONTROLLERS if self.per_controller else (self.publisher,)

    def rate_hz(self, cfg: RunConfig = DEFAULTS) -> float | None:
        """Nominal rate of this key in run ``cfg`` (Hz); None for event-driven keys."""
        return None if self.rate is None else self.rate(cfg)

    def period_s(self, cfg: RunConfig = DEFAULTS) -> float | None:
        """Nominal publication period in run ``cfg`` (s); None for event-driven keys."""
        r = self.rate_hz(cfg)
        return None if r is None else 1.0 / r

    @property
    def subscriber_text(self) -> str:
        return ", ".join(self.subscribers)

    @property
    def topic(self) -> str:
        """The key below ``handover/<rig>``, as recordings name their channels (``/controller/{arm}/torque_cmd``)."""
        return self.pattern[len(ROOT + "/{rig}") :]


WIRING: tuple[KeyRow, ...] = (
    KeyRow(
        "joint_state",
        "handover/{rig}/plant/joint_state",
        "JointState",
        "plant",
        ("recorder",),
        lambda c: 1.0 / PHYSICS_STEP_S,
        f"{_hz(1.0 / PHYSICS_STEP_S)} of sim time: every arm's encoders every {PHYSICS_STEP_S * 1e3:g} ms physics step "
        f"(the full stream; the controller reads period_state); carries period index k "
        f"({DEFAULTS.steps_per_period} samples per period, the first at t_k); real time: a period's samples "
        f"put together at its end, only while subscribed",
        qos=BULK,
    ),
    KeyRow(
        "period_state",
        "handover/{rig}/plant/period_state",
        "JointState",
        "plant",
        ("controller", "standby", "recorder"),
        lambda c: 1.0 / c.period_s,
        f"{_hz(1.0 / _T)}: the joint_state message of the first step of each {_T * 1e3:g} ms control period "
        f"(the reading of t_k, same bytes); releases the controller's period",
        qos=CONTROL_3MS,
    ),
    KeyRow(
        "torque_cmd",
        "handover/{rig}/{controller}/{arm}/torque_cmd",
        "TorqueCommand",
        "controller",
        ("plant", "recorder"),
        lambda c: 1.0 / c.period_s,
        f"{_hz(1.0 / _T)}: once per {_T * 1e3:g} ms tick, tagged with period index k and the share the "
        f"controller holds (the standby's: share 0, zero torques, its heartbeat)",
        per_arm=True,
        per_controller=True,
        qos=CONTROL_3MS,
    ),
    KeyRow(
        "grip_cmd",
        "handover/{rig}/{controller}/{arm}/grip_cmd",
        "GripCommand",
        "controller",
        ("plant", "recorder"),
        None,
        "on event (grasp / release), from the controller that leads only",
        per_arm=True,
        per_controller=True,
        qos=CONTROL_3MS,
    ),
    KeyRow(
        "grip_status",
        "handover/{rig}/plant/{arm}/grip_status",
        "GripStatus",
        "plant",
        ("controller", "standby", "recorder", "viewer"),
        lambda c: GRIP_HEARTBEAT_HZ,
        f"on change + {_hz(GRIP_HEARTBEAT_HZ)} heartbeat",
        per_arm=True,
        # the period state's queue: a reply is never overtaken by the next period's readings (FIFO per
        # priority on a link), so a lockstep shadow has every grip of the periods before one when it computes it
        qos=CONTROL_3MS,
    ),
    KeyRow(
        "scene_state",
        "handover/{rig}/plant/scene_state",
        "SceneState",
        "plant",
        ("vision", "recorder", "viewer"),
        lambda c: 1.0 / (SCENE_EVERY_STEPS * PHYSICS_STEP_S),
        f"{_hz(1.0 / (SCENE_EVERY_STEPS * PHYSICS_STEP_S))}: every "
        f"{SCENE_EVERY_STEPS * PHYSICS_STEP_S * 1e3:g} ms of sim time (real time: at "
        f"the first period end after it is due, that end's state), so vision renders from a copy without "
        f"delaying physics (lockstep: one per camera period)",
        qos=CONTROL,
    ),
    KeyRow(
        "plant_fault",
        "handover/{rig}/plant/fault",
        "PlantFault",
        "plant",
        ("controller", "standby", "harness", "recorder", "viewer"),
        lambda c: PLANT_FAULT_HEARTBEAT_HZ,
        f"on change + {_hz(PLANT_FAULT_HEARTBEAT_HZ)} heartbeat",
        qos=CONTROL,
    ),
    KeyRow(
        "authority",
        "handover/{rig}/plant/authority",
        "Authority",
        "plant",
        ("controller", "standby", "harness", "recorder", OPERATOR),
        lambda c: AUTHORITY_HEARTBEAT_HZ,
        f"on change + {_hz(AUTHORITY_HEARTBEAT_HZ)} heartbeat: which controller leads, the swap under way "
        f"(its first period, Omega, to whom) and the last authority event (start, swap, failover, ...)",
        qos=CONTROL_3MS,
    ),
    KeyRow(
        "swap_request",
        "handover/{rig}/operator/swap_request",
        "SwapRequest",
        OPERATOR,
        ("plant", "recorder"),
        None,
        "on event (`handover swap`): a planned swap by DBF to the named controller; answered on authority",
        qos=OPERATOR_EVENT,
    ),
    KeyRow(
        "camera_frame",
        "handover/{rig}/vision/camera/frame",
        "CameraFrame",
        "vision",
        ("recorder", "viewer"),
        lambda c: c.camera_rate_hz,
        f"{_hz(DEFAULTS.camera_rate_hz)} overhead camera, raw rgb8",
        qos=BULK,
    ),
    KeyRow(
        "tip_estimate",
        "handover/{rig}/vision/tip_estimate",
        "TipEstimate",
        "vision",
        ("controller", "standby", "recorder", "viewer"),
        lambda c: c.camera_rate_hz,
        f"{_hz(DEFAULTS.camera_rate_hz)}, one per camera frame, stamped with capture sim time",
        qos=CONTROL,
    ),
    KeyRow(
        "controller_timing",
        "handover/{rig}/{controller}/timing",
        "ControllerTiming",
        "controller",
        ("harness", "bench", "recorder", "viewer"),
        lambda c: 1.0 / (c.period_s * TIMING_BATCH_TICKS),
        f"{_hz(1.0 / (_T * TIMING_BATCH_TICKS))}: per-tick records batched every {TIMING_BATCH_TICKS} ticks",
        per_controller=True,
        qos=BULK,
    ),
    KeyRow(
        "controller_state",
        "handover/{rig}/{controller}/state",
        "ControllerState",
        "controller",
        ("harness", "recorder", "viewer"),
        lambda c: 1.0 / (STATE_EVERY_TICKS * c.period_s),
        f"{_hz(1.0 / (STATE_EVERY_TICKS * _T))}: every {STATE_EVERY_TICKS}rd tick and on every phase change "
        f"(phase, rho, forces, estimates, fault)",
        per_controller=True,
        qos=TOOLS,
    ),
    KeyRow(
        "ground_truth",
        "handover/{rig}/eval/ground_truth",
        "GroundTruth",
        "plant",
        ("harness", "recorder", "viewer"),
        lambda c: 1.0 / c.period_s,
        f"{_hz(1.0 / _T)}: once per control period; evaluation only, the controller never subscribes",
        qos=TOOLS,
    ),
    KeyRow(
        "bench_ping",
        "handover/{rig}/bench/ping",
        "raw bytes",
        "bench",
        ("bench",),
        None,
        "benchmark only: raw Zenoh ping-pong baseline (bench/bench_zenoh.py)",
        kind="raw",
    ),
    KeyRow(
        "bench_pong",
        "handover/{rig}/bench/pong",
        "raw bytes",
        "bench",
        ("bench",),
        None,
        "benchmark only: the echo of bench_ping",
        kind="raw",
    ),
    KeyRow(
        "status",
        "handover/{rig}/{service}/status",
        "status dict (JSON)",
        "each service",
        ("harness", "handover CLI"),
        None,
        "queryable: answers get() with version, rig, rates, counters, declared keys, status_phase/fault",
        kind="queryable",
        qos=QUERY,
        per_service=True,
    ),
    KeyRow(
        "alive",
        "handover/{rig}/{service}/alive",
        "liveliness token",
        "each service",
        ("harness", "plant", "handover CLI"),
        None,
        "declared last, once the service is ready; DELETE when it dies (the plant: a controller's is a crash)",
        kind="liveliness",
        per_service=True,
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


def key(
    name: str,
    rig: str = DEFAULT_RIG_NAME,
    arm: Arm | None = None,
    service: str | None = None,
    controller: str | None = None,
) -> str:
    """The key expression of row ``name`` for ``rig`` (and ``arm`` for per-arm rows, ``service`` for
    per-service rows, ``controller`` for per-controller rows: :data:`PRIMARY_CONTROLLER` when not
    given). Raises ConfigError for a missing or unexpected arm/service/controller."""
    r = row(name)
    _check_chunk("rig", rig)
    fields = {"rig": rig}
    if r.per_arm:
        if not isinstance(arm, Arm):
            raise ConfigError(f"key {name!r} is per arm: arm must be an Arm, got {arm!r}")
        fields["arm"] = arm.key
    elif arm is not None:
        raise ConfigError(f"key {name!r} is not per arm, got arm={arm!r}")
    if r.per_service:
        if service is None:
            raise ConfigError(f"key {name!r} is per service: give service=")
        fields["service"] = _check_chunk("service", service)
    elif service is not None:
        raise ConfigError(f"key {name!r} is not per service, got service={service!r}")
    if r.per_controller:
        fields["controller"] = _controller(PRIMARY_CONTROLLER if controller is None else controller)
    elif controller is not None:
        raise ConfigError(f"key {name!r} is not per controller, got controller={controller!r}")
    return r.pattern.format(**fields)


def _controller(name: str) -> str:
    if name not in CONTROLLERS:
        raise ConfigError(f"no controller {name!r}; the controllers: {', '.join(CONTROLLERS)}")
    return name


def key_all_arms(name: str, rig: str = DEFAULT_RIG_NAME, controller: str | None = None) -> str:
    """Wildcard key expression matching row ``name`` of every arm (``.../*/torque_cmd``), of
    ``controller`` for a per-controller row (:data:`PRIMARY_CONTROLLER` when not given)."""
    r = row(name)
    if not r.per_arm:
        raise ConfigError(f"key {name!r} is not per arm")
    fields = {"rig": _check_chunk("rig", rig), "arm": "*"}
    if r.per_controller:
        fields["controller"] = _controller(PRIMARY_CONTROLLER if controller is None else controller)
    return r.pattern.format(**fields)


def alive_key(service: str, rig: str = DEFAULT_RIG_NAME) -> str:
    """Liveliness token key of ``service`` (``handover/<rig>/<service>/alive``)."""
    return key("alive", rig, service=service)


def alive_key_all(rig: str = DEFAULT_RIG_NAME) -> str:
    """Liveliness key expression matching every service of ``rig``."""
    return _BY_NAME["alive"].pattern.format(rig=_check_chunk("rig", rig), service="*")


def status_key(service: str, rig: str = DEFAULT_RIG_NAME) -> str:
    """Status queryable key of ``service`` (``handover/<rig>/<service>/status``)."""
    return key("status", rig, service=service)


def _fields_of(key_expr: str) -> tuple[KeyRow, dict[str, str]] | None:
    """The wiring row whose pattern concrete ``key_expr`` matches and the chunks it fills
    (``rig``, and ``arm`` or ``service``); None when no row matches. The one key parser."""
    got = str(key_expr).split("/")
    for r in WIRING:
        parts = r.pattern.split("/")
        if len(parts) != len(got):
            continue
        fields = {p[1:-1]: g for p, g in zip(parts, got) if p.startswith("{")}
        if (
            all(p == g for p, g in zip(parts, got) if not p.startswith("{"))
            and fields.get("arm", ARM_KEYS[0]) in ARM_KEYS
            and fields.get("controller", PRIMARY_CONTROLLER) in CONTROLLERS
        ):
            return r, fields
    return None


def row_of(key_expr: str, rig: str | None = None) -> KeyRow | None:
    """The wiring row of concrete ``key_expr`` (``handover/rig0/plant/fault`` -> the ``plant_fault``
    row); None when it is no key of the table, or (``rig`` given) of another rig."""
    found = _fields_of(key_expr)
    if found is None or (rig is not None and found[1]["rig"] != rig):
        return None
    return found[0]


def _chunk_of(key_expr: str, chunk: str, what: str) -> str:
    found = _fields_of(key_expr)
    if found is None or chunk not in found[1]:
        raise ConfigError(f"{key_expr!r} is not a {what} key of the wiring table")
    return found[1][chunk]


def arm_of(key_expr: str) -> Arm:
    """The arm of a per-arm key (``handover/rig0/controller/arm2/torque_cmd`` -> ``Arm.ARM2``);
    ConfigError for any other key."""
    return Arm.from_key(_chunk_of(key_expr, "arm", "per-arm"))


def controller_of(key_expr: str) -> str:
    """The controller of a per-controller key (``handover/rig0/standby/arm1/torque_cmd`` -> ``standby``);
    ConfigError for any other key."""
    return _chunk_of(key_expr, "controller", "per-controller")


def service_of(key_expr: str) -> str:
    """The service chunk of a per-service key (``handover/rig0/plant/alive`` -> ``plant``, the
    ``status`` and ``alive`` rows); ConfigError for any other key."""
    return _chunk_of(key_expr, "service", "per-service")


def admin_transports(zid: str) -> str:
    """Key expression of a Zenoh session's own transports in its admin space
    (``@/<zid>/session/transport/unicast/**``): one reply per peer and one per link of each."""
    return f"@/{zid}/session/transport/unicast/**"


def transport_of(key_expr: str) -> tuple[str, bool] | None:
    """A reply key of :func:`admin_transports` as (peer zid, whether it describes one of the peer's
    links): ``@/<zid>/session/transport/unicast/<peer>`` -> (peer, False),
    ``.../<peer>/link/<link id>`` -> (peer, True); None for any other key."""
    parts = str(key_expr).split("/")
    if parts[:1] != ["@"] or parts[2:5] != ["session", "transport", "unicast"]:
        return None
    if len(parts) == 6:
        return parts[5], False
    if len(parts) == 8 and parts[6] == "link":
        return parts[5], True
    return None


def is_eval_key(key_expr: str, rig: str = DEFAULT_RIG_NAME) -> bool:
    """True if ``key_expr`` is an evaluation-only key (ground truth)."""
    return str(key_expr).startswith(EVAL_PREFIX.format(rig=rig))


def subscriptions_of(service: str) -> tuple[KeyRow, ...]:
    """Rows that ``service`` subscribes to (used to check that no control-loop service reads eval keys)."""
    return tuple(r for r in WIRING if service in r.subscribers)


def wiring_markdown(rig: str = "<rig>") -> str:
    """The wiring table as a markdown table for the README (keys shown for ``rig``)."""
    lines = [
        "| key expression | message | publisher | subscribers | rate | QoS |",
        "|---|---|---|---|---|---|",
    ]
    for r in WIRING:
        pattern = (
            r.pattern.replace("{rig}", rig)
            .replace("{arm}", "<arm>")
            .replace("{service}", "<service>")
            .replace("{controller}", "<controller>")
        )
        qos = r.qos.text if r.kind in ("pub", "raw") else "-"
        lines.append(f"| `{pattern}` | {r.message} | {r.publisher} | {r.subscriber_text} | {r.rate_text} | {qos} |")
    return "\n".join(lines)


def prefix(rig: str = DEFAULT_RIG_NAME) -> str:
    """``handover/<rig>/``: what every key of ``rig`` starts with."""
    return f"{ROOT}/{_check_chunk('rig', rig)}/"


def everything(rig: str = DEFAULT_RIG_NAME) -> str:
    """Key expression matching every key of ``rig`` (``handover/<rig>/**``)."""
    return prefix(rig) + "**"


def under_rig(key_expr: str, rig: str = DEFAULT_RIG_NAME) -> str:
    """A key expression relative to the rig (``controller/*/torque_cmd``) put under ``handover/<rig>/``;
    absolute ones (``handover/...``, admin space ``@/...``) unchanged."""
    key_expr = str(key_expr)
    if key_expr.startswith(f"{ROOT}/") or key_expr.startswith("@"):
        return key_expr
    return prefix(rig) + key_expr.lstrip("/")


def topic(name: str, arm: Arm | None = None, service: str | None = None, controller: str | None = None) -> str:
    """The recording channel of row ``name``: its key below ``handover/<rig>`` (``/eval/ground_truth``)."""
    return key(name, "RIG", arm=arm, service=service, controller=controller)[len(f"{ROOT}/RIG") :]


def topic_for_key(key_expr: str, rig: str) -> str:
    """``handover/<rig>/plant/joint_state`` -> ``/plant/joint_state``; ConfigError otherwise."""
    p = prefix(rig)
    key_expr = str(key_expr)
    if not key_expr.startswith(p) or len(key_expr) == len(p):
        raise ConfigError(f"key {key_expr!r} is not under {p}")
    return "/" + key_expr[len(p) :]


def key_for_topic(topic_: str, rig: str) -> str:
    """``/plant/joint_state`` -> ``handover/<rig>/plant/joint_state``."""
    if not topic_.startswith("/") or len(topic_) < 2:
        raise ConfigError(f"topic {topic_!r} does not start with '/'")
    return prefix(rig) + topic_[1:]


def publications_of(process: str) -> tuple[KeyRow, ...]:
    """Rows that ``process`` publishes (puts) on."""
    return tuple(r for r in WIRING if r.kind in ("pub", "raw") and process in r.publishers)
