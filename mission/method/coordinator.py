"""The 3D-APF + constraint-dynamics formation coordinator (method "apf-cd").

Each call to `step` (one coordinator period 1/rate_hz) integrates the reference (virtual)
formation in sub-steps of scenario.dt_s:

    f_goal  = speed_governor(cap(attraction + vertical + separation + leash - drag v))
    f_avoid = repulsion + vortex
    v+  = constraint-dynamics step (linearly implicit, mission.method.dynamics), split by linearity into
          a_corr (constraint spring + damping) and the responses a_goal, a_avoid to the forces;
          the rigid-rotation part of a_avoid is removed (one member's repulsion must not pitch
          the formation); a_ext = a_goal + a_avoid
    a_ext *= the largest scales in [0, 1] (horizontal, vertical) that keep every vehicle's
          a_corr + a_ext inside its caps (one pair for the whole formation), then rate-limited
          (jerk_max, again one fraction for all)
    a   = limit_acceleration(a_corr + a_ext) (per vehicle, a safety net), v+ = limit_speed(v + a dt)
    q+  = q + v+ dt
    q+, v+ = enforce_separation(q+, v+)

and sends every vehicle its reference position with velocity and acceleration feed-forward.
Everything is in the scenario's common ENU frame.

The reference's bookkeeping (goals, the graph, catch-up, the leash to the measured vehicles,
reconfiguration on a loss) is the base every method shares, mission.method.reference_formation.

With constraints disabled the reference drones fly the field independently (drag only); `edges`
and `desired` still describe the formation graph, so formation error stays measurable.
"""
from __future__ import annotations

import math

import numpy as np

from contracts.fleet import FleetSetpoint, FleetState
from mission.config.types import Scenario
from mission.method import kernels
from mission.method.dynamics import ConstraintDynamics
from mission.method.reference import SEPARATION_RANGE, kernel_limits
from mission.method.reference_formation import (LEASH_DEADBAND_M, LEASH_GAIN, LEASH_MIN_SPEED_MPS,
                                                ReferenceFormation)

# After a reconfiguration the constraint lengths move from the current distances to the new
# desired ones on a trapezoidal profile (rate and its change limited), so the survivors close
# ranks smoothly: the stiff constraints turn any step in a length into a jolt.
RECONFIG_RATE_MPS = 0.5
RECONFIG_ACCEL_MPS2 = 0.25
# The Coordinator catches up with sub-steps up to this many times dt_s long instead of more of
# them: a step that costs more the further behind it is falls further behind (on ArduCopter SITL
# at speedup 3 a 10-sub-step catch-up cost 66 ms a cycle and the reference ran at half speed).
# The constraint step is linearly implicit, so the longer sub-step stays stable.
CATCHUP_DT_FACTOR = 4


