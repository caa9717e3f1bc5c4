"""The separation guard: measured vehicles are never flown into each other.

The coordinator keeps its *reference* drones apart (mission.method.reference.enforce_separation), but a
vehicle that does not follow its reference - a starved ground station, a lagging link, an
autopilot integrating a stale setpoint - can still close on another. The guard looks only at
measured positions: each pair of flying vehicles closer than ``distance_m`` gets, instead of its
reference, a setpoint at its measured position pushed apart along the pair's axis, with zero
velocity and acceleration (a brake), until the pair is RELEASE_FACTOR x ``distance_m`` apart
again. The first time a pair is guarded (and each time again after a release) is an event.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from contracts.fleet import FleetSetpoint, FleetState

# A guarded pair is released this far apart (x distance_m): no chattering at the threshold.
RELEASE_FACTOR = 1.5


class SeparationGuard:
    def __init__(self, distance_m: float):
        self.distance_m = float(distance_m)
        self._held: set[tuple[int, int]] = set()

    def apply(self, state: FleetState, sp: FleetSetpoint, flying: np.ndarray, t: float,
              events: list) -> FleetSetpoint:
        """sp with every too-close pair among the ``flying`` vehicles braked and pushed apart."""
        if self.distance_m <= 0:
            return sp
        idx = np.flatnonzero(flying & np.all(np.isfinite(state.pos), axis=1))
        if idx.size < 2:
            self._held.clear()
            return sp
        pos = np.asarray(state.pos, dtype=float)[idx]
        release = RELEASE_FACTOR * self.distance_m
        near = cKDTree(pos).query_pairs(release, output_type="ndarray")
        if near.size == 0:
            self._held.clear()
            return sp
        pairs = idx[near]
        d = np.linalg.norm(pos[near[:, 0]] - pos[near[:, 1]], axis=1)
        keys = [tuple(p) for p in pairs.tolist()]
        held_before = self._held
        guarded = np.array([d[k] < self.distance_m or key in held_before for k, key in enumerate(keys)])
        self._held = {key for key, g in zip(keys, guarded) if g}
        for key, dist in zip(keys, d):
            if key in self._held and key not in held_before:
                events.append({"t": float(t), "vehicle": key[0], "event": "separation_guard",
                               "detail": f"vehicles {key[0]} and {key[1]} measured {dist:.2f} m apart "
                                         f"(guard {self.distance_m:g} m): braking both"})
        if not guarded.any():
            return sp
        a, b = pairs[guarded, 0], pairs[guarded, 1]
        pa, pb = np.asarray(state.pos, dtype=float)[a], np.asarray(state.pos, dtype=float)[b]
        gap = pa - pb
        dist = np.maximum(d[guarded], 1e-6)[:, None]
        # coincident vehicles: any horizontal axis will do
        unit = np.where(dist > 1e-3, gap / dist, np.array([1.0, 0.0, 0.0]))
        push = 0.5 * np.maximum(release - d[guarded], 0.0)[:, None] * unit
        target = np.asarray(state.pos, dtype=float).copy()
        moved = np.zeros(len(target), dtype=bool)
        np.add.at(target, a, push)
        np.add.at(target, b, -push)
        moved[a] = moved[b] = True
        pos_sp, vel_sp, acc_sp = (np.array(x, dtype=float) for x in (sp.pos, sp.vel, sp.acc))
        pos_sp[moved] = target[moved]
        vel_sp[moved] = 0.0
        acc_sp[moved] = 0.0
        return dataclasses.replace(sp, pos=pos_sp, vel=vel_sp, acc=acc_sp)
