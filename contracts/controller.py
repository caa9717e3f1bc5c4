"""The controller seam: what the mission loop asks of a formation controller.

Implemented by mission.method.coordinator.Coordinator (APF + constraint dynamics) and the baselines in
mission.method.baselines (siblings over mission.method.reference_formation); mission.method.registry.make_controller picks one per scenario.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from contracts.fleet import FleetSetpoint, FleetState


class Controller(Protocol):
    """One coordinator period per `step`; all positions in the scenario's common ENU frame.

    The mission loop also reads, when a controller has them, ``ref_pos`` ((N, 3) reference
    positions, recorded in the trajectory) and ``goals`` ((N, 3) per-vehicle goals, which move
    when the formation reconfigures); without ``goals`` the scenario's are used.
    """
    edges: np.ndarray        # (E, 2) int: the formation graph's vehicle pairs
    desired: np.ndarray      # (E,) m: the desired length of each edge

    def step(self, t: float, state: FleetState) -> FleetSetpoint:
        """Setpoints for vehicle time t (s since mission start) from the measured state."""
        ...

    def remove_vehicle(self, i: int) -> None:
        """Reconfigure the formation without vehicle i (lost or retired); new edges/desired."""
        ...
