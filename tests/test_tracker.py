"""Camera rendering and the OpenCV tip tracker on rendered MuJoCo frames.

The scene is built here with ``mujoco.MjSpec`` (floor, grey base box on x/y slides, a
0.8 m rod on two hinges with the orange-red tip sphere and a ``tip`` site, an
overhead camera, a mocap occluder), so these tests do not depend on the rig model;
``test_real_rig_*`` checks the tracker on ``shared.rig`` as well.

What is measured: the tracker's world ``x, y`` at the assumed tip height against the
``tip`` site's ground truth, in mm, at 320x240 with the default camera
imperfections (Gaussian noise sigma 2.5 grey levels, blur sigma 0.6 px, no MSAA, mesh detail
20/10).
Run ``pytest -q -s -k timing tests/test_tracker.py`` to print render/track times.
"""

from __future__ import annotations

import itertools
import math
import time

import cv2
import mujoco
import numpy as np
import pytest

from services.vision.camera import Camera, CameraConfig, camera_matrix_from_fovy
from services.vision.tracker import (
    TipMeasurement,
    TipTracker,
    TrackerConfig,
    height_assumption_error_xy,
    tip_drop_m,
)
from shared.errors import ConfigError

ROD_LENGTH_M = 0.8
"""Pendulum length 2 l of the paper (l = 0.40 m, §4.1); the tip is this far above the hinge."""
BASE_Z_M = 0.30
HINGE_Z_M = BASE_Z_M + 0.03
Z_TIP_M = HINGE_Z_M + ROD_LENGTH_M
CAMERA_Z_M = 2.4
MARKER_RADIUS_M = 0.025
GRID_HALF_M = 0.25


def build_scene(camera_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)) -> mujoco.MjModel:
    """Test scene; qpos = [base_x, base_y, tilt_y, tilt_x] (m, m, rad, rad)."""
    spec = mujoco.MjSpec()
    world = spec.worldbody
    world.add_light(
        pos=[0.3, -0.2, 3.0], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, diffuse=[0.6] * 3
    )
    world.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], rgba=[0.45, 0.45, 0.45, 1])
    world.add_camera(name="overhead", pos=[0, 0, CAMERA_Z_M], quat=list(camera_quat), fovy=45.0)
    occluder = world.add_body(name="occluder", mocap=True, pos=[5.0, 5.0, 1.6])
    occluder.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.05, 0.005], rgba=[0.3, 0.3, 0.35, 1], contype=0, conaffinity=0
    )
    base = world.add_body(name="base", pos=[0, 0, BASE_Z_M])
    base.add_joint(name="base_x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0])
    base.add_joint(name="base_y", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0])
    base.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.06, 0.06, 0.03], rgba=[0.6, 0.6, 0.6, 1])
    pendulum = base.add_body(name="pendulum", pos=[0, 0, HINGE_Z_M - BASE_Z_M])
    pendulum.add_joint(name="tilt_y", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0])
    pendulum.add_joint(name="tilt_x", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1, 0, 0])
    pendulum.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0, 0, 0, 0, 0, ROD_LENGTH_M],
        size=[0.008, 0, 0],
        rgba=[0.8, 0.8, 0.75, 1],
    )
    pendulum.add_geom(
        name="tip_marker",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        pos=[0, 0, ROD_LENGTH_M],
        size=[MARKER_RADIUS_M, 0, 0],
        rgba=[1.0, 0.25, 0.05, 1],
    )
    pendulum.add_site(name="tip", pos=[0, 0, ROD_LENGTH_M])
    return spec.compile()


class Scene:
    """A model, its data and the ground-truth tip, posed by ``set``."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self._tip = model.site("tip").id
        mujoco.mj_forward(model, self.data)

    def set(
        self,
        x_m: float,
        y_m: float,
        tilt_y_rad: float = 0.0,
        tilt_x_rad: float = 0.0,
        occluder_W: tuple[float, float, float] = (5.0, 5.0, 1.6),
    ) -> np.ndarray:
        """Pose the scene and return the true tip position (3,) m in world."""
        self.data.qpos[:] = [x_m, y_m, tilt_y_rad, tilt_x_rad]
        self.data.mocap_pos[0] = occluder_W
        mujoco.mj_forward(self.model, self.data)
        return self.data.site_xpos[self._tip].copy()


def yaw_pitch_quat(yaw_deg: float, pitch_deg: float) -> tuple[float, float, float, float]:
    """MuJoCo quaternion (w, x, y, z): yaw about world z, then pitch about the camera's x."""
    q_yaw = np.array([math.cos(math.radians(yaw_deg) / 2), 0.0, 0.0, math.sin(math.radians(yaw_deg) / 2)])
    q_pitch = np.array([math.cos(math.radians(pitch_deg) / 2), math.sin(math.radians(pitch_deg) / 2), 0.0, 0.0])
    q = np.empty(4)
    mujoco.mju_mulQuat(q, q_yaw, q_pitch)
    return tuple(float(v) for v in q)


