"""The paper's baselines (its Table 3) as documented simple versions, selectable by `method`.

Each is a `Coordinator` with a different formation-keeping law: it reuses the coordinator's
obstacle shapes, 3D-APF (`mission.field.Field`, including the stall/vortex escape), reference
limits and separation (`mission.reference`), drag integration (`ConstraintDynamics` without
edges), leash to the measured vehicles, and reconfiguration on vehicle loss. So a comparison on
the same scenario differs only in how the formation is kept. There are no constraint forces:
`edges` / `desired` are the scenario's constraint-edge set, kept only so the metrics measure the
same edges as for apf-cd (`constraints.enabled` does not change a baseline).

- LeaderFollower: the leader (lowest active index, vehicle 0 at the start) flies the 3D-APF to its
  goal. Each follower tracks leader + (its offset - the leader's offset) with a PD law plus the
  leader's acceleration and drag as feed-forward, and adds the field's obstacle terms (horizontal
  repulsion, vertical field) for itself:
      f_i = a_L + c v_i + KP_F (p_L + o_i - o_L - q_i) + KD_F (v_L - v_i) + f_rep_i + f_vert_i
  Its known weakness: the leader plans for itself only; followers get pushed off their slots.
- VirtualStructure: one rigid virtual body (centroid c, velocity v_c, translation only) carries
  the slots s_i = c + o_i. The body moves under the APF evaluated at every slot:
      a_c = mean_i f_att(s_i) + sum_i (f_field(s_i) - f_att(s_i)) + mean_i leash_i
  attraction averaged (the body is N unit masses, and with m = k = 2 that is the centroid's own
  attraction), obstacle terms summed so a barrier is not diluted by the number of slots.
  Vehicles not on their slots (at the start, after a reconfiguration) are blended in: the
  reference is s_i + e_i with e_i decaying as exp(-t / BLEND_TAU_S).
- BehaviorBased: every vehicle sums weighted behaviours:
      f_i = W_GOAL f_att_i + W_AVOID (f_field_i - f_att_i) + W_FORM f_form_i + W_SEP f_sep_i
      f_form_i = K_FORM (mean(q) + o_i - q_i) + D_FORM (mean(v) - v_i)
  (formation-keeping towards the slot around the current centroid, separation from
  `separation_force`).
"""
from __future__ import annotations

import numpy as np

from mission.config import Scenario
from mission.coordinator import Coordinator
from mission.dynamics import ConstraintDynamics
from mission.formation import build_edges, desired_distances
from mission.reference import enforce_separation, limit_acceleration, limit_speed, separation_force
from mission.runner import FleetSetpoint, FleetState

# Leader-follower tracking gains: critically damped (KD_F = 2 sqrt(KP_F)), 1 s time constant scale.
KP_F = 4.0             # 1/s^2
KD_F = 4.0             # 1/s
# Virtual structure: time constant of blending a vehicle onto its slot.
BLEND_TAU_S = 2.0
# Behaviour weights and formation-keeping gains (critically damped like the follower law).
W_GOAL, W_AVOID, W_FORM, W_SEP = 1.0, 1.0, 1.0, 1.0
K_FORM = 4.0           # 1/s^2
D_FORM = 4.0           # 1/s


class _Baseline(Coordinator):
    """Shared step loop: sub-steps of the reference at scenario.dt_s, limits, setpoints.

    A subclass defines `_substep(ts, q, v, a, meas, follow) -> (q, v, a)` for the active rows.
    """

    def _rebuild(self, mode: str, explicit=()) -> None:
        # edge set for the metrics only, whatever constraints.enabled says; no constraint forces
        idx = np.flatnonzero(self.active)
        local = build_edges(mode, self.offsets[idx], explicit) if idx.size >= 2 else np.zeros((0, 2), int)
        self.edges = idx[local]
        self.desired = desired_distances(self.offsets, self.edges)
        self._idx = idx
        self.dynamics = ConstraintDynamics(idx.size, np.zeros((0, 2), int), np.zeros(0), 0.0, 0.0,
                                           self.scenario.limits.drag_per_s)

    def _integrate(self, q: np.ndarray, v: np.ndarray, f: np.ndarray,
                   dynamics: ConstraintDynamics | None = None, separate: bool = True):
        """One sub-step under force f, exactly as the coordinator integrates (drag, limits)."""
        lim = self.scenario.limits
        _, v_new = (dynamics or self.dynamics).step(q, v, f, self.dt)
        acc = limit_acceleration((v_new - v) / self.dt, v, lim)
        v_new = limit_speed(v + acc * self.dt, lim)
        acc = (v_new - v) / self.dt
        q_new = q + v_new * self.dt
        if separate:
            q_new, v_new = enforce_separation(q_new, v_new, lim.min_separation_m)
        return q_new, v_new, acc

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
        for k in range(self.n_sub):
            q, v, a = self._substep(t + k * self.dt, q, v, a, meas, follow)
        self.ref_pos[idx], self.ref_vel[idx], self.ref_acc[idx] = q, v, a
        pos[idx], vel[idx], acc[idx] = q, v, a
        return FleetSetpoint(pos=pos, vel=vel, acc=acc)

    def _obstacle_terms(self, q, goals, ts) -> np.ndarray:
        """Horizontal repulsion + vertical field (no attraction, no stall logic)."""
        return self.field.repulsive(q, ts)[0] + self.field.vertical(q, goals, ts)


