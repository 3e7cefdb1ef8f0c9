"""Build the controller from the shared model builder (start-up only, never in the loop)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from services.controller.arm_model import ArmModel
from services.controller.controller import Controller, ControllerConfig, RigGeometry
from services.controller.estimator import buffer_len_covering
from services.controller.relay import Reach, RelayController, relay_certificate
from shared import paper, rig
from shared.config import RunConfig
from shared.errors import ConfigError
from shared.processes import PRIMARY_CONTROLLER
from shared.scenario import Scenario

VELOCITY_FILTER_S = paper.CONTROL_PERIOD_S
"""Below the paper's 3 ms period the encoder velocities (quantised angles differenced over one period)
are low-passed with this time constant unless ``base`` sets its own: their noise grows as 1 / T, and at
1 ms arm 2's hand never held still enough for the grasp (its velocity check, 0.03 m/s, never passed for
30 ms: the run ended in ``track_2``); filtered at 3 ms, seed 0 completed at 1.21 N (in-process,
``--design redesign``). At 3 ms and above no filter (a 10 ms one made the grasp transient worse)."""


def controller_config(
    run: RunConfig, base: ControllerConfig | None = None, controller: str = PRIMARY_CONTROLLER
) -> ControllerConfig:
    """The controller of run ``run``: ``base`` (default: the ControllerConfig defaults) with the run's
    period, switching, the design of controller process ``controller``
    (:meth:`~shared.config.RunConfig.design_of`: the standby may run its own), the flow's ``H(0)``, the
    velocity filter below 3 ms (:data:`VELOCITY_FILTER_S`) and camera period, and
    an estimator buffer that keeps every tip estimate
    the guard accepts (``tip_stale_s`` old at most; :class:`~shared.config.RunConfig` refuses a
    ``tip_latency_s`` beyond it), or ``base``'s if that is longer."""
    base = base or ControllerConfig()
    buffer_len = max(base.estimator.buffer_len, buffer_len_covering(run.tip_stale_s, run.period_s))
    qd_filter_s = base.qd_filter_s or (VELOCITY_FILTER_S if run.period_s < VELOCITY_FILTER_S else 0.0)
    return replace(
        base,
        period_s=run.period_s,
        qd_filter_s=qd_filter_s,
        switching=run.switching,
        design=run.design_of(controller),
        dbf_h0_offdiag=run.dbf_h0_offdiag,
        estimator=replace(base.estimator, camera_period_s=run.camera_period_s, buffer_len=buffer_len),
    )


def rig_geometry(params: rig.RigParams) -> RigGeometry:
    """The geometry and inertia the controller assumes: nominal values of the rig's design."""
    pend = params.pendulum
    p_B, R_B = zip(*(rig.handle_pose_B(arm, params) for arm in params.arms))
    hx, hy, hz = params.base_half_size_m
    I_base = pend.M_kg / 3.0 * np.diag([hy**2 + hz**2, hx**2 + hz**2, hx**2 + hy**2])
    d_com = params.pivot_height_m + pend.l_m  # pendulum COM above the base point
    I_pend = np.diag([pend.J_kgm2 + pend.m_kg * d_com**2] * 2 + [0.0])
    return RigGeometry(
        p_B_handle=np.array(p_B),
        R_B_handle=np.array(R_B),
        p_W_base_nominal=np.array([0.0, 0.0, params.base_height_m]),
        R_W_base_nominal=np.eye(3),
        base_mass_kg=pend.M_kg,
        pendulum_mass_kg=pend.m_kg,
        pendulum_half_length_m=pend.l_m,
        pivot_height_m=params.pivot_height_m,
        I_B_base=I_base + I_pend,
    )


def build_arm_models(params: rig.RigParams) -> tuple[ArmModel, ...]:
    """The controller's own models of the arms, in row order (``params.arms``): each arm alone on its
    mount."""
    return tuple(ArmModel(rig.build_single_arm_model(arm, params), rig.hand_name(arm)) for arm in params.arms)


def reach_of(params: rig.RigParams) -> Reach:
    """Each arm's reach (:class:`~services.controller.relay.Reach`): its shoulder (DH frame 0; the Puma
    560's ``d1`` is 0) and the farthest its wrist centre gets from it, ``hypot(d3, a2 + hypot(a3, d4))``."""
    radius = []
    for arm in params.arms:
        dh = params.puma(arm).dh
        radius.append(float(np.hypot(dh.d_m[2], dh.a_m[1] + np.hypot(dh.a_m[2], dh.d_m[3]))))
    shoulders = np.array([rig.mount_pose(arm, params)[0] for arm in params.arms])
    return Reach(shoulders, np.array(radius), params.tool_length_m)


def build_controller(
    params: rig.RigParams, scenario: Scenario, config: ControllerConfig, home_q: np.ndarray
) -> Controller:
    """The controller with its own arm models; ``home_q`` (n, 6) are the arms' park configurations.
    ``params``: the NOMINAL rig (:func:`shared.rig.nominal_params` of the run) in every runner; a run's
    model error is the plant's and the camera scene's alone (:mod:`shared.model_error`). The relay
    layout gets the :class:`~services.controller.relay.RelayController`, once the blends its flow can
    reach are certified (:func:`~services.controller.relay.relay_certificate`): ConfigError with the
    reason otherwise, before any run (in-process and in the controller service alike)."""
    arms, geometry = build_arm_models(params), rig_geometry(params)
    if params.layout == "relay":
        if reason := relay_certificate(config.design, config.period_s, params.n_arms):
            raise ConfigError(f"relay refused before the run: {reason}")
        return RelayController(arms, geometry, scenario, home_q, config, reach_of(params))
    return Controller(arms, geometry, scenario, home_q, config)
