"""The two-arm hand-over rig, built in code with ``mujoco.MjSpec`` (paper §4, Fig. 1).

Two Puma 560 arms (:mod:`shared.puma560`) face each other along the world x axis
(arm 1 at ``x = -d`` looking toward +x, arm 2 at ``x = +d`` looking toward -x). Between
them floats the pendulum's base (free joint) carrying a 2-DOF inverted pendulum.
One arm spec is built once by :func:`build_arm_spec` and attached twice with the
prefixes ``"arm1/"`` and ``"arm2/"``. The relay (:attr:`RigParams.layout` ``relay``, the paper's future
work) stands 2 to 4 arms along the base's path (+y), odd ones on the -x side and even ones on the +x
side, arms 3 and 4 holding the base's handles 1 and 2 (their own sites and welds, ``handle3``,
``grasp3``).

World frame ``W``: z up, origin on the floor midway between the arm mounts.

Names (stable; the controller and the plant rely on them):

* joints ``armK/j1`` .. ``armK/j6``, torque motors ``armK/m1`` .. ``armK/m6``
  (``ctrlrange`` = Puma 560 peak torques, N m), hand body and site ``armK/hand``
  (grasp point; site z axis points out of the hand, x axis down when grasping);
* body ``base`` with free joint ``base``; sites ``handle1`` (-x side, facing arm 1)
  and ``handle2`` (+x side); a handle site's frame is the pose the hand site must
  have to hold it (z axis from the arm horizontally into the base, x axis down);
* body ``pendulum`` on hinges ``pend_x`` (axis +y, tilts the pendulum toward +x)
  then ``pend_y`` (axis -x, toward +y); geom ``tip_marker`` and site ``tip`` at the
  tip ``2 l`` above the pivot; camera ``overhead`` looking straight down (image x =
  world +x, image up = world +y);
* weld equalities ``grasp1`` (``arm1/hand`` <-> ``base``) and ``grasp2``, inactive
  in the model; :mod:`services.plant.plant` activates them at run time.

The controller's own single-arm model (:func:`build_single_arm_model`) uses the
SAME prefixed names (``arm1/j1``, ``arm1/hand``, ...), so one name table serves both.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from math import pi

import mujoco
import numpy as np
import numpy.typing as npt
import scipy.optimize

from shared.arms import Arm, arms_of
from shared.config import PHYSICS_STEP_S
from shared.errors import ConfigError
from shared.paper import G_MPS2, PendulumParams
from shared.pendulum import SIGMA_PENDULUM
from shared.puma560 import PUMA560, Puma560
from shared.scenario import RELAY_STATION_SPACING_M

N_ARM_JOINTS = 6

DEFAULT_PENDULUM: PendulumParams = SIGMA_PENDULUM
"""Default base/pendulum: the parameters the printed Sigma of §4.2 corresponds to (shared/pendulum.py)."""

ORANGE_RED_RGBA = (1.0, 0.27, 0.0, 1.0)
"""Tip marker colour: saturated orange-red, easy to segment in HSV (hue ~ 8 deg)."""


def arm_prefix(arm: Arm) -> str:
    """Name prefix of arm ``arm``, e.g. ``"arm1/"``; ConfigError for anything but an :class:`Arm`."""
    if not isinstance(arm, Arm):
        raise ConfigError(f"arm must be an Arm, got {arm!r}")
    return f"{arm.key}/"


def joint_names(arm: Arm) -> tuple[str, ...]:
    """Joint names ``armK/j1`` .. ``armK/j6`` of arm ``arm``."""
    p = arm_prefix(arm)
    return tuple(f"{p}j{i}" for i in range(1, N_ARM_JOINTS + 1))


def actuator_names(arm: Arm) -> tuple[str, ...]:
    """Torque motor names ``armK/m1`` .. ``armK/m6`` of arm ``arm``."""
    p = arm_prefix(arm)
    return tuple(f"{p}m{i}" for i in range(1, N_ARM_JOINTS + 1))


def hand_name(arm: Arm) -> str:
    """Name of the hand body and of the hand site of arm ``arm`` (``armK/hand``)."""
    return f"{arm_prefix(arm)}hand"


def handle_name(arm: Arm) -> str:
    """Name of the handle site on the base that arm ``arm`` grasps (``handleK``)."""
    arm_prefix(arm)
    return f"handle{arm.number}"


def grasp_name(arm: Arm) -> str:
    """Name of the weld equality of arm ``arm`` (``graspK``)."""
    arm_prefix(arm)
    return f"grasp{arm.number}"


@dataclass(frozen=True)
class RigParams:
    """Geometry and physics options of the rig.

    Lengths in m, world frame. ``mount_offset_x_m`` is ``d`` (arm K's DH frame 0 sits at
    ``x = -d`` / ``+d``, ``y = 0``, ``z = shoulder_height_m``). The base's nominal centre is
    at ``(0, 0, base_height_m)``; the handles' grasp points are ``handle_offset_m`` from
    it along -x / +x; the pendulum pivot is ``pivot_height_m`` above the base centre.
    ``tool_length_m`` is the hand site's distance from the wrist centre along z_6.
    ``weld_solref``/``weld_solimp``: MuJoCo soft-constraint parameters of the grasp welds.

    Model error (:mod:`shared.model_error`; the defaults: none, the nominal rig): ``puma_by_arm``, each
    arm's own Puma 560 (None: both are ``arm``); ``camera_pos_offset_m`` (3,) m and
    ``camera_rotvec_rad`` (3,) rad, the overhead camera's pose error (world); ``handle_offsets_m``
    (2, 3) m, each handle's grasp point error in the base frame.
    """

    pendulum: PendulumParams = DEFAULT_PENDULUM
    arm: Puma560 = PUMA560
    mount_offset_x_m: float = 0.80
    shoulder_height_m: float = 0.70
    base_height_m: float = 0.50
    handle_offset_m: float = 0.07
    pivot_height_m: float = 0.02
    base_half_size_m: tuple[float, float, float] = (0.04, 0.04, 0.02)
    tool_length_m: float = 0.12
    pendulum_radius_m: float = 0.01
    tip_marker_radius_m: float = 0.025
    camera_height_m: float = 2.8
    camera_fovy_deg: float = 45.0
    timestep_s: float = PHYSICS_STEP_S
    integrator: int = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
    weld_solref: tuple[float, float] = (0.004, 1.0)
    weld_solimp: tuple[float, float, float, float, float] = (0.99, 0.999, 0.001, 0.5, 2.0)
    home_retract_m: float = 0.20
    puma_by_arm: tuple[Puma560, ...] | None = None
    camera_pos_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_rotvec_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    handle_offsets_m: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    n_arms: int = 2
    """How many arms (2 to :data:`shared.arms.MAX_ARMS`); more than 2 only in the ``relay`` layout."""
    layout: str = "facing"
    """``facing``: the paper's two arms face each other across the base, both at ``y = 0``; ``relay``:
    arm K's mount at ``y =`` :meth:`station_y_m` along the base's path (+y), odd arms on the -x side,
    even arms on the +x side (neighbours on opposite sides), each at ``x = -/+ d``."""
    station_spacing_m: float = RELAY_STATION_SPACING_M
    """``relay``: the distance along y between neighbouring arms' mounts (m)."""

    def __post_init__(self) -> None:
        arms_of(self.n_arms)
        if self.layout not in LAYOUTS:
            raise ConfigError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        if self.layout == "facing" and self.n_arms != 2:
            raise ConfigError(f"the facing layout has 2 arms, got {self.n_arms}; more arms stand in the relay layout")
        if not 0.05 <= self.station_spacing_m <= 1.0:
            raise ConfigError(f"station_spacing_m must be in [0.05, 1] m, got {self.station_spacing_m}")

    @property
    def arms(self) -> tuple[Arm, ...]:
        """The rig's arms, in row order."""
        return arms_of(self.n_arms)

    def station_y_m(self, arm: Arm) -> float:
        """The y of arm ``arm``'s mount (m): 0 in the facing layout; in the relay layout the stations
        ``station_spacing_m`` apart, centred on ``y = 0`` (under the overhead camera)."""
        if self.layout == "facing":
            return 0.0
        return (int(arm) - 0.5 * (self.n_arms - 1)) * self.station_spacing_m

    def puma(self, arm: Arm) -> Puma560:
        """Arm ``arm``'s Puma 560 parameters (``arm`` unless ``puma_by_arm`` gives each its own)."""
        arm_prefix(arm)
        if self.puma_by_arm is None or int(arm) >= len(self.puma_by_arm):
            return self.arm
        return self.puma_by_arm[arm]

    def handle_error_m(self, arm: Arm) -> np.ndarray:
        """Handle ``arm``'s grasp point error in the base frame (3,) m (zero for an arm beyond
        ``handle_offsets_m``)."""
        rows = self.handle_offsets_m
        return np.asarray(rows[arm] if int(arm) < len(rows) else (0.0, 0.0, 0.0), dtype=float)


