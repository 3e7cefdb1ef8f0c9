"""The vision step: scene state in, rendered frame and tip measurement out (no I/O).

Vision keeps its own copy of the rig model and data. It receives the plant's
``qpos`` for the capture instant (a hardware camera sees the world, not the
simulator's memory), computes kinematics, renders the overhead camera with its
imperfections, and runs the tip tracker. The in-process simulation and the vision
service both call :meth:`VisionPipeline.step`, in capture order, so the camera
noise stream is the same in both.

Once the tracker has the tip, a pipeline that need not produce whole frames
(``full_frames=False``) renders and degrades only the tracker's window (grown by the
blur's reach): the same pixels there as the whole frame's (the window is rendered
with the camera's frustum cut to it; the noise is the whole frame's at those pixels),
so the tip measurement is the same as with whole frames, for about a third of the
render's CPU. The whole frame is rendered to acquire or re-acquire the tip.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from services.vision.camera import Camera, CameraConfig, camera_config
from services.vision.tracker import TipMeasurement, TipTracker, TrackerConfig
from shared import rig
from shared.config import RunConfig
from shared.model_error import nominal_rig_params, true_rig_params


@dataclass(frozen=True)
class VisionResult:
    """One captured frame (H, W, 3) uint8 and its tip measurement; ``frame`` is None when only the
    tracker's window was rendered (``full_frames=False``)."""

    frame: np.ndarray | None
    tip: TipMeasurement


def _posed(params: rig.RigParams) -> mujoco.MjData:
    """The data of rig ``params`` at its initial state, kinematics and camera poses computed (a
    calibration's rig)."""
    _, model = rig.build_rig(params)
    data = mujoco.MjData(model)
    data.qpos[:] = rig.initial_state(params, model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    return data


class VisionPipeline:
    """Camera + tracker on a private copy of the rig model. Create it in the thread that renders.

    Args:
        params: the rig's parameters (the scene to render: the true rig of a run with model error).
        camera: camera configuration (resolution, rate, imperfections, seed).
        full_frames: render the whole frame every time (a caller that publishes frames); False:
            only the tracker's window while the tip is tracked (module doc).
        calibration: the rig the tracker's calibration assumes (camera extrinsics, upright tip
            height): the nominal one (:data:`shared.rig.DEFAULT_PARAMS`); None: ``params``.
    """

    def __init__(
        self,
        params: rig.RigParams,
        camera: CameraConfig,
        full_frames: bool = False,
        calibration: rig.RigParams | None = None,
    ):
        _, self.model = rig.build_rig(params)
        self.data = mujoco.MjData(self.model)
        self.data.qpos[:] = rig.initial_state(params, self.model)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self.camera = Camera(self.model, camera)
        self._rng = self.camera.make_rng()
        cal = self.data if calibration is None or calibration is params else _posed(calibration)
        # The paper's assumption (§4.3): the tip stays at the height it has when upright.
        z_tip = float(cal.site("tip").xpos[2])
        R_W_cam, p_W_cam = self.camera.extrinsics(cal)
        self.tracker = TipTracker(self.camera.camera_matrix, R_W_cam, p_W_cam, TrackerConfig(z_tip_m=z_tip))
        self.full_frames = full_frames
        self._frame = np.zeros((camera.height_px, camera.width_px, 3), dtype=np.uint8)
        """The windows rendered (full_frames False): the tracker reads only the newest one's pixels."""
        self.frames = 0

    @classmethod
    def of_run(cls, run: RunConfig, camera: CameraConfig | None = None) -> VisionPipeline:
        """The camera of run ``run`` as every runner builds it: the scene of the run's true rig
        (:func:`shared.model_error.true_rig_params`) seen through the nominal rig's calibration
        (:func:`shared.model_error.nominal_rig_params`: a lab calibrates against its drawings, not the truth);
        ``camera`` (None: :func:`~services.vision.camera.camera_config` of the run)."""
        return cls(true_rig_params(run), camera or camera_config(run), calibration=nominal_rig_params(run))

    def step(self, qpos: np.ndarray, full_frame: bool | None = None) -> VisionResult:
        """Render the scene at joint positions ``qpos`` (nq,) and measure the tip; ``full_frame``
        (None: the pipeline's ``full_frames``) asks for the whole frame this time (a caller that
        publishes frames only while someone subscribes). The tip measurement is the same either way."""
        full = self.full_frames if full_frame is None else full_frame
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self.frames += 1
        offset = self.camera.noise_offset(self._rng)
        if not full:
            tip = self._track_window(offset)
            if tip is not None:
                return VisionResult(None, tip)
        height, width = self._frame.shape[:2]
        frame = self.camera.degrade_window(self.camera.render_clean(self.data), offset, (0, 0, width, height))
        return VisionResult(frame, self.tracker.step(frame) if full else self.tracker.acquire(frame))

    def _track_window(self, offset: int) -> TipMeasurement | None:
        """Render and degrade the tracker's predicted window (grown by the blur's reach) and track
        in it; None when there is no track or no clean answer there."""
        height, width = self._frame.shape[:2]
        window = self.tracker.predicted_window(self._frame.shape)
        if window is None:
            return None
        reach = self.camera.blur_reach_px
        x0, y0 = max(window[0] - reach, 0), max(window[1] - reach, 0)
        x1, y1 = min(window[0] + window[2] + reach, width), min(window[1] + window[3] + reach, height)
        render = (x0, y0, x1 - x0, y1 - y0)
        clean = self.camera.render_clean(self.data, render)
        self._frame[y0:y1, x0:x1] = self.camera.degrade_window(clean, offset, render)
        return self.tracker.track_window(self._frame)

    def close(self) -> None:
        self.camera.close()
