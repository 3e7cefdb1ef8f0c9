"""Model error (issue 19): the true plant's rig, drawn from the run's seed, and the nominal rig the
controller keeps."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from services.plant.plant import plant_from_run
from services.vision.camera import camera_config
from shared import model_error, rig
from shared.arms import ARMS
from shared.config import RunConfig
from shared.errors import ConfigError


@pytest.mark.unit
def test_no_model_error_builds_the_nominal_rig_itself():
    run = RunConfig()
    assert model_error.true_rig_params(run) is rig.DEFAULT_PARAMS
    assert model_error.encoder_offsets(run) is None
    assert model_error.summary_of_run(run)["error_scale"] == 0.0


@pytest.mark.unit
def test_draws_follow_from_the_seed_and_stay_within_their_half_widths():
    a = model_error.model_error_of_run(RunConfig(model_error="calibrated", seed=3))
    b = model_error.draw(model_error.CALIBRATED, 3)
    c = model_error.draw(model_error.CALIBRATED, 4)
    assert a.as_dict() == b.as_dict()
    assert not np.array_equal(a.link_mass_rel, c.link_mass_rel)
    assert np.abs(a.link_mass_rel).max() <= 0.05 and np.abs(a.link_mass_rel).max() > 0.01
    assert np.abs(a.encoder_offset_rad).max() <= 0.5e-3
    assert np.abs(a.camera_rotvec_rad).max() <= 2e-3
    assert not a.grasp_offset_m.any()  # calibrated: the grasp offsets as today's
    rough = model_error.model_error_of_run(RunConfig(model_error="rough", seed=3))
    np.testing.assert_allclose(rough.link_length_m, 3.0 * a.link_length_m, rtol=1e-12)


@pytest.mark.unit
def test_an_explicit_half_width_replaces_the_presets_and_moves_no_other_draw():
    base = model_error.model_error_of_run(RunConfig(model_error="calibrated", seed=1))
    own = model_error.model_error_of_run(RunConfig(model_error="calibrated", seed=1, model_error_grasp_m=0.002))
    assert own.spread.grasp_m == 0.002 and 0.0 < np.abs(own.grasp_offset_m).max() <= 0.002
    np.testing.assert_array_equal(own.link_mass_rel, base.link_mass_rel)
    only = model_error.spread_of_run(RunConfig(model_error_pendulum_rel=0.1))
    assert only == model_error.ModelErrorSpread(pendulum_rel=0.1)


@pytest.mark.unit
@pytest.mark.parametrize("bad", [{"model_error": "huge"}, {"model_error_scale": -1.0}, {"model_error_camera_m": -0.5}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        RunConfig(**bad)


@pytest.mark.unit
def test_the_plant_is_the_true_rig_and_reports_through_offset_encoders():
    run = RunConfig(model_error="rough", seed=2)
    err = model_error.model_error_of_run(run)
    plant, states = plant_from_run(run)
    nominal, _ = plant_from_run(RunConfig(seed=2))
    m, m0 = plant.model, nominal.model
    for k, arm in enumerate(ARMS):
        body = m.body(f"{arm.key}/link2").id
        assert m.body_mass[body] == pytest.approx(m0.body_mass[body] * (1.0 + err.link_mass_rel[k, 1]), rel=1e-12)
    pend = m.body("pendulum").id
    assert m.body_mass[pend] == pytest.approx(m0.body_mass[pend] * (1.0 + err.pendulum_rel[1]), rel=1e-12)
    cam = m.camera("overhead").id
    np.testing.assert_allclose(m.cam_pos[cam] - m0.cam_pos[cam], err.camera_pos_m, atol=1e-12)
    # the encoders read the true angles plus their zero errors, within one quantum
    q_true = np.array([plant.data.qpos[rig.arm_qpos_adr(m, arm)] for arm in ARMS])
    q_read = np.array([s.q for s in states])
    quantum = plant.config.resolution_rad()
    assert np.all(np.abs(q_read - (q_true + err.encoder_offset_rad)) <= 0.5 * quantum + 1e-15)
    assert np.abs(q_read - q_true).max() > 2.0 * quantum.max()  # the offsets (up to 1.5 mrad) show


@pytest.mark.inprocess
def test_the_camera_renders_the_true_scene_with_the_nominal_calibration():
    from services.vision.camera import CameraConfig
    from services.vision.pipeline import VisionPipeline

    true_params = model_error.true_rig_params(RunConfig(model_error="rough", seed=0))
    nominal = VisionPipeline(rig.DEFAULT_PARAMS, CameraConfig())
    perturbed = VisionPipeline(true_params, CameraConfig(), calibration=rig.DEFAULT_PARAMS)
    try:
        cam = perturbed.model.camera("overhead").id
        assert not np.allclose(perturbed.model.cam_pos[cam], nominal.model.cam_pos[cam])
        np.testing.assert_array_equal(perturbed.tracker._p_W_cam, nominal.tracker._p_W_cam)
        np.testing.assert_array_equal(perturbed.tracker._R_W_cam, nominal.tracker._R_W_cam)
        assert perturbed.tracker._config.z_tip_m == nominal.tracker._config.z_tip_m
    finally:
        nominal.close()
        perturbed.close()


@pytest.mark.inprocess
def test_simulate_with_calibrated_error_completes_and_reports_the_drawn_errors(capsys):
    from handover import cli

    assert cli.main(["simulate", "--model-error", "calibrated", "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["completed"] is True
    drawn = summary["model_error"]
    assert drawn == json.loads(json.dumps(model_error.summary_of_run(RunConfig(model_error="calibrated"))))
    assert drawn["preset"] == "calibrated" and drawn["error_scale"] == 1.0
    assert 0.0 < np.abs(drawn["link_mass_rel"]).max() <= 0.05


@pytest.mark.unit
@pytest.mark.parametrize("seed", [3, 4])
def test_a_scaled_link_inertia_on_the_triangle_boundary_still_compiles(seed):
    """Rough seeds 3 and 4 scale arm 2's tabulated link 3 (made physical on the boundary A + B = C) so
    that rounding put it a hair outside, and MuJoCo refused the rig; moved up by ulps it compiles."""
    params = model_error.true_rig_params(RunConfig(model_error="rough", seed=seed))
    _, model = rig.build_rig(params)
    a, b, c = sorted(model.body_inertia[model.body("arm2/link3").id])
    assert a + b >= c and a + b - c < 1e-12


@pytest.mark.unit
def test_model_error_scale_multiplies_every_half_width_of_the_preset():
    run = RunConfig(model_error="calibrated", model_error_scale=2.0, seed=3)
    spread = model_error.spread_of_run(run)
    want = dict(
        link_mass_rel=0.10, link_length_m=0.002, encoder_rad=1e-3, pendulum_rel=0.06, camera_m=0.002, camera_rad=0.004
    )
    for name, value in want.items():
        assert getattr(spread, name) == pytest.approx(value, rel=1e-12), name
    assert spread.grasp_m == 0.0
    assert model_error.error_scale(run) == 2.0
    doubled = model_error.model_error_of_run(run)
    once = model_error.model_error_of_run(RunConfig(model_error="calibrated", seed=3))
    np.testing.assert_allclose(doubled.camera_rotvec_rad, 2.0 * once.camera_rotvec_rad, rtol=1e-12)
    np.testing.assert_allclose(doubled.link_length_m, 2.0 * once.link_length_m, rtol=1e-12)


@pytest.mark.unit
def test_the_true_rig_adds_each_drawn_error_with_its_sign():
    """Rough seed 2 with 2 mm grasp offsets, read back from the compiled MuJoCo model: the pendulum's
    half-length (0.40 m nominal, the tip at twice it), the DH lengths a2, a3, d3, d4 (0.4318, 0.0203,
    0.15005, 0.4318 m), the camera's orientation (identity nominal: the drawn rotation vector itself) and
    the handles' positions on the base (nominal +-x, the drawn offset added)."""
    run = RunConfig(model_error="rough", seed=2, model_error_grasp_m=0.002)
    err = model_error.model_error_of_run(run)
    true = model_error.true_rig_params(run)
    _, m = rig.build_rig(true)
    _, m0 = rig.build_rig(rig.DEFAULT_PARAMS)

    rel_l = err.pendulum_rel[2]
    assert abs(rel_l) > 0.005  # large enough that a flipped sign shows
    assert true.pendulum.l_m == pytest.approx(0.40 * (1.0 + rel_l), rel=1e-12)
    assert m.site("tip").pos[2] == pytest.approx(0.80 * (1.0 + rel_l), rel=1e-12)
    assert m0.site("tip").pos[2] == pytest.approx(0.80, rel=1e-12)

    nominal_lengths = np.array([0.4318, 0.0203, 0.15005, 0.4318])
    assert np.abs(err.link_length_m).min() > 1e-4
    for k, arm in enumerate(ARMS):
        dh = true.puma(arm).dh
        got = np.array([dh.a_m[1], dh.a_m[2], dh.d_m[2], dh.d_m[3]])
        np.testing.assert_allclose(got, nominal_lengths + err.link_length_m[k], rtol=0.0, atol=1e-15)
        assert dh.a_m[[0, 3, 4, 5]].tolist() == [0.0] * 4 and dh.d_m[[0, 1, 4, 5]].tolist() == [0.0] * 4

    rotvec = err.camera_rotvec_rad
    angle = float(np.linalg.norm(rotvec))
    assert angle > 1e-3
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, rotvec / angle, angle)
    np.testing.assert_allclose(m0.cam_quat[m0.camera("overhead").id], [1.0, 0.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(m.cam_quat[m.camera("overhead").id], quat, atol=1e-12)

    assert np.abs(err.grasp_offset_m).max() > 1e-3
    for k, name in enumerate(("handle1", "handle2")):
        np.testing.assert_allclose(m.site(name).pos - m0.site(name).pos, err.grasp_offset_m[k], atol=1e-15)


@pytest.mark.inprocess
def test_every_runners_camera_renders_the_true_rig_through_the_nominal_calibration():
    """:meth:`VisionPipeline.of_run` (the in-process run's and the vision service's camera): the scene's
    camera is the true one (rough seed 0), the tracker's extrinsics and tip height the nominal rig's
    (camera at the origin's plumb line, identity orientation; the tip 0.80 m above the base)."""
    from services.vision.pipeline import VisionPipeline

    run = RunConfig(model_error="rough", seed=0)
    err = model_error.model_error_of_run(run)
    nominal = VisionPipeline(rig.DEFAULT_PARAMS, camera_config(run))
    pipeline = VisionPipeline.of_run(run)
    try:
        cam = pipeline.model.camera("overhead").id
        np.testing.assert_allclose(
            pipeline.model.cam_pos[cam] - nominal.model.cam_pos[cam], err.camera_pos_m, atol=1e-12
        )
        assert np.abs(err.camera_pos_m).max() > 1e-3
        np.testing.assert_array_equal(pipeline.tracker._p_W_cam, nominal.tracker._p_W_cam)
        np.testing.assert_array_equal(pipeline.tracker._R_W_cam, nominal.tracker._R_W_cam)
        np.testing.assert_allclose(nominal.tracker._p_W_cam[:2], [0.0, 0.0], atol=1e-12)
        assert pipeline.tracker._config.z_tip_m == nominal.tracker._config.z_tip_m
    finally:
        nominal.close()
        pipeline.close()