LAYOUTS = ("facing", "relay")
"""The arm layouts of :class:`RigParams`."""


DEFAULT_PARAMS = RigParams()


def nominal_params(n_arms: int = 2, layout: str = "facing") -> RigParams:
    """The nominal rig (the drawings: no model error) with ``n_arms`` in ``layout``:
    :data:`DEFAULT_PARAMS` for the paper's two facing arms."""
    if n_arms == 2 and layout == "facing":
        return DEFAULT_PARAMS
    return replace(DEFAULT_PARAMS, n_arms=n_arms, layout=layout)


# Hand frame when grasping handle K, in the arm's mount frame (x forward toward the base,
# z up): hand z = forward, hand x = down, hand y = z cross x (= mount +y). With x down
# the grasp needs q6 near 0 rather than near pi.
_R_MOUNT_GRASP = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])

# Initial guess for the grasp IK: elbow up (elbow ~0.18 m above the shoulder), wrist bent
# (q5 ~ 1.06 rad, far from the q5 = 0 wrist singularity). Found by a multi-start search;
# with d = 0.80 m and the base at 0.50 m this is the grasp, and 0.20 m of retraction
# keeps q5 (1.49) and q3 (-3.62) inside their ranges.
_Q_GUESS_RAD = np.array([0.25, 0.44, -3.05, 0.29, 1.06, -0.14])