class LeaderFollower(_Baseline):
    """Leader flies the APF; followers track leader + offset (module docstring)."""

    @property
    def leader(self) -> int:
        """Full index of the current leader (lowest active index)."""
        return int(self._idx[0])

    def _substep(self, ts, q, v, a, meas, follow):
        sc = self.scenario
        idx = self._idx
        goals = self.goals[idx]
        f = separation_force(q, sc.limits.min_separation_m, sc.field.separation_gain)
        f += self._leash(q, meas, follow)
        f[:1] += self.field.force(q[:1], v[:1], goals[:1], ts, self.dt, idx[:1])
        if idx.size > 1:
            o = self.offsets[idx]
            target = q[0] + o[1:] - o[0]
            f[1:] += (a[0] + sc.limits.drag_per_s * v[1:] + KP_F * (target - q[1:])
                      + KD_F * (v[0] - v[1:]) + self._obstacle_terms(q[1:], goals[1:], ts))
        return self._integrate(q, v, f)


class VirtualStructure(_Baseline):
    """A rigid virtual body moved by the APF at its slots (module docstring)."""

    def __init__(self, scenario: Scenario, start_pos: np.ndarray):
        super().__init__(scenario, start_pos)
        self._reset_body()

    def _reset_body(self) -> None:
        idx = self._idx
        self.body_pos = self.ref_pos[idx].mean(axis=0, keepdims=True) if idx.size else np.zeros((1, 3))
        self.body_vel = self.ref_vel[idx].mean(axis=0, keepdims=True) if idx.size else np.zeros((1, 3))
        self.body_acc = np.zeros((1, 3))
        self.blend = self.ref_pos - (self.body_pos + self.offsets)   # (N, 3) decays to 0
        self._body_dyn = ConstraintDynamics(1, np.zeros((0, 2), int), np.zeros(0), 0.0, 0.0,
                                            self.scenario.limits.drag_per_s)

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
        f_att = self.field.attractive(slots, goals)
        f_all = self.field.force(slots, v_b, goals, ts, self.dt, idx)
        f_body = (f_att.mean(axis=0) + (f_all - f_att).sum(axis=0)
                  + self._leash(q, meas, follow).mean(axis=0))[None, :]
        # slots keep their spacing, so the body needs no separation projection
        self.body_pos, self.body_vel, self.body_acc = self._integrate(
            self.body_pos, self.body_vel, f_body, self._body_dyn, separate=False)
        self.blend[idx] *= np.exp(-self.dt / BLEND_TAU_S)
        e = self.blend[idx]
        # blending paths may cross; the projection is inactive once every vehicle is on its slot
        q_new, v_new = enforce_separation(self.body_pos + o + e, self.body_vel - e / BLEND_TAU_S,
                                          self.scenario.limits.min_separation_m)
        return q_new, v_new, self.body_acc + e / BLEND_TAU_S ** 2


class BehaviorBased(_Baseline):
    """Weighted sum of goal, avoidance, formation-keeping and separation behaviours."""

    def _substep(self, ts, q, v, a, meas, follow):
        sc = self.scenario
        idx = self._idx
        goals = self.goals[idx]
        f_att = self.field.attractive(q, goals)
        f_field = self.field.force(q, v, goals, ts, self.dt, idx)
        f_form = K_FORM * (q.mean(axis=0) + self.offsets[idx] - q) + D_FORM * (v.mean(axis=0) - v)
        f_sep = separation_force(q, sc.limits.min_separation_m, sc.field.separation_gain)
        f = (W_GOAL * f_att + W_AVOID * (f_field - f_att) + W_FORM * f_form + W_SEP * f_sep
             + self._leash(q, meas, follow))
        return self._integrate(q, v, f)


BASELINES = {
    "leader-follower": LeaderFollower,
    "virtual-structure": VirtualStructure,
    "behavior": BehaviorBased,
}
