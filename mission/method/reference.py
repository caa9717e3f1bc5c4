"""Limits of the reference (virtual) formation, so every vehicle can track what it is sent.

ENU, unit mass. The caps follow method.md:
- vertical acceleration in [accel_z_min, accel_z_max];
- horizontal: the thrust the vehicle needs, a_xy + c_v v_xy (c_v = limits.vehicle_drag, the
  airframe's linear drag over mass: VEHICLE_DRAG_PER_S unless the scenario or the vehicles say
  otherwise), within tan(tilt_max) (g + a_z), so the tilt the vehicle flies stays at the tilt
  limit even at full speed (drag alone costs ~0.1 rad at 5 m/s here, 0.47 rad on PX4 SIH's
  1 m/s^2 per m/s: there the cap on tilt is a cap on speed);
- speed (3D norm) <= max_speed;
- separation: a repulsive term between vehicles closer than SEPARATION_RANGE x min_separation,
  and a hard projection that pushes any pair closer than min_separation apart symmetrically.
Pairs come from a sort-and-sweep along x (no N^2 arrays), so 1000 vehicles stay cheap.
The per-vehicle arithmetic is compiled (mission.method.kernels); these functions document it and are
its entry points for the baselines and tests (the coordinator calls the kernels fused).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from contracts.constants import GRAVITY_MPS2
from mission.config.types import LimitParams
from mission.method import kernels

G = GRAVITY_MPS2
# Linear drag over mass of the default airframe (0.3 N s/m / 1.5 kg). A real airframe's is similar;
# it only shifts how much of the tilt budget goes to holding speed.
VEHICLE_DRAG_PER_S = 0.2
SEPARATION_RANGE = 2.0     # the soft separation term acts within this many min_separations
SPEED_APPROACH_GAIN = 3.0  # 1/s: the speed approaches max_speed with a 1/3 s time constant


def _rows(x: np.ndarray) -> np.ndarray:
    """(N, 3) float64 C-contiguous (the layout the kernels are compiled for)."""
    return np.ascontiguousarray(x, dtype=float)


def kernel_limits(limits: LimitParams) -> tuple:
    """The limits as the kernels take them: (z_min, z_max, tan(tilt_max), vehicle drag, g,
    max_speed, speed approach gain)."""
    drag = limits.vehicle_drag_per_s if np.isfinite(limits.vehicle_drag_per_s) else VEHICLE_DRAG_PER_S
    return (float(limits.accel_z_min_mps2), float(limits.accel_z_max_mps2), float(np.tan(limits.tilt_max_rad)),
            float(drag), G, float(limits.max_speed_mps), SPEED_APPROACH_GAIN)


def with_fleet_drag(limits: LimitParams, drag_per_s) -> LimitParams:
    """limits with vehicle_drag resolved: the scenario's if it sets one, else the largest drag the
    vehicles published (the reference keeps every one of them within its tilt), at least
    VEHICLE_DRAG_PER_S."""
    if np.isfinite(limits.vehicle_drag_per_s) or drag_per_s is None or len(drag_per_s) == 0:
        return limits
    known = np.asarray(drag_per_s, dtype=float)
    known = known[np.isfinite(known)]
    drag = max(VEHICLE_DRAG_PER_S, float(known.max()) if len(known) else 0.0)
    return dataclasses.replace(limits, vehicle_drag_per_s=drag) if drag != VEHICLE_DRAG_PER_S else limits


def speed_governor(f: np.ndarray, vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) forces with the push along v limited to SPEED_APPROACH_GAIN (v_max - |v|).

    Applied to the external force before the constraint solve, so the speed approaches its cap
    smoothly (no acceleration step for the vehicles to overshoot) and the constraint forces
    still see a consistent motion; sideways components (turning) are untouched."""
    return kernels.speed_governor(_rows(f), _rows(vel), float(limits.max_speed_mps), SPEED_APPROACH_GAIN)


def feasible_scale(a: np.ndarray, vel: np.ndarray, limits: LimitParams, offset: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) largest scales [s_xy, s_z] in [0, 1] with offset + (s_xy a_xy, s_z a_z) inside each
    vehicle's caps: s_z from the vertical range (and from keeping the cone open for the offset),
    then s_xy from the tilt cone at that vertical acceleration, |s A + B| <= R (a quadratic in s; closed form).
    Where the offset alone is outside, the s in [0, 1] that brings it nearest or into the cone
    (0 when the pull leads further out).

    Horizontal and vertical are scaled separately so a capped horizontal pull does not also
    throttle the climb (a vehicle's tilt limit and thrust range are separate limits too).
    A downward pull shrinks the cone: s_z keeps enough g + a_z for the horizontal offset.
    (NaN scales become 0, +inf 1, like clip(nan_to_num(x)).)"""
    a = _rows(a)
    off = np.zeros_like(a) if offset is None else _rows(offset)
    z_min, z_max, tan_t, drag, g, _, _ = kernel_limits(limits)
    return kernels.feasible_scale(a, _rows(vel), off, z_max, z_min, tan_t, drag, g)


def limit_acceleration(acc: np.ndarray, vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) accelerations clipped per vehicle to the vertical range and the tilt cone."""
    z_min, z_max, tan_t, drag, g, _, _ = kernel_limits(limits)
    return kernels.limit_acceleration(_rows(acc), _rows(vel), z_min, z_max, tan_t, drag, g)


def rate_limit(acc: np.ndarray, acc_prev: np.ndarray, max_step: float, uniform: bool) -> np.ndarray:
    """Move from acc_prev towards acc by at most max_step (norm) per vehicle; uniform=True uses
    the one fraction of the worst vehicle for all, which keeps a formation's motion consistent."""
    return kernels.rate_limit(_rows(acc), _rows(acc_prev), float(max_step), bool(uniform))


def limit_speed(vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) velocities with the 3D speed capped at max_speed (direction kept)."""
    return kernels.limit_speed(_rows(vel), float(limits.max_speed_mps))


def remove_rotation(q: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(N, 3) accelerations minus their least-squares rigid angular part alpha x (q - centroid).

    alpha solves I alpha = sum r x (a - mean a), I the point-mass inertia tensor (positive
    definite unless all points are collinear; then nothing is removed). Collinear (or single)
    points: the inertia tensor is singular (det ~ 0 against trace^3); the 3x3 solve is LAPACK's
    gesv (the same LU as np.linalg.solve)."""
    return kernels.remove_rotation(_rows(q), _rows(a))


def close_pairs(q: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (K, 2) closer than radius, their offsets q_i - q_j (K, 3) and distances (K,)."""
    return kernels.close_pairs(_rows(q), float(radius))


def separation_force(q: np.ndarray, min_separation: float, gain: float) -> np.ndarray:
    """(N, 3) repulsion gain * (r / d - 1) along the pair direction, for d < r = 2 min_separation;
    coincident pairs separate along east (deterministic)."""
    return kernels.separation_force(_rows(q), float(min_separation), float(gain), SEPARATION_RANGE)


def enforce_separation(q: np.ndarray, v: np.ndarray, min_separation: float) -> tuple[np.ndarray, np.ndarray]:
    """Push pairs closer than min_separation apart (half each) and drop their closing speed."""
    return kernels.enforce_separation(_rows(q), _rows(v), float(min_separation))
