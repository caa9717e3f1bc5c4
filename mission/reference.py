"""Limits of the reference (virtual) formation, so every vehicle can track what it is sent.

ENU, unit mass. The caps follow method.md:
- vertical acceleration in [accel_z_min, accel_z_max];
- horizontal: the thrust the vehicle needs, a_xy + c_v v_xy (c_v = VEHICLE_DRAG_PER_S, the
  airframe's linear drag over mass), within tan(tilt_max) (g + a_z), so the tilt the vehicle
  flies stays at the tilt limit even at full speed (drag alone costs ~0.1 rad at 5 m/s);
- speed (3D norm) <= max_speed;
- separation: a repulsive term between vehicles closer than SEPARATION_RANGE x min_separation,
  and a hard projection that pushes any pair closer than min_separation apart symmetrically.
Pairs come from a k-d tree (no N^2 arrays), so 1000 vehicles stay cheap.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from mission.config import LimitParams

G = 9.80665
# Linear drag over mass of the default airframe (0.3 N s/m / 1.5 kg). A real airframe's is similar;
# it only shifts how much of the tilt budget goes to holding speed.
VEHICLE_DRAG_PER_S = 0.2
SEPARATION_RANGE = 2.0
DENSE_PAIRS_MAX_N = 48     # below this, all pairs beat building a k-d tree
SPEED_APPROACH_GAIN = 3.0  # 1/s: the speed approaches max_speed with a 1/3 s time constant     # the soft separation term acts within this many min_separations


def speed_governor(f: np.ndarray, vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) forces with the push along v limited to SPEED_APPROACH_GAIN (v_max - |v|).

    Applied to the external force before the constraint solve, so the speed approaches its cap
    smoothly (no acceleration step for the vehicles to overshoot) and the constraint forces
    still see a consistent motion; sideways components (turning) are untouched."""
    speed = np.linalg.norm(vel, axis=1)
    u = vel / np.maximum(speed, 1e-9)[:, None]
    along = (f * u).sum(axis=1)
    room = SPEED_APPROACH_GAIN * np.maximum(limits.max_speed_mps - speed, 0.0)
    return f - np.maximum(along - room, 0.0)[:, None] * u


