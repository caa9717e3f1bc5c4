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
SEPARATION_RANGE = 2.0     # the soft separation term acts within this many min_separations


def limit_acceleration(acc: np.ndarray, vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) accelerations clipped to the vertical range and the tilt-derived horizontal cap."""
    out = np.array(acc, dtype=float)
    out[:, 2] = np.clip(out[:, 2], limits.accel_z_min_mps2, limits.accel_z_max_mps2)
    cap = np.tan(limits.tilt_max_rad) * np.maximum(G + out[:, 2], 0.0)
    thrust_xy = out[:, :2] + VEHICLE_DRAG_PER_S * vel[:, :2]
    norm = np.linalg.norm(thrust_xy, axis=1)
    scale = np.minimum(1.0, cap / np.maximum(norm, 1e-12))
    out[:, :2] = thrust_xy * scale[:, None] - VEHICLE_DRAG_PER_S * vel[:, :2]
    return out


def limit_speed(vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) velocities with the 3D speed capped at max_speed (direction kept)."""
    speed = np.linalg.norm(vel, axis=1)
    return vel * np.minimum(1.0, limits.max_speed_mps / np.maximum(speed, 1e-12))[:, None]


def close_pairs(q: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (K, 2) closer than radius, their offsets q_i - q_j (K, 3) and distances (K,)."""
    if q.shape[0] < 2 or radius <= 0:
        return np.zeros((0, 2), int), np.zeros((0, 3)), np.zeros(0)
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