class Coordinator(ReferenceFormation):
    def __init__(self, scenario: Scenario, start_pos: np.ndarray):
        super().__init__(scenario, start_pos)
        lim = scenario.limits
        self._kernel_limits = kernel_limits(lim)
        self._kernel_separation = (float(lim.min_separation_m), float(scenario.field.separation_gain), SEPARATION_RANGE)
        self._kernel_leash = (LEASH_MIN_SPEED_MPS, LEASH_DEADBAND_M, LEASH_GAIN)

    def _catchup(self, t: float) -> tuple[int, float]:
        """(sub-steps, their length) to vehicle time t: on time exactly the method's dt; behind,
        the same time span in sub-steps at most CATCHUP_DT_FACTOR x dt long."""
        n = self._substeps(t)
        if n <= self.n_sub:
            return n, self.dt
        m = max(self.n_sub, math.ceil(n / CATCHUP_DT_FACTOR))
        return m, n * self.dt / m

    # ---- formation graph and its constraints -----------------------------------------------
    def _rebuild(self, mode: str, explicit=(), from_current: bool = False) -> None:
        """The formation graph (ReferenceFormation._rebuild; it exists for the metrics even when
        its constraints are disabled) and the constraint dynamics on it, their lengths from the
        current distances after a loss (RECONFIG_*)."""
        local = super()._rebuild(mode, explicit, from_current)
        idx = self._idx
        # the step's rows of the per-vehicle arrays: all of them (as views, no gather or
        # scatter copies) until a vehicle is lost
        self._rows = slice(None) if idx.size == self.n else idx
        self._idx64 = idx.astype(np.int64)
        c = self.scenario.constraints
        used = local if c.enabled else np.zeros((0, 2), int)
        # drag is applied (explicitly, it is not stiff) with the field force, before the caps
        start = self.desired[:used.shape[0]]
        if from_current and used.shape[0]:
            start = np.linalg.norm(self.ref_pos[self.edges[:, 0]] - self.ref_pos[self.edges[:, 1]], axis=1)
        self.dynamics = ConstraintDynamics(idx.size, used, start, c.ks, c.kd)
        self._length_rate = np.zeros(used.shape[0]) if from_current and used.shape[0] else None

    def _ramp_lengths(self, period: float) -> None:
        """Move the constraint lengths towards `desired` (trapezoidal profile, see RECONFIG_*)."""
        gap = self.desired - self.dynamics.desired
        want = np.sign(gap) * np.minimum(RECONFIG_RATE_MPS, np.sqrt(2.0 * RECONFIG_ACCEL_MPS2 * np.abs(gap)))
        self._length_rate += np.clip(want - self._length_rate, -RECONFIG_ACCEL_MPS2 * period,
                                     RECONFIG_ACCEL_MPS2 * period)
        step = self._length_rate * period
        # never step past the target
        self.dynamics.desired = np.where(np.abs(step) >= np.abs(gap), self.desired, self.dynamics.desired + step)
        if np.array_equal(self.dynamics.desired, self.desired):
            self._length_rate = None

    # ---- one coordinator period --------------------------------------------------------------
    def step(self, t: float, state: FleetState) -> FleetSetpoint:
        idx = self._idx
        sc = self.scenario
        if idx.size == 0:
            nan = np.full((self.n, 3), np.nan)
            return FleetSetpoint(pos=nan, vel=nan.copy(), acc=nan.copy())
        rows = self._rows
        q, v = self.ref_pos[rows], self.ref_vel[rows]       # (read only: the kernels return new arrays)
        goals = self.goals[rows]
        meas = np.asarray(state.pos, dtype=float)[rows]
        follow = np.asarray(state.healthy, dtype=bool)[rows] & np.isfinite(meas).all(axis=1)
        meas = np.where(follow[:, None], meas, 0.0)     # rows not followed are masked below
        coupled = self.dynamics.edges.shape[0] > 0
        n_steps, dt = self._catchup(t)
        if coupled and self._length_rate is not None:
            self._ramp_lengths(n_steps * dt)
        lim = sc.limits
        a_ext_prev = self._a_ext[rows]
        field, obstacles = self.field, self.obstacles
        idx64 = self._idx64
        drag, min_sep, jerk = float(lim.drag_per_s), float(lim.min_separation_m), lim.jerk_max_mps3
        # One sub-step (mission.method.kernels, compiled; the formulas are the functions named here):
        #   f_goal = speed_governor(limit_acceleration(field goal part + separation_force
        #            + leash - drag v)), f_avoid = the field's avoidance part
        # Goal seeking is capped per vehicle to what it can fly (the quadratic attraction
        # is tens of m/s^2 far out); avoidance stays whole so that, spread over a rigid
        # formation, one member's repulsion still outweighs the others' capped pull.
        #   the constraint solve (split_step), then coordinator_integrate:
        # One member's repulsion would pitch or yaw the whole formation about its centroid:
        # the avoidance response keeps no rigid rotation (remove_rotation, when coupled; goal
        # seeking keeps it, as that turns the formation onto its world-fixed slots).
        # Limits act on the response to the external forces only, as one scale pair (and one
        # rate-limit fraction) for the whole formation: that keeps the motion constraint-
        # consistent (J dv = 0), and the constraint correction is never weakened or delayed
        # (feasible_scale, rate_limit); then limit_acceleration(a_corr + a_ext), limit_speed,
        # q+ = q + v+ dt and enforce_separation.
        for k in range(n_steps):
            ts = t + k * dt
            f_goal, f_avoid = kernels.coordinator_forces(
                q, v, goals, meas, follow, dt, idx64, field._att, obstacles.kernel_args(ts),
                field.kernel_params, field.stall_time, field.best_dist, field.v_avg, field.vortex,
                self._kernel_separation, self._kernel_leash, drag, self._kernel_limits)
            a_corr, (a_goal, a_avoid) = self.dynamics.split_step(q, v, np.array([f_goal, f_avoid]), dt)
            q, v, acc, a_ext_prev = kernels.coordinator_integrate(
                q, v, a_corr, a_goal, a_avoid, a_ext_prev, coupled, self._kernel_limits, jerk * dt, min_sep, dt)
        q, v = self._hard_leash(q, v, meas, follow)
        self._a_ext[rows] = a_ext_prev
        self.ref_pos[rows], self.ref_vel[rows], self.ref_acc[rows] = q, v, acc
        if idx.size == self.n:
            return FleetSetpoint(pos=q, vel=v, acc=acc)    # (new arrays, copied into ref_*)
        pos = np.full((self.n, 3), np.nan)
        vel = np.full((self.n, 3), np.nan)
        acc_out = np.full((self.n, 3), np.nan)
        pos[idx], vel[idx], acc_out[idx] = q, v, acc
        return FleetSetpoint(pos=pos, vel=vel, acc=acc_out)
