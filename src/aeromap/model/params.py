"""Physical parameters of a multicopter; the defaults are BRUS (thesis 4.2.4).

Departures from the thesis text, on purpose:

- Drag (eq. 4.16) is written here as the standard ``F = -1/2 rho C_D S v|v|``; the
  thesis omits the 1/2 and never gives C_D. We take C_D = 1.0 (a bluff body), i.e.
  the thesis's form with C_D = 0.5.
- Yaw torque = k x thrust with k = 0.0974 m (the text writes the ratio backwards).
- Rotor thrust limits are not in the thesis; 0..25 N per rotor (2.2x hover) is assumed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class MulticopterParams:
    """A multicopter as data (SI units, FRD body frame)."""

    mass: float = 7.0
    inertia: tuple = (0.65, 0.65, 1.33)  # kg m², principal axes = body axes
    arm: float = 0.6  # centre to motor axis (m)
    drag_area: tuple = (0.15, 0.15, 0.21)  # m², along body x, y, z
    drag_coefficient: float = 1.0
    yaw_torque_ratio: float = 0.0974  # m: yaw torque = ratio x thrust
    g: float = 9.81
    rho0: float = 1.2256  # kg/m³ at sea level, 15 °C
    density_decay: float = 1e-4  # 1/m, rho = rho0 exp(-decay h) (eq. 4.18)
    thrust_min: float = 0.0
    thrust_max: float = 25.0
    # rotor (x, y) positions in the body frame and spin sign of the yaw reaction (+1/-1),
    # coaxial Y: arm A front-left (motors 1, 2), B front-right (3, 4), C back (5, 6)
    rotor_xy: tuple = field(default=None)
    rotor_yaw_sign: tuple = (-1, 1, -1, 1, -1, 1)

    def __post_init__(self):
        if self.rotor_xy is None:
            c, s = np.cos(np.pi / 3), np.sin(np.pi / 3)
            r = self.arm
            xy = ((r * c, -r * s), (r * c, -r * s), (r * c, r * s), (r * c, r * s), (-r, 0.0), (-r, 0.0))
            object.__setattr__(self, "rotor_xy", xy)

    @property
    def inertia_matrix(self) -> np.ndarray:
        return np.diag(self.inertia)

    def mixer(self) -> np.ndarray:
        """(4, n_rotors) matrix: rotor thrusts -> [total thrust, roll, pitch, yaw torque] (N, N m).

        A thrust T at (x, y) gives torque (-T y, T x) about body x, y (eq. 4.22) and
        sign x k x T about z.
        """
        xy = np.asarray(self.rotor_xy, np.float64)
        return np.stack([np.ones(len(xy)), -xy[:, 1], xy[:, 0],
                         np.asarray(self.rotor_yaw_sign, np.float64) * self.yaw_torque_ratio])

    def hover_thrusts(self) -> np.ndarray:
        """Rotor thrusts that hold hover: total = m g, zero torque (minimum-norm solution).

        The thesis's u_e = mgR/(2R+1)... does not balance the pitch torque; with this
        geometry equal thrusts m g / 6 do.
        """
        return np.linalg.pinv(self.mixer()) @ np.array([self.mass * self.g, 0.0, 0.0, 0.0])


BRUS = MulticopterParams()