def on_view_ray(p_W: np.ndarray, z_m: float) -> np.ndarray:
    """Point (3,) at height ``z_m`` on the straight-down camera's ray through ``p_W``."""
    c = np.array([0.0, 0.0, CAMERA_Z_M])
    return c + (p_W - c) * (CAMERA_Z_M - z_m) / (CAMERA_Z_M - p_W[2])


def grid_points() -> list[tuple[float, float]]:
    axis = np.linspace(-GRID_HALF_M, GRID_HALF_M, 3)
    return [(float(x), float(y)) for x in axis for y in axis]


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene(build_scene())


@pytest.fixture(scope="module")
def noisy_camera(scene: Scene):
    with Camera(scene.model, CameraConfig()) as cam:
        yield cam


@pytest.fixture(scope="module")
def clean_camera(scene: Scene):
    with Camera(scene.model, CameraConfig(noise_sigma_grey=0.0, blur_sigma_px=0.0)) as cam:
        yield cam


def make_tracker(camera: Camera, scene: Scene, **overrides) -> TipTracker:
    R_W_cam, p_W_cam = camera.extrinsics(scene.data)
    config = TrackerConfig(z_tip_m=Z_TIP_M, marker_radius_m=MARKER_RADIUS_M, **overrides)
    return TipTracker(camera.camera_matrix, R_W_cam, p_W_cam, config)


def project(camera: Camera, scene: Scene, p_W: np.ndarray) -> np.ndarray:
    """OpenCV projection (2,) px of a world point with the camera's calibration."""
    R_W_cam, p_W_cam = camera.extrinsics(scene.data)
    rvec, _ = cv2.Rodrigues(R_W_cam.T)
    tvec = -R_W_cam.T @ p_W_cam
    uv, _ = cv2.projectPoints(p_W.reshape(1, 3), rvec, tvec, camera.camera_matrix, camera.dist_coeffs)
    return uv.reshape(2)


# --- camera -------------------------------------------------------------------------------------


@pytest.mark.unit
def test_camera_matrix_from_fovy() -> None:
    K = camera_matrix_from_fovy(45.0, 320, 240)
    f_px = 120.0 / math.tan(math.radians(22.5))
    np.testing.assert_allclose(K, [[f_px, 0, 159.5], [0, f_px, 119.5], [0, 0, 1]], rtol=0, atol=1e-12)


@pytest.mark.inprocess
def test_downward_camera_extrinsics_follow_opencv_convention(scene: Scene, clean_camera: Camera) -> None:
    R_W_cam, p_W_cam = clean_camera.extrinsics(scene.data)
    np.testing.assert_allclose(p_W_cam, [0, 0, CAMERA_Z_M], atol=1e-12)
    # optical axis (cam z) points down, image x to world +x, image y (down) to world -y
    np.testing.assert_allclose(R_W_cam, np.diag([1.0, -1.0, -1.0]), atol=1e-12)


@pytest.mark.inprocess
def test_frame_shape_and_marker_on_optical_axis(scene: Scene, clean_camera: Camera) -> None:
    scene.set(0.0, 0.0)
    frame = clean_camera.capture(scene.data, clean_camera.make_rng())
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    measurement = make_tracker(clean_camera, scene).step(frame)
    # a marker straight below the camera is imaged at the principal point ((W-1)/2, (H-1)/2)
    np.testing.assert_allclose(measurement.pixel, [159.5, 119.5], atol=0.05)


