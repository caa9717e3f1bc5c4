"""6-DOF rigid-body dynamics of N quadrotors stepped together as arrays.

World frame NED (x north, y east, z down), body frame FRD, quaternion [w, x, y, z]
rotating body vectors into NED, like PX4. Each vehicle's position is in its own
local frame whose origin is on the ground (z = 0 is the ground, z > 0 is below it);
nothing couples vehicles, so row i never depends on row j.

Integration: exact first-order motor lag, semi-implicit Euler for translation and
body rates, exponential-map quaternion update; fixed step dt (250 Hz default), compiled
per vehicle in sim_vehicle.kernels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from contracts.constants import GRAVITY_MPS2
from sim_vehicle.airframe import DEFAULT_AIRFRAME, Airframe
from sim_vehicle.kernels import physics_step

_U64 = np.uint64


@dataclass(frozen=True)
class Wind:
    """Constant mean wind plus first-order Gauss-Markov gusts per axis.

    gust_length_m = 0: each vehicle has its own gust process, a deterministic function of (seed,
    vehicle index, step number), so a vehicle sees the same gusts whatever the fleet size.
    gust_length_m > 0: one gust field over space, correlated over that length (Gaussian covariance
    std^2 exp(-d^2 / 2 L^2) between points d apart, in the limit of many modes): GUST_MODES random
    Fourier modes cos(k . x + phase) with k ~ N(0, 1/L^2), each with its own Gauss-Markov
    amplitude per axis. Vehicles close together then meet nearly the same gust, vehicles far apart
    independent ones, and a vehicle flying through the field meets its changes.
    """
    mean_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)  # air velocity over ground, NED
    gust_std_mps: float = 0.0  # stationary standard deviation of each gust axis
    gust_time_constant_s: float = 2.0  # correlation time of the gusts
    gust_length_m: float = 0.0  # correlation length of the gust field (0: independent per vehicle)

    def __post_init__(self) -> None:
        mean = np.asarray(self.mean_ned_mps, dtype=float)
        if mean.shape != (3,) or not np.all(np.isfinite(mean)):
            raise ValueError(f"Wind.mean_ned_mps must be three finite numbers, got {self.mean_ned_mps!r}")
        if not (np.isfinite(self.gust_std_mps) and self.gust_std_mps >= 0):
            raise ValueError(f"Wind.gust_std_mps must be finite and >= 0, got {self.gust_std_mps!r}")
        if not (np.isfinite(self.gust_time_constant_s) and self.gust_time_constant_s > 0):
            raise ValueError(f"Wind.gust_time_constant_s must be finite and > 0, got {self.gust_time_constant_s!r}")
        if not (np.isfinite(self.gust_length_m) and self.gust_length_m >= 0):
            raise ValueError(f"Wind.gust_length_m must be finite and >= 0, got {self.gust_length_m!r}")


@dataclass(frozen=True)
class EstimatorError:
    """Error of the vehicle's own state estimate (what it believes minus the truth), as first-order
    Gauss-Markov processes per axis stepped at `update_hz` (a GNSS-fused estimate moves at its
    fusion rate): position with `time_constant_s`, velocity with `vel_time_constant_s`, the two
    independent as EKF2's are nearly (its velocity and position corrections come from separate
    GNSS measurements). The controller flies the estimate and telemetry reports it, as an EKF's; the
    physics is unaffected. Zero std (the default): the estimate is the truth.

    Deterministic in (seed, vehicle index, update number), like the gusts.
    """
    horiz_std_m: float = 0.0        # stationary standard deviation of the north and east errors
    vert_std_m: float = 0.0         # of the down error
    time_constant_s: float = 5.0    # correlation time of the position error
    vel_std_mps: float = 0.0        # of each velocity-error axis
    vel_time_constant_s: float = 1.0
    update_hz: float = 10.0

    def __post_init__(self) -> None:
        for name in ("horiz_std_m", "vert_std_m", "vel_std_mps"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"EstimatorError.{name} must be finite and >= 0, got {v!r}")
        for name in ("time_constant_s", "vel_time_constant_s", "update_hz"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"EstimatorError.{name} must be finite and > 0, got {v!r}")

    @property
    def active(self) -> bool:
        return self.horiz_std_m > 0 or self.vert_std_m > 0 or self.vel_std_mps > 0


# Key the estimator's noises and the gust field's apart from the gusts' (same seed, different streams).
_ESTIMATOR_STREAM, _ESTIMATOR_VEL_STREAM = 0x45535449, 0x45535456
_GUST_FIELD_STREAM = 0x47555354
# Fourier modes of a correlated gust field: the covariance at 0 is exact, elsewhere within
# ~1/sqrt(GUST_MODES) of the Gaussian
GUST_MODES = 64


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """Counter-based hash (uint64 arrays, wrapping arithmetic): stateless, vectorised randomness."""
    x = x + _U64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> _U64(27))) * _U64(0x94D049BB133111EB)
    return x ^ (x >> _U64(31))


def _normal_noise(seed: int, vehicle: np.ndarray, step: int) -> np.ndarray:
    """(n, 3) standard normals keyed by (seed, vehicle, step, axis), via Box-Muller."""
    with np.errstate(over="ignore"):
        base = _splitmix64(np.uint64(seed) * _U64(0xD1B54A32D192ED03) + _U64(step))
        key = base + vehicle.astype(np.uint64)[:, None] * _U64(0x9E3779B97F4A7C15) * _U64(7) \
            + np.arange(6, dtype=np.uint64)[None, :]
        bits = _splitmix64(key)
    u = ((bits >> _U64(11)).astype(float) + 0.5) / 2.0 ** 53  # (0, 1), never 0
    r = np.sqrt(-2.0 * np.log(u[:, :3]))
    return r * np.cos(2 * np.pi * u[:, 3:])


_SPREAD_STREAM = 0x53505244


def airframe_spread(seed: int, vehicle: np.ndarray, fraction: float) -> np.ndarray:
    """(n, 3) factors on each vehicle's mass, drag and rotor thrust, uniform in [1 - f, 1 + f],
    keyed by (seed, vehicle index): the same vehicle gets the same airframe in --fast and in any
    sim-vehicle process (its index counted from the fleet's first vehicle)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"airframe spread must be in [0, 1), got {fraction!r}")
    with np.errstate(over="ignore"):
        key = (_splitmix64(np.uint64(seed) ^ _U64(_SPREAD_STREAM))
               + np.asarray(vehicle).astype(np.uint64)[:, None] * _U64(0x9E3779B97F4A7C15) + np.arange(3, dtype=np.uint64))
        bits = _splitmix64(key)
    u = ((bits >> _U64(11)).astype(float) + 0.5) / 2.0 ** 53
    return 1.0 + fraction * (2.0 * u - 1.0)


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(n, 4) [w, x, y, z] -> (n, 3, 3) rotation matrices body -> world."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quat_from_euler(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (rad) -> (n, 4) quaternions [w, x, y, z]."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    q = np.empty(np.shape(cr) + (4,))
    q[..., 0] = cr * cp * cy + sr * sp * sy
    q[..., 1] = sr * cp * cy - cr * sp * sy
    q[..., 2] = cr * sp * cy + sr * cp * sy
    q[..., 3] = cr * cp * sy - sr * sp * cy
    return q


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions -> (n, 3) roll, pitch, yaw (ZYX, rad)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


class QuadFleet:
    """N independent quadrotors; state is public, mutable numpy arrays (one row per vehicle).

    step() updates the state arrays in place, so references to fleet.pos etc. stay live.
    motor_health scales each rotor's thrust (1 healthy, 0 failed) for fault injection.
    """

    def __init__(self, n: int, airframe: Airframe = DEFAULT_AIRFRAME, dt: float = 1 / 250,
                 wind: Wind = Wind(), seed: int = 0, estimator: EstimatorError = EstimatorError(),
                 origin_ned: np.ndarray | None = None, spread: np.ndarray | None = None) -> None:
        """origin_ned: (n, 3) where each vehicle's local frame (its state's origin) lies in a frame
        common to the fleet, and to other processes given the same seed: where the gust field is
        read (default: all at one point, as if the fleet shared one frame).
        spread: (n, 3) each vehicle's factors on the airframe's mass, drag and rotor thrust
        (airframe_spread; default all 1): the vehicles differ, their controllers fly the nominal."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"QuadFleet n must be a positive integer, got {n!r}")
        if not (np.isfinite(dt) and 0 < dt <= 0.02):
            raise ValueError(f"QuadFleet dt must be in (0, 0.02] s, got {dt!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"QuadFleet seed must be a non-negative integer, got {seed!r}")
        self.n = int(n)
        self.airframe = airframe
        self.dt = float(dt)
        self.wind = wind
        self.seed = int(seed)
        self.step_count = 0
        self.t = 0.0
        self.pos = np.zeros((n, 3))
        self.vel = np.zeros((n, 3))
        self.quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self.omega = np.zeros((n, 3))
        self.motor = np.zeros((n, 4))
        self.motor_health = np.ones((n, 4))
        self.on_ground = np.ones(n, dtype=bool)
        # Per-vehicle so a fault injector can change one vehicle's wind.
        self.wind_mean_ned = np.tile(np.asarray(wind.mean_ned_mps, dtype=float), (n, 1))
        self.gust_ned = np.zeros((n, 3))
        self.acc = np.zeros((n, 3))  # NED acceleration over the last step, m/s^2
        self._inertia = np.asarray(airframe.inertia_kgm2, dtype=float)
        factors = np.ones((n, 3)) if spread is None else np.asarray(spread, dtype=float).reshape(n, 3)
        if not np.all(np.isfinite(factors) & (factors > 0)):
            raise ValueError("QuadFleet spread factors must be finite and > 0")
        self.mass_kg = airframe.mass_kg * factors[:, 0]                                  # (n,)
        self._drag = np.ascontiguousarray(np.asarray(airframe.drag_coeff_n_s_per_m, dtype=float) * factors[:, 1:2])
        self.max_thrust_n = airframe.max_thrust_per_motor_n * factors[:, 2]               # (n,) per rotor
        self._alloc = airframe.allocation  # (4, 4): thrusts -> [T, tau_x, tau_y, tau_z]
        self._lag = 1.0 - np.exp(-self.dt / airframe.motor_time_constant_s)
        self._gust_phi = np.exp(-self.dt / wind.gust_time_constant_s)
        self._origin_ned = np.zeros((n, 3)) if origin_ned is None else np.asarray(origin_ned, dtype=float).reshape(n, 3)
        if wind.gust_length_m > 0:   # the field's modes: wavevectors and phases from the seed alone
            rng = np.random.default_rng([self.seed, _GUST_FIELD_STREAM])
            self._gust_k = rng.normal(0.0, 1.0 / wind.gust_length_m, (GUST_MODES, 3))
            self._gust_phase = rng.uniform(0.0, 2 * np.pi, GUST_MODES)
            self._gust_amp = np.zeros((GUST_MODES, 3))      # unit Gauss-Markov amplitude per mode and axis
            self._mode_ids = np.arange(GUST_MODES)
        self._vehicle_ids = np.arange(n)
        self.estimator = estimator
        self.est_err = np.zeros((n, 3))       # position estimate minus true position, NED m
        self.est_vel_err = np.zeros((n, 3))   # velocity estimate minus true velocity, NED m/s
        self._est_every = max(1, round(1.0 / (estimator.update_hz * self.dt)))
        est_dt = self._est_every * self.dt
        self._est_phi = np.exp(-est_dt / estimator.time_constant_s)
        self._est_vel_phi = np.exp(-est_dt / estimator.vel_time_constant_s)
        self._est_std = np.array([estimator.horiz_std_m, estimator.horiz_std_m, estimator.vert_std_m])

    def pos_estimate(self) -> np.ndarray:
        """(n, 3) where each vehicle believes it is (NED): the truth plus its estimator's error."""
        return self.pos + self.est_err if self.estimator.active else self.pos

    def vel_estimate(self) -> np.ndarray:
        """(n, 3) the velocity each vehicle believes it has (NED)."""
        return self.vel + self.est_vel_err if self.estimator.active else self.vel

    @property
    def air_velocity_ned(self) -> np.ndarray:
        """(n, 3) wind velocity at each vehicle (mean + gust), NED m/s."""
        return self.wind_mean_ned + self.gust_ned

    def rotation(self) -> np.ndarray:
        """(n, 3, 3) body FRD -> NED."""
        return quat_to_rotmat(self.quat)

    def euler(self) -> np.ndarray:
        """(n, 3) roll, pitch, yaw in rad (ZYX, NED)."""
        return quat_to_euler(self.quat)

    def tilt(self) -> np.ndarray:
        """(n,) angle between body z and the vertical, rad."""
        q = self.quat
        cos_tilt = 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2)  # R[2, 2]
        return np.arccos(np.clip(cos_tilt, -1.0, 1.0))

    def thrust_n(self) -> np.ndarray:
        """(n, 4) rotor thrusts now, N (lagged motor state times health)."""
        return self.motor * self.motor_health * self.max_thrust_n[:, None]

    def specific_force(self) -> np.ndarray:
        """(n, 3) non-gravitational acceleration in NED (what an accelerometer reads, rotated)."""
        return self.acc - np.array([0.0, 0.0, GRAVITY_MPS2])

    def step(self, motor_cmd: np.ndarray) -> None:
        """Advance every vehicle by dt with normalised motor commands (n, 4), clipped to [0, 1]
        (NaN: motor off, it would poison the state for good).

        Per vehicle (sim_vehicle.kernels.physics_step, compiled): exact first-order motor lag;
        thrust along -z body plus linear drag on the velocity relative to the air; semi-implicit
        Euler for velocity, position and body rates (with the gyroscopic term); exponential-map
        quaternion update. On the ground (z >= 0) a vehicle neither sinks, slides nor tips over.
        """
        cmd = np.asarray(motor_cmd, dtype=float)
        if cmd.shape != (self.n, 4):
            raise ValueError(f"motor_cmd must have shape ({self.n}, 4), got {cmd.shape}")
        if self.wind.gust_std_mps > 0 and self.wind.gust_length_m > 0:
            noise = _normal_noise(self.seed ^ _GUST_FIELD_STREAM, self._mode_ids, self.step_count)
            self._gust_amp *= self._gust_phi
            self._gust_amp += np.sqrt(1 - self._gust_phi ** 2) * noise
            basis = np.cos((self.pos + self._origin_ned) @ self._gust_k.T + self._gust_phase)   # (n, modes)
            # sqrt(2 / modes): each mode's cos has mean square 1/2 over the random phase
            self.gust_ned[:] = self.wind.gust_std_mps * np.sqrt(2.0 / GUST_MODES) * (basis @ self._gust_amp)
        elif self.wind.gust_std_mps > 0:
            noise = _normal_noise(self.seed, self._vehicle_ids, self.step_count)
            self.gust_ned *= self._gust_phi
            self.gust_ned += self.wind.gust_std_mps * np.sqrt(1 - self._gust_phi ** 2) * noise
        if self.estimator.active and self.step_count % self._est_every == 0:
            k = self.step_count // self._est_every
            self.est_err *= self._est_phi
            self.est_err += self._est_std * np.sqrt(1 - self._est_phi ** 2) * _normal_noise(
                self.seed ^ _ESTIMATOR_STREAM, self._vehicle_ids, k)
            self.est_vel_err *= self._est_vel_phi
            self.est_vel_err += self.estimator.vel_std_mps * np.sqrt(1 - self._est_vel_phi ** 2) * _normal_noise(
                self.seed ^ _ESTIMATOR_VEL_STREAM, self._vehicle_ids, k)
        physics_step(np.ascontiguousarray(cmd), self.pos, self.vel, self.quat, self.omega, self.motor,
                     self.motor_health, self.air_velocity_ned, self.acc, self.on_ground,
                     self._lag, self._alloc, self._inertia, self._drag, self.mass_kg, self.max_thrust_n, self.dt)
        self.step_count += 1
        self.t = self.step_count * self.dt
