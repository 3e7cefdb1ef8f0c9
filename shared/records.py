"""Typed records between the services and the ``handover up`` harness, like the messages of
:mod:`shared.messages`: one frozen dataclass per file, one writer (``save``) and one reader
(``load``), a version, and validation that names the file and the field on a bad one
(:class:`~shared.errors.RecordError`).

* :class:`ControllerRecord`: the controller service's per-tick record (``--record FILE.npz``),
  written when the hand-over is done (or the run aborted, or on exit): per computed tick its
  outputs, the grip status after it and its hand-over phase, the loop's timing log
  (:class:`ControllerTimingRecord`), and what the controller knows of the run at its end
  (:class:`ControllerFacts`, the fields of the summary that only the controller has).
* :class:`PlantEvalRecord`: the plant service's evaluation record (``--eval-record FILE.npz``),
  written on exit: per period the arms' true joint accelerations and the plant's view of the loop
  (:class:`~services.plant.looptiming.LoopTiming`), and the timing of its 1 ms steps.

On disk an npz: every array under its field name (nested records' as ``<record>_<field>``) and the
scalar fields as JSON under ``meta_json``, with ``record`` (the class name) and ``version``.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from types import SimpleNamespace
from typing import Any, ClassVar

import numpy as np

from shared.arms import MAX_ARMS
from shared.config import DEFAULTS, RunConfig, override
from shared.errors import ConfigError, RecordError

RECORD_VERSION = 1
"""Version of both record files; bump on any incompatible field change."""


ANY_SIZE = -1
"""In a shape of :func:`_check_shapes`: an axis of any size (a model's ``nq``)."""
ARM_AXIS = -2
"""In a shape: one row per arm (2 to :data:`~shared.arms.MAX_ARMS`), of one size in every field of a record."""


def _check_shapes(where: str, arrays: dict[str, np.ndarray], shapes: dict[str, tuple[int | None, ...]]) -> int | None:
    """Check each array's shape against ``shapes`` (None: the common length ``n`` of axis 0;
    :data:`ANY_SIZE`: any; :data:`ARM_AXIS`: the record's arms, one size in every field); returns ``n``
    (None if no array has a free axis). Raises RecordError naming the field."""
    n = arms = None
    for name, shape in shapes.items():
        a = arrays[name]
        if a.ndim != len(shape):
            raise RecordError(f"{where}.{name}: expected {len(shape)} dimensions, got shape {a.shape}")
        for axis, (want, got) in enumerate(zip(shape, a.shape)):
            if want is None:
                n = got if n is None else n
                if got != n:
                    raise RecordError(f"{where}.{name}: expected {n} rows like the other fields, got {got}")
            elif want == ARM_AXIS:
                arms = got if arms is None else arms
                if got != arms or not 2 <= got <= MAX_ARMS:
                    raise RecordError(
                        f"{where}.{name}: expected one row per arm ({arms}) on axis {axis}, got {a.shape}"
                    )
            elif got != want and want != ANY_SIZE:
                raise RecordError(f"{where}.{name}: expected size {want} on axis {axis}, got shape {a.shape}")
    return n


def _write(path: str | Path, record: str, arrays: dict[str, Any], meta: dict[str, Any]) -> None:
    """Write ``arrays`` and ``meta`` (JSON) to ``path`` (npz) atomically (a harness may read it any time)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part.npz")
    np.savez(tmp, **arrays, meta_json=np.array(json.dumps({"record": record, "version": RECORD_VERSION, **meta})))
    tmp.replace(path)


def _read(
    path: str | Path, record: str, names: list[str], optional: tuple[str, ...] = ()
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The arrays ``names`` (and those of ``optional`` the file has) and the meta of the ``record`` file at
    ``path``; RecordError when it is missing, not an npz, of another record or version, or lacks a field."""
    try:
        with np.load(path, allow_pickle=False) as f:
            files = set(f.files)
            if "meta_json" not in files:
                raise RecordError(f"{path}: not a {record} file (no meta_json)")
            meta = json.loads(str(f["meta_json"]))
            if meta.get("record") != record or meta.get("version") != RECORD_VERSION:
                raise RecordError(
                    f"{path}: expected a {record} file of version {RECORD_VERSION}, got "
                    f"{meta.get('record')!r} version {meta.get('version')!r}"
                )
            missing = [n for n in names if n not in files]
            if missing:
                raise RecordError(f"{path}: {record} lacks {', '.join(missing)}")
            return {n: f[n] for n in (*names, *(o for o in optional if o in files))}, meta
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        if isinstance(exc, RecordError):
            raise
        raise RecordError(f"{path}: cannot read a {record} file: {exc}") from exc


def _meta(meta: dict[str, Any], where: str, name: str, kind: type) -> Any:
    if name not in meta:
        raise RecordError(f"{where}: meta lacks {name}")
    v = meta[name]
    if kind is float and type(v) is int:
        v = float(v)
    if type(v) is not kind:
        raise RecordError(f"{where}.{name}: expected {kind.__name__}, got {type(v).__name__}")
    return v


@dataclass(frozen=True)
class ControllerFacts:
    """What the controller knows of its run at the end, for the summary (the same fields in-process,
    :func:`handover.summary.run_summary`): ``phase_times`` (hand-over phase -> start, s, sim), the
    estimator's tip counts (applied, refused as outliers, dropped as older than its buffer) and its
    largest tip innovation (sigmas, rounded to 0.01), the guard's safe-state episodes, its latest
    fault ("" if none), its current fault (the run's end) and, of the relay, its hand-overs
    (:attr:`services.controller.relay.RelayController.handovers`: ``from``, ``to``, ``t_start``,
    ``t_done``; empty for the paper's two-arm controller)."""

    phase_times: dict[str, float]
    tip_updates: int
    tip_outliers: int
    tip_rejected_stale: int
    max_innovation_sigmas: float
    safe_state_events: int
    last_fault: str
    fault: str = ""
    handovers: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> ControllerFacts:
        kinds = {"phase_times": dict, "max_innovation_sigmas": float, "last_fault": str, "fault": str}
        kinds["handovers"] = list
        optional = {"handovers"}  # a record of before the relay has none
        return cls(
            **{
                f.name: _meta(d, where, f.name, kinds.get(f.name, int))
                for f in fields(cls)
                if f.name not in optional or f.name in d
            }
        )


@dataclass(frozen=True)
class Column:
    """One per-tick array of the tick table: its ``name`` (the same everywhere: the controller's outputs,
    its record, the file, the run's arrays), its ``shape`` per tick and its ``unit``."""

    name: str
    shape: tuple[int, ...]
    unit: str
    doc: str

    def shape_for(self, n_arms: int) -> tuple[int, ...]:
        """Its shape per tick on a rig of ``n_arms`` (:data:`ARM_AXIS` replaced)."""
        return tuple(n_arms if d == ARM_AXIS else d for d in self.shape)


TICK_OUTPUTS: tuple[Column, ...] = (
    Column("tau", (ARM_AXIS, 6), "N m", "the joint torques commanded for the next period"),
    Column("rho", (ARM_AXIS,), "1", "the commanded sharing of the stabilising force (sums to 1)"),
    Column("u_N", (2,), "N", "the controller output per horizontal axis (hand-force convention of eq. 11)"),
    Column("f_W_hand", (ARM_AXIS, 3), "N, world", "each hand's commanded force on the base"),
    Column("theta_hat", (2,), "rad", "the estimated pendulum tilts [theta_x, theta_y]"),
    Column("p_W_base_hat", (3,), "m, world", "the estimated base position"),
    Column("qdd_cmd", (ARM_AXIS, 6), "rad/s^2", "the commanded joint accelerations"),
)
"""The tick table: the array outputs of one controller tick
(:class:`~services.controller.controller.ControllerOutputs`), in this order, under these names, in
every producer and reader (the controller's :class:`~services.controller.tick_record.TickRecord`,
:class:`ControllerRecord` and its file, :class:`handover.metrics.RunRecord` and its arrays)."""
OUTPUT_NAMES: tuple[str, ...] = tuple(c.name for c in TICK_OUTPUTS)
"""The names of :data:`TICK_OUTPUTS`, in order."""


TIMING_FIELDS = ("tick", "lateness_us", "compute_us", "joint_age_ms", "tip_age_ms", "overrun")


@dataclass(frozen=True)
class ControllerTimingRecord:
    """The controller loop's timing log (:class:`~shared.rt.TimingLog`), per computed tick (m,):
    ``tick`` (period index), ``lateness_us``, ``compute_us``, ``joint_age_ms``, ``tip_age_ms`` (-1: no
    sample), ``overrun``; all on the controller's clock."""

    tick: np.ndarray
    lateness_us: np.ndarray
    compute_us: np.ndarray
    joint_age_ms: np.ndarray
    tip_age_ms: np.ndarray
    overrun: np.ndarray

    def __post_init__(self) -> None:
        _check_shapes("ControllerTimingRecord", asdict_shallow(self), {n: (None,) for n in TIMING_FIELDS})

    @property
    def running(self) -> np.ndarray:
        """Ticks of the loop proper: period 0 is released while the plant waits for it (start-up)."""
        return self.tick > 0


def asdict_shallow(obj: Any) -> dict[str, Any]:
    """``obj``'s dataclass fields by name, not copied (:func:`dataclasses.asdict` deep-copies arrays)."""
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


@dataclass(frozen=True)
class ControllerRecord:
    """The controller's record (see the module docstring): per computed tick (n rows) its period,
    time, grip status after it, hand-over phase, its outputs (the tick table, :data:`TICK_OUTPUTS`)
    and its share; then its timing log, what it knows of the run, and how it ran."""

    k: np.ndarray
    """(n,) int: the period index of each computed tick."""
    t_s: np.ndarray
    """(n,) s, sim: the period's time ``t_k``."""
    holding: np.ndarray
    """(n, arms) bool: the grip status (arm 1, arm 2, ...) after the tick."""
    phase: np.ndarray
    """(n,) str: the hand-over phase of the tick."""
    outputs: dict[str, np.ndarray]
    """The tick table: every column of :data:`TICK_OUTPUTS` by its name, (n, *shape)."""
    share: np.ndarray
    """(n,): the share of authority the tick's TorqueCommand held (:mod:`shared.authority`); the
    torques published were ``share * tau`` (``tau`` is the controller's own output)."""
    timing: ControllerTimingRecord
    facts: ControllerFacts
    mode: str
    """:attr:`shared.config.RunConfig.clock`: "lockstep" | "real time"."""
    ticks: int
    """Ticks computed."""
    overruns: int
    """Real time: ticks whose torques left more than a period after their release."""
    skipped: int
    """Real time: released periods not computed because the loop was behind."""
    scheduling: str
    """The real-time scheduling report ("not requested" without)."""
    tip_gate: dict[str, int] = field(default_factory=dict)
    """The TipGate's counts (:meth:`~services.controller.tips.TipGate.counts`)."""
    run: RunConfig = DEFAULTS
    """The run configuration the controller ran."""

    SHAPES: ClassVar[dict[str, tuple[int | None, ...]]] = {
        "k": (None,),
        "t_s": (None,),
        "holding": (None, ARM_AXIS),
        "phase": (None,),
        **{c.name: (None, *c.shape) for c in TICK_OUTPUTS},
        "share": (None,),
    }
    """Every per-tick array of the file, by name: the outputs' under their column names."""

    def __post_init__(self) -> None:
        if set(self.outputs) != set(OUTPUT_NAMES):
            raise RecordError(
                f"ControllerRecord.outputs: expected the columns {OUTPUT_NAMES}, got {tuple(self.outputs)}"
            )
        _check_shapes("ControllerRecord", self.arrays(), self.SHAPES)

    @property
    def n(self) -> int:
        return int(self.t_s.size)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every per-tick array by its name in :attr:`SHAPES` (the outputs' under their column names)."""
        return {n: self.outputs[n] if n in self.outputs else getattr(self, n) for n in self.SHAPES}

    def row(self, i: int) -> SimpleNamespace:
        """Tick ``i``'s ``phase`` and outputs as attributes (what :meth:`handover.metrics.RunRecord.append`
        reads of a tick, as of a :class:`~services.controller.controller.ControllerOutputs`)."""
        return SimpleNamespace(phase=str(self.phase[i]), **{n: self.outputs[n][i] for n in OUTPUT_NAMES})

    def save(self, path: str | Path) -> None:
        """The one writer (atomically: see :func:`_write`)."""
        arrays = self.arrays()
        arrays.update({f"timing_{n}": getattr(self.timing, n) for n in TIMING_FIELDS})
        meta = {
            "facts": self.facts.as_dict(),
            "mode": self.mode,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped": self.skipped,
            "scheduling": self.scheduling,
            "tip_gate": self.tip_gate,
            "run": self.run.as_dict(),
        }
        _write(path, "ControllerRecord", arrays, meta)

    @classmethod
    def load(cls, path: str | Path) -> ControllerRecord:
        """The one reader; RecordError (naming the file and the field) on a bad file."""
        where = f"{path}: ControllerRecord"
        arrays, meta = _read(path, "ControllerRecord", [*cls.SHAPES, *(f"timing_{n}" for n in TIMING_FIELDS)])
        timing = ControllerTimingRecord(**{n: arrays.pop(f"timing_{n}") for n in TIMING_FIELDS})
        try:
            run = override(DEFAULTS, _meta(meta, where, "run", dict), f"{path} (ControllerRecord.run)")
        except ConfigError as exc:
            raise RecordError(f"{where}.run: {exc}") from exc
        return cls(
            **{n: a for n, a in arrays.items() if n not in OUTPUT_NAMES},
            outputs={n: arrays[n] for n in OUTPUT_NAMES},
            timing=timing,
            facts=ControllerFacts.from_dict(_meta(meta, where, "facts", dict), where),
            mode=_meta(meta, where, "mode", str),
            ticks=_meta(meta, where, "ticks", int),
            overruns=_meta(meta, where, "overruns", int),
            skipped=_meta(meta, where, "skipped", int),
            scheduling=_meta(meta, where, "scheduling", str),
            tip_gate=_meta(meta, where, "tip_gate", dict),
            run=run,
        )


@dataclass(frozen=True)
class AuthorityEvent:
    """One change of authority as the plant's arbiter recorded it (``services/plant/arbiter.py``), carried
    by its evaluation record (:class:`PlantEvalRecord`) and its status to the summary
    (:func:`handover.summary.authority_summary`). ``t_sim_s`` (s, sim) and ``k`` when it was decided,
    ``event`` (:data:`~shared.messages.AUTHORITY_EVENTS`), who leads (``active``, ``active_epoch``) and
    stands by (``standby``, ``standby_epoch``) from then on and ``reason``; ``kind``
    (:data:`~shared.authority.CHANGE_KINDS`: ``crash``/``stall`` for a failover, ``swap`` for a swap's
    begin and end; "" for the others or not recorded). A failover's ``k_missing`` (its first period
    missing) and ``k_takeover`` (the first the new leader's share 1 was applied, -1: not seen); a swap's
    ``swap_k0``, ``swap_to``, ``omega`` and ``done_k``; a swap's or a refused swap's ``request_id``.
    None: not part of this event, or not known (an event a tool heard announced)."""

    t_sim_s: float
    k: int
    event: str
    active: str
    active_epoch: int
    standby: str
    standby_epoch: int
    reason: str = ""
    kind: str = ""
    k_missing: int | None = None
    k_takeover: int | None = None
    swap_k0: int | None = None
    swap_to: str | None = None
    omega: float | None = None
    done_k: int | None = None
    request_id: int | None = None

    _KINDS: ClassVar[dict[str, type]] = {
        "t_sim_s": float,
        "k": int,
        "event": str,
        "active": str,
        "active_epoch": int,
        "standby": str,
        "standby_epoch": int,
        "reason": str,
        "kind": str,
        "k_missing": int,
        "k_takeover": int,
        "swap_k0": int,
        "swap_to": str,
        "omega": float,
        "done_k": int,
        "request_id": int,
    }

    def as_dict(self) -> dict[str, Any]:
        """The event as JSON-able fields, those that are None (and an empty ``kind``) left out: the layout
        of the plant's status and of the record's ``authority_events``."""
        d = {n: getattr(self, n) for n in self._KINDS}
        return {n: v for n, v in d.items() if v is not None and not (n == "kind" and v == "")}

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "AuthorityEvent") -> AuthorityEvent:
        """The event of fields ``d`` (:meth:`as_dict`'s layout); RecordError naming ``where`` and the field
        when one is missing, unknown or of the wrong type."""
        unknown = sorted(set(d) - set(cls._KINDS))
        if unknown:
            raise RecordError(f"{where}: unknown field(s) {', '.join(unknown)}")
        names = [f.name for f in fields(cls) if f.default is MISSING or d.get(f.name) is not None]
        return cls(**{n: _meta(d, where, n, cls._KINDS[n]) for n in names})

    @classmethod
    def of(cls, e: AuthorityEvent | dict[str, Any], where: str = "AuthorityEvent") -> AuthorityEvent:
        """``e`` itself, or the event of its fields (:meth:`from_dict`)."""
        return e if isinstance(e, AuthorityEvent) else cls.from_dict(e, where)


@dataclass(frozen=True)
class PlantEvalRecord:
    """The plant's evaluation record (see the module docstring). Per period (n,): ``qacc_meas``
    (n, 2, 6) the arms' true joint accelerations (rad/s^2); the loop as the plant sees it, on its
    clock (:meth:`~services.plant.looptiming.LoopTiming.eval_record`): ``rtt_us``, ``residence_us``,
    ``uplink_us``, ``downlink_us`` (NaN: not measured), ``applied_at`` (the period whose step switched
    the pair in, -1: never); ``clock_offset_ms`` and ``clock_offset_bound_us`` (controller minus
    plant, NaN before a round trip). Per 1 ms step (m,): ``step_tick``, ``step_lateness_us``,
    ``step_work_us``. Per period (n, 2): ``shares``, the applied shares of the pair of period k per
    controller of :data:`~shared.processes.CONTROLLERS` in order (controller, standby; NaN: the pair of k
    was never applied); per period (n, 2, 6): ``tau_applied``, the torques of that pair (N m, the sum of
    the obeyed controllers' commands; NaN: never applied); ``authority_events``: the plant's authority events
    (:class:`AuthorityEvent`; given as the arbiter's entries, :attr:`services.plant.arbiter.Arbiter.events`,
    or as events); per period (n, nq): ``qpos``, the whole MuJoCo state at the period's ground truth
    (the recording's 3D scene; NaN: not reached; nq 0: not kept). A file written before these
    existed loads with ``shares`` and ``tau_applied`` all NaN, no ``qpos`` and no events."""

    qacc_meas: np.ndarray
    rtt_us: np.ndarray
    residence_us: np.ndarray
    uplink_us: np.ndarray
    downlink_us: np.ndarray
    applied_at: np.ndarray
    clock_offset_ms: float
    clock_offset_bound_us: float
    step_tick: np.ndarray
    step_lateness_us: np.ndarray
    step_work_us: np.ndarray
    shares: np.ndarray
    tau_applied: np.ndarray
    qpos: np.ndarray
    authority_events: tuple[AuthorityEvent, ...] = ()

    PERIOD_SHAPES: ClassVar[dict[str, tuple[int | None, ...]]] = {
        "qacc_meas": (None, ARM_AXIS, 6),
        "rtt_us": (None,),
        "residence_us": (None,),
        "uplink_us": (None,),
        "downlink_us": (None,),
        "applied_at": (None,),
        "shares": (None, 2),
        "tau_applied": (None, ARM_AXIS, 6),
        "qpos": (None, ANY_SIZE),
    }
    STEP_SHAPES: ClassVar[dict[str, tuple[int | None, ...]]] = {
        "step_tick": (None,),
        "step_lateness_us": (None,),
        "step_work_us": (None,),
    }
    SCALARS: ClassVar[tuple[str, ...]] = ("clock_offset_ms", "clock_offset_bound_us")

    def __post_init__(self) -> None:
        for shapes in (self.PERIOD_SHAPES, self.STEP_SHAPES):
            _check_shapes("PlantEvalRecord", {n: np.asarray(getattr(self, n)) for n in shapes}, shapes)
        events = tuple(
            AuthorityEvent.of(e, f"PlantEvalRecord.authority_events[{i}]") for i, e in enumerate(self.authority_events)
        )
        object.__setattr__(self, "authority_events", events)  # the arbiter's entries, typed

    def save(self, path: str | Path) -> None:
        """The one writer (atomically)."""
        arrays = {n: np.asarray(getattr(self, n)) for n in (*self.PERIOD_SHAPES, *self.STEP_SHAPES)}
        meta = {n: float(getattr(self, n)) for n in self.SCALARS}
        events = [e.as_dict() for e in self.authority_events]
        _write(path, "PlantEvalRecord", arrays, {**meta, "authority_events": events})

    @classmethod
    def load(cls, path: str | Path) -> PlantEvalRecord:
        """The one reader; RecordError (naming the file and the field) on a bad file."""
        optional = ("shares", "tau_applied", "qpos")
        required = [n for n in (*cls.PERIOD_SHAPES, *cls.STEP_SHAPES) if n not in optional]
        arrays, meta = _read(path, "PlantEvalRecord", required, optional=optional)
        where = f"{path}: PlantEvalRecord"
        n = arrays["qacc_meas"].shape[0]
        arms = arrays["qacc_meas"].shape[1] if arrays["qacc_meas"].ndim == 3 else 2
        for name in ("shares", "tau_applied"):  # a file of before the standby
            if name not in arrays:
                shape = tuple(arms if d == ARM_AXIS else d for d in cls.PERIOD_SHAPES[name][1:])
                arrays[name] = np.full((n, *shape), np.nan)
        arrays.setdefault("qpos", np.zeros((n, 0)))  # a file of before the recorded scene
        events = meta.get("authority_events", [])
        if type(events) is not list or not all(type(e) is dict for e in events):
            raise RecordError(f"{where}.authority_events: expected a list of objects, got {events!r:.80}")
        # JSON has no NaN by the standard, but Python's json writes and reads it
        scalars = {n: _meta(meta, where, n, float) for n in cls.SCALARS}
        typed = tuple(AuthorityEvent.from_dict(e, f"{where}.authority_events[{i}]") for i, e in enumerate(events))
        return cls(**arrays, **scalars, authority_events=typed)
