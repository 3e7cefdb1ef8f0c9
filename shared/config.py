"""The run configuration: every setting of a run of the rig, each default written once.

One typed :class:`RunConfig` describes a run for every process that takes part in
it: ``handover simulate``, ``handover up`` and each service. The services' own
configurations hold a ``RunConfig`` plus what only that process needs (where to
write a record, a real-time priority); every command line's run flags are derived
from the fields below (:func:`add_run_arguments`), and ``handover up`` hands the
services the configuration it resolved as a file, so no setting is re-listed.

Loaded in layers, later wins, the way Drake's ``hardware_sim`` loads its scenarios:

1. the defaults of :class:`RunConfig`;
2. a file, ``--run-config FILE`` (``.toml`` or ``.json``; top-level keys are field names);
3. the named scenario, ``--scenario NAME`` (:mod:`shared.scenario`: the base's motion and
   the run's time budget);
4. inline overrides: ``--set FIELD=VALUE`` (repeatable) and each field's own flag.

Units are in the field names (``_s``, ``_hz``, ``_rad``). The control period is one
value, honoured by the in-process runner and every service; the printed controller
K of the paper is discrete-time at 3 ms, so ``design="paper"`` refuses any other period.
"""

from __future__ import annotations

import argparse
import json
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from shared import paper
from shared.arms import Arm, arms_of
from shared.errors import ConfigError
from shared.processes import CORE_SERVICES, STANDBY_CONTROLLER
from shared.scenario import RELAY_STATION_SPACING_M, SCENARIO_NAMES, SCENARIOS, Scenario, relay_scenario

PHYSICS_STEP_S = 0.001
"""The plant's physics step and encoder sample period (1 kHz): the rig model's timestep, not a
run setting (the model is built with it, :mod:`shared.rig`)."""

SWITCHING_MODES = ("dbf", "hard", "reliable")
"""``dbf``: the paper's Double Bracket Flow; ``hard``: one-tick switch; ``reliable``: two
independent controllers, each applying its full output (§1)."""

SWAP_MODES = ("dbf", "hard", "both")
"""How a swap between controller processes moves authority: ``dbf``: the shares of
:func:`shared.authority.swap_schedule`; ``hard``: one-period jump; ``both``: both at full output, summed
(the baselines, ``handover simulate`` only)."""

DESIGNS = ("paper", "redesign", "slow")
"""``paper``: the printed K (discrete, 3 ms); ``redesign``: K from the recipe of §4.2 at ``period_s``;
``slow``: the same recipe with weights that leave a very slow base-position mode, stable alone but not
in every blend with ``paper`` (the pair :mod:`shared.stability` refuses to certify; a standby for the
refused swap)."""

MODEL_ERROR_PRESETS = ("none", "calibrated", "rough")
"""Model-error presets (:mod:`shared.model_error`): none; a careful lab's residual error; about three
times that."""

CONSUMERS = ("simulate", *CORE_SERVICES)
"""Who reads run settings: the in-process runner and the three services (``handover up`` passes
every field on, so it offers them all)."""


def check_design_period(design: str, period_s: float) -> None:
    """Raise ConfigError for an unknown ``design`` or a period the design cannot run at: the
    printed K (``paper``) is discrete-time at T = 3 ms (the README's reading of §4.2)."""
    if design not in DESIGNS:
        raise ConfigError(f"design must be one of {DESIGNS}, got {design!r}")
    if not period_s > 0.0:
        raise ConfigError(f"period_s must be > 0, got {period_s}")
    if design == "paper" and abs(period_s - paper.CONTROL_PERIOD_S) > 1e-12:
        raise ConfigError(
            f"design 'paper' is the printed K, discrete-time at T = {paper.CONTROL_PERIOD_S * 1e3:g} ms; "
            f"for period_s = {period_s} use design 'redesign'"
        )


def _setting(default: Any, help: str, used_by: tuple[str, ...]) -> Any:
    return field(default=default, metadata={"help": help, "used_by": used_by})


_TRUE_RIG = ("simulate", "plant", "vision")
"""Who builds the true rig (the plant and the camera's scene); the controller keeps the nominal one."""


def _explicit_error(quantity: str) -> Any:
    return _setting(-1.0, f"model error: half-width of {quantity}; -1: the preset's", _TRUE_RIG)


