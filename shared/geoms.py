"""The rig's geometry from the MuJoCo model itself: one :class:`GeomShape` per visible geom, and the
world pose of every body for a ``qpos`` (no I/O, no viewer).

A viewer draws each shape once, fixed in its body's frame, and moves the body frames with
:func:`body_poses`; a Foxglove ``SceneUpdate`` does the same with frame-locked entities
(:mod:`handover.tools.foxglove`). MuJoCo conventions: ``size`` is the geom's ``size`` (half sizes for
a box, radius and half length for a capsule or cylinder, plane half extents with 0 meaning
infinite), quaternions are ``(w, x, y, z)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from shared import rig

KINDS: dict[int, str] = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): "plane",
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
    int(mujoco.mjtGeom.mjGEOM_MESH): "mesh",
}
"""The geom types drawn (height fields and SDFs are not on the rig)."""

PLANE_HALF_EXTENT_M = 1.0
"""Half extent drawn for an infinite plane (a MuJoCo plane size of 0)."""


@dataclass(frozen=True)
class GeomShape:
    """One geom in its body's frame: ``kind`` (:data:`KINDS`), ``size`` (3,) MuJoCo sizes (m),
    ``pos_B`` (3,) m and ``quat_B`` (4,) (w, x, y, z) in body ``body``, ``rgba`` (4,) in [0, 1];
    ``vertices`` (n, 3) m and ``faces`` (m, 3) for a mesh, None otherwise."""

    name: str
    body: str
    kind: str
    size: np.ndarray
    pos_B: np.ndarray
    quat_B: np.ndarray
    rgba: np.ndarray
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices (n, 3) m, faces (m, 3))`` of a mesh geom; ValueError for a geom without them."""
        if self.vertices is None or self.faces is None:
            raise ValueError(f"geom {self.name!r} ({self.kind}) has no mesh")
        return self.vertices, self.faces


def frame_name(body: str) -> str:
    """A body's name as a flat frame / entity name (``arm1/link2`` -> ``arm1_link2``; world -> ``world``)."""
    return body.replace("/", "_")


def rig_model(params: rig.RigParams = rig.DEFAULT_PARAMS) -> mujoco.MjModel:
    """The model the plant simulates and vision renders (:func:`shared.rig.build_rig`)."""
    return rig.build_rig(params)[1]


def _rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    mat = int(model.geom_matid[g])
    return np.array(model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g], dtype=np.float64)


def _mesh(model: mujoco.MjModel, g: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    m = int(model.geom_dataid[g])
    if int(model.geom_type[g]) != int(mujoco.mjtGeom.mjGEOM_MESH) or m < 0:
        return None, None
    v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
    f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
    return model.mesh_vert[v0 : v0 + nv].astype(np.float64), model.mesh_face[f0 : f0 + nf].astype(np.int64)


def geom_shapes(model: mujoco.MjModel) -> tuple[GeomShape, ...]:
    """Every visible geom of ``model`` (alpha > 0, a drawable type), in geom order; unnamed geoms are
    called ``geom<i>``."""
    out = []
    for g in range(model.ngeom):
        kind = KINDS.get(int(model.geom_type[g]))
        rgba = _rgba(model, g)
        if kind is None or rgba[3] <= 0.0:
            continue
        size = np.array(model.geom_size[g], dtype=np.float64)
        if kind == "plane":
            size[:2] = np.where(size[:2] > 0.0, size[:2], PLANE_HALF_EXTENT_M)
        vertices, faces = _mesh(model, g)
        out.append(
            GeomShape(
                name=model.geom(g).name or f"geom{g}",
                body=model.body(int(model.geom_bodyid[g])).name,
                kind=kind,
                size=size,
                pos_B=np.array(model.geom_pos[g], dtype=np.float64),
                quat_B=np.array(model.geom_quat[g], dtype=np.float64),
                rgba=rgba,
                vertices=vertices,
                faces=faces,
            )
        )
    return tuple(out)


def posed_bodies(shapes: tuple[GeomShape, ...]) -> tuple[str, ...]:
    """The bodies carrying at least one shape, in first-use order (the frames a viewer moves)."""
    return tuple(dict.fromkeys(s.body for s in shapes))


class BodyPoser:
    """World poses of named bodies for a ``qpos``: forward kinematics on a private ``MjData``.

    ``__call__(qpos)`` -> ``(p_W (n, 3) m, quat_W (n, 4) (w, x, y, z))`` for ``bodies`` in order.
    Raises ValueError for a ``qpos`` that is not the model's ``nq`` long.
    """

    def __init__(self, model: mujoco.MjModel, bodies: tuple[str, ...]) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.bodies = bodies
        self._ids = np.array([model.body(b).id for b in bodies], dtype=np.int64)

    def __call__(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(qpos, dtype=np.float64)
        if q.shape != (self.model.nq,):
            raise ValueError(f"qpos has shape {q.shape}, the rig has nq = {self.model.nq}")
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.xpos[self._ids].copy(), self.data.xquat[self._ids].copy()
