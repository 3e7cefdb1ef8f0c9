"""Offscreen overhead camera: renders MuJoCo frames with sensor imperfections (no I/O).

The paper measures the pendulum's top with a CCD camera (§4.3). This module is the
simulated camera: it renders the named MuJoCo camera offscreen, adds Gaussian pixel
noise (and optionally a defocus blur), and exposes the camera's calibration in the
form a real calibrated camera would have it, so the tracker cannot tell the
difference:

* intrinsics as an OpenCV camera matrix ``K`` (3, 3), pixels, zero distortion;
* extrinsics as ``R_W_cam`` (3, 3) and ``p_W_cam`` (3,) m: the OpenCV camera frame
  (x right, y down in the image, z along the optical axis) expressed in world.

MuJoCo cameras look along ``-z`` of their frame with ``+y`` up in the image, so
``R_W_cam = cam_xmat @ diag(1, -1, -1)``.

Pixel convention: OpenCV's, where pixel ``(u, v)`` has its centre at integer
coordinates. MuJoCo's symmetric OpenGL frustum puts the optical axis at the centre
of the image rectangle, i.e. at ``((W - 1) / 2, (H - 1) / 2)`` in that convention.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from typing import Any

import cv2
import mujoco
import numpy as np

from shared.config import RunConfig
from shared.errors import ConfigError

_LOG = logging.getLogger(__name__)

R_MJCAM_CVCAM = np.diag([1.0, -1.0, -1.0])
"""Rotation from the OpenCV camera frame to MuJoCo's camera frame (flip y and z)."""

Box = tuple[int, int, int, int]
"""A pixel rectangle ``(x0, y0, w, h)`` of the image: columns ``x0 .. x0 + w - 1``, rows ``y0 .. y0 + h - 1``."""


@dataclass(frozen=True)
class CameraConfig:
    """Camera settings; imperfections are on by default.

    ``capture`` itself is untimed: the frame rate is the run's ``camera_rate_hz``
    (:class:`~shared.config.RunConfig`). ``noise_sigma_grey`` is the
    standard deviation of zero-mean Gaussian pixel noise in grey levels (0..255),
    independent per pixel and channel; ``blur_sigma_px`` is the standard deviation
    of a Gaussian defocus blur in pixels (0 turns it off). ``msaa_samples`` is the
    number of multisamples per pixel (0 or 1: none); a real sensor integrates light
    over each pixel's area, which multisampling approximates. Off by default: on the
    rig's scene with Mesa's software renderer 4x costs 15 ms instead of 8.5 ms per
    320x240 frame (60 Hz would take a whole core); the tip error on the rig stayed
    the same (0.71 mm rms without, 0.75 mm with, 60 random base positions) and in the
    tracker test's closer scene it grows from 0.30 to 0.77 mm rms. ``seed`` seeds the generator from
    :meth:`Camera.make_rng`.

    ``mesh_slices`` and ``mesh_stacks`` are the tessellation of the built-in geom
    meshes (spheres, capsules, cylinders) in the camera's OpenGL context, MuJoCo's
    ``vis.quality.numslices``/``numstacks`` (model default 28/16). They are visual
    only and applied to the camera's renderer alone; the model is left as it was.
    Tessellation is where the software renderer's time goes. 20/10 is the default, chosen by
    ``bench/bench_camera.py`` (rig model, 60 Hz paced, LP_NUM_THREADS=0, 200 frames): process CPU
    5.7 ms per frame against 6.8 ms at 28/16 (x0.84; render p50 3.5 vs 8.5 ms on a loaded host),
    tip error on the rig's path 0.64 mm rms (0.65 at 28/16), closer test scene 0.77-0.80 mm rms
    over seeds 0-2 (0.77-0.82 at 28/16). Coarser meshes cost less (12/8: 5.0 ms) but bias the
    tip's centroid with the position of the polygonal silhouette on the pixel grid: at 12/8 the
    moving hand-over's largest internal force rose to 3.30 and 2.55 N for seeds 0 and 1 (1.62
    and 1.17 N at 28/16, 1.10 and 1.55 N at 20/10), at 16/8 the closer scene's rms reached 0.90 mm,
    8/4 biases it to 1.02 mm, and 4/2 breaks the rig's accuracy (1.07 mm rms on the test grid).
    With multisampling on, aliasing no longer hides the polygonal silhouette (test scene, 4x:
    0.30 mm rms at 28/16, 0.67 mm at 12/8), so raise the detail together with ``msaa_samples``.
    ``renderer_threads`` is Mesa llvmpipe's rasteriser thread count, exported as
    ``LP_NUM_THREADS`` before the GL context is made unless the caller exported it
    (None: leave the environment alone). 0 rasterises in the calling thread: on the
    rig's 2 cores the extra threads of the default (one per core) saved no CPU (measured at 12/8:
    6.3 ms CPU with them, 5.8 ms with 0) and would compete with plant and controller.
    """

    camera_name: str = "overhead"
    width_px: int = 320
    height_px: int = 240
    noise_sigma_grey: float = 2.5
    blur_sigma_px: float = 0.6
    msaa_samples: int = 0
    mesh_slices: int = 20
    mesh_stacks: int = 10
    renderer_threads: int | None = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ConfigError(f"camera size must be positive, got {self.width_px}x{self.height_px}")
        if not self.noise_sigma_grey >= 0.0:
            raise ConfigError(f"noise_sigma_grey must be >= 0, got {self.noise_sigma_grey}")
        if not self.blur_sigma_px >= 0.0:
            raise ConfigError(f"blur_sigma_px must be >= 0, got {self.blur_sigma_px}")
        if not 0 <= self.msaa_samples <= 16:
            raise ConfigError(f"msaa_samples must be in 0..16, got {self.msaa_samples}")
        # A sphere needs at least 3 slices and 2 stacks to enclose any volume.
        if self.mesh_slices < 3 or self.mesh_stacks < 2:
            raise ConfigError(
                f"mesh detail must be at least 3 slices / 2 stacks, got {self.mesh_slices}/{self.mesh_stacks}"
            )
        if self.renderer_threads is not None and self.renderer_threads < 0:
            raise ConfigError(f"renderer_threads must be >= 0 or None, got {self.renderer_threads}")


