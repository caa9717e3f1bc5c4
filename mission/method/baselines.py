"""The paper's baselines (its Table 3) as documented simple versions, selectable by `method`.

Each is a sibling of the `Coordinator` with a different formation-keeping law: both derive from
`mission.method.reference_formation.ReferenceFormation` (obstacle shapes, 3D-APF
`mission.method.field.Field` including the stall/vortex escape, split into a goal-seeking and an
avoidance part, leash to the measured vehicles, formation graph and reconfiguration on vehicle
loss), and a baseline uses the coordinator's reference limits, speed governor, jerk limit and
separation (`mission.method.reference`). Every baseline hands the same per-vehicle pipeline as the coordinator's uncoupled
case a goal-seeking force (capped to what a vehicle can fly) and an avoidance force (kept whole),
so a comparison on the same scenario differs only in how the formation is kept. There are no
constraint forces: `edges` / `desired` are the formation graph, kept for the metrics only
(`constraints.enabled` does not change a baseline).

- LeaderFollower: the leader (lowest active index, vehicle 0 at the start) flies the 3D-APF to its
  goal. Each follower tracks leader + (its offset - the leader's offset) with a PD law, the
  leader's acceleration as feed-forward and its own drag compensated, plus the field's obstacle
  terms for itself (vertical field in the goal part, horizontal repulsion as avoidance):
      goal_i  = a_L + KP_F (p_L + o_i - o_L - q_i) + KD_F (v_L - v_i) + f_vert_i
      avoid_i = f_rep_i
  Its known weakness: the leader plans for itself only; followers get pushed off their slots.
- VirtualStructure: one rigid virtual body (centroid c, velocity v_c, translation only) carries
  the slots s_i = c + o_i. The body moves under the field evaluated at every slot:
      goal_c  = mean_i goal(s_i) - drag v_c + mean_i leash_i,   avoid_c = sum_i avoid(s_i)
  goal seeking averaged (the body is N unit masses; with m = k = 2 that is the centroid's own
  attraction), avoidance summed so a barrier is not diluted by the number of slots.
  Vehicles not on their slots (at the start, after a reconfiguration) are blended in: the
  reference is s_i + e_i with e_i decaying as exp(-t / BLEND_TAU_S).
- BehaviorBased: every vehicle sums weighted behaviours:
      goal_i  = W_GOAL goal_field_i + W_FORM f_form_i + W_SEP f_sep_i - drag v_i + leash_i
      avoid_i = W_AVOID avoid_field_i
      f_form_i = K_FORM (mean(q) + o_i - q_i) + D_FORM (mean(v) - v_i)
  (formation keeping towards the slot around the current centroid, separation from
  `separation_force`).
"""
from __future__ import annotations

import numpy as np

from contracts.fleet import FleetSetpoint, FleetState
from mission.config.types import Scenario
from mission.method.reference import (enforce_separation, feasible_scale, limit_acceleration, limit_speed,
                               rate_limit, separation_force, speed_governor)
from mission.method.reference_formation import ReferenceFormation

# Leader-follower tracking gains: critically damped (KD_F = 2 sqrt(KP_F)).
KP_F = 4.0             # 1/s^2
KD_F = 4.0             # 1/s
# Virtual structure: time constant of blending a vehicle onto its slot.
BLEND_TAU_S = 2.0
# Behaviour weights and formation-keeping gains (critically damped like the follower law).
W_GOAL, W_AVOID, W_FORM, W_SEP = 1.0, 1.0, 1.0, 1.0
K_FORM = 4.0           # 1/s^2
D_FORM = 4.0           # 1/s


class _Baseline(ReferenceFormation):
    """Shared step loop: sub-steps of the reference at scenario.dt_s, limits, setpoints.

    A subclass defines `_substep(ts, q, v, a, meas, follow) -> (q, v, a)` for the active rows.
    """

    def _integrate(self, q, v, f_goal, f_avoid, a_prev, separate: bool = True):
        """One sub-step, as the coordinator integrates an uncoupled formation (per vehicle).

        Returns (q+, v+, acc, a_ext) with a_ext the rate-limited response (next a_prev).
        """
        lim = self.scenario.limits
        f = speed_governor(limit_acceleration(f_goal, v, lim) + f_avoid, v, lim)
        a_ext = f * feasible_scale(f, v, lim)[:, [0, 0, 1]]
        a_ext = rate_limit(a_ext, a_prev, lim.jerk_max_mps3 * self.dt, uniform=False)
        acc = limit_acceleration(a_ext, v, lim)
        v_new = limit_speed(v + acc * self.dt, lim)
        acc = (v_new - v) / self.dt
        q_new = q + v_new * self.dt
        if separate:
            q_new, v_new = enforce_separation(q_new, v_new, lim.min_separation_m)
        return q_new, v_new, acc, a_ext

    def step(self, t: float, state: FleetState) -> FleetSetpoint:
        idx = self._idx
        pos = np.full((self.n, 3), np.nan)
        vel = np.full((self.n, 3), np.nan)
        acc = np.full((self.n, 3), np.nan)
        if idx.size == 0:
            return FleetSetpoint(pos=pos, vel=vel, acc=acc)
        q, v, a = self.ref_pos[idx], self.ref_vel[idx], self.ref_acc[idx]
        meas = np.asarray(state.pos, dtype=float)[idx]
        follow = np.asarray(state.healthy, dtype=bool)[idx] & np.all(np.isfinite(meas), axis=1)
        for k in range(self._substeps(t)):
            q, v, a = self._substep(t + k * self.dt, q, v, a, meas, follow)
        self.ref_pos[idx], self.ref_vel[idx], self.ref_acc[idx] = q, v, a
        pos[idx], vel[idx], acc[idx] = q, v, a
        return FleetSetpoint(pos=pos, vel=vel, acc=acc)

    def _separation(self, q: np.ndarray) -> np.ndarray:
        lim = self.scenario.limits
        return separation_force(q, lim.min_separation_m, self.scenario.field.separation_gain)


