"""3D artificial potential field (method.md), vectorised over N drones x O obstacles.

Forces are accelerations on a unit-mass reference drone, ENU, force = -grad U:
- attractive: U_a = 0.5 eps (rho_xy^m + kp rho_z^k), rho_xy / rho_z the horizontal / vertical
  distance to the drone's own goal (target + slot offset).
- horizontal repulsion: U_r = 0.5 eta (Ko/rho - Ko/D_L)^2 for 0 < rho < D_L, rho the planar
  distance to the obstacle's cross-section outline at the drone's altitude; the force
  eta (Ko/rho - Ko/D_L) Ko/rho^2 points along the outward planar normal. rho is floored at
  RHO_MIN so the force stays finite; inside (rho <= 0) an extra inside_gain * |rho| outward push
  (the paper's constant K_s potential inside gives no force, so it is not used). Above an
  obstacle's top (rho then measured to the top, see Obstacles.planar) the repulsion fades
  linearly to zero at top + vertical_margin / 2.
- vertical virtual field (ours; the paper names it without a formula):
      F_z = vertical_gain * max_o [ w_h * w_v * w_a ]
      w_h = clip(1 - rho_fp / D_L, 0, 1)^2     rho_fp: planar distance to the obstacle's footprint
                                                (1 over the footprint), fades out at D_L
      w_v = clip((top + margin - z) / margin, 0, 1)   1 up to the top, 0 at top + margin
      w_a = clip(u_goal . u_to_obstacle, 0, 1)  only while the obstacle is ahead (horizontally)
  so a drone approaching an obstacle it cannot get around climbs over it, and the push stops
  once it is above top + margin or has passed.
- local minima: a drone is stalled when it has not come stall_speed * stall_time_s closer to its
  goal within the last stall_time_s (an average speed of progress below stall_speed, so an
  oscillation in front of the obstacle counts too), its velocity low-passed over stall_time_s is
  below 2 stall_speed (sliding around an obstacle is progress too), it is farther than
  STALL_GOAL_DIST_M from its
  goal and its horizontal attraction and repulsion oppose (angle > 120 deg). Then the vortex of
  its nearest obstacle switches on, with a
  direction chosen once for the whole formation: pass on the side away from the obstacle centre
  relative to the centroid->goal line; to the right (counter-clockwise around it seen from above) when
  the obstacle is exactly on that line. Vortex force on every drone within D_L of that obstacle
  with the obstacle ahead (towards its goal): vortex_gain * (1 - rho/D_L) * ahead along the
  tangent, ahead = clip(-n . u_goal, 0, 1). It switches off once no drone has it ahead, so a
  formation that got around is not pushed on around it.
  Everything is a function of the state, so runs are deterministic.
The per-drone arithmetic is compiled (mission.method.kernels: planar query, repulsion, climb, stall and
vortex in one call a sub-step).
"""
from __future__ import annotations

import numpy as np

from mission.config.types import FieldParams
from mission.method import kernels
from mission.method.obstacles import Obstacles

RHO_MIN = 0.05            # m, floor of the repulsion distance (finite force at the surface)
STALL_GOAL_DIST_M = 2.0   # a drone this close to its goal is arriving, not stalled
STALL_COS = -0.5          # attraction/repulsion opposition threshold (cos 120 deg)


def _rows(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=float)


