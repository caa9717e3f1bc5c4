"""Airframe parameters of the simulated quadrotor, SI units, in one place.

The default is an Iris-class quad (about 1.5 kg, 0.25 m arms) sized so hover needs
about 49 % of full thrust. Rotor layout and numbering follow PX4's quad X:
motor 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW
(body FRD: x forward, y right, z down).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from contracts.constants import GRAVITY_MPS2


@dataclass(frozen=True)
class Airframe:
    mass_kg: float = 1.5
    inertia_kgm2: tuple[float, float, float] = (0.029, 0.029, 0.055)  # diagonal, body FRD
    arm_length_m: float = 0.25  # hub to rotor centre
    max_thrust_per_motor_n: float = 7.5  # at normalised command 1 -> hover at 0.49
    torque_per_thrust_m: float = 0.016  # rotor drag (yaw reaction) torque per newton of thrust
    motor_time_constant_s: float = 0.02  # first-order lag from command to thrust
    # The paper's linear drag -f * v, in the world (inertial) frame as the paper writes it,
    # acting on the velocity relative to the air; N per m/s along north, east, down.
    drag_coeff_n_s_per_m: tuple[float, float, float] = (0.3, 0.3, 0.5)

    def __post_init__(self) -> None:
        positive = {
            "mass_kg": self.mass_kg,
            "arm_length_m": self.arm_length_m,
            "max_thrust_per_motor_n": self.max_thrust_per_motor_n,
            "torque_per_thrust_m": self.torque_per_thrust_m,
            "motor_time_constant_s": self.motor_time_constant_s,
        }
        for name, value in positive.items():
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"Airframe.{name} must be a finite positive number, got {value!r}")
        for name, vec in (("inertia_kgm2", self.inertia_kgm2), ("drag_coeff_n_s_per_m", self.drag_coeff_n_s_per_m)):
            arr = np.asarray(vec, dtype=float)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"Airframe.{name} must be three finite numbers, got {vec!r}")
        if min(self.inertia_kgm2) <= 0:
            raise ValueError(f"Airframe.inertia_kgm2 must be positive, got {self.inertia_kgm2!r}")
        if min(self.drag_coeff_n_s_per_m) < 0:
            raise ValueError(f"Airframe.drag_coeff_n_s_per_m must be >= 0, got {self.drag_coeff_n_s_per_m!r}")
        if 4 * self.max_thrust_per_motor_n <= self.mass_kg * GRAVITY_MPS2:
            raise ValueError(
                f"Airframe.max_thrust_per_motor_n={self.max_thrust_per_motor_n} cannot lift "
                f"mass_kg={self.mass_kg} (needs > {self.mass_kg * GRAVITY_MPS2 / 4:.3f} N per motor)")

    @property
    def weight_n(self) -> float:
        return self.mass_kg * GRAVITY_MPS2

    @property
    def hover_command(self) -> float:
        """Normalised motor command that holds hover (MPC_THR_HOVER), all motors equal."""
        return self.weight_n / (4 * self.max_thrust_per_motor_n)

    @property
    def rotor_positions_m(self) -> np.ndarray:
        """(4, 2) rotor x, y in body FRD, PX4 quad X order."""
        a = self.arm_length_m / np.sqrt(2.0)
        return np.array([[a, a], [-a, -a], [a, -a], [-a, a]])

    @property
    def rotor_yaw_sign(self) -> np.ndarray:
        """+1 for CCW rotors: their reaction torque yaws the body clockwise seen from above (+yaw in FRD)."""
        return np.array([1.0, 1.0, -1.0, -1.0])

    @property
    def allocation(self) -> np.ndarray:
        """(4, 4) map from rotor thrusts (N) to [collective thrust N, roll, pitch, yaw torque N m].

        Thrust acts along -z body, so a rotor at (x, y) gives torque (-y T, x T, 0).
        """
        xy = self.rotor_positions_m
        return np.vstack([np.ones(4), -xy[:, 1], xy[:, 0], self.torque_per_thrust_m * self.rotor_yaw_sign])


DEFAULT_AIRFRAME = Airframe()
