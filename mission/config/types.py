"""The scenario as frozen dataclasses (package docstring: the YAML schema), and ConfigError."""
from __future__ import annotations

import math

from dataclasses import dataclass, field

import numpy as np

from contracts.constants import PX4_BASE_PORT, PX4_SITL_HOME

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
    jerk_max_mps3: float = 8.0     # reference external-acceleration rate limit (vehicles lag a step)
    # the vehicles' linear drag over mass (1/s) the tilt budget pays for at speed; NaN ("auto"):
    # the largest the vehicles publish (PX4 SIH: SIH_KDV / SIH_MASS), else reference.VEHICLE_DRAG_PER_S
    vehicle_drag_per_s: float = math.nan

    def onboard_velocity_limits(self) -> tuple[float, float, float]:
        """(horizontal, climb, descent) m/s for the vehicles' own controllers (PX4 MPC_XY_VEL_MAX,
        MPC_Z_VEL_MAX_UP/DN): above the reference's cap so the onboard controller never clips a
        feasible reference, within PX4's parameter ranges (20, 8, 4 m/s)."""
        v = 1.5 * self.max_speed_mps + 1.0
        return min(v, 20.0), min(v, 8.0), min(v, 4.0)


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
    base_port: int = PX4_BASE_PORT
    vehicles_per_process: int = 10
    wind_enu_mps: Vec3 = (0.0, 0.0, 0.0)
    gust_std_mps: float = 0.0
    gust_length_m: float = 0.0     # > 0: the gusts are one field over space correlated over this length
    airframe_spread: float = 0.0   # each vehicle's mass, drag, thrust within +-this fraction of the model's
    gps_noise_m: float = 0.0       # std of the vehicles' reported position noise (sim-vehicle --gps-noise)
    # sim-vehicle --airframe: "auto" flies the persona's model calibrated on its real SITL (px4-sih,
    # arducopter-sitl); "ideal" the stiff, exact vehicles that do what the coordinator asks
    airframe: str = "auto"
    home: Vec3 = PX4_SITL_HOME     # lat deg, lon deg, alt m AMSL


@dataclass(frozen=True)
class GeofenceSpec:
    """Where vehicles may fly: the coordinator clamps setpoints to it, sim-vehicle enforces it."""
    enabled: bool = False
    max_altitude_m: float = 120.0  # above home (ENU z)
    max_distance_m: float = 1000.0 # horizontal, from home (the ENU origin)
    polygon: tuple[tuple[float, float], ...] = ()   # optional ENU inclusion polygon (x, y), >= 3 vertices
    action: str = "hold"           # breach action: "hold" | "land" (PX4 GF_ACTION)


@dataclass(frozen=True)
class FailsafeSpec:
    """When the coordinator takes a vehicle out of the formation and lands it (the rest reconfigure).

    The failure detector catches a vehicle that lost control (a motor failure) although its link
    still talks - silence alone would never catch it: tilted past ``failure_tilt_rad`` (PX4's own
    FD_FAIL_R / FD_FAIL_P, 60 deg) or descending faster than ``failure_descent_mps`` (above any
    onboard descent limit: PX4's MPC_Z_VEL_MAX_DN tops out at 4 m/s; a quadrotor on three motors
    often stays level and just sinks) for ``failure_time_s`` (FD_FAIL_R_TTRI 0.3 s)."""
    battery_low: float = 0.2       # remaining charge fraction; below it the vehicle leaves and lands
    failure_tilt_rad: float = 1.05
    failure_descent_mps: float = 4.5
    failure_time_s: float = 0.3
    # What each vehicle does when the coordinator is lost, set on it at start (PX4 COM_OBL_RC_ACT,
    # ArduPilot FS_GCS_ENABLE): "land", or "hold" for a flight `formation fly --resume` takes over.
    coordinator_lost: str = "land"
    # Two vehicles whose *measured* positions come closer than this are braked and pushed apart
    # whatever the reference says (mission.method.guard): the last line when timing or tracking fails.
    separation_guard_m: float = 0.5


@dataclass(frozen=True)
class SecuritySpec:
    """MAVLink 2 signing. The key is never printed (repr=False) nor echoed in errors."""
    signing_key: bytes | None = field(default=None, repr=False)   # 32 bytes
    key_file: str = ""             # where the key came from, if from a file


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
    geofence: GeofenceSpec = field(default_factory=GeofenceSpec)
    security: SecuritySpec = field(default_factory=SecuritySpec)
    failsafe: FailsafeSpec = field(default_factory=FailsafeSpec)
    # lat deg, lon deg, alt m of the ENU origin: the `origin` key or an explicitly written
    # sim.home; None: `formation fly` takes it from the vehicles (mission.app.live)
    origin: Vec3 | None = None

    @property
    def goals(self) -> np.ndarray:
        """(N, 3) ENU goal of each vehicle: target plus its formation offset."""
        return np.asarray(self.target, dtype=float) + self.formation.offsets
