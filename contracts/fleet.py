"""The fleet seam: what a backend (in-process physics, MAVLink over UDP, ...) reports and takes.

A backend implements `Fleet`; the mission loop (mission.app.runner.fly_mission) reads `FleetState`
and sends `FleetSetpoint`. Time is the vehicles' clock, never wall time.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class FleetState:
    t: float                 # s, vehicle clock since mission start
    pos: np.ndarray          # (N, 3) ENU m, common frame
    vel: np.ndarray          # (N, 3) ENU m/s
    tilt: np.ndarray         # (N,) rad
    healthy: np.ndarray      # (N,) bool; False = telemetry missing/non-finite, do not follow
    battery: np.ndarray | None = None   # (N,) remaining charge fraction, NaN unknown; None: no data
    # (N,) what each vehicle itself reports failing ("barometer, compass"; "" = nothing); None: no data
    faults: tuple[str, ...] | None = None
    # (N,) s, each vehicle's own clock at its sample (their rates may differ); None: all run on t
    clock: np.ndarray | None = None


@dataclass(frozen=True)
class FleetSetpoint:
    pos: np.ndarray          # (N, 3) ENU m; a row of NaN = do not command that vehicle
    vel: np.ndarray          # (N, 3) ENU m/s feed-forward
    acc: np.ndarray          # (N, 3) ENU m/s^2 feed-forward


class Fleet(Protocol):
    n: int
    # (N,) 1/s: each vehicle's linear drag over mass that its own controller leaves uncompensated
    # (0: none, or not known); the backend adds drag x velocity to the acceleration it sends
    drag_per_s: np.ndarray

    def state(self) -> FleetState: ...

    def send(self, sp: FleetSetpoint) -> None: ...

    def advance_to(self, t: float) -> FleetState:
        """Return once the vehicles' clock reached t (in-process: step physics; UDP: receive)."""
        ...

    def retire(self, i: int, reason: str) -> None:
        """Take vehicle i out of the formation for good and land it; it gets no more setpoints."""
        ...
