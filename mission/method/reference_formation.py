"""What every formation-keeping method shares (mission.method.registry): the reference (virtual)
formation the vehicles are sent, and its bookkeeping.

A `ReferenceFormation` holds each vehicle's goal (target + slot offset), the reference state
(ref_pos, ref_vel, ref_acc), the obstacles and the 3D-APF field the reference flies, the formation
graph (`edges`, `desired`: the metrics measure the formation on it), the sub-step clock that keeps
the reference on vehicle time (catch-up after skipped cycles), the leash to the measured vehicles,
and the reconfiguration when a vehicle is lost (new slots and goals for the survivors, a new
graph). A method adds how it integrates the reference: `step` (the contracts.controller.Controller
protocol); the coordinator (mission.method.coordinator) also keeps constraint dynamics on the
graph, rebuilt with it (`_rebuild`).

Leash: the metrics are on measured positions, so the reference must not run away from vehicles
that cannot follow (wind, a weak motor). A reference drone farther than LEASH_DEADBAND_M from its
measured vehicle gets a pull back, LEASH_GAIN * (|e| - deadband) along -e; inside the deadband
the leash is off, so with good tracking the reference dynamics are exactly the method's. As a
last resort the coordinator clamps the reference to LEASH_MAX_M of its vehicle (the paper
parameter set commands far more than a quadrotor can fly; without the clamp its reference runs away).
"""
from __future__ import annotations

import numpy as np

from mission.config.types import Scenario
from mission.method import kernels
from mission.method.field import Field
from mission.method.formation import build_edges, desired_distances, reconfigure, rigidity_report
from mission.method.obstacles import Obstacles

LEASH_DEADBAND_M = 1.0
LEASH_GAIN = 4.0          # 1/s^2
LEASH_MAX_M = 3.0         # hard limit: the reference is kept within this of its measured vehicle
LEASH_MIN_SPEED_MPS = 0.1 # below this the reference has no direction of motion: the leash is symmetric
# A ground station that falls behind its vehicles (load, a slow link) skips cycles; the reference
# then catches up on vehicle time, at most this many periods at once so a long stall is not replayed.
MAX_CATCHUP_PERIODS = 5


class ReferenceFormation:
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
        self._a_ext = np.zeros((n, 3))    # last limited response to the external forces
        self.n_sub = max(1, int(round(1.0 / (scenario.rate_hz * scenario.dt_s))))
        self.dt = 1.0 / (scenario.rate_hz * self.n_sub)   # sub-steps tile the period exactly
        self._t: float | None = None     # vehicle time the reference was last integrated to
        self._rebuild(scenario.constraints.edges, scenario.constraints.explicit_edges)

    def _substeps(self, t: float) -> int:
        """Sub-steps that bring the reference to vehicle time t: one period per call at the
        coordinator rate, more when cycles were skipped (the reference keeps vehicle time)."""
        elapsed = 1.0 / self.scenario.rate_hz if self._t is None else t - self._t
        self._t = t
        return min(max(round(elapsed / self.dt), 1), MAX_CATCHUP_PERIODS * self.n_sub)   # (np.clip: 10 us)

    # ---- formation graph ---------------------------------------------------------------------
    def _rebuild(self, mode: str, explicit=(), from_current: bool = False) -> np.ndarray:
        """The formation graph of the active vehicles: `edges` (full indices), `desired` (their
        lengths in the slots) and `_idx` (the active rows); returns the edges in active-row
        indices. `from_current`: rebuilt after a loss (the coordinator then starts its constraint
        lengths from the current distances)."""
        idx = np.flatnonzero(self.active)
        local = build_edges(mode, self.offsets[idx], explicit) if idx.size >= 2 else np.zeros((0, 2), int)
        self.edges = idx[local]
        self.desired = desired_distances(self.offsets, self.edges)
        self._idx = idx
        return local

    def remove_vehicle(self, i: int) -> None:
        """Reconfigure without vehicle i: new slots, a new rigid edge set, new desired distances
        (`desired`)."""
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
        self._rebuild(mode, explicit, from_current=True)

    # ---- the leash (module docstring) --------------------------------------------------------
    @staticmethod
    def _lead(q: np.ndarray, v: np.ndarray, meas: np.ndarray, follow: np.ndarray) -> np.ndarray:
        """How far each reference runs ahead of its vehicle: q - meas without the part where the
        vehicle is *ahead* along the reference's motion. A vehicle overshooting its reference
        (a real autopilot's own shaping, stale setpoints) is brought back by its own position
        loop; dragging the reference along with it feeds the overshoot back into the setpoints
        (seen on ArduCopter SITL: references dragged up to 75 m above a 30 m goal)."""
        return kernels.lead(*_leash_args(q, v, meas, follow), LEASH_MIN_SPEED_MPS)

    @classmethod
    def _hard_leash(cls, q: np.ndarray, v: np.ndarray, meas: np.ndarray, follow: np.ndarray):
        """Clamp the reference to LEASH_MAX_M ahead of its vehicle, dropping the velocity that
        would take it farther (only reached when a vehicle cannot fly what it is sent)."""
        return kernels.hard_leash(*_leash_args(q, v, meas, follow), LEASH_MIN_SPEED_MPS, LEASH_MAX_M)

    @classmethod
    def _leash(cls, q: np.ndarray, v: np.ndarray, meas: np.ndarray, follow: np.ndarray) -> np.ndarray:
        """The pull back LEASH_GAIN * (|e| - deadband) along -e of the lead e (module docstring)."""
        return kernels.leash(*_leash_args(q, v, meas, follow), LEASH_MIN_SPEED_MPS, LEASH_DEADBAND_M, LEASH_GAIN)


def _leash_args(q, v, meas, follow):
    return (np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(v, dtype=float),
            np.ascontiguousarray(meas, dtype=float), np.ascontiguousarray(follow, dtype=np.bool_))
