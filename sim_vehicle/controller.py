"""PX4-like cascaded multicopter controller for N vehicles at once (NED, body FRD).

position P -> velocity PID (+ velocity and acceleration feed-forward) -> acceleration
-> thrust vector with tilt limit and vertical priority -> attitude (PX4's tilt-priority
quaternion error) -> body-rate PID -> mixer with saturation -> motor commands.

The hover thrust (MPC_THR_HOVER) is taken from the airframe, as a tuned PX4 has it. D terms
act on measured acceleration / angular acceleration, not on the error (no setpoint kick).
Position and velocity are the vehicle's estimates (QuadFleet.pos_estimate / vel_estimate), as an
EKF's are what a real autopilot flies. With ControllerGains.shape_* set (ArduCopter), the position
loop tracks a jerk-limited path to the setpoint (kernels._shape) instead of the setpoint itself.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim_vehicle.airframe import DEFAULT_AIRFRAME, Airframe
from sim_vehicle.kernels import controller_step, limits_ok
from sim_vehicle.physics import QuadFleet

# Beyond this (m, m/s, m/s^2, rad, rad/s) a setpoint is garbage, and products of it could overflow to NaN.
SETPOINT_ABS_MAX = 1e6
# Longest a stamped setpoint is carried along its feed-forward (contracts.feedforward.carry, in
# sim_vehicle.kernels): a stream silent for longer has stalled, and its target must not run away.
STAMP_AGE_MAX_S = 0.5


@dataclass(frozen=True)
class ControllerGains:
    """Loop gains. Velocity-loop gains are in acceleration units (PX4's *_ACC params)."""
    pos_p_xy: float = 2.0  # MPC_XY_P, 1/s
    pos_p_z: float = 2.5  # MPC_Z_P, 1/s
    vel_p_xy: float = 9.0  # MPC_XY_VEL_P_ACC, 1/s
    vel_i_xy: float = 2.0  # MPC_XY_VEL_I_ACC, 1/s^2 (PX4 default 0.4 leaves a wind step ~15 s to trim out)
    vel_d_xy: float = 0.1  # MPC_XY_VEL_D_ACC, s (on measured acceleration)
    vel_p_z: float = 6.0  # MPC_Z_VEL_P_ACC, 1/s
    vel_i_z: float = 1.0  # MPC_Z_VEL_I_ACC, 1/s^2
    vel_d_z: float = 0.0  # MPC_Z_VEL_D_ACC, s
    vel_i_max: float = 3.0  # cap on each velocity integrator, m/s^2
    # Fraction of the airframe's known linear drag fed forward from the velocity setpoint
    # (0 = stock PX4, which leaves drag to the integrator and lags a moving reference).
    drag_ff: float = 1.0
    att_p: tuple[float, float, float] = (10.0, 10.0, 3.0)  # MC_ROLL_P, MC_PITCH_P, MC_YAW_P, 1/s
    # Body-rate PID in angular-acceleration units (torque = inertia * output), so the
    # same gains fit any airframe; PX4's MC_*RATE_* are in normalised torque instead.
    rate_p: tuple[float, float, float] = (30.0, 30.0, 10.0)  # 1/s
    rate_i: tuple[float, float, float] = (10.0, 10.0, 2.0)  # 1/s^2
    rate_d: tuple[float, float, float] = (0.3, 0.3, 0.0)  # s (on measured angular acceleration)
    rate_i_max: float = 5.0  # cap on each rate integrator, rad/s^2
    # MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX in rad/s. Yaw is kept to what rotor drag
    # can stop within the yaw P zone (about 4 rad/s^2 of yaw authority at hover), else turns overshoot.
    rate_max: tuple[float, float, float] = (3.8, 3.8, 1.5)
    thrust_min: float = 0.08  # MPC_THR_MIN, fraction of full collective thrust
    thrust_max: float = 0.95  # MPC_THR_MAX
    # ArduCopter's position-target shaping (kernels._shape): the loops track a path to the setpoint
    # whose acceleration is bounded (WPNAV_ACCEL, WPNAV_ACCEL_Z, m/s^2) and changes at most at the
    # jerk limit (PSC_JERK_XY, PSC_JERK_Z, m/s^3). 0 = none: the setpoint is tracked as given (PX4 offboard).
    shape_acc_xy: float = 0.0
    shape_jerk_xy: float = 0.0
    shape_acc_z: float = 0.0
    shape_jerk_z: float = 0.0

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(value)) or np.any(value < 0):
                raise ValueError(f"ControllerGains.{name} must be finite and >= 0, got {getattr(self, name)!r}")
        shaped = [self.shape_acc_xy > 0 and self.shape_jerk_xy > 0, self.shape_acc_z > 0 and self.shape_jerk_z > 0]
        if any(shaped) and not all(shaped):
            raise ValueError("ControllerGains shaping needs all of shape_acc_xy, shape_jerk_xy, shape_acc_z, "
                             "shape_jerk_z > 0, or none")
        if not 0 <= self.thrust_min < self.thrust_max <= 1:
            raise ValueError(f"ControllerGains needs 0 <= thrust_min < thrust_max <= 1, got "
                             f"{self.thrust_min!r}, {self.thrust_max!r}")


