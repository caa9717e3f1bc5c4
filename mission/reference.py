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

from functools import lru_cache

import numpy as np
from scipy.linalg.lapack import dgesv as _gesv
from scipy.spatial import cKDTree

from mission.config import LimitParams

G = 9.80665
# Linear drag over mass of the default airframe (0.3 N s/m / 1.5 kg). A real airframe's is similar;
# it only shifts how much of the tilt budget goes to holding speed.
VEHICLE_DRAG_PER_S = 0.2
SEPARATION_RANGE = 2.0     # the soft separation term acts within this many min_separations
DENSE_PAIRS_MAX_N = 48     # below this, all pairs beat building a k-d tree
SPEED_APPROACH_GAIN = 3.0  # 1/s: the speed approaches max_speed with a 1/3 s time constant
_EYE3 = np.eye(3)


def row_norm(x: np.ndarray) -> np.ndarray:
    """Row norms, the same sum as np.linalg.norm(x, axis=1) without its dispatch overhead."""
    return np.sqrt(np.add.reduce(x * x, axis=1))


def speed_governor(f: np.ndarray, vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) forces with the push along v limited to SPEED_APPROACH_GAIN (v_max - |v|).

    Applied to the external force before the constraint solve, so the speed approaches its cap
    smoothly (no acceleration step for the vehicles to overshoot) and the constraint forces
    still see a consistent motion; sideways components (turning) are untouched."""
    speed = row_norm(vel)
    u = vel / np.maximum(speed, 1e-9)[:, None]
    along = np.add.reduce(f * u, axis=1)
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
    az, off_z = a[:, 2], off[:, 2]
    up, down = az > 0, az < 0
    big_a = a[:, :2]
    big_b = off[:, :2] + VEHICLE_DRAG_PER_S * vel[:, :2]
    tan_t = np.tan(limits.tilt_max_rad)
    out = np.empty((a.shape[0], 2))
    # (fmax(x, 0) then min(., 1): NaN to 0, +inf to 1, like clip(nan_to_num(x)))
    with np.errstate(divide="ignore", invalid="ignore"):
        s_z = np.where(up | down, (np.where(up, limits.accel_z_max_mps2, limits.accel_z_min_mps2) - off_z) / az, 1.0)
        # a downward pull shrinks the cone: keep enough g + a_z for the horizontal offset
        s_cone = np.where(down, (G + off_z - row_norm(big_b) / tan_t) / -az, 1.0)
        s_z = out[:, 1] = np.minimum(np.fmax(np.minimum(s_z, s_cone), 0.0), 1.0)
        radius = tan_t * np.maximum(G + off_z + s_z * az, 0.0)
        qa = np.add.reduce(big_a * big_a, axis=1)
        qb = np.add.reduce(big_a * big_b, axis=1)
        qc = np.add.reduce(big_b * big_b, axis=1) - radius * radius
        disc = qb * qb - qa * qc
        upper = (-qb + np.sqrt(np.maximum(disc, 0.0))) / qa
    s_xy = np.where(qa <= 1e-18, np.where(qc <= 0, 1.0, 0.0), np.where(disc >= 0, upper, 0.0))
    s_xy = np.where(qc > 0, 0.0, s_xy)     # offset alone outside the cone
    out[:, 0] = np.minimum(np.fmax(s_xy, 0.0), 1.0)
    return out


def limit_acceleration(acc: np.ndarray, vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) accelerations clipped per vehicle to the vertical range and the tilt cone."""
    out = np.empty_like(acc, dtype=float)
    az = out[:, 2] = np.minimum(np.maximum(acc[:, 2], limits.accel_z_min_mps2), limits.accel_z_max_mps2)
    cap = np.tan(limits.tilt_max_rad) * np.maximum(G + az, 0.0)
    drag = VEHICLE_DRAG_PER_S * vel[:, :2]
    thrust_xy = acc[:, :2] + drag
    scale = np.minimum(1.0, cap / np.maximum(row_norm(thrust_xy), 1e-12))
    out[:, :2] = thrust_xy * scale[:, None] - drag
    return out