@pytest.mark.inprocess
@pytest.mark.parametrize(
    "camera_quat",
    [(1.0, 0.0, 0.0, 0.0), yaw_pitch_quat(30.0, 12.0)],
    ids=["straight_down", "yawed_30_pitched_12"],
)
def test_rendered_centroid_matches_opencv_projection(camera_quat) -> None:
    """Intrinsics and extrinsics agree with the renderer: centroid vs cv2.projectPoints within 0.25 px."""
    tilted = Scene(build_scene(camera_quat=camera_quat))
    with Camera(tilted.model, CameraConfig(noise_sigma_grey=0.0, blur_sigma_px=0.0)) as camera:
        tracker = make_tracker(camera, tilted)
        for x_m, y_m in [(0.0, 0.0), (0.2, 0.0), (0.0, -0.2), (-0.15, 0.15)]:
            p_W_tip = tilted.set(x_m, y_m)
            measurement = tracker.step(camera.capture(tilted.data, camera.make_rng()))
            assert measurement.found
            np.testing.assert_allclose(measurement.pixel, project(camera, tilted, p_W_tip), atol=0.25)
            np.testing.assert_allclose(measurement.p_W_tip_xy, p_W_tip[:2], atol=1.5e-3)


@pytest.mark.inprocess
def test_pixel_noise_has_configured_sigma(scene: Scene) -> None:
    scene.set(0.0, 0.0)
    config = CameraConfig(noise_sigma_grey=2.5, blur_sigma_px=0.0)
    with Camera(scene.model, config) as camera:
        clean = camera.render_clean(scene.data).astype(np.float64)
        noisy = camera.capture(scene.data, camera.make_rng()).astype(np.float64)
    unclipped = (clean > 20) & (clean < 235)
    residual = (noisy - clean)[unclipped]
    # rounding adds 1/12 grey level^2 to the variance
    assert residual.std() == pytest.approx(math.sqrt(2.5**2 + 1.0 / 12.0), rel=0.02)
    assert abs(residual.mean()) < 0.02


def _noise_of(camera: Camera, clean: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The noise ``degrade`` adds to the uint8 frame ``clean`` (float64, same shape)."""
    return camera.degrade(clean, rng).astype(np.float64) - clean


@pytest.mark.inprocess
def test_noise_is_fresh_every_frame_and_deterministic_for_the_seed(scene: Scene) -> None:
    """The noise bank's windows: consecutive frames uncorrelated (|r| < 0.05 over 10 pairs), each with
    the configured sigma and zero mean; the same seed gives the same frames, another seed others."""
    scene.set(0.0, 0.0)
    config = CameraConfig(noise_sigma_grey=2.5, blur_sigma_px=0.0)
    with Camera(scene.model, config) as camera, Camera(scene.model, CameraConfig(blur_sigma_px=0.0, seed=1)) as other:
        clean = camera.render_clean(scene.data).copy()
        unclipped = (clean > 20) & (clean < 235)
        rng = camera.make_rng()
        noise = [_noise_of(camera, clean, rng)[unclipped] for _ in range(11)]
        for a, b in itertools.pairwise(noise):
            assert abs(np.corrcoef(a, b)[0, 1]) < 0.05
        for n in noise:
            assert n.std() == pytest.approx(math.sqrt(2.5**2 + 1.0 / 12.0), rel=0.02)
            assert abs(n.mean()) < 0.03
        again = camera.make_rng()
        np.testing.assert_array_equal(_noise_of(camera, clean, again)[unclipped], noise[0])
        np.testing.assert_array_equal(_noise_of(camera, clean, again)[unclipped], noise[1])
        assert np.any(_noise_of(other, clean, other.make_rng())[unclipped] != noise[0])


@pytest.mark.unit
def test_camera_rejects_unknown_camera(scene: Scene) -> None:
    with pytest.raises(ConfigError, match="no camera named"):
        Camera(scene.model, CameraConfig(camera_name="nope"))


@pytest.mark.inprocess
def test_camera_leaves_model_quality_alone(scene: Scene) -> None:
    """Offscreen buffer size, multisampling and mesh detail are the camera's; the model (which the plant
    may share) keeps its own."""
    quality, offscreen = scene.model.vis.quality, scene.model.vis.global_

    def settings() -> tuple[int, ...]:
        return (
            int(quality.offsamples),
            int(quality.numslices),
            int(quality.numstacks),
            int(offscreen.offwidth),
            int(offscreen.offheight),
        )

    before = settings()
    with Camera(scene.model, CameraConfig(msaa_samples=0, mesh_slices=5, mesh_stacks=3, width_px=64, height_px=48)):
        pass
    assert settings() == before


@pytest.mark.inprocess
def test_mesh_detail_reaches_the_renderer(scene: Scene) -> None:
    """A 3-slice marker renders as a visibly different silhouette from the default detail's."""
    scene.set(0.1, 0.1)
    frames = []
    for slices, stacks in [(12, 8), (3, 2)]:
        with Camera(
            scene.model, CameraConfig(noise_sigma_grey=0.0, blur_sigma_px=0.0, mesh_slices=slices, mesh_stacks=stacks)
        ) as camera:
            frames.append(camera.render_clean(scene.data).astype(np.int16))
    assert np.count_nonzero(np.abs(frames[0] - frames[1]).max(axis=2) > 30) > 20


