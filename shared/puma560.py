"""Puma 560 kinematic, inertial and drive parameters (standard Denavit-Hartenberg).

Sources (facts only; no code taken from them):

* [Corke96] P. I. Corke, "A robotics toolbox for MATLAB", IEEE Robotics & Automation
  Magazine 3(1), 1996, model ``puma560`` (standard DH, link parameters after
  [AKB86], motor inertia ``Jm``, gear ratio ``G``, motor-side viscous friction ``B``,
  Coulomb friction ``Tc``, joint limits ``qlim``).
* [AKB86] B. Armstrong, O. Khatib, J. Burdick, "The explicit dynamic model and inertial
  parameters of the PUMA 560 arm", Proc. IEEE ICRA 1986, pp. 510-518 (link masses,
  centres of mass, principal inertias, maximum joint torques).
* [CAH95] P. I. Corke, B. Armstrong-Helouvry, "A search for consensus among model
  parameters reported for the PUMA 560 robot", Proc. IEEE ICRA 1994 (gear ratios,
  armature, encoder resolution).

Frames: link ``i`` frame is the standard DH frame ``i`` (z_i is the axis of joint
``i+1``); ``T_{i-1,i} = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``. Centres of mass and
inertias are expressed in link frame ``i``. All arrays are read-only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import pi

import numpy as np
import numpy.typing as npt


def _frozen(values: npt.ArrayLike, shape: tuple[int, ...]) -> np.ndarray:
    array = np.array(values, dtype=float).reshape(shape)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class DHParams:
    """Standard DH parameters, one entry per joint: ``d_m``, ``a_m`` (m), ``alpha_rad`` (rad), shapes (6,)."""

    d_m: np.ndarray
    a_m: np.ndarray
    alpha_rad: np.ndarray


@dataclass(frozen=True)
class LinkInertia:
    """Rigid-body parameters of the six links.

    ``mass_kg`` (6,); ``r_L_com_m`` (6, 3) centre of mass in link frame i (m);
    ``I_principal_kgm2`` (6, 3) principal moments about the COM, axes parallel to link
    frame i (kg m^2) [AKB86 via Corke96].
    """

    mass_kg: np.ndarray
    r_L_com_m: np.ndarray
    I_principal_kgm2: np.ndarray


@dataclass(frozen=True)
class DriveParams:
    """Joint ranges, torque limits and joint-referred drive dynamics, shapes (6,).

    ``armature_kgm2`` = ``Jm G^2`` (reflected rotor inertia, kg m^2) and
    ``damping_Nms`` = ``B G^2`` (joint-side viscous friction, N m s/rad), from
    Corke96's motor-side ``Jm``, ``B`` and gear ratio ``G``.
    ``encoder_counts_per_motor_rev``: 250-line quadrature encoders, 1000 counts per
    motor revolution [CAH95]; the joint-side resolution is ``2 pi / (counts |G|)``.
    """

    q_min_rad: np.ndarray
    q_max_rad: np.ndarray
    tau_max_Nm: np.ndarray
    gear_ratio: np.ndarray
    motor_inertia_kgm2: np.ndarray
    motor_viscous_Nms: np.ndarray
    encoder_counts_per_motor_rev: float

    @property
    def armature_kgm2(self) -> np.ndarray:
        """Rotor inertia reflected to the joint, ``Jm G^2`` (6,), kg m^2."""
        return self.motor_inertia_kgm2 * self.gear_ratio**2

    @property
    def damping_Nms(self) -> np.ndarray:
        """Viscous friction reflected to the joint, ``B G^2`` (6,), N m s/rad."""
        return self.motor_viscous_Nms * self.gear_ratio**2

    @property
    def encoder_resolution_rad(self) -> np.ndarray:
        """Joint-side encoder quantum (6,), rad."""
        return 2.0 * pi / (self.encoder_counts_per_motor_rev * np.abs(self.gear_ratio))


@dataclass(frozen=True)
class Puma560:
    """All Puma 560 parameters used by the rig."""

    dh: DHParams = field(
        default_factory=lambda: DHParams(
            # [Corke96] / [AKB86]: a2 = 0.4318, a3 = 0.0203, d3 = 0.15005, d4 = 0.4318 m.
            d_m=_frozen([0.0, 0.0, 0.15005, 0.4318, 0.0, 0.0], (6,)),
            a_m=_frozen([0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0], (6,)),
            alpha_rad=_frozen([pi / 2, 0.0, -pi / 2, pi / 2, -pi / 2, 0.0], (6,)),
        )
    )
    links: LinkInertia = field(
        default_factory=lambda: LinkInertia(
            # [AKB86] as tabulated in [Corke96]; link 1's mass is lumped in the fixed base.
            mass_kg=_frozen([0.0, 17.4, 4.8, 0.82, 0.34, 0.09], (6,)),
            r_L_com_m=_frozen(
                [
                    [0.0, 0.0, 0.0],
                    [-0.3638, 0.006, 0.2275],
                    [-0.0203, -0.0141, 0.070],
                    [0.0, 0.019, 0.0],
                    [0.0, 0.0, 0.0],
                    [0.0, 0.0, 0.032],
                ],
                (6, 3),
            ),
            I_principal_kgm2=_frozen(
                [
                    # Only Iyy (about the joint-1 axis, y_1 = z_0) is given for link 1;
                    # it turns about that axis only, so the other two are dynamically inert.
                    [0.0, 0.35, 0.0],
                    [0.13, 0.524, 0.539],
                    [0.066, 0.086, 0.0125],
                    [1.8e-3, 1.3e-3, 1.8e-3],
                    [0.3e-3, 0.4e-3, 0.3e-3],
                    [0.15e-3, 0.15e-3, 0.04e-3],
                ],
                (6, 3),
            ),
        )
    )
    drive: DriveParams = field(
        default_factory=lambda: DriveParams(
            # [Corke96] qlim (degrees): [-160 160], [-45 225], [-225 45], [-110 170], [-100 100], [-266 266].
            q_min_rad=_frozen(np.deg2rad([-160.0, -45.0, -225.0, -110.0, -100.0, -266.0]), (6,)),
            q_max_rad=_frozen(np.deg2rad([160.0, 225.0, 45.0, 170.0, 100.0, 266.0]), (6,)),
            # [AKB86] maximum joint torques (N m), as quoted in the team brief; not re-read
            # from the original table in this session.
            tau_max_Nm=_frozen([97.6, 186.4, 89.4, 24.2, 20.1, 21.3], (6,)),
            # [Corke96] gear ratios G, motor inertia Jm (kg m^2) and motor-side viscous B (N m s/rad).
            gear_ratio=_frozen([-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686], (6,)),
            motor_inertia_kgm2=_frozen([200e-6, 200e-6, 200e-6, 33e-6, 33e-6, 33e-6], (6,)),
            motor_viscous_Nms=_frozen([1.48e-3, 0.817e-3, 1.38e-3, 71.2e-6, 82.6e-6, 36.7e-6], (6,)),
            encoder_counts_per_motor_rev=1000.0,
        )
    )


PUMA560 = Puma560()
"""The default (and only) parameter set."""