def rate_limit(acc: np.ndarray, acc_prev: np.ndarray, max_step: float, uniform: bool) -> np.ndarray:
    """Move from acc_prev towards acc by at most max_step (norm) per vehicle; uniform=True uses
    the one fraction of the worst vehicle for all, which keeps a formation's motion consistent."""
    step = acc - acc_prev
    frac = np.minimum(1.0, max_step / np.maximum(row_norm(step), 1e-12))
    if uniform and frac.size:
        return acc_prev + step * frac.min()
    return acc_prev + step * frac[:, None]


def limit_speed(vel: np.ndarray, limits: LimitParams) -> np.ndarray:
    """(N, 3) velocities with the 3D speed capped at max_speed (direction kept)."""
    return vel * np.minimum(1.0, limits.max_speed_mps / np.maximum(row_norm(vel), 1e-12))[:, None]


def remove_rotation(q: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(N, 3) accelerations minus their least-squares rigid angular part alpha x (q - centroid).

    alpha solves I alpha = sum r x (a - mean a), I the point-mass inertia tensor (positive
    definite unless all points are collinear; then nothing is removed)."""
    n = q.shape[0]
    # (add.reduce / n is what ndarray.mean computes, without its Python wrapper)
    r = q - np.add.reduce(q, axis=0) / n
    inertia = _EYE3 * (r * r).sum() - r.T @ r
    torque = _cross(r, a - np.add.reduce(a, axis=0) / n).sum(axis=0)
    # collinear (or single) points: the inertia tensor is singular (det ~ 0 against trace^3);
    # the 3x3 determinant by cofactors in Python floats (numpy's det costs ~20 us of dispatch)
    (i00, i01, i02), (_, i11, i12), (_, _, i22) = inertia.tolist()
    det = i00 * (i11 * i22 - i12 * i12) - i01 * (i01 * i22 - i12 * i02) + i02 * (i01 * i12 - i11 * i02)
    if abs(det) <= 1e-9 * max(i00 + i11 + i22, 1e-12) ** 3:
        return a
    # LAPACK's gesv directly: the same LU as np.linalg.solve (bit for bit), without its overhead
    alpha = _gesv(inertia, torque)[2].tolist()
    return a - _cross_left(alpha, r)


def _cross(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Row-wise cross product (np.cross's axis handling costs more than the arithmetic here)."""
    out = np.empty_like(x)
    out[:, 0] = x[:, 1] * y[:, 2] - x[:, 2] * y[:, 1]
    out[:, 1] = x[:, 2] * y[:, 0] - x[:, 0] * y[:, 2]
    out[:, 2] = x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]
    return out


def _cross_left(x: list[float], y: np.ndarray) -> np.ndarray:
    """Rows x cross y_i for one vector x (Python floats: no broadcast array)."""
    out = np.empty_like(y)
    out[:, 0] = x[1] * y[:, 2] - x[2] * y[:, 1]
    out[:, 1] = x[2] * y[:, 0] - x[0] * y[:, 2]
    out[:, 2] = x[0] * y[:, 1] - x[1] * y[:, 0]
    return out


@lru_cache(maxsize=8)
def _all_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(n, k=1)
    return i, j


def close_pairs(q: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (K, 2) closer than radius, their offsets q_i - q_j (K, 3) and distances (K,)."""
    n = q.shape[0]
    if n < 2 or radius <= 0:
        return np.zeros((0, 2), int), np.zeros((0, 3)), np.zeros(0)
    if n <= DENSE_PAIRS_MAX_N:
        i, j = _all_pairs(n)
        diff = q[i] - q[j]
        dist = row_norm(diff)
        close = dist < radius
        if not close.any():
            return np.zeros((0, 2), int), np.zeros((0, 3)), np.zeros(0)
        return np.stack([i[close], j[close]], axis=1), diff[close], dist[close]
    pairs = cKDTree(q).query_pairs(radius, output_type="ndarray")
    diff = q[pairs[:, 0]] - q[pairs[:, 1]] if pairs.size else np.zeros((0, 3))
    return pairs.reshape(-1, 2), diff, row_norm(diff)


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