@pytest.mark.unit
def test_camera_config_rejects_degenerate_mesh_and_threads() -> None:
    with pytest.raises(ConfigError, match="mesh detail"):
        CameraConfig(mesh_slices=2)
    with pytest.raises(ConfigError, match="renderer_threads"):
        CameraConfig(renderer_threads=-1)


# --- tracker ------------------------------------------------------------------------------------


@pytest.mark.inprocess
@pytest.mark.parametrize(
    ("msaa_samples", "mesh_detail", "max_mm", "rms_mm"),
    [
        # multisampled, with MuJoCo's default tessellation: measured 0.40 mm max, 0.30 mm rms (seed 0).
        # At 12/8 the polygonal silhouette becomes the floor once aliasing is gone: 1.10 / 0.67 mm.
        (4, (28, 16), 1.0, 0.6),
        # the default (no multisampling, mesh 20/10): measured 1.07-1.09 / 0.77-0.80 mm over seeds 0-2
        # (1.07-1.09 / 0.77-0.82 at 28/16; 16/8 reached 0.90 mm rms)
        (0, (20, 10), 1.5, 0.9),
    ],
)
def test_tracker_error_over_workspace_grid(
    scene: Scene, msaa_samples: int, mesh_detail: tuple[int, int], max_mm: float, rms_mm: float
) -> None:
    """9 points within +-0.25 m, noise and blur on (1 px ~ 4.4 mm here)."""
    slices, stacks = mesh_detail
    with Camera(scene.model, CameraConfig(msaa_samples=msaa_samples, mesh_slices=slices, mesh_stacks=stacks)) as camera:
        tracker = make_tracker(camera, scene)
        rng = camera.make_rng()
        errors_mm = []
        for x_m, y_m in grid_points():
            p_W_tip = scene.set(x_m, y_m)
            measurement = tracker.step(camera.capture(scene.data, rng))
            assert measurement.found, (x_m, y_m)
            assert measurement.quality > 0.8
            errors_mm.append(np.linalg.norm(measurement.p_W_tip_xy - p_W_tip[:2]) * 1e3)
    errors_mm = np.array(errors_mm)
    assert errors_mm.max() < max_mm
    assert math.sqrt(np.mean(errors_mm**2)) < rms_mm


@pytest.mark.inprocess
def test_not_found_when_out_of_view(scene: Scene, noisy_camera: Camera) -> None:
    scene.set(2.0, 0.0)  # the view is +-0.72 m wide at the tip plane
    measurement = make_tracker(noisy_camera, scene).step(noisy_camera.capture(scene.data, noisy_camera.make_rng()))
    assert not measurement.found
    assert measurement.area_px == 0.0
    assert np.all(np.isnan(measurement.pixel)) and np.all(np.isnan(measurement.p_W_tip_xy))


@pytest.mark.inprocess
def test_not_found_when_occluded(scene: Scene, noisy_camera: Camera) -> None:
    p_W_tip = scene.set(0.1, 0.1)
    scene.set(0.1, 0.1, occluder_W=tuple(on_view_ray(p_W_tip, 1.6)))
    measurement = make_tracker(noisy_camera, scene).step(noisy_camera.capture(scene.data, noisy_camera.make_rng()))
    assert not measurement.found
    assert np.all(np.isnan(measurement.p_W_tip_xy))


