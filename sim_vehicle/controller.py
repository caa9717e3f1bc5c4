"""PX4-like cascaded multicopter controller for N vehicles at once (NED, body FRD).

position P -> velocity PID (+ velocity and acceleration feed-forward) -> acceleration
-> thrust vector with tilt limit and vertical priority -> attitude (PX4's tilt-priority
quaternion error) -> body-rate PID -> mixer with saturation -> motor commands.

The hover thrust (MPC_THR_HOVER) is taken from the airframe, as a tuned PX4 has it. D terms
act on measured acceleration / angular acceleration, not on the error (no setpoint kick).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim_vehicle.airframe import DEFAULT_AIRFRAME, GRAVITY_MPS2, Airframe
from sim_vehicle.physics import QuadFleet, cross3, quat_conj, quat_from_euler, quat_mul

_E3 = np.array([0.0, 0.0, 1.0])
# Beyond this (m, m/s, m/s^2, rad, rad/s) a setpoint is garbage, and products of it could overflow to NaN.
SETPOINT_ABS_MAX = 1e6
STAMP_AGE_MAX_S = 0.5  # longest a stamped setpoint is carried forward along its feed-forward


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

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(value)) or np.any(value < 0):
                raise ValueError(f"ControllerGains.{name} must be finite and >= 0, got {getattr(self, name)!r}")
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

    def validate(self, n: int) -> None:
        """Raise ValueError naming the field if a limit has the wrong shape or value."""
        try:  # fast path, run every control step
            arr = np.array([getattr(self, name) for name in self._FIELDS], dtype=float)
            if arr.shape == (4, n) and np.all(arr > 0) and np.all(arr[:3] < np.inf) and np.all(arr[3] < np.pi / 2):
                return
        except (ValueError, TypeError):
            pass
        for name in self._FIELDS:
            try:
                value = np.asarray(getattr(self, name), dtype=float)
            except (ValueError, TypeError):
                raise ValueError(f"FlightLimits.{name} must be a numeric array, got {getattr(self, name)!r}") from None
            if value.shape != (n,):
                raise ValueError(f"FlightLimits.{name} must have shape ({n},), got {value.shape}")
            if not np.all(np.isfinite(value)) or np.any(value <= 0):
                raise ValueError(f"FlightLimits.{name} must be finite and > 0, got {value!r}")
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


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.sqrt(np.einsum("ni,ni->n", v, v)), 1e-12)[:, None]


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
        self._yaw_weight = min(1.0, g.att_p[2] / max(g.att_p[0], g.att_p[1], 1e-9))
        self._att_gain = np.array([g.att_p[0], g.att_p[1], g.att_p[2] / max(self._yaw_weight, 1e-9)])
        self._rate_p = np.asarray(g.rate_p, dtype=float)
        self._rate_i = np.asarray(g.rate_i, dtype=float)
        self._rate_d = np.asarray(g.rate_d, dtype=float)
        self._rate_max = np.asarray(g.rate_max, dtype=float)
        self._inertia = np.asarray(airframe.inertia_kgm2, dtype=float)
        self._t_max_total = 4 * airframe.max_thrust_per_motor_n  # N
        self._mix = np.linalg.inv(airframe.allocation)  # [T, tau] -> rotor thrusts
        self.vel_int = np.zeros((n, 3))  # velocity-loop integrator, m/s^2
        self.rate_int = np.zeros((n, 3))  # rate-loop integrator, rad/s^2
        self._prev_omega = np.zeros((n, 3))  # last gyro reading, for the rate D term
        self._last_t: float | None = None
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
        """One control step at sim time t; returns (n, 4) normalised motor commands in [0, 1]."""
        if fleet.n != self.n or sp.n != self.n:
            raise ValueError(f"controller has n={self.n}, got fleet n={fleet.n} and setpoint n={sp.n}")
        self.limits.validate(self.n)
        dt = fleet.dt if self._last_t is None or not t > self._last_t else min(t - self._last_t, 0.1)
        self._last_t = t
        lim = self.limits
        airborne = ~fleet.on_ground[:, None]  # integrators stay frozen on the ground, as PX4's when landed

        # Position P with velocity feed-forward, per axis (NaN = not given).
        pos_given = ~np.isnan(sp.pos)
        vel_given = ~np.isnan(sp.vel)
        acc_given = ~np.isnan(sp.acc)
        vel_ff = np.where(vel_given, sp.vel, 0.0)
        acc_ff = np.where(acc_given, sp.acc, 0.0)
        pos_sp = np.where(pos_given, sp.pos, 0.0)
        if sp.stamp is not None:
            # Setpoint age, capped so a stale stream cannot run the target away.
            age = np.minimum(np.maximum(np.nan_to_num(t - sp.stamp, nan=0.0), 0.0), STAMP_AGE_MAX_S)[:, None]
            pos_sp = pos_sp + (vel_ff + 0.5 * acc_ff * age) * age
            vel_ff = np.where(vel_given, vel_ff + acc_ff * age, 0.0)
        vel_sp = np.where(pos_given, self._kp_pos * (pos_sp - fleet.pos) + vel_ff, vel_ff)
        # Clip to the limits: horizontal by norm (direction kept), vertical per direction.
        xy_speed = np.hypot(vel_sp[:, 0], vel_sp[:, 1])
        vel_sp[:, :2] *= (np.minimum(1.0, lim.xy_vel_max / np.maximum(xy_speed, 1e-12)))[:, None]
        vel_sp[:, 2] = np.minimum(np.maximum(vel_sp[:, 2], -lim.z_vel_max_up), lim.z_vel_max_dn)

        # Velocity PID; an axis with only acceleration given skips it.
        vel_ctrl = pos_given | vel_given | ~acc_given
        vel_err = vel_sp - fleet.vel
        acc_sp = np.where(vel_ctrl, self._kp_vel * vel_err + self.vel_int - self._kd_vel * fleet.acc
                          + self._drag_ff * vel_sp, 0.0) + acc_ff

        thrust_vec, saturated = self._thrust_vector(acc_sp, lim.tilt_max)
        # Anti-windup: integrate only where the thrust vector was not limited.
        grow = vel_ctrl & airborne & ~saturated
        i_max = self.gains.vel_i_max
        self.vel_int = np.minimum(np.maximum(self.vel_int + np.where(grow, self._ki_vel * vel_err * dt, 0.0),
                                             -i_max), i_max)
        self.acc_sp = acc_sp

        # Attitude: body z opposite the thrust vector, heading from yaw setpoint.
        rot = fleet.rotation()
        yaw_now = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
        yaw_sp = np.where(np.isnan(sp.yaw), yaw_now, sp.yaw)
        yaw_rate_ff = np.nan_to_num(sp.yaw_rate, nan=0.0)
        body_z_sp = -_normalize(thrust_vec)
        # Attitude setpoint with that body z and ZYX yaw = yaw_sp exactly (so telemetry yaw matches
        # the setpoint while tilted): roll/pitch from body z seen in the yaw-rotated frame.
        c, s = np.cos(yaw_sp), np.sin(yaw_sp)
        zx = c * body_z_sp[:, 0] + s * body_z_sp[:, 1]
        zy = c * body_z_sp[:, 1] - s * body_z_sp[:, 0]
        zz = body_z_sp[:, 2]  # > 0: the thrust vector always keeps an upward part
        q_sp = quat_from_euler(np.arctan2(-zy, np.hypot(zx, zz)), np.arctan2(zx, zz), yaw_sp)
        rate_sp = self._attitude_rates(fleet.quat, rot[:, :, 2], body_z_sp, q_sp) \
            + yaw_rate_ff[:, None] * rot[:, 2, :]  # yaw-rate feed-forward is about world down, in body axes
        rate_sp = np.minimum(np.maximum(rate_sp, -self._rate_max), self._rate_max)
        self.rate_sp = rate_sp

        # Body-rate PID (D on measured angular acceleration) plus gyroscopic compensation.
        rate_err = rate_sp - fleet.omega
        omega_dot = (fleet.omega - self._prev_omega) / dt
        self._prev_omega = fleet.omega.copy()
        ang_acc = self._rate_p * rate_err + self.rate_int - self._rate_d * omega_dot
        torque = self._inertia * ang_acc + cross3(fleet.omega, self._inertia * fleet.omega)

        # Collective along the current body z (the part of the thrust vector we can produce now).
        collective = np.maximum(np.einsum("ni,ni->n", thrust_vec, -rot[:, :, 2]), 0.0)
        cmd, mix_sat = self._mix_motors(collective, torque)
        # Anti-windup from the mixer (as PX4's saturation feedback): an axis the motors could not
        # deliver does not integrate, else a long yaw turn winds up and overshoots.
        grow = airborne & ~mix_sat
        i_max = self.gains.rate_i_max
        self.rate_int = np.minimum(np.maximum(self.rate_int + np.where(grow, self._rate_i * rate_err * dt, 0.0),
                                              -i_max), i_max)
        return cmd

    def _attitude_rates(self, q: np.ndarray, body_z: np.ndarray, body_z_sp: np.ndarray,
                        q_sp: np.ndarray) -> np.ndarray:
        """PX4 AttitudeControl: tilt first, yaw with reduced weight, error from the canonical quaternion.

        Correcting the tilt (reduced attitude) first keeps a large yaw error from disturbing the
        thrust direction, and the canonical error has no dead point at 180 deg yaw.
        """
        # Shortest rotation taking the current body z to the desired one (world frame).
        cos_a = np.einsum("ni,ni->n", body_z, body_z_sp)
        q_red = np.column_stack([1.0 + cos_a, cross3(body_z, body_z_sp)])
        flipped = 1.0 + cos_a < 1e-6  # upside down: no unique shortest rotation, use the full setpoint
        q_red = _normalize(np.where(flipped[:, None], 1.0, q_red))
        qd_red = np.where(flipped[:, None], q_sp, quat_mul(q_red, q))
        q_mix = quat_mul(quat_conj(qd_red), q_sp)
        q_mix *= np.where(q_mix[:, :1] < 0, -1.0, 1.0)
        w = self._yaw_weight
        yaw_part = np.zeros((self.n, 4))
        yaw_part[:, 0] = np.cos(w * np.arccos(np.minimum(q_mix[:, 0], 1.0)))  # canonical: w >= 0
        yaw_part[:, 3] = np.sin(w * np.arcsin(np.minimum(np.maximum(q_mix[:, 3], -1.0), 1.0)))
        qd = quat_mul(qd_red, yaw_part)
        qe = quat_mul(quat_conj(q), qd)
        qe *= np.where(qe[:, :1] < 0, -1.0, 1.0)
        return self._att_gain * 2.0 * qe[:, 1:]

    def _thrust_vector(self, acc_sp: np.ndarray, tilt_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Desired thrust force (n, 3) NED in N, and an (n, 3) mask of axes that hit a limit.

        Vertical has priority: vertical thrust is limited first, then the horizontal part is
        cut to what the tilt limit and the remaining thrust margin allow (PX4 ControlMath).
        """
        m = self.airframe.mass_kg
        t_min = self.gains.thrust_min * self._t_max_total
        t_max = self.gains.thrust_max * self._t_max_total
        want = m * (acc_sp - GRAVITY_MPS2 * _E3)  # thrust force needed, NED (z negative = up)
        up = np.minimum(np.maximum(-want[:, 2], t_min), t_max)
        z_sat = up != -want[:, 2]
        xy_cap = np.minimum(np.tan(tilt_max) * up, np.sqrt(np.maximum(t_max ** 2 - up ** 2, 0.0)))
        xy_norm = np.hypot(want[:, 0], want[:, 1])
        scale = np.minimum(1.0, xy_cap / np.maximum(xy_norm, 1e-12))
        xy_sat = scale < 1.0
        want[:, :2] *= scale[:, None]
        want[:, 2] = -up
        sat = np.empty((self.n, 3), dtype=bool)
        sat[:, 0], sat[:, 1], sat[:, 2] = xy_sat, xy_sat, z_sat
        return want, sat

    def _mix_motors(self, collective_n: np.ndarray, torque: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotor thrusts from collective + torque with PX4-like desaturation.

        Roll/pitch keep priority over collective (the collective shifts to fit them), and yaw
        gets only the margin that is left. Returns commands (n, 4) in [0, 1] and an (n, 3)
        mask of the torque axes (roll, pitch, yaw) that were cut.
        """
        f_max = self.airframe.max_thrust_per_motor_n
        mix = self._mix
        base = collective_n[:, None] * mix[:, 0]  # (n, 4)
        rp = torque[:, :2] @ mix[:, 1:3].T
        yaw = torque[:, 2:3] * mix[:, 3]
        # Roll/pitch alone wider than the motor range: scale them down.
        span = rp.max(axis=1) - rp.min(axis=1)
        rp_cut = span > f_max
        rp *= np.minimum(1.0, f_max / np.maximum(span, 1e-12))[:, None]
        thr = base + rp
        low, high = thr.min(axis=1), thr.max(axis=1)
        shift = np.where(low < 0, -low, np.where(high > f_max, f_max - high, 0.0))
        thr += shift[:, None]
        # Largest yaw fraction that keeps every rotor inside [0, f_max].
        safe_yaw = np.where(yaw == 0.0, 1.0, yaw)
        room = np.where(yaw > 0, (f_max - thr) / safe_yaw, np.where(yaw < 0, -thr / safe_yaw, np.inf))
        k = np.minimum(np.maximum(room.min(axis=1), 0.0), 1.0)
        thr += k[:, None] * yaw
        sat = np.empty((self.n, 3), dtype=bool)
        sat[:, 0], sat[:, 1], sat[:, 2] = rp_cut, rp_cut, k < 1.0
        return np.minimum(np.maximum(thr / f_max, 0.0), 1.0), sat
