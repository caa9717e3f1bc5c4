"""Assembly: bring vehicles that stand wherever they are onto the formation's start slots.

1. Assign vehicles to slots with the least total distance (Hungarian method, scipy's
   linear_sum_assignment).
2. Fly there without conflicts in three synchronised phases: every vehicle climbs vertically to its
   own altitude layer, flies horizontally inside that layer to above its slot, then descends
   vertically onto the slot. Vertical moves happen at distinct horizontal positions and horizontal
   moves at distinct altitudes, so no two paths come closer than the layer spacing or the smaller
   of the start/slot separations.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AssemblyPlan:
    slot_of_vehicle: np.ndarray      # (N,) slot index assigned to each vehicle
    phases: tuple[np.ndarray, ...]   # waypoint sets, each (N, 3) ENU: climb, transfer, descend


def assign_slots(current: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """(N,) slot index of each vehicle, with the least total distance between them."""
    current = np.asarray(current, dtype=float)
    slots = np.asarray(slots, dtype=float)
    if current.shape != slots.shape or current.ndim != 2 or current.shape[1] != 3:
        raise ValueError(f"current and slots must both be (N, 3), got {current.shape} and {slots.shape}")
    cost = np.linalg.norm(current[:, None, :] - slots[None, :, :], axis=-1)
    # imported here: scipy.optimize is ~0.3 s of every `formation` process's start-up (mission.app.live)
    from scipy.optimize import linear_sum_assignment
    vehicles, slot_idx = linear_sum_assignment(cost)
    slot_of_vehicle = np.empty(len(current), dtype=int)
    slot_of_vehicle[vehicles] = slot_idx
    return slot_of_vehicle


def plan_assembly(current: np.ndarray, slots: np.ndarray, layer_base_m: float,
                  layer_spacing_m: float) -> AssemblyPlan:
    if layer_spacing_m <= 0:
        raise ValueError(f"layer_spacing_m: must be > 0 (got {layer_spacing_m!r})")
    slot_of_vehicle = assign_slots(current, slots)
    current = np.asarray(current, dtype=float)
    slots = np.asarray(slots, dtype=float)
    target = slots[slot_of_vehicle]
    # Longest transfers get the lowest layers: they spend the most time in transit, and the climb
    # for everyone else is then over vehicles that are already out of the way.
    order = np.argsort(-np.linalg.norm((target - current)[:, :2], axis=1), kind="stable")
    layer = np.empty(len(current))
    base = max(layer_base_m, float(current[:, 2].max()), float(slots[:, 2].max()))
    layer[order] = base + layer_spacing_m * np.arange(len(current))
    climb = np.column_stack([current[:, :2], layer])
    transfer = np.column_stack([target[:, :2], layer])
    return AssemblyPlan(slot_of_vehicle=slot_of_vehicle, phases=(climb, transfer, target))