@pytest.mark.inprocess
def test_partial_occlusion_lowers_quality(scene: Scene, noisy_camera: Camera) -> None:
    tracker = make_tracker(noisy_camera, scene)
    rng = noisy_camera.make_rng()
    p_W_tip = scene.set(0.1, 0.1)
    full = tracker.step(noisy_camera.capture(scene.data, rng))
    # the occluder's -x edge (half-width 0.05 m) on the ray through the marker centre hides half of it
    scene.set(0.1, 0.1, occluder_W=tuple(on_view_ray(p_W_tip, 1.6) + np.array([0.05, 0.0, 0.0])))
    half = tracker.step(noisy_camera.capture(scene.data, rng))
    assert full.quality > 0.85
    assert half.quality < 0.7
    assert half.area_px < 0.7 * full.area_px


@pytest.mark.inprocess
def test_not_found_when_cut_by_image_border(scene: Scene, noisy_camera: Camera) -> None:
    # image half-width at the tip plane: 1.27 m * tan(22.5 deg) * 320/240 = 0.70 m
    scene.set(0.70, 0.0)
    measurement = make_tracker(noisy_camera, scene).step(noisy_camera.capture(scene.data, noisy_camera.make_rng()))
    assert not measurement.found
    assert measurement.area_px > 0.0


@pytest.mark.inprocess
def test_noise_gives_small_nonzero_jitter(scene: Scene, noisy_camera: Camera, clean_camera: Camera) -> None:
    """Static marker, 40 frames: per-axis std between 0.005 and 0.3 mm with noise, exactly 0 without."""
    p_W_tip = scene.set(0.15, -0.10)
    tracker = make_tracker(noisy_camera, scene)
    rng = noisy_camera.make_rng()
    xy_mm = np.array([tracker.step(noisy_camera.capture(scene.data, rng)).p_W_tip_xy for _ in range(40)]) * 1e3
    std_mm = xy_mm.std(axis=0)
    assert np.all(std_mm > 0.005) and np.all(std_mm < 0.3), std_mm
    assert np.linalg.norm(xy_mm.mean(axis=0) - p_W_tip[:2] * 1e3) < 1.5

    clean_tracker = make_tracker(clean_camera, scene)
    clean_mm = np.array([clean_tracker.step(clean_camera.capture(scene.data, rng)).p_W_tip_xy for _ in range(3)])
    assert np.all(clean_mm == clean_mm[0])  # identical, not merely a std that rounds to 0


@pytest.mark.inprocess
def test_windowed_tracking_equals_the_full_frame(scene: Scene, noisy_camera: Camera) -> None:
    """Along a path of 1-3 mm per frame, every step answers from the window (after the first, which
    acquires) and equals the full frame's answer on the same frame bit for bit."""
    tracker = make_tracker(noisy_camera, scene)
    rng = noisy_camera.make_rng()
    for k in range(40):
        scene.set(0.1 + 0.002 * k, -0.05 + 0.001 * k, math.radians(0.1 * k), 0.0)
        frame = noisy_camera.capture(scene.data, rng)
        windowed, full = tracker.step(frame), tracker.measure_full(frame)
        assert windowed.found and full.found
        np.testing.assert_array_equal(windowed.pixel, full.pixel)
        np.testing.assert_array_equal(windowed.p_W_tip_xy, full.p_W_tip_xy)
        assert (windowed.area_px, windowed.quality) == (full.area_px, full.quality)
    assert (tracker.acquisitions, tracker.windowed) == (1, 39)


@pytest.mark.inprocess
def test_windowed_tracking_reacquires_a_lost_or_jumping_tip(scene: Scene, noisy_camera: Camera) -> None:
    """A tip that jumps out of the window, leaves the view or is occluded is searched in the whole
    frame: found again at once where it is, and the answer is the full frame's."""
    tracker = make_tracker(noisy_camera, scene)
    rng = noisy_camera.make_rng()

    def step(*pose, **kw) -> tuple[TipMeasurement, TipMeasurement]:
        """(tracked, full-frame) measurements of one frame at ``pose``."""
        scene.set(*pose, **kw)
        frame = noisy_camera.capture(scene.data, rng)
        return tracker.step(frame), tracker.measure_full(frame)

    assert step(0.1, 0.1)[0].found and step(0.1, 0.1)[0].found
    assert tracker.windowed == 1
    acquired = tracker.acquisitions
    jumped, full = step(-0.2, 0.15)  # 0.3 m away: far outside the window
    assert jumped.found and np.array_equal(jumped.pixel, full.pixel)
    assert tracker.acquisitions == acquired + 1
    assert not step(2.0, 0.0)[0].found  # out of view: lost
    p_W_tip = scene.set(0.05, -0.1)
    occluded, _ = step(0.05, -0.1, occluder_W=tuple(on_view_ray(p_W_tip, 1.6)))
    assert not occluded.found
    back, full = step(0.05, -0.1)
    assert back.found and np.array_equal(back.pixel, full.pixel)
    np.testing.assert_allclose(back.p_W_tip_xy, p_W_tip[:2], atol=1.5e-3)
    assert tracker.acquisitions == acquired + 4
    assert step(0.05, -0.1)[0].found and tracker.windowed == 2