def _rot_quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(9))
    return q


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotvec_matrix(rotvec: npt.ArrayLike) -> np.ndarray:
    """The rotation (3, 3) of rotation vector ``rotvec`` (3,) rad (the identity for zero)."""
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.array([1.0, 0.0, 0.0]), 0.0)
    v = np.asarray(rotvec, dtype=float)
    angle = float(np.linalg.norm(v))
    if angle > 0.0:
        mujoco.mju_axisAngle2Quat(quat, v / angle, angle)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quat)
    return R.reshape(3, 3)


def side(arm: Arm) -> float:
    """The side of the base arm ``arm`` stands on: -1 (-x: arms 1, 3) or +1 (+x: arms 2, 4)."""
    arm_prefix(arm)
    return -1.0 if int(arm) % 2 == 0 else 1.0


def mount_pose(arm: Arm, params: RigParams = DEFAULT_PARAMS) -> tuple[np.ndarray, np.ndarray]:
    """World pose ``(p_W_mount (3,), R_W_mount (3, 3))`` of arm ``arm``'s DH frame 0."""
    sign = side(arm)
    p = np.array([sign * params.mount_offset_x_m, params.station_y_m(arm), params.shoulder_height_m])
    R = _rot_z(0.0 if sign < 0.0 else pi)
    return p, R


