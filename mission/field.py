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
"""
from __future__ import annotations

import numpy as np

from mission.config import FieldParams
from mission.obstacles import Obstacles, PlanarQuery
from mission.reference import row_norm

RHO_MIN = 0.05            # m, floor of the repulsion distance (finite force at the surface)
STALL_GOAL_DIST_M = 2.0   # a drone this close to its goal is arriving, not stalled
STALL_COS = -0.5          # attraction/repulsion opposition threshold (cos 120 deg)


class Field:
    def __init__(self, params: FieldParams, obstacles: Obstacles, n: int):
        self.p = params
        self.obs = obstacles
        self.stall_time = np.zeros(n)               # s each drone has been stalled (full index)
        self.best_dist = np.full(n, np.inf)         # closest each drone has come to its goal
        self.v_avg = np.zeros((n, 3))               # velocity low-passed over stall_time_s
        self.vortex = np.zeros(obstacles.n, int)    # per obstacle: 0 off, +1 / -1 direction
        p = params
        # m = k = 2 (both shipped parameter sets): the attraction is linear in q - goal
        self._linear_gain = (np.array([-(0.5 * p.eps * p.m)] * 2 + [-(0.5 * p.eps * p.kp * p.k)])
                             if p.m == 2.0 and p.k == 2.0 else None)

    def attractive(self, q: np.ndarray, goals: np.ndarray) -> np.ndarray:
        p = self.p
        e = q - goals
        if self._linear_gain is not None:
            return e * self._linear_gain
        rxy = np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2)
        rz = np.abs(e[:, 2])
        # d/dq of 0.5 eps rho^m = 0.5 eps m rho^(m-2) e  (guarded at rho = 0 for m < 2)
        cxy = 0.5 * p.eps * p.m * np.where(rxy > 1e-9, np.maximum(rxy, 1e-9) ** (p.m - 2.0), 0.0 if p.m > 2 else 1.0)
        cz = 0.5 * p.eps * p.kp * p.k * np.where(rz > 1e-9, np.maximum(rz, 1e-9) ** (p.k - 2.0), 0.0 if p.k > 2 else 1.0)
        return -np.stack([cxy * e[:, 0], cxy * e[:, 1], cz * e[:, 2]], axis=1)

    def repulsive(self, q: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Horizontal repulsion (N, 3), plus the planar distances (N, O) and normals (N, O, 2)."""
        if self.obs.n == 0:
            return np.zeros_like(q), np.full((q.shape[0], 0), np.inf), np.zeros((q.shape[0], 0, 2))
        pq = self.obs.planar(q, t)
        out = np.zeros_like(q)
        out[:, :2] = self._repulsion(pq)
        return out, pq.rho, pq.normal

    def _repulsion(self, pq: PlanarQuery) -> np.ndarray:
        """(N, 2) horizontal repulsion from a planar query."""
        p = self.p
        rho = pq.rho
        rc = np.maximum(rho, RHO_MIN)
        mag = np.where(rho < p.d_l, p.eta * (p.ko / rc - p.ko / p.d_l) * p.ko / (rc * rc), 0.0)
        inside = rho <= 0.0
        if inside.any():
            mag = mag + np.where(inside, p.inside_gain * -np.minimum(rho, 0.0), 0.0)
        # above the top the repulsion fades out linearly (continuous at the top) and is gone at
        # top + margin/2, below where the vertical field ends: a formation lifted over an obstacle
        # is not held back by it (1 - x/fade <= 1 for x >= 0: only the lower clip is needed)
        fade = 0.5 * max(p.vertical_margin_m, 1e-9)
        mag = mag * np.maximum(1.0 - np.maximum(pq.above, 0.0) / fade, 0.0)
        return (mag[..., None] * pq.normal).sum(axis=1)

    def vertical(self, q: np.ndarray, goals: np.ndarray, t: float) -> np.ndarray:
        out = np.zeros_like(q)
        if self.p.vertical_gain == 0.0 or self.obs.n == 0:
            return out
        out[:, 2] = self._climb(q, self.obs.planar(q, t), _unit_to_goal(q, goals), t)
        return out

    def _climb(self, q: np.ndarray, pq: PlanarQuery, u: np.ndarray, t: float) -> np.ndarray:
        """(N,) vertical field from a planar query and the unit directions to the goals."""
        p = self.p
        w_h = np.minimum(np.maximum(1.0 - pq.footprint_rho / p.d_l, 0.0), 1.0) ** 2
        w_v = np.minimum(np.maximum((self.obs.top(t) + p.vertical_margin_m - q[:, 2:3]) / p.vertical_margin_m, 0.0), 1.0)
        w_a = np.minimum(np.maximum(-(u[:, None, :] * pq.footprint_normal).sum(axis=2), 0.0), 1.0)
        return p.vertical_gain * (w_h * w_v * w_a).max(axis=1)

    def force(self, q: np.ndarray, v: np.ndarray, goals: np.ndarray, t: float, dt: float,
              idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Field accelerations at reference positions q, velocities v, as two (N_active, 3) parts:
        (attractive, repulsive + vertical + vortex), i.e. (goal seeking, obstacle avoidance), so
        the coordinator can cap the first to what a vehicle can fly and keep the second whole
        (and keep one member's avoidance from pitching the formation).

        idx: full vehicle indices of the rows (stall timers are kept per vehicle); advances
        the stall timers by dt and switches vortices on/off (module docstring).
        """
        p = self.p
        f_att = self.attractive(q, goals)
        f = np.zeros_like(q)
        if self.obs.n == 0:
            return f_att, f
        pq = self.obs.planar(q, t)        # one query for the repulsion, the climb and the vortex
        rho, normal = pq.rho, pq.normal
        r_xy = f[:, :2] = self._repulsion(pq)
        u = _unit_to_goal(q, goals)
        if p.vertical_gain != 0.0:
            f[:, 2] = self._climb(q, pq, u, t)
        if p.vortex_gain == 0.0:
            return f_att, f
        near = rho < p.d_l                                            # (N, O)
        # stall detection
        # progress: time since the drone last gained stall_speed * stall_time on its goal, so a
        # formation oscillating in front of an obstacle (fast, but going nowhere) is stalled too
        dist = row_norm(q - goals)
        best = self.best_dist[idx]
        gained = dist < best - p.stall_speed_mps * p.stall_time_s
        self.best_dist[idx] = np.where(gained, dist, best)
        stall_time = self.stall_time[idx] = np.where(gained, 0.0, self.stall_time[idx] + dt)
        # ... and slow on average (sliding around an obstacle also makes little progress, but is
        # not a stall)
        v_avg = self.v_avg[idx]
        v_avg = self.v_avg[idx] = v_avg + (v - v_avg) * min(dt / max(p.stall_time_s, dt), 1.0)
        stalled = stall_time >= p.stall_time_s
        if stalled.any():                 # (the other conditions only matter then)
            a_xy = f_att[:, :2]
            opposing = (a_xy * r_xy).sum(axis=1) < STALL_COS * row_norm(a_xy) * row_norm(r_xy)
            slow = row_norm(v_avg) < 2.0 * p.stall_speed_mps
            triggered = stalled & slow & (dist > STALL_GOAL_DIST_M) & opposing & near.any(axis=1)
            if triggered.any():
                nearest = np.argmin(rho[triggered], axis=1)
                new = np.unique(nearest[self.vortex[nearest] == 0])
                if new.size:
                    self.vortex[new] = self._direction(q, goals, t, new)
        if not self.vortex.any():         # (nothing to release or to apply)
            return f_att, f
        # ahead: the obstacle lies towards the drone's goal (-normal . goal direction > 0)
        ahead = np.clip(-(normal * u[:, None, :]).sum(axis=2), 0.0, 1.0) * near      # (N, O)
        self.vortex[~(ahead > 0.1).any(axis=0)] = 0                  # passed (or left): release
        active = self.vortex != 0
        if active.any():
            tangent = np.stack([-normal[..., 1], normal[..., 0]], axis=2) * self.vortex[None, :, None]
            w = np.where(active[None, :], np.clip(1.0 - rho / p.d_l, 0.0, 1.0) * ahead, 0.0)
            f[:, :2] += p.vortex_gain * (w[..., None] * tangent).sum(axis=1)
        return f_att, f

    def _direction(self, q: np.ndarray, goals: np.ndarray, t: float, obs_idx: np.ndarray) -> np.ndarray:
        """Vortex sign per obstacle: +1 = counter-clockwise normal rotation = pass on the right."""
        c = q[:, :2].mean(axis=0)
        u = goals[:, :2].mean(axis=0) - c
        w = self.obs.centers(t)[obs_idx, :2] - c
        lateral = u[0] * w[:, 1] - u[1] * w[:, 0]                    # > 0: obstacle left of the line
        return np.where(lateral >= 0.0, 1, -1)

    def keep(self, idx: np.ndarray) -> None:
        """Reset the stall timers of vehicles leaving the formation (reconfiguration)."""
        mask = np.ones(self.stall_time.size, bool)
        mask[idx] = False
        self.stall_time[mask] = 0.0
        self.best_dist[mask] = np.inf
        self.v_avg[mask] = 0.0


def _unit_to_goal(q: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """(N, 2) horizontal unit directions from q to the goals (0 at a goal)."""
    g = goals[:, :2] - q[:, :2]
    return g / np.maximum(row_norm(g), 1e-9)[:, None]