@pytest.mark.inprocess
@pytest.mark.parametrize(
    ("x_m", "y_m", "tilt_y_deg", "tilt_x_deg"),
    [(0.15, 0.05, 10.0, 0.0), (0.10, -0.05, 15.0, 0.0), (-0.10, 0.0, -15.0, 0.0), (0.0, 0.05, 0.0, -20.0)],
)
def test_tilt_error_matches_height_assumption_formula(
    scene: Scene, noisy_camera: Camera, x_m: float, y_m: float, tilt_y_deg: float, tilt_x_deg: float
) -> None:
    """The tip drops by 2 l (1 - cos theta); the tracker's error is the predicted parallax within 1.5 mm.

    1.5 mm covers the tracker's own error where the tilted tip goes (up to 0.33 m from
    the nadir, 1 px ~ 4.4 mm); the predicted errors are 2.8, 6.5, 6.5 and 11.8 mm.
    """
    theta_y, theta_x = math.radians(tilt_y_deg), math.radians(tilt_x_deg)
    p_W_tip = scene.set(x_m, y_m, theta_y, theta_x)
    theta = theta_y if theta_y else theta_x
    assert Z_TIP_M - p_W_tip[2] == pytest.approx(tip_drop_m(theta, ROD_LENGTH_M / 2.0), abs=1e-9)

    _, p_W_cam = noisy_camera.extrinsics(scene.data)
    predicted_mm = height_assumption_error_xy(p_W_tip, p_W_cam, Z_TIP_M) * 1e3
    assert np.linalg.norm(predicted_mm) > 2.5  # the effect is larger than the tolerance

    measurement = make_tracker(noisy_camera, scene).step(noisy_camera.capture(scene.data, noisy_camera.make_rng()))
    assert measurement.found
    measured_mm = (measurement.p_W_tip_xy - p_W_tip[:2]) * 1e3
    np.testing.assert_allclose(measured_mm, predicted_mm, atol=1.5)


@pytest.mark.unit
def test_height_assumption_error_closed_form() -> None:
    """Straight-down camera: error = -(p_xy - c_xy) dz / (c_z - z_tip + dz), towards the nadir."""
    dz = tip_drop_m(math.radians(10.0), 0.4)
    assert dz == pytest.approx(0.8 * (1.0 - math.cos(math.radians(10.0))), rel=1e-12)
    c = np.array([0.05, -0.02, 2.4])
    p = np.array([0.30, 0.10, 1.13 - dz])
    expected = -(p[:2] - c[:2]) * dz / (c[2] - 1.13 + dz)
    np.testing.assert_allclose(height_assumption_error_xy(p, c, 1.13), expected, rtol=1e-12)


@pytest.mark.unit
def test_pixel_to_world_inverts_projection_for_tilted_camera() -> None:
    K = camera_matrix_from_fovy(50.0, 320, 240)
    R_W_cam = cv2.Rodrigues(np.array([2.9, 0.3, -0.4]))[0]
    assert R_W_cam[2, 2] < -0.8  # looking mostly down
    p_W_cam = np.array([0.2, -0.1, 2.2])
    tracker = TipTracker(K, R_W_cam, p_W_cam, TrackerConfig(z_tip_m=1.1))
    rvec, _ = cv2.Rodrigues(R_W_cam.T)
    for p_xy in [(0.0, 0.0), (0.3, -0.2), (-0.25, 0.25)]:
        p_W = np.array([p_xy[0], p_xy[1], 1.1])
        uv, _ = cv2.projectPoints(p_W.reshape(1, 3), rvec, -R_W_cam.T @ p_W_cam, K, None)
        np.testing.assert_allclose(tracker.pixel_to_world_xy(uv.reshape(2)), p_xy, atol=1e-9)