def _set_inertial(
    body: mujoco.MjsBody, mass: float, ipos: npt.ArrayLike, R_body_principal: np.ndarray, inertia: npt.ArrayLike
) -> None:
    body.explicitinertial = True
    body.mass = float(mass)
    body.ipos = np.asarray(ipos, dtype=float)
    body.iquat = _rot_quat(R_body_principal)
    body.inertia = np.asarray(inertia, dtype=float)


def _make_physical(inertia: np.ndarray) -> np.ndarray:
    """Principal moments (3,) raised, if needed, to satisfy the triangle inequality.

    The tabulated link-3 moments [0.066, 0.086, 0.0125] kg m^2 (Corke96) violate
    ``Ixx + Izz >= Iyy``, which no rigid body can, and MuJoCo rejects them. The moment
    about the joint axes (Iyy, about z_2) and the forearm-axis moment (Izz) are kept;
    the smallest other one is raised to the least physical value (0.066 -> 0.0735).
    """
    inertia = np.array(inertia, dtype=float)
    for k in range(3):
        others = [inertia[j] for j in range(3) if j != k]
        if inertia[k] > sum(others):
            j_small = [j for j in range(3) if j != k][int(np.argmin(others))]
            inertia[j_small] = inertia[k] - (sum(others) - inertia[j_small])
    return inertia


def _visual(geom: mujoco.MjsGeom, rgba: npt.ArrayLike) -> None:
    # Contacts are off for everything the arms touch: only the welds couple the bodies.
    geom.contype = 0
    geom.conaffinity = 0
    geom.rgba = np.asarray(rgba, dtype=float)


def build_arm_spec(params: RigParams = DEFAULT_PARAMS, puma: Puma560 | None = None) -> mujoco.MjSpec:
    """One Puma 560 arm in its own spec, DH frame 0 at the spec's world origin.

    Body ``link{i}`` has the frame ``i-1`` of the standard DH convention rotated by
    ``q_i`` about its z axis (joint ``j{i}``); its inertial frame is link frame ``i``
    (``Tz(d_i) Tx(a_i) Rx(alpha_i)`` from the body frame). Motor ``m{i}`` drives ``j{i}``
    with unit gear. Body and site ``hand`` sit ``tool_length_m`` along z_6 from the wrist
    centre. Names carry no prefix; :func:`build_rig` attaches with ``armK/``. ``puma``: the arm's
    parameters (None: ``params.arm``).
    """
    puma = params.arm if puma is None else puma
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.copy_during_attach = True  # the one arm spec is attached twice

    pedestal = spec.worldbody.add_body(name="pedestal")
    _visual(
        pedestal.add_geom(
            name="pedestal",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.09, params.shoulder_height_m / 2, 0],
            pos=[0, 0, -params.shoulder_height_m / 2 - 0.05],
        ),
        (0.35, 0.35, 0.4, 1),
    )

    parent = pedestal
    T_pos = np.zeros(3)
    T_rot = np.eye(3)
    colours = [(0.8, 0.8, 0.85, 1), (0.2, 0.35, 0.7, 1)]
    for i in range(N_ARM_JOINTS):
        body = parent.add_body(name=f"link{i + 1}", pos=T_pos, quat=_rot_quat(T_rot))
        body.add_joint(
            name=f"j{i + 1}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0, 0, 1],
            range=[puma.drive.q_min_rad[i], puma.drive.q_max_rad[i]],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            armature=float(puma.drive.armature_kgm2[i]),
            damping=float(puma.drive.damping_Nms[i]),
        )
        d, a, alpha = puma.dh.d_m[i], puma.dh.a_m[i], puma.dh.alpha_rad[i]
        p_link = np.array([a, 0.0, d])  # origin of link frame i in the body frame
        R_link = _rot_x(alpha)
        inertia = np.array(puma.links.I_principal_kgm2[i], dtype=float)
        mass = float(puma.links.mass_kg[i])
        if i == 0:
            # Link 1 turns about z_0 = y_1 only; its two unused moments are set to half of
            # Iyy so the inertia is physical (A + B >= C), which changes no dynamics. Its mass
            # (0 in AKB86) is a token 1 g on the joint axis, inert for the same reason.
            inertia = np.array([0.5 * inertia[1] + 1e-4, inertia[1], 0.5 * inertia[1] + 1e-4])
            mass = 1e-3
        inertia = _make_physical(inertia)
        _set_inertial(body, mass, p_link + R_link @ puma.links.r_L_com_m[i], R_link, inertia)
        colour = colours[i % 2]
        if abs(d) > 1e-6:
            _visual(
                body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.045, 0, 0], fromto=[0, 0, 0, 0, 0, d]), colour
            )
        if abs(a) > 1e-6:
            _visual(
                body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.05, 0, 0], fromto=[0, 0, d, a, 0, d]), colour
            )
        _visual(body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.05 if i < 3 else 0.035, 0, 0]), colour)
        T_pos, T_rot = p_link, R_link
        parent = body

    hand = parent.add_body(
        name="hand", pos=T_pos + T_rot @ np.array([0.0, 0.0, params.tool_length_m]), quat=_rot_quat(T_rot)
    )
    _visual(
        hand.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.015, 0.03], pos=[0, 0, -0.035]),
        (0.15, 0.15, 0.15, 1),
    )
    hand.add_site(name="hand", size=[0.008, 0, 0], rgba=[0, 1, 0, 1])

    for i in range(N_ARM_JOINTS):
        tau_max = float(puma.drive.tau_max_Nm[i])
        spec.add_actuator(
            name=f"m{i + 1}",
            target=f"j{i + 1}",
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            ctrlrange=[-tau_max, tau_max],
            ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
        )
    return spec


