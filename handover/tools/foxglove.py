"""The rig's 3D scene in Foxglove's well-known schemas, for recordings: ``foxglove.SceneUpdate`` (the
MuJoCo model's geoms, once a second) and ``foxglove.FrameTransforms`` (every body's pose), protobuf
encoded with the schemas of ``foxglove-schemas-protobuf`` (Foxglove's own definitions, shipped as
compiled descriptors), so a recording dropped into Foxglove shows the arms and the pendulum without setup.

Frames: ``world`` (MuJoCo's world frame, z up) and one per moving body (:func:`shared.geoms.frame_name`,
``arm1_link2``, ``base``, ``pendulum``); each body's geoms are one frame-locked entity in its frame.
Times: ``timestamp`` is the sim time. The camera is already a Foxglove ``RawImage`` /
``CompressedImage`` JSON channel of :mod:`handover.tools.mcap.schemas`.

:class:`FoxgloveScene` turns a ``qpos`` into these messages; :meth:`McapRecorder.write_scene
<handover.tools.mcap.recorder.McapRecorder.write_scene>`
puts them in a recording (``handover record`` for each ``SceneState``, ``handover
simulate --out`` for the run's per-tick ``qpos``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor import Descriptor, FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet

from shared.geoms import BodyPoser, GeomShape, frame_name, geom_shapes, posed_bodies, rig_model
from shared.rig import DEFAULT_PARAMS, RigParams

SCENE_TOPIC = "/foxglove/scene"
"""Recording-only channel (no key of the rig): ``foxglove.SceneUpdate``."""
TF_TOPIC = "/foxglove/tf"
"""Recording-only channel: ``foxglove.FrameTransforms``, parent ``world``."""
WORLD_FRAME = "world"
SCENE_REPEAT_S = 1.0
"""The geometry is written again every second of sim time, so a seek anywhere in Foxglove finds it."""
PROTOBUF = "protobuf"


_SCHEMAS: dict[str, bytes] = {}


def file_descriptor_set(desc: Descriptor) -> bytes:
    """The serialized ``FileDescriptorSet`` of ``desc``'s file and its imports (an MCAP protobuf schema)."""
    if desc.full_name in _SCHEMAS:
        return _SCHEMAS[desc.full_name]
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(desc.file)
    _SCHEMAS[desc.full_name] = fds.SerializeToString()
    return _SCHEMAS[desc.full_name]


def _pose(p: Pose, pos: np.ndarray, quat_wxyz: np.ndarray) -> None:
    p.position.x, p.position.y, p.position.z = (float(v) for v in pos)
    w, x, y, z = (float(v) for v in quat_wxyz)
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = x, y, z, w


def _color(c: Color, rgba: np.ndarray) -> None:
    c.r, c.g, c.b, c.a = (float(v) for v in np.clip(rgba, 0.0, 1.0))


def _rotate(quat_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, u = float(quat_wxyz[0]), np.asarray(quat_wxyz[1:], dtype=np.float64)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def add_primitives(entity: SceneEntity, s: GeomShape) -> None:
    """The primitives of one geom, posed in its body's frame (MuJoCo sizes: see :mod:`shared.geoms`)."""
    sx, sy, sz = (float(v) for v in s.size)
    if s.kind in ("box", "plane"):
        cube = entity.cubes.add()
        _pose(cube.pose, s.pos_B, s.quat_B)
        cube.size.x, cube.size.y, cube.size.z = 2 * sx, 2 * sy, (2 * sz if s.kind == "box" else 2e-3)
        _color(cube.color, s.rgba)
    elif s.kind in ("sphere", "ellipsoid"):
        sphere = entity.spheres.add()
        _pose(sphere.pose, s.pos_B, s.quat_B)
        sphere.size.x, sphere.size.y, sphere.size.z = (2 * sx,) * 3 if s.kind == "sphere" else (2 * sx, 2 * sy, 2 * sz)
        _color(sphere.color, s.rgba)
    elif s.kind in ("cylinder", "capsule"):
        cyl = entity.cylinders.add()
        _pose(cyl.pose, s.pos_B, s.quat_B)
        cyl.size.x, cyl.size.y, cyl.size.z = 2 * sx, 2 * sx, 2 * sy
        cyl.bottom_scale = cyl.top_scale = 1.0
        _color(cyl.color, s.rgba)
        if s.kind == "capsule":  # the two caps, at +-half length along the geom's own z
            for sign in (-1.0, 1.0):
                cap = entity.spheres.add()
                _pose(cap.pose, s.pos_B + _rotate(s.quat_B, np.array([0.0, 0.0, sign * sy])), s.quat_B)
                cap.size.x = cap.size.y = cap.size.z = 2 * sx
                _color(cap.color, s.rgba)
    else:  # mesh: one triangle list, three points per face
        tri = entity.triangles.add()
        _pose(tri.pose, s.pos_B, s.quat_B)
        vertices, faces = s.mesh()
        for face in faces:
            for v in vertices[face]:
                pt = tri.points.add()
                pt.x, pt.y, pt.z = (float(c) for c in v)
        _color(tri.color, s.rgba)


class FoxgloveScene:
    """Builds the scene messages of the rig model (:func:`shared.geoms.rig_model` of ``params``: the paper's
    two arms, or the relay's).

    :meth:`messages` ``(t_s, qpos)`` -> ``[(topic, protobuf message), ...]``: a ``SceneUpdate`` when none
    was given for :data:`SCENE_REPEAT_S`, and the ``FrameTransforms`` of every moving body.
    """

    def __init__(self, params: RigParams = DEFAULT_PARAMS) -> None:
        model = rig_model(params)
        self.shapes = geom_shapes(model)
        self.poser = BodyPoser(model, tuple(b for b in posed_bodies(self.shapes) if b != WORLD_FRAME))
        self._last_update_s: float | None = None

    def scene_update(self, t_s: float) -> SceneUpdate:
        """Every geom, one frame-locked entity per body, stamped ``t_s``."""
        update = SceneUpdate()
        entities: dict[str, SceneEntity] = {}
        for s in self.shapes:
            frame = frame_name(s.body)
            if frame not in entities:
                e = update.entities.add()
                e.timestamp.FromNanoseconds(round(t_s * 1e9))
                e.frame_id = e.id = frame
                e.frame_locked = True
                entities[frame] = e
            add_primitives(entities[frame], s)
        return update

    def transforms(self, t_s: float, qpos: np.ndarray) -> FrameTransforms:
        """``world`` -> body for every moving body at ``qpos`` (nq,), stamped ``t_s``."""
        p_W, q_W = self.poser(qpos)
        out = FrameTransforms()
        ns = round(t_s * 1e9)
        for body, p, q in zip(self.poser.bodies, p_W, q_W):
            tf = out.transforms.add()
            tf.timestamp.FromNanoseconds(ns)
            tf.parent_frame_id, tf.child_frame_id = WORLD_FRAME, frame_name(body)
            tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in p)
            w, x, y, z = (float(v) for v in q)
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = x, y, z, w
        return out

    def messages(self, t_s: float, qpos: np.ndarray) -> list[tuple[str, Any]]:
        out: list[tuple[str, Any]] = []
        if self._last_update_s is None or t_s - self._last_update_s >= SCENE_REPEAT_S or t_s < self._last_update_s:
            out.append((SCENE_TOPIC, self.scene_update(t_s)))
            self._last_update_s = t_s
        out.append((TF_TOPIC, self.transforms(t_s, qpos)))
        return out