@pytest.mark.unit
def test_tracker_rejects_bad_inputs() -> None:
    K = camera_matrix_from_fovy(45.0, 320, 240)
    with pytest.raises(ConfigError, match="rotation"):
        TipTracker(K, 2.0 * np.eye(3), np.array([0, 0, 2.0]), TrackerConfig(z_tip_m=1.0))
    with pytest.raises(ConfigError, match="above the assumed tip plane"):
        TipTracker(K, np.diag([1.0, -1.0, -1.0]), np.array([0, 0, 0.5]), TrackerConfig(z_tip_m=1.0))
    with pytest.raises(ConfigError, match="hue_range"):
        TrackerConfig(z_tip_m=1.0, hue_range=(170, 200))
    tracker = TipTracker(K, np.diag([1.0, -1.0, -1.0]), np.array([0, 0, 2.0]), TrackerConfig(z_tip_m=1.0))
    with pytest.raises(ConfigError, match="uint8"):
        tracker.step(np.zeros((240, 320, 3), dtype=np.float32))


@pytest.mark.inprocess
def test_timing_report(scene: Scene, noisy_camera: Camera) -> None:
    """Prints render, capture and track times per frame (ms); asserts only that they were measured."""
    tracker = make_tracker(noisy_camera, scene)
    rng = noisy_camera.make_rng()
    scene.set(0.1, 0.1)
    n = 100
    frame = noisy_camera.capture(scene.data, rng)
    t0 = time.perf_counter()
    for _ in range(n):
        noisy_camera.render_clean(scene.data)
    t1 = time.perf_counter()
    for _ in range(n):
        frame = noisy_camera.capture(scene.data, rng)
    t2 = time.perf_counter()
    for _ in range(n):
        measurement = tracker.step(frame)
    t3 = time.perf_counter()
    render_ms, capture_ms, track_ms = ((t1 - t0) / n * 1e3, (t2 - t1) / n * 1e3, (t3 - t2) / n * 1e3)
    print(
        f"\n320x240, default camera: render {render_ms:.2f} ms, capture (render+blur+noise) {capture_ms:.2f} ms, "
        f"track {track_ms:.2f} ms per frame"
    )
    assert measurement.found
    assert all(math.isfinite(v) and v > 0.0 for v in (render_ms, capture_ms, track_ms))


# --- the real rig (shared.rig) ------------------------------------------------------------------


@pytest.fixture(scope="module")
def rig():
    """(params, model, data at the initial state, qpos0, camera with default imperfections)."""
    from shared.rig import RigParams, build_rig, initial_state

    params = RigParams()
    _, model = build_rig(params)
    qpos0 = initial_state(params, model)
    data = mujoco.MjData(model)
    data.qpos[:] = qpos0
    mujoco.mj_forward(model, data)
    with Camera(model, CameraConfig(camera_name="overhead")) as camera:
        yield params, model, data, qpos0, camera


def _rig_tracker(rig) -> tuple[TipTracker, float]:
    params, model, data, qpos0, camera = rig
    data.qpos[:] = qpos0
    mujoco.mj_forward(model, data)
    z_tip_m = float(data.site_xpos[model.site("tip").id][2])  # upright tip height, the paper's assumption
    R_W_cam, p_W_cam = camera.extrinsics(data)
    config = TrackerConfig(z_tip_m=z_tip_m, marker_radius_m=params.tip_marker_radius_m)
    return TipTracker(camera.camera_matrix, R_W_cam, p_W_cam, config), z_tip_m