def _new_world_spec(params: RigParams) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.copy_during_attach = True  # deep-copy attached arm specs, so one arm spec serves twice
    spec.option.timestep = params.timestep_s
    spec.option.integrator = params.integrator
    spec.option.gravity = [0.0, 0.0, -G_MPS2]
    # Dense constraint Jacobian (nv = 20): rows of efc_J can be read directly per weld.
    spec.option.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    return spec


def _attach_arm(spec: mujoco.MjSpec, arm_spec: mujoco.MjSpec, arm: Arm, params: RigParams) -> None:
    p, R = mount_pose(arm, params)
    frame = spec.worldbody.add_frame(pos=p, quat=_rot_quat(R))
    spec.attach(arm_spec, prefix=arm_prefix(arm), frame=frame)


def handle_pose_B(arm: Arm, params: RigParams = DEFAULT_PARAMS) -> tuple[np.ndarray, np.ndarray]:
    """Pose ``(p_B_handle (3,), R_B_handle (3, 3))`` of handle ``arm`` in the base frame ``B``."""
    _, R_W_mount = mount_pose(arm, params)
    p_B = np.array([side(arm) * params.handle_offset_m, 0.0, 0.0]) + params.handle_error_m(arm)
    return p_B, R_W_mount @ _R_MOUNT_GRASP


