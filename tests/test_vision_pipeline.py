"""The vision pipeline's window rendering: while the tip is tracked, a pipeline that need not produce
whole frames renders and degrades only the tracker's window, and its tip measurements must be those
of the whole frames bit for bit (lockstep, which publishes frames, must equal simulate, which does not).

Measured here on the rig: the window's clean pixels equal the whole frame's crop exactly; over the
path below (base Lissajous +-0.2 m, pendulum tilts up to 0.15 rad, the tip out of view now and then)
both pipelines give identical measurements on every frame.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from services.vision.camera import CameraConfig
from services.vision.pipeline import VisionPipeline
from shared import rig

pytestmark = pytest.mark.inprocess

FRAMES = 240


@pytest.fixture(scope="module")
def pipelines():
    full = VisionPipeline(rig.DEFAULT_PARAMS, CameraConfig(), full_frames=True)
    windowed = VisionPipeline(rig.DEFAULT_PARAMS, CameraConfig(), full_frames=False)
    yield full, windowed
    full.close()
    windowed.close()


def _path(model: mujoco.MjModel, q0: np.ndarray, k: int) -> np.ndarray:
    """Pose k of the path: base on a Lissajous curve, both pendulum hinges swinging, out of view at k % 97 == 50."""
    base = model.jnt_qposadr[model.joint("base").id]
    phase = 2.0 * math.pi * k / 150.0
    q = q0.copy()
    q[base : base + 2] += [0.2 * math.sin(phase), 0.2 * math.sin(1.5 * phase + 0.3)]
    q[model.jnt_qposadr[model.joint("pend_x").id]] = 0.15 * math.sin(3.0 * phase)
    q[model.jnt_qposadr[model.joint("pend_y").id]] = 0.10 * math.cos(2.0 * phase)
    if k % 97 == 50:
        q[base] += 3.0
    return q


def test_window_render_is_the_whole_frames_crop(pipelines) -> None:
    full, _ = pipelines
    camera = full.camera
    whole = camera.render_clean(full.data).copy()
    for x0, y0, w, h in [(130, 90, 60, 50), (0, 0, 40, 30), (290, 200, 30, 40)]:
        np.testing.assert_array_equal(camera.render_clean(full.data, (x0, y0, w, h)), whole[y0 : y0 + h, x0 : x0 + w])


def test_window_degrade_is_the_whole_frames_away_from_the_blur_band(pipelines) -> None:
    full, _ = pipelines
    camera, reach = full.camera, full.camera.blur_reach_px
    assert reach == 2  # sigma 0.6 px: OpenCV's 5x5 kernel
    whole_clean = camera.render_clean(full.data).copy()
    offset = camera.noise_offset(camera.make_rng())
    whole = camera.degrade_window(whole_clean, offset, (0, 0, 320, 240))
    x0, y0, w, h = 130, 90, 60, 50
    part = camera.degrade_window(whole_clean[y0 : y0 + h, x0 : x0 + w].copy(), offset, (x0, y0, w, h))
    np.testing.assert_array_equal(
        part[reach:-reach, reach:-reach], whole[y0 + reach : y0 + h - reach, x0 + reach : x0 + w - reach]
    )
    assert np.any(part != whole[y0 : y0 + h, x0 : x0 + w])  # the band does differ: the guard is needed


def test_windowed_pipeline_measures_what_the_whole_frames_do(pipelines) -> None:
    full, windowed = pipelines
    q0 = full.data.qpos.copy()
    found = 0
    for k in range(FRAMES):
        q = _path(full.model, q0, k)
        a, b = full.step(q), windowed.step(q)
        assert a.frame is not None
        assert (a.tip.found, a.tip.area_px, a.tip.quality) == (b.tip.found, b.tip.area_px, b.tip.quality), k
        np.testing.assert_array_equal(a.tip.pixel, b.tip.pixel)
        np.testing.assert_array_equal(a.tip.p_W_tip_xy, b.tip.p_W_tip_xy)
        found += a.tip.found
    assert found == FRAMES - 2  # out of view at k = 50 and 147
    # lost twice (k = 50, 147): each costs that frame's and the next frame's acquisition, plus the first
    assert windowed.tracker.acquisitions == full.tracker.acquisitions == 5
    assert windowed.tracker.windowed == FRAMES - 5