@dataclass(frozen=True)
class RunConfig:
    """Every setting of one run; defaults reproduce the paper's stopped experiment (§4.3)."""

    scenario: str = _setting(
        "stopped",
        "stopped | moving (the base at 3 cm/s, paper Fig. 5) | relay (the base carried along `arms` arms, "
        "handed from each to the next)",
        ("simulate", "plant", "controller"),
    )
    arms: int = _setting(
        2,
        "how many arms: 2 (the paper's rig) to 4; more than 2 stand along the base's path (scenario relay)",
        CONSUMERS,
    )
    switching: str = _setting("dbf", "dbf (the paper) | hard | reliable (the baselines)", ("simulate", "controller"))
    design: str = _setting(
        "paper",
        "paper (the printed K, 3 ms only) | redesign (K from §4.2 at period_s) | slow (stable alone, not certified "
        "with paper: the refused swap's example)",
        ("simulate", "controller"),
    )
    standby: bool = _setting(
        False,
        "a second controller, `standby`, runs in shadow beside `controller` (a process of its own in real "
        "time, also in lockstep, where the plant advances on both controllers' commands; in `handover simulate` a "
        "second controller in the loop)",
        ("simulate", "plant", "controller"),
    )
    standby_design: str = _setting(
        "",
        'the standby\'s design: paper | redesign | slow; "": the same as design',
        ("simulate", "plant", "controller"),
    )
    dbf_h0_offdiag: float = _setting(
        0.0,
        "off-diagonal entry of the hand-over flow's H(0) in [0, 0.5] (its eigenvalues stay 1 and 0); "
        "0: the paper's diag(1, 0), which only Omega moves off",
        ("simulate", "controller"),
    )
    swap_at_s: float = _setting(
        -1.0,
        "a planned swap to the other controller at this sim time (s): decided at the end of the first period "
        "whose end reaches it, begun two periods on (the plant's arbiter, in every runner); -1: none",
        ("simulate", "plant"),
    )
    swap_omega: float = _setting(
        float(paper.DBF_OMEGA[0, 1]),
        "Omega_12 of a swap's Double Bracket Flow (1/s): the paper's 0.02 moves authority in ~7 s",
        ("simulate", "plant"),
    )
    swap_mode: str = _setting(
        "dbf",
        "how a swap moves authority: dbf (the paper's flow) | hard (the shares jump 1->0 / 0->1 at swap_at_s) | "
        "both (both controllers at full output from swap_at_s on, their torques summed: the reliable design "
        "of §1); the baselines are `handover simulate` only (needs a standby and a swap): the live plant "
        "refuses anything but dbf",
        ("simulate", "plant"),
    )
    seed: int = _setting(
        0, "seed of every random draw: the noise (encoders, camera), the model error and the link jitter", CONSUMERS
    )
    max_duration_s: float = _setting(
        0.0, "sim-time budget of the run (s); 0: the scenario's (40 s)", ("simulate", "plant", "controller")
    )
    initial_theta_rad: tuple[float, float] = _setting(
        (0.02, 0.0),
        "initial tilt of the pendulum about x and y (rad): the disturbance arm 1 rejects",
        ("simulate", "plant"),
    )
    period_s: float = _setting(paper.CONTROL_PERIOD_S, "control period (s); the paper's loop ran every 3 ms", CONSUMERS)
    camera_rate_hz: float = _setting(60.0, "overhead camera frame rate (Hz), a 60 Hz video camera", CONSUMERS)
    tip_latency_s: float = _setting(
        0.020,
        "modelled frame capture to tip estimate at the controller (s); in-process and lockstep runs",
        ("simulate", "controller"),
    )
    lockstep: bool = _setting(
        False,
        "deterministic: period k advances when its inputs are in (same result as `handover simulate`)",
        ("plant", "vision", "controller"),
    )
    realtime: bool = _setting(
        True, "ask for SCHED_FIFO and freeze the gc (degrades gracefully when refused)", ("plant", "controller")
    )
    watchdog_s: float = _setting(
        0.100, "the plant holds the arms when torque commands are older than this (s); real time", ("plant",)
    )
    joint_stale_s: float = _setting(0.050, "the controller goes safe beyond this joint-state age (s)", ("controller",))
    tip_stale_s: float = _setting(
        0.800,
        "the controller goes safe beyond this tip-estimate age (s), a cap on the guard's covariance bound",
        ("controller",),
    )

    model_error: str = _setting(
        "none",
        "none | calibrated | rough: the true plant's errors from the controller's nominal rig, drawn from the seed",
        _TRUE_RIG,
    )
    model_error_scale: float = _setting(1.0, "multiplies every half-width of the model_error preset", _TRUE_RIG)
    model_error_link_mass_rel: float = _explicit_error("the link masses and inertias, relative")
    model_error_link_length_m: float = _explicit_error("the arms' DH lengths (m)")
    model_error_encoder_rad: float = _explicit_error("the encoders' zero offsets (rad)")
    model_error_pendulum_rel: float = _explicit_error("the base mass, pendulum mass and length, relative")
    model_error_camera_m: float = _explicit_error("the camera's position (m)")
    model_error_camera_rad: float = _explicit_error("the camera's orientation (rad)")
    model_error_grasp_m: float = _explicit_error("the handles' grasp points on the base (m)")

    def __post_init__(self) -> None:
        self._check_model_error()
        if self.scenario not in SCENARIO_NAMES:
            raise ConfigError(f"unknown scenario {self.scenario!r}; choose one of {sorted(SCENARIO_NAMES)}")
        self._check_relay()
        if self.switching not in SWITCHING_MODES:
            raise ConfigError(f"switching must be one of {SWITCHING_MODES}, got {self.switching!r}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        steps = self.period_s / PHYSICS_STEP_S
        if not (abs(steps - round(steps)) < 1e-9 and round(steps) >= 1):
            raise ConfigError(
                f"period_s must be a positive whole number of {PHYSICS_STEP_S * 1e3:g} ms physics "
                f"steps, got {self.period_s}"
            )
        check_design_period(self.design, self.period_s)
        self._check_standby()
        if not 0.0 < self.camera_rate_hz <= 1.0 / self.period_s:
            raise ConfigError(
                f"camera_rate_hz must be in (0, {1.0 / self.period_s:g}] (one frame per control "
                f"period at most), got {self.camera_rate_hz}"
            )
        if not self.tip_latency_s >= 0.0:
            raise ConfigError(f"tip_latency_s must be >= 0, got {self.tip_latency_s}")
        if not 0.0 < self.watchdog_s < 10.0:
            raise ConfigError(f"watchdog_s must be in (0, 10) s, got {self.watchdog_s}")
        if not (self.joint_stale_s > 0.0 and self.tip_stale_s > 0.0):
            raise ConfigError("joint_stale_s and tip_stale_s must be > 0")
        if not self.tip_latency_s < self.tip_stale_s:
            # every tip estimate would arrive stale: the guard would go safe at the first one
            raise ConfigError(
                f"tip_latency_s ({self.tip_latency_s:g} s) must be below tip_stale_s "
                f"({self.tip_stale_s:g} s): every tip estimate would arrive stale; lower "
                f"tip_latency_s or raise tip_stale_s"
            )
        if not self.max_duration_s >= 0.0:
            raise ConfigError(f"max_duration_s must be >= 0 (0: the scenario's budget), got {self.max_duration_s}")
        if len(self.initial_theta_rad) != 2:
            raise ConfigError(f"initial_theta_rad takes two angles (x, y), got {self.initial_theta_rad}")

    @property
    def clock(self) -> str:
        """How periods advance: "lockstep" (when their inputs are in) or "real time" (on the clock)."""
        return "lockstep" if self.lockstep else "real time"

    def design_of(self, controller: str) -> str:
        """The design controller process ``controller`` runs: ``design``, or for ``standby`` its own
        ``standby_design`` when one is given."""
        return self.standby_design if controller == STANDBY_CONTROLLER and self.standby_design else self.design

    def _check_standby(self) -> None:
        if self.standby_design:
            check_design_period(self.standby_design, self.period_s)
        if self.swap_at_s != -1.0 and not (self.standby and self.swap_at_s >= 0.0):
            raise ConfigError(
                f"swap_at_s must be -1 (no swap) or a sim time >= 0 with a standby (--standby), got {self.swap_at_s}"
            )
        if not 0.0 <= self.dbf_h0_offdiag <= 0.5:
            raise ConfigError(f"dbf_h0_offdiag must be in [0, 0.5], got {self.dbf_h0_offdiag}")
        if not 1e-4 <= self.swap_omega <= 10.0:
            raise ConfigError(f"swap_omega must be in [1e-4, 10] 1/s, got {self.swap_omega}")
        if self.swap_mode not in SWAP_MODES:
            raise ConfigError(f"swap_mode must be one of {SWAP_MODES}, got {self.swap_mode!r}")
        if self.swap_mode != "dbf" and self.swap_at_s < 0.0:
            raise ConfigError(
                f"swap_mode {self.swap_mode!r} is a baseline of a swap: it needs a standby and a swap "
                "(--standby --swap-at-s T)"
            )

    def _check_relay(self) -> None:
        if not (isinstance(self.arms, int) and 2 <= self.arms <= 4):
            raise ConfigError(f"arms must be 2 to 4, got {self.arms!r}")
        if self.arms > 2 and self.scenario != "relay":
            raise ConfigError(f"{self.arms} arms stand along the base's path: they need --scenario relay")
        if self.scenario != "relay":
            return
        if self.switching != "dbf":
            raise ConfigError("the relay needs switching dbf (the flow moves the shares)")

    @property
    def rig_arms(self) -> tuple[Arm, ...]:
        """The rig's arms, in row order (:func:`shared.arms.arms_of` of ``arms``)."""
        return arms_of(self.arms)

    @property
    def rig_layout(self) -> str:
        """The arms' layout (:class:`shared.rig.RigParams`): ``relay`` for the relay, else ``facing``."""
        return "relay" if self.scenario == "relay" else "facing"

    def _check_model_error(self) -> None:
        if self.model_error not in MODEL_ERROR_PRESETS:
            raise ConfigError(f"model_error must be one of {MODEL_ERROR_PRESETS}, got {self.model_error!r}")
        if not self.model_error_scale >= 0.0:
            raise ConfigError(f"model_error_scale must be >= 0, got {self.model_error_scale}")
        for name in (
            f.name for f in fields(self) if f.name.startswith("model_error_") and f.name != "model_error_scale"
        ):
            value = getattr(self, name)
            if not (value >= 0.0 or value == -1.0):
                raise ConfigError(f"{name} must be >= 0 (a half-width) or -1 (the preset's), got {value}")

    @property
    def scenario_spec(self) -> Scenario:
        """The named scenario (base reference), with this run's time budget; the relay's along this run's
        arms (:func:`shared.scenario.relay_scenario`, the rig's default spacing)."""
        if self.scenario == "relay":
            sc = relay_scenario(self.arms, RELAY_STATION_SPACING_M)
        else:
            sc = SCENARIOS[self.scenario]
        return replace(sc, max_duration_s=self.max_duration_s) if self.max_duration_s > 0.0 else sc

    @property
    def steps_per_period(self) -> int:
        """Physics steps (encoder samples) per control period (3 at the defaults)."""
        return round(self.period_s / PHYSICS_STEP_S)

    @property
    def camera_period_s(self) -> float:
        """Camera frame period (s)."""
        return 1.0 / self.camera_rate_hz

    @property
    def camera_every_periods(self) -> int:
        """Control periods per camera frame in the in-process and lockstep runs (6 at the defaults)."""
        return max(1, round(self.camera_period_s / self.period_s))

    def as_dict(self) -> dict[str, Any]:
        """The fields as plain JSON values (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def write(self, path: Path) -> Path:
        """Write the configuration as JSON (what :func:`load_file` reads back)."""
        path = Path(path)
        path.write_text(json.dumps(self.as_dict(), indent=2) + "\n")
        return path


DEFAULTS = RunConfig()
"""The embedded default run (the paper's stopped experiment). Step-function configurations that
need a run setting (the camera rate, the period) take it from here, not from a copy."""

_FIELDS = {f.name: f for f in fields(RunConfig)}


def field_names(consumer: str | None = None) -> tuple[str, ...]:
    """Names of the fields ``consumer`` reads (all fields for None)."""
    if consumer is not None and consumer not in CONSUMERS:
        raise ConfigError(f"unknown consumer {consumer!r}; known: {CONSUMERS}")
    return tuple(n for n, f in _FIELDS.items() if consumer is None or consumer in f.metadata["used_by"])


def _coerce(name: str, value: Any, origin: str) -> Any:
    """``value`` (from a file or a command line string) as the type of field ``name``."""
    default = _FIELDS[name].default
    assert default is not MISSING
    try:
        if isinstance(default, bool):
            if isinstance(value, bool):
                return value
            text = str(value).strip().lower()
            if text in ("1", "true", "yes", "on"):
                return True
            if text in ("0", "false", "no", "off"):
                return False
            raise ValueError(f"expected true or false, got {value!r}")
        if isinstance(default, tuple):
            items = value.split(",") if isinstance(value, str) else list(value)
            out = tuple(float(x) for x in items)
            if len(out) != len(default):
                raise ValueError(f"expected {len(default)} comma-separated numbers, got {value!r}")
            return out
        if isinstance(default, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(f"expected an integer, got {value!r}")
            return int(value)
        if isinstance(default, float):
            return float(value)
        return str(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{origin}: {name}: {exc}") from None


def override(base: RunConfig, values: Mapping[str, Any], origin: str) -> RunConfig:
    """``base`` with the fields in ``values`` replaced; unknown names raise ConfigError naming ``origin``."""
    unknown = sorted(set(values) - set(_FIELDS))
    if unknown:
        raise ConfigError(f"{origin}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(_FIELDS)}")
    return replace(base, **{k: _coerce(k, v, origin) for k, v in values.items()})


def load_file(path: str | Path) -> dict[str, Any]:
    """The settings of a ``.toml`` or ``.json`` run configuration file (not yet validated)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read run configuration {path}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"run configuration {path} is not valid {path.suffix.lstrip('.') or 'json'}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"run configuration {path} must hold a table of settings, got {type(data).__name__}")
    return data


def parse_assignments(items: Iterable[str]) -> dict[str, str]:
    """``["seed=3", "design=redesign"]`` -> ``{"seed": "3", "design": "redesign"}``."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE, e.g. --set seed=3")
        out[name.strip().replace("-", "_")] = value.strip()
    return out


def load(
    path: str | Path | None = None, scenario: str | None = None, overrides: Mapping[str, Any] | None = None
) -> RunConfig:
    """The run configuration from its layers: defaults, ``path``, ``scenario``, ``overrides``."""
    cfg = DEFAULTS
    if path is not None:
        cfg = override(cfg, load_file(path), str(path))
    if scenario is not None:
        cfg = override(cfg, {"scenario": scenario}, "--scenario")
    if overrides:
        cfg = override(cfg, overrides, "overrides")
    return cfg


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_run_arguments(parser: argparse.ArgumentParser, consumer: str | None = None) -> None:
    """``--run-config FILE``, ``--set FIELD=VALUE`` and one flag per field ``consumer`` reads
    (every field for None), each with the field's help and default."""
    g = parser.add_argument_group("run configuration (defaults < --run-config FILE < flags and --set)")
    g.add_argument(
        "--run-config", metavar="FILE", default=None, help="a .toml or .json file of settings (field names as keys)"
    )
    g.add_argument(
        "--set",
        dest="run_set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override one setting, e.g. --set tip_latency_s=0.03 (repeatable)",
    )
    for name in field_names(consumer):
        f = _FIELDS[name]
        default = f.default
        text = f"{f.metadata['help']} (default {default})"
        if isinstance(default, bool):
            g.add_argument(
                _flag(name), dest=f"run_{name}", action=argparse.BooleanOptionalAction, default=None, help=text
            )
        elif isinstance(default, tuple):
            g.add_argument(
                _flag(name),
                dest=f"run_{name}",
                type=float,
                nargs=len(default),
                default=None,
                metavar=("X", "Y"),
                help=text,
            )
        else:
            g.add_argument(
                _flag(name),
                dest=f"run_{name}",
                type=type(default),
                default=None,
                metavar=name.rsplit("_", 1)[-1].upper(),
                help=text,
            )


def run_config_from_args(args: argparse.Namespace) -> RunConfig:
    """The layered run configuration of a command line built by :func:`add_run_arguments`."""
    flags = {name: getattr(args, f"run_{name}") for name in _FIELDS if getattr(args, f"run_{name}", None) is not None}
    scenario = flags.pop("scenario", None)
    inline = parse_assignments(args.run_set)
    inline.update(flags)
    return load(args.run_config, scenario, inline)


def markdown_table() -> str:
    """The settings as a markdown table for the README: field, default, who reads it, meaning."""
    lines = ["| field | default | read by | meaning |", "|---|---|---|---|"]
    for name, f in _FIELDS.items():
        default = list(f.default) if isinstance(f.default, tuple) else f.default
        lines.append(
            f"| `{name}` | `{json.dumps(default)}` | {', '.join(f.metadata['used_by'])} | {f.metadata['help']} |"
        )
    return "\n".join(lines)
