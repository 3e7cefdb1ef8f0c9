"""The scene check of the vision service: a scene state must fit the rig vision renders (no I/O).

Kept apart from :mod:`services.vision.pipeline` so that the service can check scenes from the
start without importing the camera (and with it the GL backend) outside its rendering thread.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared import rig
from shared.errors import MessageError
from shared.messages import SceneState


@dataclass(frozen=True)
class SceneCheck:
    """A :class:`~shared.messages.SceneState` checked against the rig vision renders, not only its own
    shape: ``qpos`` must have the model's ``nq`` values and ``qvel``, when sent, ``nv``. Why: the
    decoder accepts any length (the message does not know the rig), and a short ``qpos`` copied
    into the model's state raised in the render thread and stopped the camera."""

    nq: int
    nv: int

    @classmethod
    def of_rig(cls, params: rig.RigParams) -> SceneCheck:
        """The sizes of the rig model built from ``params`` (the model vision renders)."""
        _, model = rig.build_rig(params)
        return cls(nq=model.nq, nv=model.nv)

    def __call__(self, scene: SceneState) -> None:
        """Raise MessageError when ``scene`` does not fit the rig (an inbox check)."""
        if scene.qpos.shape[0] != self.nq:
            raise MessageError(f"SceneState.qpos: {scene.qpos.shape[0]} values, the rig has nq = {self.nq}")
        if scene.qvel is not None and scene.qvel.shape[0] != self.nv:
            raise MessageError(f"SceneState.qvel: {scene.qvel.shape[0]} values, the rig has nv = {self.nv}")
