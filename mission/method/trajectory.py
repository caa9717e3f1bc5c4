"""A flight as arrays: what the metrics, the report and the plots read.

Same shape whatever produced it (in-process --fast run, a live UDP flight, a replayed tlog).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FormationSegment:
    """The formation a flight was judged against from time t_s on (it changes when a vehicle is
    lost and the rest reconfigure): each vehicle's goal and the constraint edges."""
    t_s: float
    goals: np.ndarray              # (N, 3) ENU goal per vehicle (rows of dropped vehicles unused)
    edges: np.ndarray              # (E, 2) constraint edges
    desired: np.ndarray            # (E,) desired edge lengths, m

    def as_dict(self) -> dict:
        return {"t_s": self.t_s, "goals": self.goals.tolist(), "edges": self.edges.tolist(),
                "desired": self.desired.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "FormationSegment":
        return cls(t_s=float(d["t_s"]), goals=np.asarray(d["goals"], dtype=float).reshape(-1, 3),
                   edges=np.asarray(d["edges"], dtype=int).reshape(-1, 2),
                   desired=np.asarray(d["desired"], dtype=float).reshape(-1))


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
    segments: tuple[FormationSegment, ...] = ()  # formation changes; empty = the scenario's throughout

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
