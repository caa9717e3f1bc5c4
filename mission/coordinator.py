"""The 3D-APF + constraint-dynamics formation coordinator (method "apf-cd").

Each call to `step` (one coordinator period 1/rate_hz) integrates the reference (virtual)
formation in sub-steps of scenario.dt_s:

    f   = field(q) + separation(q) + leash(q, measured)
    v+  = constraint-dynamics step with drag (linearly implicit, mission.dynamics)
    a   = limit_acceleration((v+ - v) / dt),   v+ = limit_speed(v + a dt),   q+ = q + v+ dt
    q+, v+ = enforce_separation(q+, v+)

and sends every vehicle its reference position with velocity and acceleration feed-forward.
Everything is in the scenario's common ENU frame.

Leash: the metrics are on measured positions, so the reference must not run away from vehicles
that cannot follow (wind, a weak motor). A reference drone farther than LEASH_DEADBAND_M from its
measured vehicle gets a pull back, LEASH_GAIN * (|e| - deadband) along -e; inside the deadband
the leash is off, so with good tracking the reference dynamics are exactly the method's.

With constraints disabled the reference drones fly the field independently (drag only); `edges`
and `desired` still describe the formation graph, so formation error stays measurable.
"""
from __future__ import annotations

import numpy as np

from mission.config import Scenario
from mission.dynamics import ConstraintDynamics
from mission.field import Field
from mission.formation import build_edges, desired_distances, rigidity_report, reconfigure
from mission.obstacles import Obstacles
from mission.reference import enforce_separation, limit_acceleration, limit_speed, separation_force
from mission.runner import FleetSetpoint, FleetState

LEASH_DEADBAND_M = 1.0
LEASH_GAIN = 4.0          # 1/s^2


