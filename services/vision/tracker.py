"""Pendulum-tip tracker: colour blob -> sub-pixel centroid -> world xy at an assumed tip height (no I/O).

The paper (§4.3) measures the top of the pendulum with a CCD camera, "assuming that
the pendulum stay in the same height", and computes the pendulum's posture from the
tip and the base position. :class:`TipTracker` does the same with one calibrated
camera: it segments the coloured tip marker in HSV, takes the largest blob's image
moments for a sub-pixel centroid, turns the pixel into a viewing ray with
``cv2.undistortPoints`` and intersects the ray with the plane ``z = z_tip_m``.

Systematic error of the height assumption
-----------------------------------------
A pendulum of length ``2 l`` tilted by ``theta`` has its tip lower by

.. math:: \\Delta z = 2 l (1 - \\cos\\theta)

than the assumed plane. The ray through the true tip ``p`` from the camera centre
``c`` meets the plane ``z = z_tip`` at

.. math:: \\hat p = c + (p - c) \\frac{c_z - z_{tip}}{c_z - p_z},

so the horizontal estimate is pulled towards the camera's nadir by

.. math:: \\hat p_{xy} - p_{xy} = -(p_{xy} - c_{xy}) \\frac{\\Delta z}{c_z - z_{tip} + \\Delta z}.

It vanishes under the camera and grows with the tip's horizontal distance from it:
for the paper's ``2 l = 0.8`` m, ``theta = 10°`` gives ``Delta z = 12.2`` mm, and at
0.25 m from the nadir with the camera 1.3 m above the tip plane the error is 2.3 mm.
:func:`tip_drop_m` and :func:`height_assumption_error_xy` compute both. (The
horizontal tip offset itself is ``2 l sin(theta)``, which the paper's linearised
output ``r + 2 l theta`` approximates; that is the controller's business.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, overload

import cv2
import numpy as np

from shared.errors import ConfigError


@dataclass(frozen=True)
class TrackerConfig:
    """Segmentation thresholds and the geometric assumption of the tracker.

    HSV values use OpenCV's 8-bit ranges (hue 0..179, saturation and value 0..255).
    ``hue_range = (lo, hi)`` with ``lo > hi`` wraps through 0 (reds straddle it).
    The saturation and value floors are low on purpose: the marker's silhouette edge
    is an antialiased blend with the background, and cutting it at a high
    saturation keeps only the lit cap, whose centroid shifts away from the optical
    axis off-axis (over a +-0.25 m grid at 320x240: max error 0.95 mm with
    ``sat_min=100``, 0.40 mm with 50).
    ``z_tip_m`` is the assumed constant tip height in world (m), e.g. the upright
    tip's height at the initial state; it has no default. ``marker_radius_m``
    (m) gives the blob area expected at the measured range, against which
    ``quality`` is judged; a blob whose ``quality`` is below ``min_quality`` (e.g. a
    mostly occluded marker) or that touches the image border (its centroid would be
    biased) is reported as not found.
    ``window_margin_px`` is how far (px) the tracking window reaches beyond the blob's
    bounding box of the last frame, moved by its last motion (:meth:`TipTracker.step`);
    at 60 Hz the rig's tip moves a few px per frame. 0 turns windowing off (every frame
    is segmented whole).
    """

    z_tip_m: float
    hue_range: tuple[int, int] = (170, 20)
    sat_min: int = 50
    val_min: int = 40
    min_area_px: int = 12
    open_kernel_px: int = 3
    marker_radius_m: float = 0.025
    min_quality: float = 0.25
    window_margin_px: int = 12

    def __post_init__(self) -> None:
        lo, hi = self.hue_range
        if not (0 <= lo <= 179 and 0 <= hi <= 179):
            raise ConfigError(f"hue_range must lie in 0..179, got {self.hue_range}")
        if not (0 <= self.sat_min <= 255 and 0 <= self.val_min <= 255):
            raise ConfigError(f"sat_min and val_min must lie in 0..255, got {self.sat_min}, {self.val_min}")
        if self.min_area_px < 1:
            raise ConfigError(f"min_area_px must be >= 1, got {self.min_area_px}")
        if self.open_kernel_px < 0:
            raise ConfigError(f"open_kernel_px must be >= 0, got {self.open_kernel_px}")
        if not math.isfinite(self.z_tip_m):
            raise ConfigError(f"z_tip_m must be finite, got {self.z_tip_m}")
        if not self.marker_radius_m > 0.0:
            raise ConfigError(f"marker_radius_m must be positive, got {self.marker_radius_m}")
        if not 0.0 <= self.min_quality <= 1.0:
            raise ConfigError(f"min_quality must lie in [0, 1], got {self.min_quality}")
        if self.window_margin_px < 0:
            raise ConfigError(f"window_margin_px must be >= 0, got {self.window_margin_px}")


@dataclass(frozen=True)
class TipMeasurement:
    """One tracker output.

    ``pixel`` (2,) is the blob centroid ``(u, v)`` in pixels (OpenCV convention, pixel
    centres at integers); ``p_W_tip_xy`` (2,) m is the tip's world ``x, y`` at the
    assumed height. Both are NaN when ``found`` is False. ``area_px`` is the blob
    area in pixels (0 if there is none); ``quality`` in [0, 1] is
    ``min(area / expected, expected / area)`` for the marker's expected image area.
    """

    found: bool
    pixel: np.ndarray
    p_W_tip_xy: np.ndarray
    area_px: float
    quality: float


def tip_drop_m(theta_rad: float, l_m: float) -> float:
    """Height lost by the tip of a ``2 l`` long pendulum tilted by ``theta``: ``2 l (1 - cos theta)`` (m)."""
    return 2.0 * l_m * (1.0 - math.cos(theta_rad))


def height_assumption_error_xy(p_W_tip: np.ndarray, p_W_cam: np.ndarray, z_tip_m: float) -> np.ndarray:
    """Horizontal error (2,) m of back-projecting the true tip ``p_W_tip`` (3,) onto ``z = z_tip_m``.

    ``p_W_cam`` (3,) is the camera centre. Exact for an ideal pinhole at any
    orientation: ``(c + (p - c) (c_z - z_tip) / (c_z - p_z))_xy - p_xy``.
    """
    p = np.asarray(p_W_tip, dtype=float)
    c = np.asarray(p_W_cam, dtype=float)
    depth = c[2] - p[2]
    if depth == 0.0:
        raise ConfigError("the tip is at the camera's height; its ray never meets the assumed plane")
    p_hat = c + (p - c) * (c[2] - z_tip_m) / depth
    return p_hat[:2] - p[:2]


_NAN2 = np.full(2, np.nan)
_NAN2.setflags(write=False)

Box = tuple[int, int, int, int]
"""A pixel rectangle ``(x0, y0, w, h)``: columns ``x0 .. x0 + w - 1``, rows ``y0 .. y0 + h - 1``."""


class TipTracker:
    """Tracks the coloured tip marker in camera frames, in a window around where it is expected.

    ``camera_matrix`` (3, 3) px: OpenCV intrinsics; ``R_W_cam`` (3, 3), ``p_W_cam``
    (3,) m: the OpenCV camera frame (z along the optical axis, y down in the image)
    in world, as :meth:`services.vision.camera.Camera.extrinsics` gives them.
    ``dist_coeffs`` are OpenCV distortion coefficients (default zero).

    :meth:`step` segments only a window around the predicted blob once the tip has been
    found (acquired), and the whole frame to acquire it or when the window does not give
    a clean answer (re-acquire). Its result is that of :meth:`measure_full` on the same
    frame whenever the tip blob is the largest in the frame (on the rig it is the only one):
    the window's answer is kept only if it found the tip clear of the window's edge, where
    segmentation and blob are then the full frame's pixel for pixel. A larger red blob
    appearing elsewhere while the tip is tracked is not looked for.
    """

    def __init__(
        self,
        camera_matrix: np.ndarray,
        R_W_cam: np.ndarray,
        p_W_cam: np.ndarray,
        config: TrackerConfig,
        dist_coeffs: np.ndarray | None = None,
    ) -> None:
        K = np.asarray(camera_matrix, dtype=np.float64)
        R = np.asarray(R_W_cam, dtype=np.float64)
        p = np.asarray(p_W_cam, dtype=np.float64)
        if K.shape != (3, 3) or R.shape != (3, 3) or p.shape != (3,):
            raise ConfigError(f"expected K (3, 3), R_W_cam (3, 3), p_W_cam (3,); got {K.shape}, {R.shape}, {p.shape}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(R)) and np.all(np.isfinite(p))):
            raise ConfigError("camera calibration must be finite")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
            raise ConfigError("R_W_cam is not a rotation matrix")
        if not p[2] > config.z_tip_m:
            raise ConfigError(f"camera height {p[2]:.3f} m must be above the assumed tip plane {config.z_tip_m:.3f} m")
        self._K = K
        self._R_W_cam = R
        self._p_W_cam = p
        self._config = config
        self._dist = np.zeros(5) if dist_coeffs is None else np.asarray(dist_coeffs, dtype=np.float64)
        self._f_px = 0.5 * (K[0, 0] + K[1, 1])
        lo, hi = config.hue_range
        self._hue_bands = ((lo, hi),) if lo <= hi else ((lo, 179), (0, hi))
        k = config.open_kernel_px
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)) if k > 1 else None
        # Opening changes mask pixels up to k - 1 px from a window's edge (erosion, then
        # dilation, each of half-width k // 2); a blob at least this far inside is exact.
        self._edge_guard_px = max(k, 1)
        self._track: tuple[Box, float, float] | None = None
        """(blob bounding box, last motion du, dv px) of the last frame if the tip was found."""
        self._last_pixel: np.ndarray | None = None
        self.acquisitions = 0
        """Frames segmented whole (acquire or re-acquire)."""
        self.windowed = 0
        """Frames whose answer came from the window."""

    @property
    def config(self) -> TrackerConfig:
        return self._config

    def segment(self, frame_rgb: np.ndarray) -> np.ndarray:
        """Binary marker mask (H, W) uint8 in {0, 255} of an RGB frame (H, W, 3) uint8."""
        cfg = self._config
        hsv = cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2HSV)
        (h_lo, h_hi), *more_bands = self._hue_bands
        mask = cv2.inRange(hsv, (h_lo, cfg.sat_min, cfg.val_min), (h_hi, 255, 255))
        for h_lo, h_hi in more_bands:
            mask = cv2.bitwise_or(mask, cv2.inRange(hsv, (h_lo, cfg.sat_min, cfg.val_min), (h_hi, 255, 255)))
        if self._kernel is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
        return mask

    def pixel_to_world_xy(self, pixel: np.ndarray) -> np.ndarray:
        """World ``x, y`` (2,) m where the ray through ``pixel`` (2,) meets ``z = z_tip_m``; NaN if it never does."""
        uv = np.asarray(pixel, dtype=np.float64).reshape(1, 1, 2)
        xn = cv2.undistortPoints(uv, self._K, self._dist).reshape(2)
        d_W = self._R_W_cam @ np.array([xn[0], xn[1], 1.0])
        if d_W[2] >= 0.0:
            return _NAN2
        t = (self._config.z_tip_m - self._p_W_cam[2]) / d_W[2]
        return (self._p_W_cam + t * d_W)[:2]

    def reset(self) -> None:
        """Forget the tracked tip: the next :meth:`step` segments the whole frame."""
        self._track = None
        self._last_pixel = None

    def step(self, frame_rgb: np.ndarray) -> TipMeasurement:
        """Measure the tip in one RGB frame (H, W, 3) uint8: in the predicted window if the tip
        was found in the last frame and the window finds it clear of its edge, else in the whole
        frame (see the class doc)."""
        measurement = self.track_window(frame_rgb)
        return self.acquire(frame_rgb) if measurement is None else measurement

    def track_window(self, frame_rgb: np.ndarray) -> TipMeasurement | None:
        """The tip measured in the predicted window of the frame (H, W, 3) uint8 (only that window
        of it is read), or None when there is no track or the window gives no clean answer (then
        :meth:`acquire` on the whole frame). Updates the track on success."""
        self._check_frame(frame_rgb)
        window = self.predicted_window(frame_rgb.shape)
        result = None if window is None else self._measure(frame_rgb, window, self._edge_guard_px)
        if result is None:
            return None
        self.windowed += 1
        self._remember(*result)
        return result[0]

    def acquire(self, frame_rgb: np.ndarray) -> TipMeasurement:
        """The tip measured in the whole frame (H, W, 3) uint8; starts (or ends) the track."""
        self.acquisitions += 1
        measurement, box = self._measure(frame_rgb, (0, 0, frame_rgb.shape[1], frame_rgb.shape[0]), 0)
        self._remember(measurement, box)
        return measurement

    def measure_full(self, frame_rgb: np.ndarray) -> TipMeasurement:
        """Measure the tip segmenting the whole frame (H, W, 3) uint8; no state read or changed."""
        self._check_frame(frame_rgb)
        return self._measure(frame_rgb, (0, 0, frame_rgb.shape[1], frame_rgb.shape[0]), 0)[0]

    @staticmethod
    def _check_frame(frame_rgb: np.ndarray) -> None:
        if frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
            raise ConfigError(f"expected an (H, W, 3) uint8 RGB frame, got {frame_rgb.shape} {frame_rgb.dtype}")

    def predicted_window(self, shape: tuple[int, ...]) -> Box | None:
        """The window :meth:`track_window` reads in a frame of ``shape`` (H, W, 3): the last blob's
        box moved by its last motion and grown by the margin, clipped to the image; None when there
        is no track (or windowing is off)."""
        margin = self._config.window_margin_px
        if self._track is None or margin == 0:
            return None
        (x0, y0, w, h), du, dv = self._track
        left, top = max(round(x0 + du) - margin, 0), max(round(y0 + dv) - margin, 0)
        right = min(round(x0 + du) + w + margin, shape[1])
        bottom = min(round(y0 + dv) + h + margin, shape[0])
        if right - left <= 2 * self._edge_guard_px or bottom - top <= 2 * self._edge_guard_px:
            return None
        return left, top, right - left, bottom - top

    def _remember(self, measurement: TipMeasurement, box: Box | None) -> None:
        if not measurement.found or box is None:  # a found tip always has its box
            self.reset()
            return
        du, dv = (0.0, 0.0) if self._last_pixel is None else measurement.pixel - self._last_pixel
        self._track = (box, float(du), float(dv))
        self._last_pixel = measurement.pixel

    @overload
    def _measure(
        self, frame_rgb: np.ndarray, window: Box, guard_px: Literal[0]
    ) -> tuple[TipMeasurement, Box | None]: ...
    @overload
    def _measure(
        self, frame_rgb: np.ndarray, window: Box, guard_px: int
    ) -> tuple[TipMeasurement, Box | None] | None: ...
    def _measure(self, frame_rgb: np.ndarray, window: Box, guard_px: int) -> tuple[TipMeasurement, Box | None] | None:
        """Measure the tip in ``window`` of the frame: (measurement, blob box in the frame or None).

        ``guard_px`` > 0 (a tracking window): None unless the tip is found at least that far
        inside the window's edges. 0 (the whole frame): always an answer.
        """
        cfg = self._config
        wx, wy, ww, wh = window
        mask = self.segment(frame_rgb[wy : wy + wh, wx : wx + ww])
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return None if guard_px else (TipMeasurement(False, _NAN2, _NAN2, 0.0, 0.0), None)
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x0, y0, w, h, area = (int(v) for v in stats[k])
        lost = None if guard_px else (TipMeasurement(False, _NAN2, _NAN2, float(area), 0.0), None)
        if guard_px and (x0 < guard_px or y0 < guard_px or x0 + w > ww - guard_px or y0 + h > wh - guard_px):
            return None
        if area < cfg.min_area_px:
            return lost
        height_px, width_px = frame_rgb.shape[:2]
        box = (wx + x0, wy + y0, w, h)
        if box[0] == 0 or box[1] == 0 or box[0] + w == width_px or box[1] + h == height_px:
            return lost

        roi = (labels[y0 : y0 + h, x0 : x0 + w] == k).astype(np.uint8)
        m = cv2.moments(roi, binaryImage=True)
        pixel = np.array([box[0] + m["m10"] / m["m00"], box[1] + m["m01"] / m["m00"]])
        p_W_tip_xy = self.pixel_to_world_xy(pixel)
        if not np.all(np.isfinite(p_W_tip_xy)):
            return lost

        c = self._p_W_cam
        range_m = math.sqrt((p_W_tip_xy[0] - c[0]) ** 2 + (p_W_tip_xy[1] - c[1]) ** 2 + (cfg.z_tip_m - c[2]) ** 2)
        radius_px = self._f_px * cfg.marker_radius_m / range_m
        expected_px = math.pi * radius_px * radius_px
        quality = min(area / expected_px, expected_px / area)
        if quality < cfg.min_quality:
            return None if guard_px else (TipMeasurement(False, _NAN2, _NAN2, float(area), quality), None)
        return TipMeasurement(True, pixel, p_W_tip_xy, float(area), quality), box