def camera_config(run: RunConfig, **overrides: Any) -> CameraConfig:
    """The camera of run ``run``: the CameraConfig defaults, seeded with the run's seed."""
    return CameraConfig(**{"seed": run.seed, **overrides})


def camera_matrix_from_fovy(fovy_deg: float, width_px: int, height_px: int) -> np.ndarray:
    """OpenCV camera matrix (3, 3) of a MuJoCo perspective camera with vertical field of view ``fovy_deg``.

    .. math:: f = \\frac{H / 2}{\\tan(\\mathrm{fovy} / 2)}, \\quad
              c_x = \\frac{W - 1}{2}, \\quad c_y = \\frac{H - 1}{2}

    MuJoCo keeps the vertical field of view and widens the horizontal one with the
    aspect ratio, so pixels are square (``f_x = f_y``).
    """
    if not 0.0 < fovy_deg < 180.0:
        raise ConfigError(f"fovy must be in (0, 180) degrees, got {fovy_deg}")
    f_px = 0.5 * height_px / math.tan(math.radians(fovy_deg) / 2.0)
    return np.array(
        [
            [f_px, 0.0, 0.5 * (width_px - 1)],
            [0.0, f_px, 0.5 * (height_px - 1)],
            [0.0, 0.0, 1.0],
        ]
    )


NOISE_BANK_FRAMES = 8
"""Frames' worth of pixel noise drawn once per camera; each frame takes a window of it at a random offset."""