def build_rig(params: RigParams = DEFAULT_PARAMS) -> tuple[mujoco.MjSpec, mujoco.MjModel]:
    """The full rig: floor, light, overhead camera, the arms (``params.arms``), floating base and pendulum.

    Returns the spec (kept so callers can inspect or recompile) and the compiled model.
    Welds ``grasp1``, ``grasp2``, ... are inactive; their ``eq_data`` hold the nominal grasp
    (hand site on its handle site), which the plant overwrites with the actual relative
    pose when it closes a grasp.
    """
    pend = params.pendulum
    spec = _new_world_spec(params)
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960

    floor = spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.0, 2.0, 0.05])
    floor.rgba = [0.55, 0.6, 0.55, 1.0]
    spec.worldbody.add_light(pos=[0, 0, 3.0], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    # Overhead camera: identity orientation looks along -z_W; image right = +x_W, image up = +y_W.
    spec.worldbody.add_camera(
        name="overhead",
        pos=np.array([0, 0, params.camera_height_m]) + params.camera_pos_offset_m,
        quat=_rot_quat(_rotvec_matrix(params.camera_rotvec_rad)),
        fovy=params.camera_fovy_deg,
    )

    arm_spec = build_arm_spec(params) if params.puma_by_arm is None else None
    for arm in params.arms:
        _attach_arm(spec, arm_spec or build_arm_spec(params, params.puma(arm)), arm, params)

    hx, hy, hz = params.base_half_size_m
    base = spec.worldbody.add_body(name="base", pos=[0, 0, params.base_height_m])
    base.add_freejoint(name="base")
    # A light compact block of mass M (box inertia).
    _set_inertial(
        base,
        pend.M_kg,
        [0, 0, 0],
        np.eye(3),
        pend.M_kg / 3.0 * np.array([hy**2 + hz**2, hx**2 + hz**2, hx**2 + hy**2]),
    )
    _visual(base.add_geom(name="base", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hz]), (0.9, 0.8, 0.2, 1))
    for arm in params.arms:
        p_B, R_B = handle_pose_B(arm, params)
        sign = np.sign(p_B[0])
        if int(arm) >= 2:  # the relay's arms 3 and 4 hold the handles of arms 1 and 2: no new geom
            base.add_site(name=handle_name(arm), pos=p_B, quat=_rot_quat(R_B), size=[0.006, 0, 0])
            continue
        _visual(
            base.add_geom(
                name=f"handle{arm.number}",
                type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                size=[0.012, 0.5 * (params.handle_offset_m - hx), 0],
                pos=[sign * 0.5 * (params.handle_offset_m + hx), 0, 0],
                quat=_rot_quat(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=float)),
            ),
            (0.3, 0.3, 0.3, 1),
        )
        base.add_site(name=handle_name(arm), pos=p_B, quat=_rot_quat(R_B), size=[0.006, 0, 0])

    pendulum = base.add_body(name="pendulum", pos=[0, 0, params.pivot_height_m])
    pendulum.add_joint(name="pend_x", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0])
    pendulum.add_joint(name="pend_y", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[-1, 0, 0])
    r = params.pendulum_radius_m
    axial = 0.5 * pend.m_kg * r**2  # a thin rod's axial moment; irrelevant near upright
    _set_inertial(pendulum, pend.m_kg, [0, 0, pend.l_m], np.eye(3), [pend.J_kgm2, pend.J_kgm2, axial])
    _visual(
        pendulum.add_geom(
            name="rod", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[r, 0, 0], fromto=[0, 0, 0, 0, 0, 2 * pend.l_m]
        ),
        (0.85, 0.85, 0.85, 1),
    )
    _visual(
        pendulum.add_geom(
            name="tip_marker",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[params.tip_marker_radius_m, 0, 0],
            pos=[0, 0, 2 * pend.l_m],
        ),
        ORANGE_RED_RGBA,
    )
    pendulum.add_site(name="tip", pos=[0, 0, 2 * pend.l_m], size=[0.005, 0, 0])

    for arm in params.arms:
        p_B, R_B = handle_pose_B(arm, params)
        # Nominal relative pose: hand frame == handle frame, so base-in-hand = inverse(handle-in-base).
        eq = spec.add_equality(
            name=grasp_name(arm),
            type=mujoco.mjtEq.mjEQ_WELD,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            name1=hand_name(arm),
            name2="base",
            active=False,
            solref=list(params.weld_solref),
            solimp=list(params.weld_solimp),
        )
        eq.data[0:3] = p_B  # anchor (weld point) in the base frame: the handle's grasp point
    model = spec.compile()
    for arm in params.arms:
        p_B, R_B = handle_pose_B(arm, params)
        # Nominal grasp: hand frame == handle frame, so the anchor sits at the hand origin.
        set_weld_relpose(model, grasp_name(arm), p_B, np.zeros(3), _rot_quat(R_B.T))
    return spec, model