@pytest.mark.inprocess
def test_real_rig_camera_and_single_blob(rig) -> None:
    """Rig camera: straight down, image x = world +x, image up = world +y; only the marker segments."""
    params, _model, data, _qpos0, camera = rig
    tracker, _ = _rig_tracker(rig)
    R_W_cam, p_W_cam = camera.extrinsics(data)
    np.testing.assert_allclose(R_W_cam, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(p_W_cam, [0.0, 0.0, params.camera_height_m], atol=1e-12)
    n_labels, _ = cv2.connectedComponents(tracker.segment(camera.capture(data, camera.make_rng())))
    assert n_labels == 2  # background + the tip marker: arms, base, handles and floor stay out


RIG_GRID_M = [(float(dx), float(dy)) for dx in np.linspace(-0.2, 0.2, 5) for dy in np.linspace(-0.2, 0.2, 5)]
"""25 base offsets (m) over the hand-over workspace, +-0.2 m around the initial base position."""


def rig_tip_errors_mm(rig, camera: Camera) -> np.ndarray:
    """Tracker error (mm) with ``camera`` at each of RIG_GRID_M (kinematics only, arms where they are)."""
    _, model, data, qpos0, _ = rig
    tracker, _ = _rig_tracker(rig)
    rng = camera.make_rng()
    base_adr = model.jnt_qposadr[model.joint("base").id]
    tip_id = model.site("tip").id
    errors_mm = []
    for dx_m, dy_m in RIG_GRID_M:
        data.qpos[:] = qpos0
        data.qpos[base_adr : base_adr + 2] += [dx_m, dy_m]
        mujoco.mj_forward(model, data)
        measurement = tracker.step(camera.capture(data, rng))
        assert measurement.found, (dx_m, dy_m)
        errors_mm.append(np.linalg.norm(measurement.p_W_tip_xy - data.site_xpos[tip_id][:2]) * 1e3)
    return np.array(errors_mm)


RIG_RMS_MM = 0.95
"""Bound on the rig's tip error rms over RIG_GRID_M (seed 0). Measured: 0.73 mm at the default
mesh detail 20/10 (0.73-0.81 over seeds 0-2; 0.73-0.84 at 28/16, 0.82 at 12/8); 1.07 mm at 4/2,
which has to fail it (:func:`test_real_rig_accuracy_bound_rejects_coarse_mesh`)."""
RIG_MAX_MM = 2.0
"""Bound on the rig's largest tip error over RIG_GRID_M. Measured (seeds 0-2): 1.66-1.91 mm at
20/10, 1.66-1.76 mm at 28/16 (the pixel grid and the noise, not the mesh), 1.25-1.56 mm at 12/8,
1.79-2.36 mm at 4/2. The test uses seed 0 (1.76 mm at 20/10 and at 28/16)."""


@pytest.mark.inprocess
def test_real_rig_tracker_error_against_ground_truth(rig) -> None:
    """At the camera's default mesh detail: below RIG_RMS_MM rms and RIG_MAX_MM max over RIG_GRID_M."""
    errors_mm = rig_tip_errors_mm(rig, rig[4])
    assert math.sqrt(np.mean(errors_mm**2)) < RIG_RMS_MM, errors_mm
    assert errors_mm.max() < RIG_MAX_MM, errors_mm


@pytest.mark.inprocess
def test_real_rig_accuracy_bound_rejects_coarse_mesh(rig) -> None:
    """The bounds above are tight enough to catch a mesh detail that breaks accuracy: 4/2 exceeds them."""
    with Camera(rig[1], CameraConfig(mesh_slices=4, mesh_stacks=2)) as coarse:
        errors_mm = rig_tip_errors_mm(rig, coarse)
    assert math.sqrt(np.mean(errors_mm**2)) > RIG_RMS_MM, errors_mm


@pytest.mark.inprocess
@pytest.mark.parametrize(("joint", "angle_deg"), [("pend_x", 15.0), ("pend_x", -20.0), ("pend_y", 20.0)])
def test_real_rig_tilt_error_matches_formula(rig, joint: str, angle_deg: float) -> None:
    params, model, data, qpos0, camera = rig
    tracker, z_tip_m = _rig_tracker(rig)
    theta = math.radians(angle_deg)
    data.qpos[:] = qpos0
    data.qpos[model.jnt_qposadr[model.joint(joint).id]] = theta
    mujoco.mj_forward(model, data)
    p_W_tip = data.site_xpos[model.site("tip").id].copy()
    assert z_tip_m - p_W_tip[2] == pytest.approx(tip_drop_m(theta, params.pendulum.l_m), abs=1e-9)
    _, p_W_cam = camera.extrinsics(data)
    predicted_mm = height_assumption_error_xy(p_W_tip, p_W_cam, z_tip_m) * 1e3
    assert np.linalg.norm(predicted_mm) > 2.5
    measurement = tracker.step(camera.capture(data, camera.make_rng()))
    assert measurement.found
    np.testing.assert_allclose((measurement.p_W_tip_xy - p_W_tip[:2]) * 1e3, predicted_mm, atol=1.5)