class LeaderFollower(_Baseline):
    """Leader flies the APF; followers track leader + offset (module docstring)."""

    @property
    def leader(self) -> int:
        """Full index of the current leader (lowest active index)."""
        return int(self._idx[0])

    def _substep(self, ts, q, v, a, meas, follow):
        idx = self._idx
        goals = self.goals[idx]
        drag = self.scenario.limits.drag_per_s
        f_goal = self._separation(q) + self._leash(q, v, meas, follow)
        f_avoid = np.zeros_like(q)
        g_l, av_l = self.field.force(q[:1], v[:1], goals[:1], ts, self.dt, idx[:1])
        f_goal[:1] += g_l - drag * v[:1]
        f_avoid[:1] = av_l
        if idx.size > 1:
            o = self.offsets[idx]
            slot = q[0] + o[1:] - o[0]
            f_goal[1:] += (a[0] + KP_F * (slot - q[1:]) + KD_F * (v[0] - v[1:])
                           + self.field.vertical(q[1:], goals[1:], ts))
            f_avoid[1:] = self.field.repulsive(q[1:], ts)[0]
        q, v, acc, self._a_ext[idx] = self._integrate(q, v, f_goal, f_avoid, self._a_ext[idx])
        return q, v, acc


class VirtualStructure(_Baseline):
    """A rigid virtual body moved by the APF at its slots (module docstring)."""

    def __init__(self, scenario: Scenario, start_pos: np.ndarray):
        super().__init__(scenario, start_pos)
        self._reset_body()

    def _reset_body(self) -> None:
        idx = self._idx
        if idx.size:
            self.body_pos = self.ref_pos[idx].mean(axis=0, keepdims=True)
            self.body_vel = self.ref_vel[idx].mean(axis=0, keepdims=True)
        else:
            self.body_pos, self.body_vel = np.zeros((1, 3)), np.zeros((1, 3))
        self.body_acc = np.zeros((1, 3))
        self._body_a_ext = np.zeros((1, 3))
        self.blend = self.ref_pos - (self.body_pos + self.offsets)   # (N, 3) decays to 0

    def remove_vehicle(self, i: int) -> None:
        was_active = bool(0 <= i < self.n and self.active[i])
        super().remove_vehicle(i)
        if was_active:
            self._reset_body()     # new slots: blend the survivors onto them

    def _substep(self, ts, q, v, a, meas, follow):
        idx = self._idx
        o, goals = self.offsets[idx], self.goals[idx]
        slots = self.body_pos + o
        v_b = np.broadcast_to(self.body_vel, slots.shape)
        g, av = self.field.force(slots, v_b, goals, ts, self.dt, idx)
        f_goal = (g.mean(axis=0, keepdims=True) - self.scenario.limits.drag_per_s * self.body_vel
                  + self._leash(q, v, meas, follow).mean(axis=0, keepdims=True))
        f_avoid = av.sum(axis=0, keepdims=True)
        # slots keep their spacing, so the body needs no separation projection
        self.body_pos, self.body_vel, self.body_acc, self._body_a_ext = self._integrate(
            self.body_pos, self.body_vel, f_goal, f_avoid, self._body_a_ext, separate=False)
        self.blend[idx] *= np.exp(-self.dt / BLEND_TAU_S)
        e = self.blend[idx]
        # blending paths may cross; the projection is inactive once every vehicle is on its slot
        q_new, v_new = enforce_separation(self.body_pos + o + e, self.body_vel - e / BLEND_TAU_S,
                                          self.scenario.limits.min_separation_m)
        return q_new, v_new, self.body_acc + e / BLEND_TAU_S ** 2


class BehaviorBased(_Baseline):
    """Weighted sum of goal, avoidance, formation-keeping and separation behaviours."""

    def _substep(self, ts, q, v, a, meas, follow):
        idx = self._idx
        g, av = self.field.force(q, v, self.goals[idx], ts, self.dt, idx)
        f_form = K_FORM * (q.mean(axis=0) + self.offsets[idx] - q) + D_FORM * (v.mean(axis=0) - v)
        f_goal = (W_GOAL * g + W_FORM * f_form + W_SEP * self._separation(q)
                  - self.scenario.limits.drag_per_s * v + self._leash(q, v, meas, follow))
        q, v, acc, self._a_ext[idx] = self._integrate(q, v, f_goal, W_AVOID * av, self._a_ext[idx])
        return q, v, acc