def set_weld_relpose(
    model: mujoco.MjModel, eq_name: str, p_B_anchor: np.ndarray, p_H_anchor: np.ndarray, quat_H_B: np.ndarray
) -> None:
    """Write a weld's relative pose into ``model.eq_data`` (compiled layout, MuJoCo 3/4).

    ``p_B_anchor`` (3,): weld point in body2 (base) frame, m; ``p_H_anchor`` (3,): the same
    point in body1 (hand) frame, m; ``quat_H_B`` (4,): orientation of body2 relative to
    body1 (``q_hand^-1 q_base``). Torque scale stays 1. The weld holds the two bodies at
    exactly this relative pose.
    """
    row = model.eq_data[model.equality(eq_name).id]
    row[0:3] = p_B_anchor
    row[3:6] = p_H_anchor
    row[6:10] = quat_H_B
    row[10] = 1.0


def build_single_arm_model(arm: Arm, params: RigParams = DEFAULT_PARAMS) -> mujoco.MjModel:
    """The controller's model of arm ``arm`` alone: fixed mount at the rig's mount pose.

    Same joints, inertias, armature, damping, motors and hand site as in the rig, with
    the same prefixed names (``armK/j1`` .. ``armK/j6``, ``armK/hand``), so
    ``M_i(q)``, bias forces and the hand Jacobian match the rig's arm exactly. nq = nv = 6.
    """
    spec = _new_world_spec(params)
    _attach_arm(spec, build_arm_spec(params, params.puma(arm)), arm, params)
    return spec.compile()


def arm_qpos_adr(model: mujoco.MjModel, arm: Arm) -> np.ndarray:
    """qpos addresses (6,) of arm ``arm``'s joints in ``model``."""
    return np.array([model.jnt_qposadr[model.joint(n).id] for n in joint_names(arm)])


def arm_dof_adr(model: mujoco.MjModel, arm: Arm) -> np.ndarray:
    """dof (qvel) addresses (6,) of arm ``arm``'s joints in ``model``."""
    return np.array([model.jnt_dofadr[model.joint(n).id] for n in joint_names(arm)])


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """World-frame rotation vector (3,) rad taking ``R`` to ``R_target``.

    MuJoCo's quaternion routines: a few microseconds, cheap enough for the 3 ms controller
    path (scipy's ``Rotation`` costs ~0.2 ms there).
    """
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, (R_target @ R.T).ravel())
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def site_pose_error(
    data: mujoco.MjData, site: str, p_W_target: np.ndarray, R_W_target: np.ndarray
) -> tuple[float, float]:
    """Position (m) and orientation (rad) distance of site ``site`` from a target pose (after kinematics)."""
    s = data.site(site)
    dp = float(np.linalg.norm(s.xpos - p_W_target))
    dr = float(np.linalg.norm(rotation_error(R_W_target, s.xmat.reshape(3, 3))))
    return dp, dr


