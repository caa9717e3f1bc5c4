"""Mission time <-> one vehicle's own clock (seconds since its boot).

At mission start every vehicle's clock is taken at one wall instant (t0); from then on the vehicle
at mission time t is the vehicle at its clock t0 + t + offset(t). The offset is 0 while the
vehicles' clocks run at one rate. When they do not - real PX4 SITL is lockstep and falls behind a
requested speed factor on a busy host while ArduCopter SITL keeps its own; two simulator processes
under load - the fleet follows the slowest and a vehicle found ahead of mission time by more than
the fleet's allowed lag is re-anchored: its offset grows by the lead, so the coordinator steers on
where it is now, not where it was seconds ago (measured: 2 PX4 + 1 ArduCopter at speed 3 on a
loaded host, ArduCopter 36 s ahead after 25 s wall without it, and two vehicles flown to 0.62 m).
The steps are kept (the flight's sidecar), so a replay samples the tlog exactly as the flight did.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ClockMap:
    t0_s: float                                                # the vehicle's clock at mission time 0
    steps: list[tuple[float, float]] = field(default_factory=list)   # (mission t from, total offset s)

    @property
    def offset_s(self) -> float:
        return self.steps[-1][1] if self.steps else 0.0

    def skip(self, t: float, lead_s: float) -> None:
        """From mission time t on, the vehicle's clock is lead_s further on."""
        if lead_s <= 0:
            raise ValueError(f"a clock map only skips forward, got lead {lead_s!r} s")
        self.steps.append((float(t), self.offset_s + float(lead_s)))

    def clock(self, t):
        """The vehicle's clock at mission time(s) t."""
        t = np.asarray(t, dtype=float)
        return self.t0_s + t + self._offset_at(t)

    def mission(self, clock):
        """Mission time(s) of vehicle clock value(s); clock values a skip jumped over map to its instant."""
        c = np.asarray(clock, dtype=float)
        if not self.steps:
            return c - self.t0_s
        t_k, off_k = np.array(self.steps).T
        off_before = np.concatenate([[0.0], off_k[:-1]])
        k = np.searchsorted(self.t0_s + t_k + off_before, c, side="right") - 1   # last step begun before c
        off = np.where(k >= 0, off_k[np.maximum(k, 0)], 0.0)
        return np.maximum(c - self.t0_s - off, np.where(k >= 0, t_k[np.maximum(k, 0)], -np.inf))

    def _offset_at(self, t: np.ndarray) -> np.ndarray:
        if not self.steps:
            return np.zeros_like(t)
        t_k, off_k = np.array(self.steps).T
        k = np.searchsorted(t_k, t + 1e-9, side="right") - 1
        return np.where(k >= 0, off_k[np.maximum(k, 0)], 0.0)

    def as_list(self) -> list[list[float]]:
        return [[t, off] for t, off in self.steps]
