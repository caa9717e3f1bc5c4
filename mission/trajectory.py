"""A flight as arrays: what the metrics, the report and the plots read.

Same shape whatever produced it (in-process --fast run, a live UDP flight, a replayed tlog).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    t: np.ndarray                  # (T,) s, vehicle clock, from mission start
    pos: np.ndarray                # (T, N, 3) measured ENU m in the common frame
    vel: np.ndarray                # (T, N, 3) measured ENU m/s
    tilt: np.ndarray               # (T, N) rad, from the vehicles' attitude
    active: np.ndarray             # (T, N) bool: vehicle still part of the formation
    ref_pos: np.ndarray | None = None          # (T, N, 3) the coordinator's reference, if known
    step_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))   # coordinator step durations
    events: tuple[dict, ...] = ()              # {"t": s, "vehicle": i, "event": str}

    def __post_init__(self):
        n_t = self.t.shape[0]
        if self.pos.shape[0] != n_t or self.pos.ndim != 3 or self.pos.shape[2] != 3:
            raise ValueError(f"pos must be (T, N, 3) with T={n_t}, got {self.pos.shape}")
        n = self.pos.shape[1]
        for name in ("vel",):
            if getattr(self, name).shape != self.pos.shape:
                raise ValueError(f"{name} must be {self.pos.shape}, got {getattr(self, name).shape}")
        for name in ("tilt", "active"):
            if getattr(self, name).shape != (n_t, n):
                raise ValueError(f"{name} must be {(n_t, n)}, got {getattr(self, name).shape}")

    @property
    def n_vehicles(self) -> int:
        return self.pos.shape[1]

    def save(self, path) -> None:
        """Compact trajectory file (npz, float32 positions)."""
        arrays = dict(t=self.t, pos=self.pos.astype(np.float32), vel=self.vel.astype(np.float32),
                      tilt=self.tilt.astype(np.float32), active=self.active, step_ms=self.step_ms)
        if self.ref_pos is not None:
            arrays["ref_pos"] = self.ref_pos.astype(np.float32)
        np.savez_compressed(path, **arrays)
