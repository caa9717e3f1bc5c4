"""Scenario configuration: frozen dataclasses (the seam between the YAML files and the coordinator).

ENU metres, seconds, radians everywhere. The loader (``load_scenario``) validates every field and
raises ConfigError naming the file, the field path and the bad value.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

Vec3 = tuple[float, float, float]


class ConfigError(ValueError):
    """A bad scenario file: the message names the file, the field path and the value."""


@dataclass(frozen=True)
class ObstacleSpec:
    kind: str                      # "hemisphere" | "ellipsoid" | "cylinder" (vertical axis)
    center: Vec3                   # ENU m; hemisphere/ellipsoid: centre (usually on the ground); cylinder: base centre
    radii: Vec3                    # ellipsoid semi-axes (a, b, c); hemisphere (r, r, r); cylinder (r, r, height)
    velocity: Vec3 = (0.0, 0.0, 0.0)              # m/s, constant drift
    waypoints: tuple[tuple[float, float, float, float], ...] = ()  # (t_s, x, y, z) centre path, linear between


@dataclass(frozen=True)
class FieldParams:
    """3D-APF gains (method.md)."""
    eps: float = 1.0               # attractive scale
    kp: float = 0.5                # vertical attraction scale
    m: float = 2.0                 # horizontal exponent
    k: float = 2.0                 # vertical exponent
    eta: float = 0.8               # repulsive scale
    ko: float = 2.0                # repulsive constant
    d_l: float = 10.0              # influence range to the obstacle surface, m
    k_s: float = 5.0               # paper's inside-obstacle constant (kept for the paper set)
    inside_gain: float = 50.0      # push-out acceleration gain inside an obstacle, m/s^2 per m
    vertical_gain: float = 0.0     # vertical virtual field gain (0 = off, the paper set)
    vertical_margin_m: float = 2.0 # vertical field vanishes this far above an obstacle's top
    vortex_gain: float = 0.0       # tangential escape gain used when a stall is detected (0 = off)
    stall_speed_mps: float = 0.3   # stall: speed below this ...
    stall_time_s: float = 1.0      # ... for this long, far from the goal
    separation_gain: float = 5.0   # inter-vehicle repulsion gain


@dataclass(frozen=True)
class ConstraintParams:
    enabled: bool = True
    ks: float = 10.0               # spring gain per constraint (rho in m^2)
    kd: float = 5.0                # damper gain per constraint
    edges: str = "auto-rigid"      # "auto-rigid" | "all-pairs" | "explicit"
    explicit_edges: tuple[tuple[int, int], ...] = ()


@dataclass(frozen=True)
class LimitParams:
    max_speed_mps: float = 5.0
    tilt_max_rad: float = 0.2      # reference acceleration cap |a_xy| <= tan(tilt) * (g + a_z)
    accel_z_min_mps2: float = -3.0
    accel_z_max_mps2: float = 5.0
    min_separation_m: float = 1.0
    drag_per_s: float = 1.5        # linear drag of the reference model (f / m), 1/s


@dataclass(frozen=True)
class FormationSpec:
    shape: str                     # "triangle" | "line" | "grid" | "polygon" | "explicit"
    offsets: np.ndarray            # (N, 3) ENU offsets of each slot from the formation centroid
    spacing_m: float = 4.0


@dataclass(frozen=True)
class VehicleSpec:
    count: int
    spawn: np.ndarray              # (N, 3) ENU start positions in the common frame (home = origin)


@dataclass(frozen=True)
class SimSpec:
    """How `formation run` starts the built-in vehicles."""
    persona: str = "px4"           # "px4" | "ardupilot"
    base_port: int = 14540
    vehicles_per_process: int = 10
    wind_enu_mps: Vec3 = (0.0, 0.0, 0.0)
    gust_std_mps: float = 0.0
    home: Vec3 = (47.397742, 8.545594, 488.0)   # lat deg, lon deg, alt m (PX4 SITL default)


@dataclass(frozen=True)
class Scenario:
    name: str
    source: str                    # file path it was loaded from
    method: str                    # "apf-cd" | "leader-follower" | "virtual-structure" | "behavior"
    param_set: str                 # "tuned" | "paper"
    vehicles: VehicleSpec
    formation: FormationSpec
    target: Vec3                   # ENU m; the formation centroid goes here
    obstacles: tuple[ObstacleSpec, ...]
    field: FieldParams
    constraints: ConstraintParams
    limits: LimitParams
    rate_hz: float = 50.0          # coordinator rate
    dt_s: float = 0.01             # reference-dynamics integration step
    duration_s: float = 40.0
    goal_tolerance_m: float = 0.5
    seed: int = 0
    sim: SimSpec = field(default_factory=SimSpec)

    @property
    def goals(self) -> np.ndarray:
        """(N, 3) ENU goal of each vehicle: target plus its formation offset."""
        return np.asarray(self.target, dtype=float) + self.formation.offsets