def noise_bank(sigma_grey: float, n_values: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``rint(sigma z)`` for ``n_values`` standard normal ``z`` as two uint8 arrays (n_values,): the
    positive part and the magnitude of the negative part (one of them is 0 for every value).

    Drawn from ``default_rng((seed, 1))``: deterministic for ``seed`` and independent of the
    per-frame offsets drawn from :meth:`Camera.make_rng`'s ``default_rng(seed)``. Split in two so
    that the noisy pixel is two saturating uint8 operations, ``(I + pos) - neg``, which equals
    ``clip(I + n, 0, 255)`` exactly because one of ``pos``, ``neg`` is 0.
    """
    z = np.random.default_rng((seed, 1)).standard_normal(n_values)
    n = np.clip(np.rint(sigma_grey * z), -255, 255).astype(np.int16)
    return np.maximum(n, 0).astype(np.uint8), np.maximum(-n, 0).astype(np.uint8)


class Camera:
    """Renders one named camera of ``model`` offscreen and degrades the frame like a real sensor.

    Owns a :class:`mujoco.Renderer` (an OpenGL context; create it in the thread that
    calls :meth:`capture`). Shadows, reflections and the skybox are off (a 320x240
    frame renders in ~1-2 ms with Mesa's software renderer instead of ~30 ms), and
    sites are hidden: a camera sees geoms only.

    What the render costs (rig scene, one context, LP_NUM_THREADS=0, process CPU p50 of 300
    frames on a loaded host): the whole frame 3.3 ms; nothing drawn 0.5 ms (clear, read-back,
    per-call overhead); the floor alone 1.5 ms; every geom but the floor 2.1 ms. The floor is
    not uniform (the lights' specular highlight), so it cannot become the clear colour; haze and
    post-processing flags and the plane's grid spacing change neither pixels nor cost; face
    culling off costs 1.37x. Kept: an offscreen buffer of the frame's size (0.90x) and the
    window render of :meth:`render_clean` (a 38x38 window: 0.31-0.34x of the whole frame).

    Only perspective cameras defined by ``fovy`` are supported; a camera given by
    sensor intrinsics (``sensorsize``/``focal``) or an orthographic one raises
    :class:`ConfigError`.
    """

    def __init__(self, model: mujoco.MjModel, config: CameraConfig) -> None:
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, config.camera_name)
        if cam_id < 0:
            raise ConfigError(f"model has no camera named {config.camera_name!r}")
        if int(model.cam_projection[cam_id]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE):
            raise ConfigError(f"camera {config.camera_name!r} is not a perspective camera")
        if np.any(model.cam_sensorsize[cam_id] != 0.0):
            raise ConfigError(
                f"camera {config.camera_name!r} is defined by sensor intrinsics; only fovy cameras are supported"
            )
        self._model = model
        self._config = config
        self._cam_id = int(cam_id)
        self._K = camera_matrix_from_fovy(float(model.cam_fovy[cam_id]), config.width_px, config.height_px)
        self._K.setflags(write=False)

        if config.renderer_threads is not None:
            # llvmpipe reads LP_NUM_THREADS once, when the process's first GL display is
            # initialised, so it can only be set here, before the context exists, and
            # only through the environment. A value the caller exported wins: it is
            # how a benchmark or an operator overrides the default without a code change.
            # Drivers other than Mesa llvmpipe ignore it.
            os.environ.setdefault("LP_NUM_THREADS", str(config.renderer_threads))
        # The offscreen buffer's size and multisampling and the built-in meshes' tessellation
        # are read from the model when the GL context is made; set them for this camera only
        # and leave the model as it was (the physics never reads them). A buffer of the
        # frame's size, not the model's (the rig's is 1280x960): the same pixels for 0.90x
        # the render CPU (bench/bench_camera.py --against).
        quality, offscreen = model.vis.quality, model.vis.global_
        saved = (
            int(quality.offsamples),
            int(quality.numslices),
            int(quality.numstacks),
            int(offscreen.offwidth),
            int(offscreen.offheight),
        )
        quality.offsamples = config.msaa_samples
        quality.numslices = config.mesh_slices
        quality.numstacks = config.mesh_stacks
        offscreen.offwidth, offscreen.offheight = config.width_px, config.height_px
        try:
            self._renderer = mujoco.Renderer(model, height=config.height_px, width=config.width_px)
        finally:
            (quality.offsamples, quality.numslices, quality.numstacks, offscreen.offwidth, offscreen.offheight) = saved
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0
        self._mjv_camera = mujoco.MjvCamera()
        self._mjv_camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._mjv_camera.fixedcamid = self._cam_id

        shape = (config.height_px, config.width_px, 3)
        self._clean = np.empty(shape, dtype=np.uint8)
        self._blurred = np.empty(shape, dtype=np.uint8)
        self._frame_rect = mujoco.MjrRect(0, 0, config.width_px, config.height_px)
        size = int(np.prod(shape))
        self._bank_pos, self._bank_neg = noise_bank(config.noise_sigma_grey, NOISE_BANK_FRAMES * size, config.seed)
        self._bank_offsets = (NOISE_BANK_FRAMES - 1) * size + 1
        _LOG.debug("camera %r: K=%s", config.camera_name, self._K.tolist())

    @property
    def config(self) -> CameraConfig:
        return self._config

    @property
    def camera_matrix(self) -> np.ndarray:
        """OpenCV intrinsics ``K`` (3, 3), pixels; read-only."""
        return self._K

    @property
    def dist_coeffs(self) -> np.ndarray:
        """OpenCV distortion coefficients (5,): zero, the rendered camera is an ideal pinhole."""
        return np.zeros(5)

    def make_rng(self) -> np.random.Generator:
        """A fresh noise generator seeded with ``config.seed``."""
        return np.random.default_rng(self._config.seed)

    def extrinsics(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """``(R_W_cam (3, 3), p_W_cam (3,) m)``: the OpenCV camera frame in world.

        Reads ``data.cam_xmat``/``cam_xpos``, so ``data`` must have had its kinematics
        computed (``mj_forward`` or ``mj_kinematics``). Copies, safe to keep.
        """
        R_W_mjcam = data.cam_xmat[self._cam_id].reshape(3, 3)
        R_W_cam = R_W_mjcam @ R_MJCAM_CVCAM
        p_W_cam = data.cam_xpos[self._cam_id].copy()
        return R_W_cam, p_W_cam

    @property
    def blur_reach_px(self) -> int:
        """How far (px) the blur reaches: a pixel's blurred value depends on its neighbours up to
        this far (OpenCV's kernel size for uint8 at ``blur_sigma_px``); 0 without blur."""
        sigma = self._config.blur_sigma_px
        return ((round(sigma * 6.0 + 1.0) | 1) // 2) if sigma > 0.0 else 0

    def render_clean(self, data: mujoco.MjData, window: Box | None = None) -> np.ndarray:
        """The ideal rendered frame (H, W, 3) uint8 RGB, no noise or blur; or only its ``window``
        (h, w, 3), rendered alone (the same camera, its frustum cut to the window, a viewport of
        the window's size: the same pixels as the whole frame's there, for a fraction of the cost).

        Returns an internal buffer that the next call overwrites.
        """
        self._renderer.update_scene(data, camera=self._mjv_camera, scene_option=self._option)
        if window is None:
            return self._renderer.render(out=self._clean)
        _, _, w, h = self._check_window(window)
        self._cut_frustum(window)
        rect = mujoco.MjrRect(0, 0, w, h)
        # mujoco.Renderer has no call for a part of its viewport: its own context and GL
        # context, as its render() uses them (MuJoCo 3.x-4.x).
        self._renderer._gl_context.make_current()
        mujoco.mjr_render(rect, self._renderer.scene, self._renderer._mjr_context)
        patch = np.empty((h, w, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(patch, None, rect, self._renderer._mjr_context)
        return patch[::-1]

    def _check_window(self, window: Box) -> Box:
        x0, y0, w, h = window
        if not (
            x0 >= 0
            and y0 >= 0
            and w > 0
            and h > 0
            and x0 + w <= self._config.width_px
            and y0 + h <= self._config.height_px
        ):
            raise ConfigError(
                f"window {window} is not inside the {self._config.width_px}x{self._config.height_px} image"
            )
        return window

    def _cut_frustum(self, window: Box) -> None:
        """Narrow the updated scene's camera frustum to the pixels of ``window`` (OpenGL: rows from the bottom)."""
        x0, y0, w, h = window
        width, height = self._config.width_px, self._config.height_px
        for cam in self._renderer.scene.camera:
            bottom, top = cam.frustum_bottom, cam.frustum_top
            half_w = cam.frustum_width if cam.frustum_width > 0.0 else 0.5 * (top - bottom) * width / height
            left = cam.frustum_center - half_w
            x_l, x_r = left + 2.0 * half_w * x0 / width, left + 2.0 * half_w * (x0 + w) / width
            cam.frustum_center, cam.frustum_width = 0.5 * (x_l + x_r), 0.5 * (x_r - x_l)
            cam.frustum_bottom = bottom + (top - bottom) * (height - y0 - h) / height
            cam.frustum_top = bottom + (top - bottom) * (height - y0) / height

    def capture(self, data: mujoco.MjData, rng: np.random.Generator) -> np.ndarray:
        """One camera frame of the current state of ``data``: (H, W, 3) uint8 RGB, a new array.

        Blur (if on) models defocus and is applied before the noise, which models the
        sensor: see :meth:`degrade`.
        """
        return self.degrade(self.render_clean(data), rng)

    def degrade(self, clean: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Blur and noise applied to a clean frame (H, W, 3) uint8 of this camera's size; a new array.

        The pixel value is ``clip(I + rint(sigma z), 0, 255)`` with ``z`` standard normal,
        independent per pixel and channel within a frame. The ``rint(sigma z)`` are not drawn per
        frame: :func:`noise_bank` drew ``NOISE_BANK_FRAMES`` frames' worth once, and each frame
        takes the ``H W 3`` consecutive values at an offset drawn uniformly from ``rng`` (one
        integer per frame), so consecutive frames' noise is a shifted, uncorrelated window of the
        bank (the same offset twice has probability ``1 / (7 H W 3 + 1)``). Deterministic for the
        camera's seed and the state of ``rng``. CPU per 320x240 frame, blur included
        (``bench/bench_camera.py --against 5143262``): 0.38 ms p50 for a whole frame against 1.61 ms
        for the per-frame 16-bit random table lookup it replaced, 0.14 ms for a tracking window).
        """
        cfg = self._config
        if clean.shape != self._clean.shape or clean.dtype != np.uint8:
            raise ConfigError(f"expected a {self._clean.shape} uint8 frame, got {clean.shape} {clean.dtype}")
        if cfg.blur_sigma_px > 0.0:
            clean = cv2.GaussianBlur(
                clean, (0, 0), sigmaX=cfg.blur_sigma_px, dst=self._blurred, borderType=cv2.BORDER_REPLICATE
            )
        if cfg.noise_sigma_grey == 0.0:
            return clean.copy()
        return self._add_noise(clean, self.noise_offset(rng), (0, 0, clean.shape[1], clean.shape[0]))

    def noise_offset(self, rng: np.random.Generator) -> int:
        """Draw a frame's noise offset into the bank from ``rng`` (what :meth:`degrade` draws)."""
        return int(rng.integers(self._bank_offsets))

    def degrade_window(self, clean: np.ndarray, offset: int, window: Box) -> np.ndarray:
        """:meth:`degrade` of the frame whose noise ``offset`` is given, for its ``window`` alone:
        ``clean`` (h, w, 3) uint8 is the window's clean pixels; a new array. Equal to the whole
        frame's degraded pixels except within :attr:`blur_reach_px` of a window edge that is not an
        image edge (the blur there sees beyond the window)."""
        _, _, w, h = self._check_window(window)
        if clean.shape != (h, w, 3) or clean.dtype != np.uint8:
            raise ConfigError(f"expected a {(h, w, 3)} uint8 window, got {clean.shape} {clean.dtype}")
        cfg = self._config
        if cfg.blur_sigma_px > 0.0:
            clean = cv2.GaussianBlur(clean, (0, 0), sigmaX=cfg.blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
        if cfg.noise_sigma_grey == 0.0:
            return clean.copy()
        return self._add_noise(clean, offset, window)

    def _add_noise(self, image: np.ndarray, offset: int, window: Box) -> np.ndarray:
        """``clip(image + noise)`` with the noise of ``window`` in the frame of noise ``offset``; a new array."""
        x0, y0, w, h = window
        bank = slice(offset, offset + self._clean.size)
        pos = self._bank_pos[bank].reshape(self._clean.shape)[y0 : y0 + h, x0 : x0 + w]
        neg = self._bank_neg[bank].reshape(self._clean.shape)[y0 : y0 + h, x0 : x0 + w]
        return cv2.subtract(cv2.add(image, pos), neg)

    def close(self) -> None:
        """Release the OpenGL context."""
        self._renderer.close()

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