@dataclass
class FlightLimits:
    """Per-vehicle limits (n,) the autopilot edits when parameters change."""
    xy_vel_max: np.ndarray  # MPC_XY_VEL_MAX, m/s
    z_vel_max_up: np.ndarray  # MPC_Z_VEL_MAX_UP, m/s
    z_vel_max_dn: np.ndarray  # MPC_Z_VEL_MAX_DN, m/s
    tilt_max: np.ndarray  # MPC_TILTMAX_AIR, rad

    @classmethod
    def default(cls, n: int) -> "FlightLimits":
        return cls(xy_vel_max=np.full(n, 12.0), z_vel_max_up=np.full(n, 3.0),
                   z_vel_max_dn=np.full(n, 1.5), tilt_max=np.full(n, 0.35))

    _FIELDS = ("xy_vel_max", "z_vel_max_up", "z_vel_max_dn", "tilt_max")

    def arrays(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The four limits as contiguous float arrays, validated (run every control step)."""
        try:
            arrays = tuple(np.ascontiguousarray(getattr(self, name), dtype=float) for name in self._FIELDS)
            if all(a.shape == (n,) for a in arrays) and limits_ok(*arrays):
                return arrays
        except (ValueError, TypeError):
            pass
        self.validate(n)   # raises, naming the field
        return tuple(np.ascontiguousarray(getattr(self, name), dtype=float) for name in self._FIELDS)

    def validate(self, n: int) -> None:
        """Raise ValueError naming the field if a limit has the wrong shape or value."""
        for name in self._FIELDS:
            try:
                value = np.asarray(getattr(self, name), dtype=float)
            except (ValueError, TypeError):
                raise ValueError(f"FlightLimits.{name} must be a numeric array, got {getattr(self, name)!r}") from None
            if value.shape != (n,):
                raise ValueError(f"FlightLimits.{name} must have shape ({n},), got {value.shape}")
            if not np.all(np.isfinite(value)) or np.any(value <= 0):
                raise ValueError(f"FlightLimits.{name} must be finite and > 0, got {value!r}")
        if np.any(np.asarray(self.tilt_max, dtype=float) >= np.pi / 2):
            raise ValueError(f"FlightLimits.tilt_max must be below pi/2 rad, got {self.tilt_max!r}")


@dataclass(frozen=True)
class SetpointBatch:
    """NED setpoints, one row per vehicle; NaN means "not given" (PX4 type_mask semantics).

    Per axis: position given -> position control, with vel/acc on that axis as feed-forward;
    only velocity -> velocity control; only acceleration -> acceleration control; nothing ->
    hold zero velocity on that axis. yaw NaN holds the current heading; yaw_rate NaN is 0.
    """
    pos: np.ndarray = field(default_factory=lambda: np.full((1, 3), np.nan))  # m
    vel: np.ndarray = field(default_factory=lambda: np.full((1, 3), np.nan))  # m/s
    acc: np.ndarray = field(default_factory=lambda: np.full((1, 3), np.nan))  # m/s^2
    yaw: np.ndarray = field(default_factory=lambda: np.full(1, np.nan))  # rad
    yaw_rate: np.ndarray = field(default_factory=lambda: np.full(1, np.nan))  # rad/s
    # Optional (n,) sim time (s) at which pos/vel/acc were valid. When given, the controller
    # carries the position (and velocity) forward along the feed-forward until the next update,
    # so a 20-50 Hz stream does not lag by its own period. None or NaN: use as is (stock PX4).
    stamp: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = np.asarray(self.pos).shape[0] if np.ndim(self.pos) == 2 else -1
        for name, shape in (("pos", (n, 3)), ("vel", (n, 3)), ("acc", (n, 3)), ("yaw", (n,)), ("yaw_rate", (n,))):
            value = np.asarray(getattr(self, name), dtype=float)
            if n < 1 or value.shape != shape:
                raise ValueError(f"SetpointBatch.{name} must have shape {shape if n >= 1 else '(n, 3)'}, got {value.shape}")
            if np.any(np.abs(value) > SETPOINT_ABS_MAX):  # NaN compares False: "not given" passes
                raise ValueError(f"SetpointBatch.{name} has an entry that is inf or beyond "
                                 f"+-{SETPOINT_ABS_MAX:g}: {value[np.abs(value) > SETPOINT_ABS_MAX][:3]}")
            object.__setattr__(self, name, value)
        if self.stamp is not None:
            stamp = np.asarray(self.stamp, dtype=float)
            if stamp.shape != (n,) or np.any(np.isinf(stamp)):
                raise ValueError(f"SetpointBatch.stamp must be ({n},) sim times (NaN = none), got {self.stamp!r}")
            object.__setattr__(self, "stamp", stamp)

    @property
    def n(self) -> int:
        return self.pos.shape[0]

    @classmethod
    def empty(cls, n: int) -> "SetpointBatch":
        nan3 = np.full((n, 3), np.nan)
        return cls(pos=nan3, vel=nan3.copy(), acc=nan3.copy(), yaw=np.full(n, np.nan), yaw_rate=np.full(n, np.nan))

    @classmethod
    def hold(cls, pos: np.ndarray, yaw: np.ndarray) -> "SetpointBatch":
        pos = np.atleast_2d(np.asarray(pos, dtype=float))
        n = pos.shape[0]
        nan3 = np.full((n, 3), np.nan)
        return cls(pos=pos, vel=nan3, acc=nan3.copy(), yaw=np.broadcast_to(np.asarray(yaw, dtype=float), (n,)).copy(),
                   yaw_rate=np.full(n, np.nan))


class CascadedController:
    """Computes (n, 4) motor commands from fleet state and setpoints; integrators are per vehicle."""

    def __init__(self, n: int, airframe: Airframe = DEFAULT_AIRFRAME, gains: ControllerGains = ControllerGains(),
                 limits: FlightLimits | None = None) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"CascadedController n must be a positive integer, got {n!r}")
        self.n = int(n)
        self.airframe = airframe
        self.gains = gains
        self.limits = FlightLimits.default(n) if limits is None else limits
        self.limits.validate(self.n)
        g = gains
        self._kp_pos = np.array([g.pos_p_xy, g.pos_p_xy, g.pos_p_z])
        self._kp_vel = np.array([g.vel_p_xy, g.vel_p_xy, g.vel_p_z])
        self._ki_vel = np.array([g.vel_i_xy, g.vel_i_xy, g.vel_i_z])
        self._kd_vel = np.array([g.vel_d_xy, g.vel_d_xy, g.vel_d_z])
        self._drag_ff = g.drag_ff * np.asarray(airframe.drag_coeff_n_s_per_m, dtype=float) / airframe.mass_kg
        # Yaw is weighted down inside the error, so its gain is scaled back up (as PX4 does).
        self._yaw_weight = float(min(1.0, g.att_p[2] / max(g.att_p[0], g.att_p[1], 1e-9)))
        self._att_gain = np.array([g.att_p[0], g.att_p[1], g.att_p[2] / max(self._yaw_weight, 1e-9)])
        self._rate_p = np.asarray(g.rate_p, dtype=float)
        self._rate_i = np.asarray(g.rate_i, dtype=float)
        self._rate_d = np.asarray(g.rate_d, dtype=float)
        self._rate_max = np.asarray(g.rate_max, dtype=float)
        self._inertia = np.asarray(airframe.inertia_kgm2, dtype=float)
        self._t_max_total = 4 * airframe.max_thrust_per_motor_n  # N
        self._mix = np.linalg.inv(airframe.allocation)  # [T, tau] -> rotor thrusts
        self._shaping = gains.shape_jerk_xy > 0
        self._shape_acc_max = np.array([g.shape_acc_xy, g.shape_acc_z])
        self._shape_jerk_max = np.array([g.shape_jerk_xy, g.shape_jerk_z])
        # the shaped target path (position, velocity, acceleration), NED; restarted on the ground
        self.shape_pos = np.zeros((n, 3))
        self.shape_vel = np.zeros((n, 3))
        self.shape_acc = np.zeros((n, 3))
        self.vel_int = np.zeros((n, 3))  # velocity-loop integrator, m/s^2
        self.rate_int = np.zeros((n, 3))  # rate-loop integrator, rad/s^2
        self._prev_omega = np.zeros((n, 3))  # last gyro reading, for the rate D term
        self._last_t: float | None = None
        self._no_stamp = np.full(n, np.nan)
        # Outputs of the last update, for telemetry and tests.
        self.acc_sp = np.zeros((n, 3))
        self.rate_sp = np.zeros((n, 3))

    def reset(self, mask: np.ndarray) -> None:
        """Zero the integrators of the vehicles in the (n,) bool mask (e.g. on arming)."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (self.n,):
            raise ValueError(f"reset mask must have shape ({self.n},), got {mask.shape}")
        self.vel_int[mask] = 0.0
        self.rate_int[mask] = 0.0

    def update(self, t: float, fleet: QuadFleet, sp: SetpointBatch) -> np.ndarray:
        """One control step at sim time t; returns (n, 4) normalised motor commands in [0, 1].

        Per vehicle (sim_vehicle.kernels.controller_step, compiled):
        [with shaping: the setpoint replaced by the next point of a path to it whose acceleration
        and jerk are bounded, horizontally by norm, with that path's velocity and acceleration as
        feed-forward] -> position P with velocity feed-forward per axis (a stamped setpoint carried along its
        feed-forward for its age, at most STAMP_AGE_MAX_S) -> velocity setpoint clipped to the
        limits (horizontal by norm, vertical per direction) -> velocity PID with drag feed-forward
        (an axis with only acceleration given skips it) -> thrust vector with vertical priority,
        the horizontal part cut to the tilt limit and the thrust margin (PX4 ControlMath) ->
        attitude: body z opposite the thrust, heading from the yaw setpoint, PX4 AttitudeControl's
        tilt-first quaternion error with yaw weighted down -> body-rate PID (D on measured angular
        acceleration) with gyroscopic compensation -> mixer: roll/pitch keep priority over the
        collective, yaw gets the margin left. Integrators grow only where nothing saturated, and
        stay frozen on the ground (as PX4's when landed).
        """
        if fleet.n != self.n or sp.n != self.n:
            raise ValueError(f"controller has n={self.n}, got fleet n={fleet.n} and setpoint n={sp.n}")
        xy_vel_max, z_vel_max_up, z_vel_max_dn, tilt_max = self.limits.arrays(self.n)
        dt = fleet.dt if self._last_t is None or not t > self._last_t else min(t - self._last_t, 0.1)
        self._last_t = t
        g = self.gains
        has_stamp = sp.stamp is not None
        cmd = np.empty((self.n, 4))
        c = np.ascontiguousarray
        controller_step(
            dt, t, fleet.pos_estimate(), fleet.vel_estimate(), fleet.acc, fleet.quat, fleet.omega, fleet.on_ground,
            c(sp.pos), c(sp.vel), c(sp.acc), c(sp.yaw), c(sp.yaw_rate), c(sp.stamp) if has_stamp else self._no_stamp,
            has_stamp, STAMP_AGE_MAX_S,
            xy_vel_max, z_vel_max_up, z_vel_max_dn, tilt_max,
            self._shaping, self._shape_acc_max, self._shape_jerk_max, self.shape_pos, self.shape_vel, self.shape_acc,
            self._kp_pos, self._kp_vel, self._ki_vel, self._kd_vel, self._drag_ff, float(g.vel_i_max),
            self._yaw_weight, self._att_gain, self._rate_p, self._rate_i, self._rate_d, self._rate_max,
            float(g.rate_i_max), self._inertia, float(self.airframe.mass_kg),
            g.thrust_min * self._t_max_total, g.thrust_max * self._t_max_total, self._mix,
            float(self.airframe.max_thrust_per_motor_n),
            self.vel_int, self.rate_int, self._prev_omega, self.acc_sp, self.rate_sp, cmd)
        return cmd
