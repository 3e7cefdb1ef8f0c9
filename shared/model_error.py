"""Model error: the plant's true rig differs from the nominal one the controller, the estimator and the
tracker's calibration assume.

A run's model error is its :class:`~shared.config.RunConfig` setting ``model_error`` (a preset of
:data:`PRESETS`: the half-widths of uniform draws), times ``model_error_scale``, with any of the
``model_error_*`` fields (>= 0) replacing the preset's value for that quantity (:func:`spread_of_run`).
The errors are drawn from the run's seed, on a stream of their own (:func:`draw`), so the same
configuration always gives the same true rig, and changing one spread changes no other draw.

What is perturbed (per arm where the hardware is per arm):

* ``link_mass_rel``: each link's mass and, independently, its principal inertias (one factor per link),
  relative;
* ``link_length_m``: every non-zero DH length of each arm (``a2, a3, d3, d4`` of the Puma 560), m;
* ``encoder_rad``: each joint's encoder zero: the plant reports ``q_true + offset`` (before quantising);
* ``pendulum_rel``: the base's mass ``M``, the pendulum's mass ``m`` and half-length ``l``, relative
  (``J`` follows as ``m l^2``);
* ``camera_m`` / ``camera_rad``: the overhead camera's position and orientation (a rotation vector);
* ``grasp_m``: each handle's grasp point on the base, m.

Who sees what: the plant (:func:`services.plant.plant.plant_from_run`) and the camera's rendered scene
(:class:`services.vision.pipeline.VisionPipeline`) are built from :func:`true_rig_params`; the
controller's arm models, its object model, the estimator (the printed Sigma), the LMI certificate and
the tracker's calibration stay on :data:`shared.rig.DEFAULT_PARAMS`, the nominal rig.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from functools import lru_cache
from typing import Any

import numpy as np
import numpy.typing as npt

from shared import rig
from shared.config import MODEL_ERROR_PRESETS, RunConfig
from shared.paper import PendulumParams
from shared.puma560 import DHParams, LinkInertia, Puma560


@dataclass(frozen=True)
class ModelErrorSpread:
    """Half-widths of the uniform draws of each quantity (module doc); 0: none of that error."""

    link_mass_rel: float = 0.0
    link_length_m: float = 0.0
    encoder_rad: float = 0.0
    pendulum_rel: float = 0.0
    camera_m: float = 0.0
    camera_rad: float = 0.0
    grasp_m: float = 0.0

    def scaled(self, k: float) -> ModelErrorSpread:
        """Every half-width times ``k``."""
        return ModelErrorSpread(**{f.name: k * getattr(self, f.name) for f in fields(self)})

    @property
    def is_zero(self) -> bool:
        return all(getattr(self, f.name) == 0.0 for f in fields(self))


CALIBRATED = ModelErrorSpread(
    link_mass_rel=0.05, link_length_m=0.001, encoder_rad=0.5e-3, pendulum_rel=0.03, camera_m=0.001, camera_rad=0.002
)
"""A careful lab's residual error; the grasp offsets stay as today's (the closing hand's own
error, no drawn offset)."""

PRESET_SCALES = {"none": 0.0, "calibrated": 1.0, "rough": 3.0}
"""Each preset as a multiple of :data:`CALIBRATED`: its "error scale" (the sweep's x axis)."""
PRESETS = {name: CALIBRATED.scaled(k) for name, k in PRESET_SCALES.items()}
assert tuple(PRESETS) == MODEL_ERROR_PRESETS

SPREAD_FIELDS = {f"model_error_{f.name}": f.name for f in fields(ModelErrorSpread)}
"""The RunConfig field of each quantity's explicit half-width (-1 there: the preset's)."""

_STREAM = 19
"""The model error's own entropy word, next to the seed: its draws leave every other noise stream alone."""


def spread_of_run(run: RunConfig) -> ModelErrorSpread:
    """The half-widths of run ``run``: its preset times ``model_error_scale``, with each explicit
    ``model_error_*`` field that is >= 0 in place of the preset's value."""
    spread = PRESETS[run.model_error].scaled(run.model_error_scale)
    explicit = {q: getattr(run, f) for f, q in SPREAD_FIELDS.items() if getattr(run, f) >= 0.0}
    return replace(spread, **explicit)


def error_scale(run: RunConfig) -> float:
    """The run's error as a multiple of :data:`CALIBRATED` (preset scale x ``model_error_scale``); the
    explicit fields are not counted."""
    return PRESET_SCALES[run.model_error] * run.model_error_scale


@dataclass(frozen=True)
class ModelError:
    """The drawn errors of one run (module doc for the quantities), true minus nominal.

    ``link_mass_rel``, ``link_inertia_rel``, ``encoder_offset_rad`` (n, 6): per arm (rows) and joint;
    ``link_length_m`` (n, 4): per arm, the DH lengths ``a2, a3, d3, d4``; ``pendulum_rel`` (3,): ``M, m,
    l``; ``camera_pos_m``, ``camera_rotvec_rad`` (3,), world; ``grasp_offset_m`` (2, 3): per handle, base
    frame."""

    spread: ModelErrorSpread
    link_mass_rel: np.ndarray
    link_inertia_rel: np.ndarray
    link_length_m: np.ndarray
    encoder_offset_rad: np.ndarray
    pendulum_rel: np.ndarray
    camera_pos_m: np.ndarray
    camera_rotvec_rad: np.ndarray
    grasp_offset_m: np.ndarray

    @property
    def is_zero(self) -> bool:
        return self.spread.is_zero

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON values: the half-widths (``spread``) and every drawn array as nested lists."""
        out: dict[str, Any] = {"spread": asdict(self.spread)}
        for f in fields(self):
            if f.name != "spread":
                out[f.name] = (np.asarray(getattr(self, f.name)) + 0.0).tolist()  # + 0.0: no "-0.0" of a zero draw
        return out


_SHAPES = {
    "link_mass_rel": ((2, 6), "link_mass_rel"),
    "link_inertia_rel": ((2, 6), "link_mass_rel"),
    "link_length_m": ((2, 4), "link_length_m"),
    "encoder_offset_rad": ((2, 6), "encoder_rad"),
    "pendulum_rel": ((3,), "pendulum_rel"),
    "camera_pos_m": ((3,), "camera_m"),
    "camera_rotvec_rad": ((3,), "camera_rad"),
    "grasp_offset_m": ((2, 3), "grasp_m"),
}
"""Each drawn array's shape and the half-width it is drawn with, in the order of the draws."""


_PER_ARM = ("link_mass_rel", "link_inertia_rel", "link_length_m", "encoder_offset_rad")
"""The quantities with a row per arm (the handles are the base's two, whatever the arms)."""


def draw(spread: ModelErrorSpread, seed: int, n_arms: int = 2) -> ModelError:
    """Uniform draws in ``[-w, w]`` for each quantity, ``w`` its half-width in ``spread``, from
    ``seed`` on the model error's own stream. Every quantity is drawn, in a fixed order, whatever the
    half-widths: a spread of 0 gives exact zeros, and the others' draws do not move. The rows of arms
    beyond the first two (the relay's, ``n_arms`` up to 4) are drawn after all of those, so the two
    arms' draws are the same for any ``n_arms``."""
    rng = np.random.default_rng([seed, _STREAM])
    values = {}
    for name, (shape, width) in _SHAPES.items():
        unit = rng.uniform(-1.0, 1.0, size=shape)
        values[name] = unit * getattr(spread, width)
    for name in _PER_ARM:
        shape, width = _SHAPES[name]
        extra = rng.uniform(-1.0, 1.0, size=(n_arms - 2, *shape[1:])) * getattr(spread, width)
        values[name] = np.concatenate([values[name], extra])
    return ModelError(spread=spread, **values)


@lru_cache(maxsize=64)
def model_error_of_run(run: RunConfig) -> ModelError:
    """The drawn errors of run ``run`` (:func:`spread_of_run` drawn from ``run.seed``, for its arms)."""
    return draw(spread_of_run(run), run.seed, run.arms)


def _frozen(a: npt.ArrayLike) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _true_arm(nominal: Puma560, err: ModelError, k: int) -> Puma560:
    """Arm ``k + 1``'s true Puma 560: masses and inertias scaled, non-zero DH lengths shifted."""
    links = nominal.links
    true_links = LinkInertia(
        mass_kg=_frozen(links.mass_kg * (1.0 + err.link_mass_rel[k])),
        r_L_com_m=links.r_L_com_m,
        I_principal_kgm2=_frozen(
            [_physical(moments) for moments in links.I_principal_kgm2 * (1.0 + err.link_inertia_rel[k])[:, None]]
        ),
    )
    dh = nominal.dh
    lengths = np.concatenate([dh.a_m, dh.d_m])
    idx = np.flatnonzero(lengths)
    if idx.size != err.link_length_m.shape[1]:
        raise ValueError(f"the arm has {idx.size} non-zero DH lengths, the model error {err.link_length_m.shape[1]}")
    lengths = lengths.copy()
    lengths[idx] += err.link_length_m[k]
    true_dh = DHParams(d_m=_frozen(lengths[6:]), a_m=_frozen(lengths[:6]), alpha_rad=dh.alpha_rad)
    return replace(nominal, dh=true_dh, links=true_links)


def _physical(inertia: np.ndarray) -> np.ndarray:
    """Principal moments (3,) as the rig makes them physical (:func:`shared.rig._make_physical`), then
    the raised one moved up by ulps until MuJoCo's test ``A + B >= C`` holds in floating point (a scaled
    tabulated link 3 lands on the boundary, and rounding may put it a hair outside); moments that pass
    are returned unchanged, so the rig's own adjustment leaves them alone."""
    out = rig._make_physical(inertia)
    for k in range(3):
        i, j = (n for n in range(3) if n != k)
        while out[i] + out[j] < out[k]:
            small = i if out[i] <= out[j] else j
            out[small] = np.nextafter(out[small], np.inf)
    return out


def _true_pendulum(nominal: PendulumParams, rel: np.ndarray) -> PendulumParams:
    M, m, half = (1.0 + rel[0]) * nominal.M_kg, (1.0 + rel[1]) * nominal.m_kg, (1.0 + rel[2]) * nominal.l_m
    J = nominal.J_kgm2 * (m / nominal.m_kg) * (half / nominal.l_m) ** 2  # J ~ m l^2
    return PendulumParams(M_kg=M, m_kg=m, l_m=half, J_kgm2=J)


def true_params(nominal: rig.RigParams, err: ModelError) -> rig.RigParams:
    """The true rig: ``nominal`` with the drawn errors ``err`` applied (``nominal`` itself, the same
    object, when there is no error: a run without model error builds exactly today's rig)."""
    if err.is_zero:
        return nominal
    return replace(
        nominal,
        puma_by_arm=tuple(_true_arm(nominal.puma(arm), err, int(arm)) for arm in nominal.arms),
        pendulum=_true_pendulum(nominal.pendulum, err.pendulum_rel),
        # added to the nominal's own offsets (zero for the default rig), not put in their place
        camera_pos_offset_m=_vec3(np.add(nominal.camera_pos_offset_m, err.camera_pos_m)),
        camera_rotvec_rad=_vec3(np.add(nominal.camera_rotvec_rad, err.camera_rotvec_rad)),
        # arm K holds handle K; the relay's arms 3 and 4 hold the base's handles 1 and 2 (rows 0 and 1)
        handle_offsets_m=tuple(
            _vec3(np.add(nominal.handle_error_m(arm), err.grasp_offset_m[int(arm) % 2])) for arm in nominal.arms
        ),
    )


def _vec3(v: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in v)
    return x, y, z


def true_rig_params(run: RunConfig) -> rig.RigParams:
    """The true rig of run ``run`` (its nominal rig, :func:`nominal_rig_params`, perturbed by its drawn
    errors)."""
    return true_params(nominal_rig_params(run), model_error_of_run(run))


def nominal_rig_params(run: RunConfig) -> rig.RigParams:
    """The nominal rig of run ``run``: :data:`shared.rig.DEFAULT_PARAMS` with the run's arms and layout
    (:func:`shared.rig.nominal_params`): what the controller and the camera's calibration assume."""
    return rig.nominal_params(run.arms, run.rig_layout)


def encoder_offsets(run: RunConfig) -> tuple[tuple[float, ...], ...] | None:
    """The encoders' zero errors (n, 6) rad of run ``run`` as the plant takes them; None without error."""
    err = model_error_of_run(run)
    if err.is_zero or not np.any(err.encoder_offset_rad):
        return None
    return tuple(tuple(float(x) for x in row) for row in err.encoder_offset_rad)


def summary_of_run(run: RunConfig) -> dict[str, Any]:
    """The ``model_error`` section of a run's summary and recording: the preset, the scale, the error
    scale (:func:`error_scale`), the half-widths and the drawn values (:meth:`ModelError.as_dict`)."""
    return {
        "preset": run.model_error,
        "scale": run.model_error_scale,
        "error_scale": error_scale(run),
        "seed": run.seed,
        **model_error_of_run(run).as_dict(),
    }