def feasible_scale(a: np.ndarray, vel: np.ndarray, limits: LimitParams, offset: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) largest scales [s_xy, s_z] in [0, 1] with offset + (s_xy a_xy, s_z a_z) inside each
    vehicle's caps: s_z from the vertical range (and from keeping the cone open for the offset),
    then s_xy from the tilt cone at that vertical acceleration, |s A + B| <= R (a quadratic in s; closed form). 0 where the offset alone is
    outside.

    Horizontal and vertical are scaled separately so a capped horizontal pull does not also
    throttle the climb (a vehicle's tilt limit and thrust range are separate limits too)."""
    off = np.zeros_like(a) if offset is None else offset
    az = a[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s_z = np.where(az > 0, (limits.accel_z_max_mps2 - off[:, 2]) / az,
                       np.where(az < 0, (limits.accel_z_min_mps2 - off[:, 2]) / az, 1.0))
    big_a = a[:, :2]
    big_b = off[:, :2] + VEHICLE_DRAG_PER_S * vel[:, :2]
    tan_t = np.tan(limits.tilt_max_rad)
    # a downward pull shrinks the cone: keep enough g + a_z for the horizontal offset
    with np.errstate(divide="ignore", invalid="ignore"):
        s_cone = np.where(az < 0, (G + off[:, 2] - np.linalg.norm(big_b, axis=1) / tan_t) / -az, 1.0)
    s_z = np.clip(np.nan_to_num(np.minimum(s_z, s_cone), nan=0.0), 0.0, 1.0)
    radius = tan_t * np.maximum(G + off[:, 2] + s_z * az, 0.0)
    qa = (big_a ** 2).sum(axis=1)
    qb = (big_a * big_b).sum(axis=1)
    qc = (big_b ** 2).sum(axis=1) - radius ** 2
    disc = qb ** 2 - qa * qc
    with np.errstate(divide="ignore", invalid="ignore"):
        upper = (-qb + np.sqrt(np.maximum(disc, 0.0))) / qa
    s_xy = np.where(qa <= 1e-18, np.where(qc <= 0, 1.0, 0.0), np.where(disc >= 0, upper, 0.0))
    s_xy = np.where(qc > 0, 0.0, s_xy)     # offset alone outside the cone
    return np.stack([np.clip(np.nan_to_num(s_xy, nan=0.0), 0.0, 1.0), s_z], axis=1)


def limit_acceleration(acc: np.ndarray, vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) accelerations clipped per vehicle to the vertical range and the tilt cone."""
    out = np.array(acc, dtype=float)
    out[:, 2] = np.clip(out[:, 2], limits.accel_z_min_mps2, limits.accel_z_max_mps2)
    cap = np.tan(limits.tilt_max_rad) * np.maximum(G + out[:, 2], 0.0)
    thrust_xy = out[:, :2] + VEHICLE_DRAG_PER_S * vel[:, :2]
    norm = np.linalg.norm(thrust_xy, axis=1)
    scale = np.minimum(1.0, cap / np.maximum(norm, 1e-12))
    out[:, :2] = thrust_xy * scale[:, None] - VEHICLE_DRAG_PER_S * vel[:, :2]
    return out


def rate_limit(acc: np.ndarray, acc_prev: np.ndarray, max_step: float, uniform: bool) -> np.ndarray:
    """Move from acc_prev towards acc by at most max_step (norm) per vehicle; uniform=True uses
    the one fraction of the worst vehicle for all, which keeps a formation's motion consistent."""
    step = acc - acc_prev
    frac = np.minimum(1.0, max_step / np.maximum(np.linalg.norm(step, axis=1), 1e-12))
    if uniform and frac.size:
        frac = np.full_like(frac, frac.min())
    return acc_prev + step * frac[:, None]


def limit_speed(vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) velocities with the 3D speed capped at max_speed (direction kept)."""
    speed = np.linalg.norm(vel, axis=1)
    return vel * np.minimum(1.0, limits.max_speed_mps / np.maximum(speed, 1e-12))[:, None]


def remove_rotation(q: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(N, 3) accelerations minus their least-squares rigid angular part alpha x (q - centroid).

    alpha solves I alpha = sum r x (a - mean a), I the point-mass inertia tensor (positive
    definite unless all points are collinear; then nothing is removed)."""
    r = q - q.mean(axis=0)
    da = a - a.mean(axis=0)
    inertia = np.eye(3) * (r ** 2).sum() - r.T @ r
    torque = _cross(r, da).sum(axis=0)
    # collinear (or single) points: the inertia tensor is singular (det ~ 0 against trace^3)
    if abs(np.linalg.det(inertia)) <= 1e-9 * max(np.trace(inertia), 1e-12) ** 3:
        return a
    alpha = np.linalg.solve(inertia, torque)
    return a - _cross(np.broadcast_to(alpha, r.shape), r)


def _cross(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Row-wise cross product (np.cross's axis handling costs more than the arithmetic here)."""
    return np.stack([x[:, 1] * y[:, 2] - x[:, 2] * y[:, 1],
                     x[:, 2] * y[:, 0] - x[:, 0] * y[:, 2],
                     x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]], axis=1)


def close_pairs(q: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (K, 2) closer than radius, their offsets q_i - q_j (K, 3) and distances (K,)."""
    n = q.shape[0]
    if n < 2 or radius <= 0:
        return np.zeros((0, 2), int), np.zeros((0, 3)), np.zeros(0)
    if n <= DENSE_PAIRS_MAX_N:
        i, j = np.triu_indices(n, k=1)
        diff = q[i] - q[j]
        dist = np.sqrt((diff ** 2).sum(axis=1))
        close = dist < radius
        return np.stack([i[close], j[close]], axis=1), diff[close], dist[close]
    pairs = cKDTree(q).query_pairs(radius, output_type="ndarray")
    diff = q[pairs[:, 0]] - q[pairs[:, 1]] if pairs.size else np.zeros((0, 3))
    return pairs.reshape(-1, 2), diff, np.linalg.norm(diff, axis=1)


def _apart(diff: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Unit vectors from j to i; coincident pairs separate along east (deterministic)."""
    return np.where(dist[:, None] > 1e-9, diff / np.maximum(dist, 1e-9)[:, None], np.array([1.0, 0.0, 0.0]))


def separation_force(q: np.ndarray, min_separation: float, gain: float) -> np.ndarray:
    """(N, 3) repulsion gain * (r / d - 1) along the pair direction, for d < r = 2 min_separation."""
    out = np.zeros_like(q)
    r = SEPARATION_RANGE * min_separation
    pairs, diff, dist = close_pairs(q, r)
    if pairs.shape[0] == 0 or gain == 0.0:
        return out
    mag = gain * (r / np.maximum(dist, 0.05 * min_separation) - 1.0)
    f = mag[:, None] * _apart(diff, dist)
    np.add.at(out, pairs[:, 0], f)
    np.add.at(out, pairs[:, 1], -f)
    return out


def enforce_separation(q: np.ndarray, v: np.ndarray, min_separation: float) -> tuple[np.ndarray, np.ndarray]:
    """Push pairs closer than min_separation apart (half each) and drop their closing speed."""
    pairs, diff, dist = close_pairs(q, min_separation)
    if pairs.shape[0] == 0:
        return q, v
    q, v = q.copy(), v.copy()
    u = _apart(diff, dist)
    push = 0.5 * (min_separation - dist)[:, None] * u
    np.add.at(q, pairs[:, 0], push)
    np.add.at(q, pairs[:, 1], -push)
    closing = np.minimum(((v[pairs[:, 0]] - v[pairs[:, 1]]) * u).sum(axis=1), 0.0)
    dv = 0.5 * closing[:, None] * u
    np.add.at(v, pairs[:, 0], -dv)
    np.add.at(v, pairs[:, 1], dv)
    return q, v