class Coordinator:
    def __init__(self, scenario: Scenario, start_pos: np.ndarray):
        start = np.asarray(start_pos, dtype=float)
        n = scenario.vehicles.count
        if start.shape != (n, 3) or not np.all(np.isfinite(start)):
            raise ValueError(f"start_pos must be finite ({n}, 3) ENU, got shape {start.shape}")
        if not scenario.rate_hz > 0 or not scenario.dt_s > 0:
            raise ValueError(f"rate_hz and dt must be > 0, got rate_hz={scenario.rate_hz!r} dt={scenario.dt_s!r}")
        self.scenario = scenario
        self.n = n
        self.obstacles = Obstacles.from_specs(scenario.obstacles)
        self.field = Field(scenario.field, self.obstacles, n)
        self.active = np.ones(n, dtype=bool)
        self.offsets = np.array(scenario.formation.offsets, dtype=float)
        self.goals = np.asarray(scenario.target, dtype=float) + self.offsets
        self.ref_pos = start.copy()
        self.ref_vel = np.zeros((n, 3))
        self.ref_acc = np.zeros((n, 3))
        self.n_sub = max(1, int(round(1.0 / (scenario.rate_hz * scenario.dt_s))))
        self.dt = 1.0 / (scenario.rate_hz * self.n_sub)   # sub-steps tile the period exactly
        self._t = 0.0
        self._rebuild(scenario.constraints.edges, scenario.constraints.explicit_edges)

    # ---- formation graph ---------------------------------------------------------------------
    def _rebuild(self, mode: str, explicit=()) -> None:
        idx = np.flatnonzero(self.active)
        c = self.scenario.constraints
        # The formation graph exists (for the metrics) even when its constraints are disabled.
        local = build_edges(mode, self.offsets[idx], explicit) if idx.size >= 2 else np.zeros((0, 2), int)
        self.edges = idx[local]
        self.desired = desired_distances(self.offsets, self.edges)
        self._idx = idx
        used = local if c.enabled else np.zeros((0, 2), int)
        self.dynamics = ConstraintDynamics(idx.size, used, self.desired[:used.shape[0]], c.ks, c.kd,
                                           self.scenario.limits.drag_per_s)

    def remove_vehicle(self, i: int) -> None:
        """Reconfigure without vehicle i: new slots, a new rigid edge set, new desired distances."""
        if not (0 <= i < self.n):
            raise ValueError(f"remove_vehicle: index {i} out of range for {self.n} vehicles")
        if not self.active[i]:
            return
        self.active[i] = False
        keep = np.flatnonzero(self.active)
        self.field.keep(keep)
        f = self.scenario.formation
        if keep.size:
            rel = self.ref_pos[keep] - self.ref_pos[keep].mean(axis=0)
            self.offsets[keep] = reconfigure(f.shape, f.spacing_m, self.offsets, keep, rel)
            self.goals[keep] = np.asarray(self.scenario.target, dtype=float) + self.offsets[keep]
        mode = self.scenario.constraints.edges
        explicit = ()
        if mode == "explicit":
            # keep the user's edges among survivors if still rigid, else fall back to auto-rigid
            pos = {int(v): k for k, v in enumerate(keep)}
            kept = [(pos[a], pos[b]) for a, b in self.scenario.constraints.explicit_edges
                    if a in pos and b in pos]
            if keep.size >= 3 and kept and rigidity_report(self.offsets[keep], np.array(kept))["rigid"]:
                explicit = tuple(kept)
            else:
                mode = "auto-rigid" if keep.size >= 3 else "all-pairs"
        elif mode == "auto-rigid" and keep.size < 3:
            mode = "all-pairs"
        self._rebuild(mode, explicit)

    # ---- one coordinator period --------------------------------------------------------------
    def step(self, t: float, state: FleetState) -> FleetSetpoint:
        idx = self._idx
        sc = self.scenario
        q, v = self.ref_pos[idx], self.ref_vel[idx]
        goals = self.goals[idx]
        meas = np.asarray(state.pos, dtype=float)[idx]
        follow = np.asarray(state.healthy, dtype=bool)[idx] & np.all(np.isfinite(meas), axis=1)
        acc = np.zeros_like(q)
        for k in range(self.n_sub):
            ts = t + k * self.dt
            f = self.field.force(q, v, goals, ts, self.dt, idx)
            f += separation_force(q, sc.limits.min_separation_m, sc.field.separation_gain)
            f += self._leash(q, meas, follow)
            _, v_new = self.dynamics.step(q, v, f, self.dt)
            acc = limit_acceleration((v_new - v) / self.dt, v, sc.limits)
            v_new = limit_speed(v + acc * self.dt, sc.limits)
            acc = (v_new - v) / self.dt
            q, v = enforce_separation(q + v_new * self.dt, v_new, sc.limits.min_separation_m)
        self.ref_pos[idx], self.ref_vel[idx], self.ref_acc[idx] = q, v, acc
        pos = np.full((self.n, 3), np.nan)
        vel = np.full((self.n, 3), np.nan)
        acc_out = np.full((self.n, 3), np.nan)
        pos[idx], vel[idx], acc_out[idx] = q, v, acc
        return FleetSetpoint(pos=pos, vel=vel, acc=acc_out)

    @staticmethod
    def _leash(q: np.ndarray, meas: np.ndarray, follow: np.ndarray) -> np.ndarray:
        e = np.where(follow[:, None], q - np.nan_to_num(meas), 0.0)
        dist = np.linalg.norm(e, axis=1)
        pull = LEASH_GAIN * np.maximum(dist - LEASH_DEADBAND_M, 0.0) / np.maximum(dist, 1e-9)
        return -pull[:, None] * e


def make_controller(scenario: Scenario, start_pos: np.ndarray):
    """The controller for scenario.method: the Coordinator for "apf-cd", else a baseline.

    Baselines live in mission.baselines as BASELINES: {method name: class with the same
    interface (__init__(scenario, start_pos), step, remove_vehicle, ref_pos, edges, desired)}.
    """
    if scenario.method == "apf-cd":
        return Coordinator(scenario, start_pos)
    from mission import baselines  # imported lazily: optional module, owned by the config engineer
    table = getattr(baselines, "BASELINES", {})
    if scenario.method not in table:
        raise ValueError(f"method {scenario.method!r}: no controller (known: apf-cd, {', '.join(table)})")
    return table[scenario.method](scenario, start_pos)