class Field:
    def __init__(self, params: FieldParams, obstacles: Obstacles, n: int):
        self.p = params
        self.obs = obstacles
        self.stall_time = np.zeros(n)               # s each drone has been stalled (full index)
        self.best_dist = np.full(n, np.inf)         # closest each drone has come to its goal
        self.v_avg = np.zeros((n, 3))               # velocity low-passed over stall_time_s
        self.vortex = np.zeros(obstacles.n, np.int64)   # per obstacle: 0 off, +1 / -1 direction
        p = params
        # m = k = 2 (both shipped parameter sets): the attraction is linear in q - goal;
        # otherwise d/dq of 0.5 eps rho^m = 0.5 eps m rho^(m-2) e (guarded at rho = 0 for m < 2)
        linear = p.m == 2.0 and p.k == 2.0
        gain = np.array([-(0.5 * p.eps * p.m)] * 2 + [-(0.5 * p.eps * p.kp * p.k)]) if linear else np.zeros(3)
        self._att = (bool(linear), gain, float(0.5 * p.eps * p.m), float(0.5 * p.eps * p.kp * p.k),
                     float(p.m), float(p.k))
        # above the top the repulsion fades out linearly (continuous at the top) and is gone at
        # top + margin/2, below where the vertical field ends: a formation lifted over an obstacle
        # is not held back by it
        self._fade = 0.5 * max(p.vertical_margin_m, 1e-9)
        self.kernel_params = tuple(float(x) for x in (
            p.eta, p.ko, p.d_l, p.inside_gain, self._fade, p.vertical_margin_m, p.vertical_gain,
            p.vortex_gain, p.stall_speed_mps, p.stall_time_s, RHO_MIN, STALL_GOAL_DIST_M, STALL_COS))

    def attractive(self, q: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return kernels.attractive(_rows(q), _rows(goals), *self._att)

    def repulsive(self, q: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Horizontal repulsion (N, 3), plus the planar distances (N, O) and normals (N, O, 2)."""
        if self.obs.n == 0:
            return np.zeros_like(q), np.full((q.shape[0], 0), np.inf), np.zeros((q.shape[0], 0, 2))
        pq = self.obs.planar(q, t)
        p = self.p
        out = np.zeros_like(q, dtype=float)
        out[:, :2] = kernels.repulsion(pq.rho, pq.normal, pq.above, p.eta, p.ko, p.d_l, p.inside_gain,
                                       self._fade, RHO_MIN)
        return out, pq.rho, pq.normal

    def vertical(self, q: np.ndarray, goals: np.ndarray, t: float) -> np.ndarray:
        out = np.zeros_like(q, dtype=float)
        p = self.p
        if p.vertical_gain == 0.0 or self.obs.n == 0:
            return out
        q = _rows(q)
        pq = self.obs.planar(q, t)
        u = kernels.unit_to_goal(q, _rows(goals))
        out[:, 2] = kernels.climb(q[:, 2].copy(), pq.footprint_rho, pq.footprint_normal, self.obs.top(t), u,
                                  p.d_l, p.vertical_margin_m, p.vertical_gain)
        return out

    def force(self, q: np.ndarray, v: np.ndarray, goals: np.ndarray, t: float, dt: float,
              idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Field accelerations at reference positions q, velocities v, as two (N_active, 3) parts:
        (attractive, repulsive + vertical + vortex), i.e. (goal seeking, obstacle avoidance), so
        the coordinator can cap the first to what a vehicle can fly and keep the second whole
        (and keep one member's avoidance from pitching the formation).

        idx: full vehicle indices of the rows (stall timers are kept per vehicle); advances
        the stall timers by dt and switches vortices on/off (module docstring).
        """
        return kernels.field_force(_rows(q), _rows(v), _rows(goals), float(dt),
                                   np.ascontiguousarray(idx, dtype=np.int64), self._att,
                                   self.obs.kernel_args(t), self.kernel_params, self.stall_time,
                                   self.best_dist, self.v_avg, self.vortex)

    def _direction(self, q: np.ndarray, goals: np.ndarray, t: float, obs_idx: np.ndarray) -> np.ndarray:
        """Vortex sign per obstacle: +1 = counter-clockwise normal rotation = pass on the right."""
        return kernels.vortex_direction(_rows(q), _rows(goals), self.obs.kernel_args(t)[0],
                                        np.ascontiguousarray(obs_idx, dtype=np.int64))

    def keep(self, idx: np.ndarray) -> None:
        """Reset the stall timers of vehicles leaving the formation (reconfiguration)."""
        mask = np.ones(self.stall_time.size, bool)
        mask[idx] = False
        self.stall_time[mask] = 0.0
        self.best_dist[mask] = np.inf
        self.v_avg[mask] = 0.0