def solve_arm_ik(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    arm: Arm,
    p_W_target: np.ndarray,
    R_W_target: np.ndarray,
    q0: np.ndarray,
    tol_m: float = 1e-6,
    tol_rad: float = 1e-5,
) -> np.ndarray:
    """Joint angles (6,) rad that put site ``armK/hand`` at the world pose ``(p_W_target, R_W_target)``.

    Works on ``model`` (the rig or a single-arm model); the other joints keep the values
    in ``data.qpos``, which is not modified. Bounded least squares
    (``scipy.optimize.least_squares``) on the site pose residual from ``mj_kinematics``,
    started at ``q0`` and kept inside the joint ranges. Raises :class:`ConfigError`
    when the target is not reached within ``tol_m`` / ``tol_rad``.
    """
    scratch = mujoco.MjData(model)
    scratch.qpos[:] = data.qpos
    adr = arm_qpos_adr(model, arm)
    site_id = model.site(hand_name(arm)).id
    jnt_ids = [model.joint(n).id for n in joint_names(arm)]
    lo = model.jnt_range[jnt_ids, 0]
    hi = model.jnt_range[jnt_ids, 1]
    p_t = np.asarray(p_W_target, dtype=float)
    R_t = np.asarray(R_W_target, dtype=float)

    def residual(q: np.ndarray) -> np.ndarray:
        scratch.qpos[adr] = q
        mujoco.mj_kinematics(model, scratch)
        e_p = scratch.site_xpos[site_id] - p_t
        e_r = rotation_error(R_t, scratch.site_xmat[site_id].reshape(3, 3))
        return np.concatenate([e_p, 0.2 * e_r])  # 0.2 m per rad: balances the two parts

    q_start = np.clip(np.asarray(q0, dtype=float), lo + 1e-6, hi - 1e-6)
    sol = scipy.optimize.least_squares(residual, q_start, bounds=(lo, hi), xtol=1e-12, ftol=1e-12, gtol=1e-12)
    residual(sol.x)
    dp, dr = site_pose_error(scratch, hand_name(arm), p_t, R_t)
    if dp > tol_m or dr > tol_rad:
        raise ConfigError(f"IK for {arm.key} did not reach the target: {dp * 1e3:.3f} mm, {dr:.2e} rad off")
    return sol.x


def nominal_handle_pose_W(arm: Arm, params: RigParams = DEFAULT_PARAMS) -> tuple[np.ndarray, np.ndarray]:
    """World pose of handle ``arm`` with the base at its nominal pose (identity orientation)."""
    p_B, R_B = handle_pose_B(arm, params)
    return p_B + np.array([0.0, 0.0, params.base_height_m]), R_B


def initial_state(
    params: RigParams = DEFAULT_PARAMS,
    model: mujoco.MjModel | None = None,
    p_W_base_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    theta_rad: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Initial ``qpos`` (nq,) of the rig: arm 1's hand on handle 1, the others retracted, pendulum upright.

    Base at ``(0, 0, base_height_m) + p_W_base_offset_m`` with identity orientation; arm 2's
    hand on the handle-2 orientation but ``home_retract_m`` back along its approach axis. In the
    relay layout every arm but the first parks so in front of its own station (the base's
    nominal pose moved to the arm's station ``y``), where the base will pass.
    Both arms elbow up with the wrist bent (|q5| well away from 0). ``theta_rad`` tilts the
    pendulum (``pend_x``, ``pend_y``) as an initial disturbance.
    """
    if model is None:
        _, model = build_rig(params)
    data = mujoco.MjData(model)
    qpos = model.qpos0.copy()
    offset = np.asarray(p_W_base_offset_m, dtype=float)
    base_adr = model.jnt_qposadr[model.joint("base").id]
    qpos[base_adr : base_adr + 3] = np.array([0.0, 0.0, params.base_height_m]) + offset
    qpos[base_adr + 3 : base_adr + 7] = [1.0, 0.0, 0.0, 0.0]
    qpos[model.jnt_qposadr[model.joint("pend_x").id]] = theta_rad[0]
    qpos[model.jnt_qposadr[model.joint("pend_y").id]] = theta_rad[1]
    data.qpos[:] = qpos
    for arm in params.arms:
        p_W, R_W = nominal_handle_pose_W(arm, params)
        if arm is Arm.ARM1 or params.layout == "facing":
            p_W = p_W + offset
        else:
            p_W = p_W + np.array([offset[0], params.station_y_m(arm), offset[2]])
        if arm is not Arm.ARM1:
            p_W = p_W - params.home_retract_m * R_W[:, 2]
        q = solve_arm_ik(model, data, arm, p_W, R_W, _Q_GUESS_RAD)
        qpos[arm_qpos_adr(model, arm)] = q
    return qpos
